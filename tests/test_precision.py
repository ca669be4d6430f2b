"""The physics' matrix products ask for full float32 precision when lowered for a GPU.

The claim (``dnd_jax.precision``): at JAX's default precision an NVIDIA GPU multiplies float32
matrices from TF32-rounded inputs, which made the composite-rigid-body M indefinite and the
H100's float32 window NaN; every product the rollout and the dynamics' public functions trace
must therefore carry ``precision = HIGHEST``. Checked on the StableHLO that JAX lowers for CUDA
(cross-lowered here, no GPU), where each ``dot_general`` states its precision."""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import pytest

from dnd_jax import body as body_lib
from dnd_jax import contact, dynamics
from dnd_jax import rollout as R
from dnd_jax.bench import timing


def _precisions(fn, *args) -> list[str]:
    text = jax.jit(fn).trace(*args).lower(lowering_platforms=("cuda",)).as_text()
    dots = re.findall(r"stablehlo\.dot_general.*", text)
    assert dots, "no matrix product lowered: the check would be empty"
    return [m.group(1) if (m := re.search(r"precision = \[([A-Z]+), ([A-Z]+)\]", d)) else "none" for d in dots]


@pytest.fixture(scope="module")
def window():
    mj = timing.template_mj_model()
    inputs, init = timing.stance_window(mj, T=2)
    body = body_lib.load(dtype=jnp.float32)
    return body, timing.to_device(inputs, jnp.float32), timing.to_device(init, jnp.float32)


def test_rollout_products_are_full_precision(window):
    body, inputs, init = window
    cfg = R.RolloutConfig()
    got = _precisions(lambda b, i, s: R.rollout(b, i, s, cfg), body, inputs, init)
    assert set(got) == {"HIGHEST"}, f"{len(got)} products, precisions {sorted(set(got))}"


@pytest.mark.parametrize("fn", [dynamics.quantities, dynamics.quantities_mjx])
def test_dynamics_products_are_full_precision(window, fn):
    body, _, init = window
    assert set(_precisions(lambda b, q, qd: fn(b, q, qd), body, init.q, init.qd)) == {"HIGHEST"}


def test_contact_projection_products_are_full_precision(window):
    body, _, init = window
    Qs = dynamics.quantities(body, init.q, init.qd)
    args = (Qs.jac_site, jnp.zeros(4), jnp.eye(3), init.qd, jnp.zeros(3), jnp.ones(4), 1 / 30, Qs.M)
    assert set(_precisions(lambda *a: contact.project(*a).qd, *args)) == {"HIGHEST"}


def test_a_plain_product_is_not_full_precision():
    """The check can fail: a product traced outside ``precision.physics`` lowers at DEFAULT."""
    a = jnp.ones((4, 4), jnp.float32)
    assert set(_precisions(lambda a: a @ a, a)) == {"DEFAULT"}
