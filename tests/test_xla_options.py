"""``dnd_jax.xla_options``: the per-compile XLA options of our entry points.

The reference is XLA itself: its option parser rejects a command-type name it does not know,
so compiling with our list proves every name in it is one of XLA's. (What the options do to
speed is a GPU question, answered by ``python -m experiments.benchmark``, never by a test.)
"""

import jax
import jax.numpy as jnp
import pytest

from dnd_jax import model as model_lib
from dnd_jax import xla_options
from dnd_jax.infer import _clip_step, _clip_step_motion

KEY = "xla_gpu_enable_command_buffer"


def test_only_a_gpu_with_graph_loops_gets_options(monkeypatch):
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    assert xla_options.compiler_options(backend="cpu", graph_loops=True) == {}
    assert xla_options.compiler_options(backend="gpu", graph_loops=False) == {}
    types = xla_options.compiler_options(backend="gpu", graph_loops=True)[KEY].split(",")
    assert types[:len(xla_options.DEFAULT_COMMAND_TYPES)] == list(xla_options.DEFAULT_COMMAND_TYPES)
    assert {"WHILE", "CONDITIONAL"} <= set(types)
    assert xla_options.compiler_options() == {}  # off by default, and this is a CPU
    with pytest.raises(TypeError, match="graph_loops"):
        xla_options.compiler_options(backend="gpu", graph_loops=1)


def test_the_users_xla_flags_win(monkeypatch):
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_enable_command_buffer=FUSION")
    assert xla_options.compiler_options(backend="gpu", graph_loops=True) == {}


def test_xla_accepts_every_command_type_we_name(monkeypatch):
    """XLA parses the option on any backend (the CPU ignores a GPU option's effect); a name it
    does not know is an error, so the check can fail."""
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    opts = xla_options.compiler_options(backend="gpu", graph_loops=True)
    f = lambda x: jax.lax.fori_loop(0, 3, lambda i, a: jnp.sin(a), x)  # noqa: E731
    x = jnp.ones(4)
    got = jax.jit(f, compiler_options=opts).lower(x).compile()(x)
    assert jnp.allclose(got, jax.jit(f)(x))
    with pytest.raises(Exception, match="not a valid enum value"):
        jax.jit(f, compiler_options={KEY: opts[KEY] + ",LOOPS"}).lower(x).compile()


def test_infers_step_follows_the_setting(monkeypatch):
    """``infer`` compiles one step per config and setting: flipping ``GRAPH_LOOPS`` gives
    another step (no stale executable), flipping it back the first one again (cached)."""
    cfg = model_lib.ModelConfig.small()
    first = _clip_step(cfg)
    monkeypatch.setattr(xla_options, "GRAPH_LOOPS", not xla_options.GRAPH_LOOPS)
    assert _clip_step(cfg) is not first
    assert _clip_step_motion(cfg) is _clip_step_motion(cfg)
    monkeypatch.undo()
    assert _clip_step(cfg) is first
