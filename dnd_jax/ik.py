"""Hybrid analytical inverse kinematics (HybrIK: Li et al., CVPR 2021), on our skeleton.

3D joint positions fix every bone's *direction* but not the rotation about it; HybrIK splits
each joint rotation into a **swing** (found analytically from the bone directions) and a
**twist** about the bone (predicted by the network), ``R_i = R_sw,i · R_tw,i`` (their Eq. 4).

Definitions used here (one frame; callers ``vmap`` over frames):

- Rest skeleton: ``o_i = body.rest_offsets(betas)[i]``, joint i's offset in its parent's frame
  at rest (SMPL axes: x left, y up, z forward; body frames are aligned with these at rest).
  Forward kinematics: ``G_i = G_pa(i) R_i``, ``J_i = J_pa(i) + G_pa(i) o_i`` with ``R_i`` the
  local rotation (relative to the parent; the root's is global) and ``G_i`` the global one.
- Twist axis ``t_i`` of joint i (i = 1..23), a unit vector in joint i's own frame:
    * one child c (17 joints): ``t_i = o_c / |o_c|``, the rest direction of the bone i → c;
    * the leaves head, hands, feet (15, 22, 23, 10, 11), which have no child bone in our
      24-joint tree: ``t_i = o_i / |o_i|``, the direction of the bone that ends at i. HybrIK's
      29-joint skeleton gives these joints extra end points; with 24 joints their swing is
      unobservable, so we set ``R_i = R_tw,i`` (swing = identity): head yaw about the neck
      axis, hand roll about the forearm axis, toe roll about the foot axis;
    * spine3 (9), three children: ``t_9`` = the neck direction (recorded by
      ``twist_from_rotations`` for completeness; the IK does not use φ_9, see below).
  The twist angle ``φ_i`` is the angle of ``R_i``'s twist about ``t_i`` in the decomposition
  ``R_i = R_sw(t_i → R_i t_i) · Rot(t_i, φ_i)``, where ``R_sw(a → b)`` is the minimal rotation
  taking ``a`` to ``b``. (HybrIK indexes the same angle by the child c rather than by i: our
  ``φ_i`` is its ``φ_c``.)
- Joints with several children, the pelvis (0: hips 1, 2 and spine1 3) and spine3 (9: neck 12,
  collars 13, 14), are solved as HybrIK does for spine3: the orthogonal Procrustes (Kabsch) fit
  ``R = argmin Σ_k |R ô_k − p̂_k|²`` over their unit rest bone directions ``ô_k`` and unit
  target directions ``p̂_k``, by SVD of ``H = Σ_k p̂_k ô_kᵀ = U S Vᵀ``:
  ``R = U diag(1, 1, det(U Vᵀ)) Vᵀ`` (or, opt-in, ``KABSCH_METHOD = "horn"``: Horn's
  quaternion form with no library call, ``procrustes_rotation``). Their twist angles are not
  used (the pelvis has none in the 23; φ_9 is ignored).

Swing (single-child joints), in closed form without any axis normalisation, so that it is
smooth at zero swing: with unit ``t`` (rest) and ``p̂`` (target) and ``k = t × p̂``,
``c = t · p̂``, ``R_sw = I + [k]× + [k]×² / (1 + c)`` (Rodrigues with sin θ = |k|, cos θ = c).
It is singular only for a bone flipped by 180° (c = −1), where the minimal rotation is not
unique; the denominator is floored there so the output stays finite.

Only bone *directions* enter, so predicted joints whose bone lengths disagree with ``betas``
still give a rotation per joint (HybrIK's design); with exact joints the IK inverts the FK.
Pure jnp: ``jit``/``vmap``/``grad``-able; normalisations are floored so gradients stay finite.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dnd_jax import body as body_lib
from dnd_jax import constants as C
from dnd_jax import rotations as rot

N_TWIST = C.N_JOINTS - 1  # one twist angle per non-root joint, twist[i - 1] belongs to joint i

CHILDREN = tuple(tuple(j for j, p in enumerate(C.PARENTS) if p == i) for i in range(C.N_JOINTS))
LEAVES = tuple(i for i in range(C.N_JOINTS) if not CHILDREN[i])            # (10, 11, 15, 22, 23)
MULTI_CHILD = tuple(i for i in range(C.N_JOINTS) if len(CHILDREN[i]) > 1)  # (0, 9)
# The child whose bone carries joint i's twist axis (the first child for spine3); -1 for leaves.
TWIST_CHILD = tuple(CHILDREN[i][0] if CHILDREN[i] else -1 for i in range(C.N_JOINTS))

_TINY_SQ = 1e-24  # floor of a squared length, m²: keeps 1/|v| and its gradient finite at v = 0
_SWING_FLOOR = 1e-9  # floor of (1 + cos θ) in the swing: finite output for a 180° flip


def _unit(v):
    """v / |v| along the last axis, floored at |v| = 1e-12.  (..., 3) → (..., 3)."""
    sq = jnp.sum(v * v, axis=-1, keepdims=True)
    return v / jnp.sqrt(jnp.maximum(sq, _TINY_SQ))


def swing_rotation(t, p):
    """Minimal rotation taking unit ``t`` to unit ``p``: ``I + [k]× + [k]×²/(1 + c)``.

    (..., 3), (..., 3) → (..., 3, 3); k = t × p, c = t · p (module docstring)."""
    k = rot.cross3(t, p)
    c = jnp.sum(t * p, axis=-1)
    K = rot.skew(k)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=K.dtype), K.shape)
    return eye + K + rot.matmul3(K, K) / jnp.maximum(1.0 + c, _SWING_FLOOR)[..., None, None]


def twist_rotation(axis, cos_sin):
    """Rotation by φ about unit ``axis`` from ``(cos φ, sin φ)``: ``I + s[a]× + (1 − c)[a]×²``.

    (..., 3), (..., 2) → (..., 3, 3)."""
    A = rot.skew(axis)
    c, s = cos_sin[..., 0], cos_sin[..., 1]
    eye = jnp.broadcast_to(jnp.eye(3, dtype=A.dtype), A.shape)
    return eye + s[..., None, None] * A + (1.0 - c)[..., None, None] * rot.matmul3(A, A)


# The Kabsch fit's method: "svd" (default, ``jnp.linalg.svd``) or "horn" (opt-in, below). On a
# GPU the SVD is a cuSOLVER call, which XLA keeps out of its CUDA graphs; in the H100 window's
# profile each of its two calls is followed by an idle gap of ≈ 0.2 ms (benchmarks/NOTES.md,
# 2026-12-14). "horn" has no library call, but it stays opt-in: the window with it ran 4.31
# against the SVD's 4.39 ms on an H200 (p90 4.46 / 4.48) and 3.72 against 3.70 ms on an H100
# (p90 3.84 / 3.76), same runs: no gain beyond the noise (the benchmark's window row "with
# horn_kabsch", ``forward_window.batch1_opt_in``, times it in every run).
KABSCH_METHOD = "svd"
KABSCH_METHODS = ("svd", "horn")


def procrustes_rotation(rest_dirs, target_dirs, method: str | None = None):
    """Kabsch: the rotation R minimising ``Σ_k |R ô_k − p̂_k|²``.  (K, 3), (K, 3) → (3, 3).

    Needs the ``ô_k`` to span at least a plane (K ≥ 2, not all parallel). ``method``: "svd"
    or "horn" (default ``KABSCH_METHOD``)."""
    method = KABSCH_METHOD if method is None else method
    if method not in KABSCH_METHODS:
        raise ValueError(f"method: expected one of {KABSCH_METHODS}, got {method!r}")
    H = jnp.einsum("ki,kj->ij", target_dirs, rest_dirs)  # Σ p̂ ôᵀ = U S Vᵀ
    if method == "horn":
        return _kabsch_horn(H)
    U, _, Vt = jnp.linalg.svd(H)
    d = jnp.sign(jnp.linalg.det(U @ Vt))
    d = jnp.where(d == 0, 1.0, d)
    D = jnp.diag(jnp.stack([jnp.ones_like(d), jnp.ones_like(d), d]))
    return U @ D @ Vt


# Kabsch by Horn's quaternion form (J. Opt. Soc. Am. A 4(4), 1987): with S = Hᵀ, the rotation
# maximising tr(Rᵀ H) is the unit quaternion q maximising qᵀ N q, N the traceless symmetric 4 × 4
# matrix of ``_horn_matrix``: N's top eigenvector. Found by squaring the shifted N + σI
# (σ = |N|_F: positive semi-definite, same top eigenvector) ``_HORN_SQUARINGS`` times, each square
# a 4 × 4 product (a dot, not a long elementwise chain: a cyclic-Jacobi form of 36 written-out
# rotations made the H100 window compile for 143.6 s, benchmarks/NOTES.md), then one Newton step
# on SO(3) that takes the float32 round-off of the squarings (≈ 2e-6) to the SVD's level.
_HORN_SQUARINGS = 12  # (N + σI)^(2^12): the top eigenvector to (λ₂ + σ)/(λ₁ + σ) ^ 4096


def _horn_matrix(H):
    """Horn's N (4, 4) from H = Σ p̂ ôᵀ (S_ab = Σ ô_a p̂_b = H_ba).  (3, 3) → (4, 4)."""
    xx, xy, xz, yx, yy, yz, zx, zy, zz = (H[b, a] for a in range(3) for b in range(3))
    return jnp.stack([jnp.stack(r) for r in (
        [xx + yy + zz, yz - zy, zx - xz, xy - yx],
        [yz - zy, xx - yy - zz, xy + yx, zx + xz],
        [zx - xz, xy + yx, yy - xx - zz, yz + zy],
        [xy - yx, zx + xz, yz + zy, zz - xx - yy])])


