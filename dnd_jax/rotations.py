"""Rotations: paper Euler angles <-> rotation matrix <-> axis-angle <-> quaternion.

Conventions (DESIGN.md §2):

- **Euler** ``e = (α, β, γ)`` with ``R = Rz(γ) · Ry(β) · Rx(α)`` (the paper's, supplement Eq. 9).
  In scipy's words this is the *extrinsic* ``"xyz"`` sequence with angles ``(α, β, γ)``.
- **Quaternion** ``(w, x, y, z)``, scalar first, as MuJoCo stores them.
- **Axis-angle** ``r = θ · n`` (a rotation vector, SMPL/AMASS ``poses``).

Every function takes arrays with arbitrary leading batch dimensions ``(...)``.

Singularities, and what we do about them:

- ``matrix_to_euler`` at gimbal lock (``cos β = 0``, i.e. ``R[2, 0] = ∓1``): only ``α ∓ γ`` is
  defined; we return ``γ = 0`` and put the whole rotation into ``α``. The returned angles still
  reproduce ``R`` exactly. ``β`` is taken from ``atan2`` (not ``asin``) so it is accurate near
  ±π/2 too.
- ``axis_angle_to_matrix`` / ``axis_angle_to_quat`` at ``θ → 0``: the ``sin θ / θ`` and
  ``(1 − cos θ) / θ²`` factors switch to their Taylor series, with the "double where" so that
  gradients stay finite at exactly zero.
- ``matrix_to_quat`` uses Shepperd's method (the largest of the four candidate pivots), so it is
  stable for every rotation, θ = π included; ``quat_to_axis_angle`` uses ``atan2`` and picks the
  ``w ≥ 0`` hemisphere, so θ ∈ [0, π].

Why hand-written rather than ``jax.scipy.spatial.transform.Rotation``: we need arbitrary
leading batch dims inside ``vmap``/``scan``, MuJoCo's scalar-first order, and gradients that are
finite at the singular points above (the training loss differentiates through these). The
tests check every function against ``scipy.spatial.transform.Rotation`` as the reference.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax

_SMALL_ANGLE = 1e-4  # below this θ, Taylor series: exact to float32 and float64 rounding


def skew(v):
    """``[v]×`` such that ``skew(v) @ u = v × u``.  (..., 3) → (..., 3, 3)."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack(
        [jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2
    )


def matmul3(a, b):
    """``a @ b`` for 3 × 3 blocks, written as three broadcast products.  (..., 3, 3) and
    (..., 3, k), batch dimensions broadcast, → (..., 3, k).

    The same sums as a dot, at full float32 precision whatever the matmul precision setting (no
    TF32 on a GPU).
    Why not ``@``: on a GPU XLA gives every dot a kernel of its own and ends the fusions around it,
    and at batch 1 each kernel is a launch; elementwise products fuse with their neighbours (the
    kinematic tree's products were ≈ 20 of the ≈ 100 kernels of a rollout step)."""
    return a[..., :, 0:1] * b[..., 0:1, :] + a[..., :, 1:2] * b[..., 1:2, :] + a[..., :, 2:3] * b[..., 2:3, :]


def matvec3(a, v):
    """``a @ v`` for 3 × 3 blocks (see ``matmul3``).  (..., 3, 3) and (..., 3), broadcast → (..., 3)."""
    return a[..., :, 0] * v[..., None, 0] + a[..., :, 1] * v[..., None, 1] + a[..., :, 2] * v[..., None, 2]


def cross3(a, b, axis: int = -1):
    """``a × b``, written out over ``axis`` (the vectors' axis of both, and of the result).
    (..., 3) and (..., 3), batch dimensions broadcast (a (3,) against (n, 3) needs no
    ``broadcast_to``) → (..., 3).

    Why not ``jnp.cross``: it broadcasts both arguments to one shape, stacks the three components
    on a new leading axis and moves that axis last. On a GPU XLA turned those broadcast
    components into kernels of their own — in the rollout's step the inertial wrench's cross
    products with the camera's ω were 24 one-column broadcast kernels per 4 steps (the H100's
    compiled window, benchmarks/NOTES.md); here the scalar components fuse into their products."""
    a0, a1, a2 = (lax.index_in_dim(a, i, axis, keepdims=False) for i in range(3))
    b0, b1, b2 = (lax.index_in_dim(b, i, axis, keepdims=False) for i in range(3))
    out = jnp.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)
    return out if axis in (-1, out.ndim - 1) else jnp.moveaxis(out, -1, axis)


