"""DyNet's bidirectional GRU (supplement §C.2) with its gates' products fused.

The recurrence is flax's ``GRUCell`` (Cho et al. 2014, the form with the reset gate applied to
the recurrent product), per direction, frame t, hidden state h (H,):

    r = σ(W_ir x_t + b_ir + W_hr h)          z = σ(W_iz x_t + b_iz + W_hz h)
    n = tanh(W_in x_t + b_in + r ⊙ (W_hn h + b_hn))       h ← (1 − z) ⊙ n + z ⊙ h

from h = 0, the forward direction over t = 0 … T − 1 and the backward one over T − 1 … 0; the
output at each frame is [h_fwd(t), h_bwd(t)] (``nn.Bidirectional(nn.RNN(cell), nn.RNN(cell))``
with its default merge).

Why not flax's modules: they compute each gate's input and recurrent terms as separate ``Dense``
calls at every frame, six products per frame and direction. At batch 1 on a GPU each product is
a kernel launch, and the GRU was 145 of the 350 kernels of the model window outside the
rollout's loop (the H100's compiled window, benchmarks/NOTES.md). Here every frame's input
terms of both directions are one product before the loop, and each frame's recurrent terms of
both directions one batched product. The sums are the same; only float rounding differs.

Parameters keep flax's names and shapes (``GRUCell_0`` forward, ``GRUCell_1`` backward, each
with Dense layers ``ir iz in`` (kernel (F, H), bias) and ``hr hz`` (kernel (H, H)), ``hn``
(kernel, bias)) and initialisers, so checkpoints load in either implementation. ``IMPL =
"flax"`` runs flax's modules instead: the reference of the tests and the benchmark's A/B.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import linen as nn

IMPLS = ("fused", "flax")
IMPL = "fused"


class GRUWeights(NamedTuple):
    """One direction's gates stacked in the order r, z, n along the last axis."""

    w_i: jax.Array  # (F, 3H) input kernels
    b_i: jax.Array  # (3H,)   input biases
    w_h: jax.Array  # (H, 3H) recurrent kernels
    b_h: jax.Array  # (3H,)   recurrent biases: 0, 0, b_hn


class _DenseParams(nn.Module):
    """The kernel (F, H) and bias (H,) or None of one of ``GRUCell``'s ``Dense`` layers, under
    its parameter names and with its initialisers."""

    features: int
    use_bias: bool
    recurrent: bool
    dtype: jnp.dtype

    @nn.compact
    def __call__(self, in_features: int):
        init = nn.initializers.orthogonal() if self.recurrent else nn.linear.default_kernel_init
        kernel = self.param("kernel", init, (in_features, self.features), self.dtype)
        bias = (self.param("bias", nn.initializers.zeros_init(), (self.features,), self.dtype)
                if self.use_bias else None)
        return kernel, bias


class GRUParams(nn.Module):
    """One direction's parameters (flax's ``GRUCell`` tree) → ``GRUWeights``."""

    features: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, in_features: int) -> GRUWeights:
        H, dt = self.features, self.dtype
        ir, iz, in_ = (_DenseParams(H, True, False, dt, name=n)(in_features) for n in ("ir", "iz", "in"))
        hr, hz = (_DenseParams(H, False, True, dt, name=n)(H) for n in ("hr", "hz"))
        hn = _DenseParams(H, True, True, dt, name="hn")(H)
        cat = lambda *a: jnp.concatenate(a, -1).astype(dt)  # noqa: E731  (Dense computes in its dtype)
        return GRUWeights(w_i=cat(ir[0], iz[0], in_[0]), b_i=cat(ir[1], iz[1], in_[1]),
                          w_h=cat(hr[0], hz[0], hn[0]), b_h=cat(jnp.zeros((2 * H,), dt), hn[1]))


def bidirectional_gru(x, fwd: GRUWeights, bwd: GRUWeights, unroll: int = 1):
    """x (..., T, F) → (..., T, 2H): the forward direction's state at each frame, then the
    backward one's (module docstring). ``unroll``: frames per iteration of the time loop."""
    H = fwd.w_h.shape[0]
    T = x.shape[-2]
    lead = x.shape[:-2]
    # Every frame's input terms, both directions: one product.  (..., T, 6H)
    gx = x @ jnp.concatenate([fwd.w_i, bwd.w_i], -1) + jnp.concatenate([fwd.b_i, bwd.b_i])
    gx = jnp.moveaxis(gx, -2, 0)  # (T, ..., 6H)
    # (T, 2, ..., 3H): at step s the forward direction reads frame s, the backward T − 1 − s.
    gx = jnp.stack([gx[..., :3 * H], gx[::-1, ..., 3 * H:]], axis=1)
    w_h = jnp.stack([fwd.w_h, bwd.w_h])  # (2, H, 3H)
    b_h = jnp.stack([fwd.b_h, bwd.b_h]).reshape((2,) + (1,) * len(lead) + (3 * H,))

    def step(h, g):  # h (2, ..., H), g (2, ..., 3H)
        gh = jnp.einsum("d...h,dhk->d...k", h, w_h) + b_h  # both directions: one batched product
        r = jax.nn.sigmoid(g[..., :H] + gh[..., :H])
        z = jax.nn.sigmoid(g[..., H:2 * H] + gh[..., H:2 * H])
        n = jnp.tanh(g[..., 2 * H:] + r * gh[..., 2 * H:])
        h = (1.0 - z) * n + z * h
        return h, h

    h0 = jnp.zeros((2,) + lead + (H,), x.dtype)
    _, hs = jax.lax.scan(step, h0, gx, unroll=max(1, min(unroll, T)))  # (T, 2, ..., H)
    out = jnp.concatenate([hs[:, 0], hs[::-1, 1]], axis=-1)  # (T, ..., 2H), frames in order
    return jnp.moveaxis(out, 0, -2)


def bidirectional(x, features: int, dtype=jnp.float32, unroll: int = 1):
    """(..., T, F) → (..., T, 2H) (module docstring); ``IMPL`` picks the implementation. Call it
    inside a compact method: the parameters are the caller's submodules ``GRUCell_0`` and
    ``GRUCell_1``, where flax's ``nn.GRUCell``s made in the caller would put them."""
    if IMPL not in IMPLS:
        raise ValueError(f"gru.IMPL: expected one of {IMPLS}, got {IMPL!r}")
    if IMPL == "flax":
        # The GRU's carry is created in its param dtype: keep it the compute dtype.
        cell = lambda: nn.GRUCell(features, dtype=dtype, param_dtype=dtype)  # noqa: E731
        return nn.Bidirectional(nn.RNN(cell(), unroll=unroll), nn.RNN(cell(), unroll=unroll))(x)
    x = x.astype(dtype)
    fwd = GRUParams(features, dtype, name="GRUCell_0")(x.shape[-1])
    bwd = GRUParams(features, dtype, name="GRUCell_1")(x.shape[-1])
    return bidirectional_gru(x, fwd, bwd, unroll)