def _top_eigenvector_sym4(N):
    """Unit top eigenvector (4,) of a symmetric (4, 4) by repeated squaring of N + σI, each square
    normalised by its trace; the limit is rank one, so its column of largest diagonal entry is
    the eigenvector (then one power step with N + σI)."""
    tiny = jnp.finfo(N.dtype).tiny
    Ns = N + jnp.sqrt(jnp.sum(N * N)) * jnp.eye(4, dtype=N.dtype)
    P = Ns / jnp.maximum(jnp.trace(Ns), tiny)
    for _ in range(_HORN_SQUARINGS):
        P = jnp.matmul(P, P, precision="highest")
        P = P / jnp.maximum(jnp.trace(P), tiny)
    v = Ns @ P[:, jnp.argmax(jnp.diagonal(P))]
    return v / jnp.sqrt(jnp.maximum(jnp.sum(v * v), tiny))


def _kabsch_normal(P):
    """From P = Rᵀ H (3, 3): ``adj(G)`` and det G of G = tr P · I − sym(P).  The maximiser of
    tr(Rᵀ H) has P symmetric; G is positive definite at a strict maximum (singular only when
    the fit is not unique: the ô_k all parallel)."""
    G = jnp.trace(P) * jnp.eye(3, dtype=P.dtype) - 0.5 * (P + P.T)
    adj = jnp.stack([rot.cross3(G[1], G[2]), rot.cross3(G[2], G[0]), rot.cross3(G[0], G[1])])  # symmetric
    return adj, jnp.sum(G[0] * adj[0])


