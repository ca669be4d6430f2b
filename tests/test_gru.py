"""``nets.gru``: the fused bidirectional GRU against flax's own modules (``nn.Bidirectional`` of
two ``nn.RNN(nn.GRUCell)``), the reference it replaces: the same parameter tree and initial
values, the same outputs and gradients."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import linen as nn

from dnd_jax.nets import gru

T, F, H = 7, 5, 4


class _Trunk(nn.Module):  # the GRU as DyNet's trunk calls it: inside a compact method
    unroll: int = 1
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        return gru.bidirectional(x, H, self.dtype, self.unroll)


class _Flax(nn.Module):  # flax's modules, written here as flax documents them
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        cell = lambda: nn.GRUCell(H, dtype=self.dtype, param_dtype=self.dtype)  # noqa: E731
        return nn.Bidirectional(nn.RNN(cell()), nn.RNN(cell()))(x)


def _x(dtype, lead=(3,)):
    return jax.random.normal(jax.random.PRNGKey(1), lead + (T, F), dtype)


def test_parameters_are_flax_grucells():
    """Same tree (``GRUCell_0`` forward, ``GRUCell_1`` backward, flax's Dense names and shapes)
    and the same initial values, so checkpoints of either load in the other."""
    ours = _Trunk().init(jax.random.PRNGKey(0), _x(jnp.float32))
    ref = _Flax().init(jax.random.PRNGKey(0), _x(jnp.float32))
    a, b = jax.tree_util.tree_leaves_with_path(ours), jax.tree_util.tree_leaves_with_path(ref)
    assert [k for k, _ in a] == [k for k, _ in b]
    for (k, u), (_, v) in zip(a, b):
        assert u.shape == v.shape and u.dtype == v.dtype, k
        np.testing.assert_array_equal(u, v, err_msg=jax.tree_util.keystr(k))


@pytest.mark.parametrize("unroll", [1, T])
def test_outputs_and_gradients_are_flaxs(unroll):
    """float64: the same outputs (batch dims, both directions) and parameter gradients as flax's
    modules to 1e-12; float32 to its rounding."""
    with jax.enable_x64(True):
        x = _x(jnp.float64, lead=(2, 3))
        params = _Flax(jnp.float64).init(jax.random.PRNGKey(0), x)
        ours, ref = _Trunk(unroll, jnp.float64), _Flax(jnp.float64)
        y, y_ref = ours.apply(params, x), ref.apply(params, x)
        assert y.shape == (2, 3, T, 2 * H)
        np.testing.assert_allclose(y, y_ref, rtol=0, atol=1e-12)
        w = jax.random.normal(jax.random.PRNGKey(2), y.shape, jnp.float64)
        loss = lambda m: lambda p: jnp.sum(w * jnp.tanh(m.apply(p, x)))  # noqa: E731
        g, g_ref = jax.grad(loss(ours))(params), jax.grad(loss(ref))(params)
        for u, v in zip(jax.tree_util.tree_leaves(g), jax.tree_util.tree_leaves(g_ref)):
            np.testing.assert_allclose(u, v, rtol=0, atol=1e-12)
    x32 = _x(jnp.float32)
    p32 = _Flax().init(jax.random.PRNGKey(0), x32)
    np.testing.assert_allclose(_Trunk(unroll).apply(p32, x32), _Flax().apply(p32, x32), rtol=0, atol=1e-5)


def test_the_backward_direction_reads_the_frames_last_to_first():
    """The forward half at frame t has seen frames 0 … t, the backward half frames t … T − 1:
    changing the last frame moves the forward half at that frame only, and the backward half at
    every frame."""
    x = _x(jnp.float32, lead=())
    params = _Trunk().init(jax.random.PRNGKey(0), x)
    y = _Trunk().apply(params, x)
    y_last = _Trunk().apply(params, x.at[-1].add(1.0))
    moved = np.abs(np.asarray(y_last - y)) > 1e-7  # (T, 2H)
    assert not moved[:-1, :H].any() and moved[-1, :H].any()      # forward: the last frame only
    assert moved[:, H:].any(axis=1).all()                         # backward: every frame


def test_a_bad_implementation_name_raises(monkeypatch):
    monkeypatch.setattr(gru, "IMPL", "cudnn")
    with pytest.raises(ValueError, match="gru.IMPL"):
        _Trunk().init(jax.random.PRNGKey(0), _x(jnp.float32))


def test_float64_parameters_compute_in_the_modules_dtype():
    """Like flax's Dense (which promotes to its dtype), float64 parameters in a float32 module
    give float32 outputs, flax's to float32 rounding (the infer tests' float64 checkpoints)."""
    x = _x(jnp.float32)
    with jax.enable_x64(True):
        p64 = jax.tree_util.tree_map(lambda a: a.astype(jnp.float64), _Flax().init(jax.random.PRNGKey(0), x))
        y, y_ref = _Trunk().apply(p64, x), _Flax().apply(p64, x)
    assert y.dtype == y_ref.dtype == jnp.float32
    np.testing.assert_allclose(y, y_ref, rtol=0, atol=1e-5)
