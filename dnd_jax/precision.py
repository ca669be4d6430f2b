"""Full float32 matrix products for the physics, on every backend.

On NVIDIA GPUs since Ampere, XLA computes a float32 ``dot`` at JAX's default precision from
TF32-rounded inputs (a 10-bit mantissa, ≈ 5e-4 relative). Networks do not mind; the physics
does. The composite-rigid-body mass matrix (``dynamics._mass_matrix``: M_kl = s_kᵀ I^c s_l,
the entries of one symmetric matrix from separate products) then is no longer positive
definite to float32 accuracy — its smallest eigenvalue, ≈ 0.05 against entries up to ≈ 75, is
of the size of the rounding — and cuSOLVER's Cholesky of it fails: on an H100 (2026-12-14,
``benchmarks/NOTES.md``) the float32 window's motion was NaN. (Eq. 1's Jᵀ m J, the form before,
stays a Gram matrix of the rounded J and so stayed positive definite; its motion differed from
float64 by 6e-4 rad on the H100 against 1e-4 on the CPU.)

So the physics' public functions trace their products at ``"highest"`` precision (true float32
products; the CPU computes them so anyway, so nothing changes there): ``physics`` wraps a
function in ``jax.default_matmul_precision``. ``tests/test_precision.py`` lowers the rollout for
CUDA and checks that every ``dot_general`` in it asks for the highest precision.
"""

from __future__ import annotations

import functools

import jax

PRECISION = "highest"  # jax.default_matmul_precision's name for full float32 products


def physics(fn):
    """``fn`` with every matrix product it traces at ``PRECISION``."""

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        with jax.default_matmul_precision(PRECISION):
            return fn(*args, **kwargs)

    return wrapped


__all__ = ["PRECISION", "physics"]