def _axial(X):
    """(X₂₁, X₀₂, X₁₀) of a (3, 3): the vector of its antisymmetric part, doubled."""
    return jnp.stack([X[2, 1], X[0, 2], X[1, 0]])


@jax.custom_jvp
def _kabsch_horn(H):
    """argmax over SO(3) of tr(Rᵀ H).  (3, 3) → (3, 3)"""
    R = rot.quat_to_matrix(_top_eigenvector_sym4(_horn_matrix(H)))
    # Newton on R exp([ω]×): skew(Rᵀ H) = 0 to first order gives (tr P · I − P) ω = axial(P − Pᵀ).
    P = rot.matmul3(R.T, H)
    adj, det = _kabsch_normal(P)
    det = jnp.where(jnp.abs(det) > jnp.finfo(H.dtype).tiny, det, 1.0)
    return rot.matmul3(R, rot.axis_angle_to_matrix(rot.matvec3(adj, _axial(P - P.T)) / det))


@_kabsch_horn.defjvp
def _kabsch_horn_jvp(primals, tangents):
    # Differentiating skew(Rᵀ H) = 0 with dR = R [ω]×: (tr P · I − P) ω = axial(Rᵀ dH − dHᵀ R),
    # solved by the adjugate (the derivative of the maximum, implicit; no iteration differentiated).
    (H,), (dH,) = primals, tangents
    R = _kabsch_horn(H)
    adj, det = _kabsch_normal(rot.matmul3(R.T, H))
    X = rot.matmul3(R.T, dH)
    omega = rot.matvec3(adj, _axial(X - X.T)) / det
    return R, rot.matmul3(R, rot.skew(omega))