def euler_to_matrix(e):
    """Paper Euler ``(α, β, γ)`` → ``Rz(γ) Ry(β) Rx(α)``.  (..., 3) → (..., 3, 3).

    The product written out (supplement Eq. 9): one fusion instead of three matrices and two dots."""
    ca, sa = jnp.cos(e[..., 0]), jnp.sin(e[..., 0])
    cb, sb = jnp.cos(e[..., 1]), jnp.sin(e[..., 1])
    cg, sg = jnp.cos(e[..., 2]), jnp.sin(e[..., 2])
    return jnp.stack(
        [
            jnp.stack([cg * cb, cg * sb * sa - sg * ca, cg * sb * ca + sg * sa], -1),
            jnp.stack([sg * cb, sg * sb * sa + cg * ca, sg * sb * ca - cg * sa], -1),
            jnp.stack([-sb, cb * sa, cb * ca], -1),
        ],
        -2,
    )


def matrix_to_euler(R):
    """Rotation matrix → paper Euler ``(α, β, γ)``, β ∈ [−π/2, π/2].  (..., 3, 3) → (..., 3).

    At gimbal lock (|cos β| < √eps of the dtype) γ is set to 0 (module docstring); that threshold
    bounds the round-trip error by ≈ 2√eps (3e-8 in float64, 7e-4 in float32) on both sides."""
    sy = jnp.sqrt(R[..., 0, 0] ** 2 + R[..., 1, 0] ** 2)  # = |cos β|
    beta = jnp.arctan2(-R[..., 2, 0], sy)
    locked = sy < jnp.sqrt(jnp.finfo(sy.dtype).eps)
    alpha_free = jnp.arctan2(R[..., 2, 1], R[..., 2, 2])
    gamma_free = jnp.arctan2(R[..., 1, 0], R[..., 0, 0])
    # At lock with γ = 0: R = Ry(β) Rx(α), so R[0,1] = sinβ sinα, R[1,1] = cos α.
    sb = jnp.sign(-R[..., 2, 0])
    alpha_lock = jnp.arctan2(sb * R[..., 0, 1], R[..., 1, 1])
    alpha = jnp.where(locked, alpha_lock, alpha_free)
    gamma = jnp.where(locked, 0.0, gamma_free)
    return jnp.stack([alpha, beta, gamma], -1)


def euler_rate_matrix(e):
    """Supplement Eq. 9: ``W(β, γ)`` with ``ω = W · (α̇, β̇, γ̇)`` in the parent frame.

    (..., 3) → (..., 3, 3); only β = e[..., 1] and γ = e[..., 2] enter."""
    b, g = e[..., 1], e[..., 2]
    cb, sb, cg, sg = jnp.cos(b), jnp.sin(b), jnp.cos(g), jnp.sin(g)
    o, i = jnp.zeros_like(b), jnp.ones_like(b)
    return jnp.stack(
        [jnp.stack([cb * cg, -sg, o], -1), jnp.stack([cb * sg, cg, o], -1), jnp.stack([-sb, o, i], -1)],
        -2,
    )


def _safe_norm(v):
    """|v| with a finite gradient at v = 0 (returns 0 there)."""
    sq = jnp.sum(v * v, axis=-1)
    nz = sq > 0
    return jnp.where(nz, jnp.sqrt(jnp.where(nz, sq, 1.0)), 0.0)


def axis_angle_to_matrix(r):
    """Rodrigues: rotation vector → matrix (the exponential map of so(3)).  (..., 3) → (..., 3, 3)."""
    theta = _safe_norm(r)
    small = theta < _SMALL_ANGLE
    t = jnp.where(small, 1.0, theta)  # "double where": no 0/0 in either branch's gradient
    t2 = theta * theta
    a = jnp.where(small, 1.0 - t2 / 6.0, jnp.sin(t) / t)  # sin θ / θ
    b = jnp.where(small, 0.5 - t2 / 24.0, (1.0 - jnp.cos(t)) / (t * t))  # (1 − cos θ) / θ²
    K = skew(r)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=r.dtype), K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * matmul3(K, K)


so3_exp = axis_angle_to_matrix


def axis_angle_to_quat(r):
    """Rotation vector → unit quaternion (w, x, y, z), w ≥ 0 for θ ≤ π.  (..., 3) → (..., 4)."""
    theta = _safe_norm(r)
    small = theta < _SMALL_ANGLE
    t = jnp.where(small, 1.0, theta)
    half_sinc = jnp.where(small, 0.5 - theta * theta / 48.0, jnp.sin(0.5 * t) / t)  # sin(θ/2)/θ
    return jnp.concatenate([jnp.cos(0.5 * theta)[..., None], half_sinc[..., None] * r], -1)