def twist_axes(betas=None):
    """Unit twist axis ``t_i`` of each joint i = 1..23, in joint i's frame.  (10,) → (23, 3).

    Row i − 1 belongs to joint i (module docstring: child bone, or the joint's own bone for a
    leaf)."""
    return _unit(body_lib.rest_offsets(betas)[_TWIST_BONE])


# The row of ``rest_offsets`` that carries joint i's twist axis, i = 1..23: its child's bone, or
# for a leaf its own
_TWIST_BONE = np.asarray([TWIST_CHILD[i] if TWIST_CHILD[i] >= 0 else i for i in range(1, C.N_JOINTS)], np.int32)


def twist_from_rotations(local_rotations, betas=None):
    """Twist angle φ_i of each local rotation about its twist axis, in [−π, π].

    ``local_rotations`` (..., 24, 3, 3) (row 0, the root, is not used) → (..., 23).
    With the unit quaternion ``(w, v)`` of ``R_i`` (w ≥ 0), the twist about ``t`` is
    ``φ = 2 atan2(v · t, w)``: the swing's axis is ⟂ t, so it does not contribute to v · t."""
    local_rotations = jnp.asarray(local_rotations)
    if local_rotations.shape[-3:] != (C.N_JOINTS, 3, 3):
        raise ValueError(f"local_rotations: expected shape (..., {C.N_JOINTS}, 3, 3), "
                         f"got {local_rotations.shape}")
    quat = rot.matrix_to_quat(local_rotations[..., 1:, :, :])  # (..., 23, 4)
    axes = twist_axes(betas).astype(quat.dtype)  # (23, 3)
    along = jnp.sum(quat[..., 1:] * axes, axis=-1)
    return 2.0 * jnp.arctan2(along, quat[..., 0])


def twist_to_cos_sin(twist):
    """Twist angles (..., 23) → (cos φ, sin φ) pairs (..., 23, 2)."""
    return jnp.stack([jnp.cos(twist), jnp.sin(twist)], axis=-1)


def _check(name, x, shape):
    got = jnp.shape(x)
    if got != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {got}")


# The order ``solve_rotations`` solves the joints in: "levels" (default) — every joint of one
# depth of the tree at once, the 23 twists at once before them — or "joints", one joint after
# another in SMPL order (the same rotations to rounding; kept as the benchmark's same-run A/B,
# ``forward_window.batch1_opt_in``). The tree is 9 levels deep against 24 joints, and at batch 1
# on a GPU each joint's small ops are kernels of their own, each a launch the host pays for:
# the model window is host-bound there (benchmarks/NOTES.md, 2026-12-23).
SOLVE_ORDER = "levels"
SOLVE_ORDERS = ("levels", "joints")


def _depths() -> tuple[int, ...]:
    d = [0] * C.N_JOINTS
    for i in range(1, C.N_JOINTS):
        d[i] = d[C.PARENTS[i]] + 1
    return tuple(d)


DEPTH = _depths()  # joint i's number of ancestors
# The joints whose global frame a child needs (all but the leaves), by depth; within a level,
# single-child joints first, then the Procrustes ones: ((0,), (1, 2, 3), …, (7, 8, 9), …, (20, 21)).
SOLVE_LEVELS = tuple(
    level for level in (
        tuple(sorted((i for i in range(C.N_JOINTS) if DEPTH[i] == d and CHILDREN[i]),
                     key=lambda i: (len(CHILDREN[i]) > 1, i)))
        for d in range(max(DEPTH) + 1))
    if level)


def solve_rotations(joints, twist_cos_sin, betas=None):
    """HybrIK: joint positions + twist → local joint rotations (root global).

    joints (24, 3) in any frame (the camera frame in use), m; twist_cos_sin (23, 2) unit
    (cos φ_i, sin φ_i) pairs, row i − 1 for joint i (normalised here); betas (10,) or None.
    Returns (24, 3, 3): row 0 the root's rotation in the joints' frame, row i joint i's
    rotation relative to its parent. Each joint's target bone directions are taken into its
    parent's solved frame, so parents are solved before children: level by level of the tree
    (``SOLVE_ORDER``), or one joint after another (SMPL order is topological)."""
    joints = jnp.asarray(joints)
    _check("joints", joints, (C.N_JOINTS, 3))
    _check("twist_cos_sin", twist_cos_sin, (N_TWIST, 2))
    if SOLVE_ORDER not in SOLVE_ORDERS:
        raise ValueError(f"ik.SOLVE_ORDER: expected one of {SOLVE_ORDERS}, got {SOLVE_ORDER!r}")
    dtype = joints.dtype
    offsets = body_lib.rest_offsets(betas).astype(dtype)  # (24, 3)
    rest_dir = _unit(offsets)  # row 0 (the root, zero offset) is never used
    cs = jnp.asarray(twist_cos_sin, dtype)
    cs = cs / jnp.sqrt(jnp.maximum(jnp.sum(cs * cs, -1, keepdims=True), _TINY_SQ))
    axes = twist_axes(betas).astype(dtype)  # (23, 3)
    if SOLVE_ORDER == "levels":
        return _solve_by_levels(joints, rest_dir, twist_rotation(axes, cs))
    return _solve_by_joints(joints, rest_dir, axes, cs)


# Where each joint's local rotation sits in ``_solve_by_levels``' concatenation (the levels in
# turn, then the leaves), and each level's joints' parents in the level above's rows.
# (int32: a module-level int64 index array failed to trace under ``jax.enable_x64(False)`` once
# an x64 trace had used it — lax.add of int64 and int32 in JAX 0.10.2's index normalisation.)
_LEVEL_ORDER = np.asarray([i for level in SOLVE_LEVELS for i in level] + list(LEAVES), np.int32)
_FROM_LEVEL_ORDER = np.argsort(_LEVEL_ORDER).astype(np.int32)
_PARENT_ROW = tuple(
    np.asarray([SOLVE_LEVELS[d - 1].index(C.PARENTS[i]) for i in level], np.int32) if d else None
    for d, level in enumerate(SOLVE_LEVELS))


def _solve_by_levels(joints, rest_dir, twist):
    """``solve_rotations`` one depth of the tree at a time: each level's single-child joints
    by one batched swing (times their twists, all 23 found at once: ``twist`` (23, 3, 3)), its
    Procrustes joint (the pelvis at depth 0, spine3 at 3) by its own fit; the leaves are their
    twists. 3 × 3 products written out (``rot.matmul3``: no dot kernels on a GPU)."""
    dtype = joints.dtype
    rows = []  # each level's local rotations, in its SOLVE_LEVELS order
    G_prev = None  # the level above's global rotations, same order
    for d, level in enumerate(SOLVE_LEVELS):
        n = len(level)
        G_par = (jnp.broadcast_to(jnp.eye(3, dtype=dtype), (n, 3, 3)) if G_prev is None
                 else G_prev[_PARENT_ROW[d]])  # (n, 3, 3)
        n_single = sum(len(CHILDREN[i]) == 1 for i in level)  # they come first in a level
        parts = []
        if n_single:
            s = np.asarray(level[:n_single])
            c = np.asarray([CHILDREN[i][0] for i in s])
            G_s = G_par[:n_single]
            target = _unit(rot.matvec3(jnp.swapaxes(G_s, -1, -2), joints[c] - joints[s]))  # G_paᵀ (J_c − J_i)
            parts.append(rot.matmul3(swing_rotation(rest_dir[c], target), twist[s - 1]))
        for k in range(n_single, n):  # Procrustes over all child bones (pelvis, spine3)
            i = level[k]
            idx = np.asarray(CHILDREN[i])
            target = _unit(rot.matvec3(jnp.swapaxes(G_par[k], -1, -2)[None], joints[idx] - joints[i]))
            parts.append(procrustes_rotation(rest_dir[idx], target)[None])
        R = parts[0] if len(parts) == 1 else jnp.concatenate(parts)
        rows.append(R)
        G_prev = R if d == 0 else rot.matmul3(G_par, R)
    rows.append(twist[np.asarray(LEAVES) - 1])  # leaves: twist only (module docstring)
    return jnp.concatenate(rows)[_FROM_LEVEL_ORDER]