def quat_to_axis_angle(q):
    """Unit quaternion (w, x, y, z) → rotation vector with θ ∈ [0, π].  (..., 4) → (..., 3)."""
    q = q * jnp.where(q[..., :1] < 0, -1.0, 1.0)  # the w ≥ 0 hemisphere: θ ≤ π
    v = q[..., 1:]
    s = _safe_norm(v)  # = sin(θ/2)
    theta = 2.0 * jnp.arctan2(s, q[..., 0])
    small = s < 1e-7
    sd = jnp.where(small, 1.0, s)
    # θ / sin(θ/2) → 2 (1 + θ²/24) as θ → 0; with w ≈ 1, s ≈ θ/2.
    scale = jnp.where(small, 2.0 / jnp.where(small, q[..., 0], 1.0), theta / sd)
    return scale[..., None] * v


def quat_to_matrix(q):
    """Quaternion (w, x, y, z), normalised here → rotation matrix.  (..., 4) → (..., 3, 3)."""
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quat(R):
    """Rotation matrix → unit quaternion (w, x, y, z) with w ≥ 0 (Shepperd).  (..., 3, 3) → (..., 4)."""
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    # Four candidate quaternions, each scaled by 4·(its pivot component); pick the largest pivot.
    cand = jnp.stack(
        [
            jnp.stack([1 + tr, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1),
            jnp.stack([R[..., 2, 1] - R[..., 1, 2], 1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0]], -1),
            jnp.stack([R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22, R[..., 1, 2] + R[..., 2, 1]], -1),
            jnp.stack([R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1], 1 - m00 - m11 + m22], -1),
        ],
        -2,
    )  # (..., 4 candidates, 4)
    pivots = jnp.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    k = jnp.argmax(pivots, axis=-1)
    q = jnp.take_along_axis(cand, k[..., None, None], axis=-2)[..., 0, :]
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return q * jnp.where(q[..., :1] < 0, -1.0, 1.0)


def matrix_to_axis_angle(R):
    """Rotation matrix → rotation vector, θ ∈ [0, π].  (..., 3, 3) → (..., 3)."""
    return quat_to_axis_angle(matrix_to_quat(R))


def euler_to_quat(e):
    """Paper Euler → quaternion (w, x, y, z).  (..., 3) → (..., 4)."""
    ha, hb, hg = 0.5 * e[..., 0], 0.5 * e[..., 1], 0.5 * e[..., 2]
    ca, sa, cb, sb, cg, sg = jnp.cos(ha), jnp.sin(ha), jnp.cos(hb), jnp.sin(hb), jnp.cos(hg), jnp.sin(hg)
    # q = qz(γ) ⊗ qy(β) ⊗ qx(α)
    w = cg * cb * ca + sg * sb * sa
    x = cg * cb * sa - sg * sb * ca
    y = cg * sb * ca + sg * cb * sa
    z = sg * cb * ca - cg * sb * sa
    return jnp.stack([w, x, y, z], -1)


def quat_to_euler(q):
    """Quaternion (w, x, y, z) → paper Euler.  (..., 4) → (..., 3)."""
    return matrix_to_euler(quat_to_matrix(q))


def axis_angle_to_euler(r):
    """Rotation vector → paper Euler.  (..., 3) → (..., 3)."""
    return matrix_to_euler(axis_angle_to_matrix(r))


def euler_to_axis_angle(e):
    """Paper Euler → rotation vector.  (..., 3) → (..., 3)."""
    return quat_to_axis_angle(euler_to_quat(e))


def quat_mul(a, b):
    """Hamilton product ``a ⊗ b`` (w, x, y, z).  (..., 4), (..., 4) → (..., 4)."""
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def quat_conj(q):
    """Conjugate (= inverse for unit quaternions).  (..., 4) → (..., 4)."""
    return q * jnp.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def quat_slerp(q0, q1, t):
    """Spherical linear interpolation along the shorter arc.  (..., 4), (..., 4), (...) → (..., 4)."""
    t = jnp.asarray(t, dtype=q0.dtype)
    dot = jnp.sum(q0 * q1, -1)
    q1 = jnp.where((dot < 0)[..., None], -q1, q1)
    dot = jnp.abs(dot)
    # Relative rotation q0⁻¹ q1 as a rotation vector, scaled by t: exact and stable at dot → 1.
    rel = quat_to_axis_angle(quat_mul(quat_conj(q0), q1))
    return quat_mul(q0, axis_angle_to_quat(rel * t[..., None]))


def geodesic_angle(R1, R2):
    """Angle of ``R1ᵀ R2`` in [0, π].  (..., 3, 3), (..., 3, 3) → (...)."""
    return _safe_norm(matrix_to_axis_angle(jnp.swapaxes(R1, -1, -2) @ R2))


def unwrap_euler(e, axis=0):
    """Make a sequence of Euler angles continuous along ``axis`` (removes 2π jumps).

    Equivalent rotations are kept equivalent: each angle is unwrapped on its own, which is
    valid because adding 2π to any one Euler angle leaves the rotation unchanged."""
    return jnp.unwrap(e, axis=axis)