def _solve_by_joints(joints, rest_dir, axes, cs):
    """``solve_rotations`` one joint after another, in SMPL order."""
    dtype = joints.dtype
    local = [None] * C.N_JOINTS
    glob = [None] * C.N_JOINTS
    for i in range(C.N_JOINTS):
        parent = C.PARENTS[i]
        G_parent = jnp.eye(3, dtype=dtype) if parent < 0 else glob[parent]
        kids = CHILDREN[i]
        if len(kids) > 1:  # pelvis, spine3: Procrustes over all child bones
            idx = np.asarray(kids)
            target = _unit((joints[idx] - joints[i]) @ G_parent)  # rows: G_parentᵀ (J_c − J_i)
            R = procrustes_rotation(rest_dir[idx], target)
        elif kids:  # one child: swing from the bone direction, then the predicted twist
            c = kids[0]
            target = _unit(G_parent.T @ (joints[c] - joints[i]))
            R = swing_rotation(rest_dir[c], target) @ twist_rotation(axes[i - 1], cs[i - 1])
        else:  # leaf: twist only (its swing is unobservable from 24 joints)
            R = twist_rotation(axes[i - 1], cs[i - 1])
        local[i] = R
        glob[i] = G_parent @ R
    return jnp.stack(local)


def rotations_to_q(local_rotations, root_position):
    """Local rotations (24, 3, 3) + root (pelvis) position (3,) → q (75,), paper layout."""
    euler = rot.matrix_to_euler(local_rotations)  # (24, 3)
    return jnp.concatenate([jnp.asarray(root_position, euler.dtype), euler.reshape(-1)])


def q_to_rotations(q):
    """q (..., 75) → local rotations (..., 24, 3, 3) (root global), the inverse of the Euler part."""
    q = jnp.asarray(q)
    if q.shape[-1:] != (C.NQ,):
        raise ValueError(f"q: expected shape (..., {C.NQ}), got {q.shape}")
    return rot.euler_to_matrix(q[..., C.POSE].reshape(q.shape[:-1] + (C.N_JOINTS, 3)))


def hybrik(joints, twist, betas=None):
    """Joint positions (24, 3) + twist angles (23,) (radians) → q (75,), paper layout.

    The root translation q[0:3] is the pelvis position joints[0] (the MJCF root sits at the
    pelvis); the Euler angles come from ``solve_rotations``. For (cos, sin) twist pairs, as the
    backbone predicts them, use ``hybrik_cos_sin``."""
    twist = jnp.asarray(twist)
    _check("twist", twist, (N_TWIST,))
    return hybrik_cos_sin(joints, twist_to_cos_sin(twist), betas)


def hybrik_cos_sin(joints, twist_cos_sin, betas=None):
    """``hybrik`` with the twist as (cos φ, sin φ) pairs (23, 2) (normalised here) → q (75,)."""
    joints = jnp.asarray(joints)
    R = solve_rotations(joints, twist_cos_sin, betas)
    return rotations_to_q(R, joints[0])
