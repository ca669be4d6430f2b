"""Hybrid analytical IK (dnd_jax.ik) against MuJoCo C forward kinematics and scipy rotations."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dnd_jax import body, ik
from dnd_jax import constants as C
from mujoco_reference import joint_fk

N_POSES = 6  # per body shape
ROT_TOL = 1e-4  # rad, the bound; float64 gets ~1e-12


def _random_q(rng, pure_twist_leaves, betas):
    """Random moderate pose: any root orientation, joints within ±0.7 rad per Euler angle.

    With ``pure_twist_leaves`` the leaves' rotations are pure twists about their axes (all the
    IK can recover for joints without a child bone)."""
    q = np.zeros(C.NQ)
    q[C.ROOT_TRANS] = rng.normal(0.0, 1.0, 3) + [0.0, 0.0, 4.0]
    q[C.ROOT_ROT] = [rng.uniform(-np.pi, np.pi), rng.uniform(-1.4, 1.4), rng.uniform(-np.pi, np.pi)]
    q[C.joint_slice(1).start:] = rng.uniform(-0.7, 0.7, 3 * (C.N_JOINTS - 1))
    if pure_twist_leaves:
        axes = np.asarray(ik.twist_axes(betas))
        for leaf in ik.LEAVES:
            r = Rotation.from_rotvec(axes[leaf - 1] * rng.uniform(-1.2, 1.2))
            # scipy's extrinsic "xyz" = Rz(γ) Ry(β) Rx(α), the paper's Euler convention
            q[C.joint_slice(leaf)] = r.as_euler("xyz")
    return q


@pytest.fixture(scope="module")
def solve():
    """jit(vmap(solve_rotations)) over frames, one compile for the module."""
    return jax.jit(jax.vmap(ik.solve_rotations, in_axes=(0, 0, None)))


@pytest.fixture(scope="module")
def fns():
    """Jitted twist read-out and the full q → q path (eager dispatch is slow on a busy CPU)."""
    twist = jax.jit(ik.twist_from_rotations)
    to_q = jax.jit(jax.vmap(ik.rotations_to_q))
    return twist, to_q


def _scipy_rotations(q):
    """Local rotations (N, 24, 3, 3) of paper-layout q by scipy (extrinsic xyz = Rz Ry Rx)."""
    e = np.asarray(q)[:, C.POSE].reshape(-1, 3)
    return Rotation.from_euler("xyz", e).as_matrix().reshape(len(q), C.N_JOINTS, 3, 3)


@pytest.fixture(scope="module")
def cases():
    """Two random shapes (and the template), with FK of random poses by MuJoCo C."""
    rng = np.random.default_rng(5)
    out = []
    for betas in (np.zeros(body.N_BETAS), rng.uniform(-1.5, 1.5, body.N_BETAS),
                  rng.uniform(-1.5, 1.5, body.N_BETAS)):
        mj_model = mujoco.MjModel.from_xml_string(body.write_mjcf(betas))
        for pure in (True, False):
            qs = np.stack([_random_q(rng, pure, betas) for _ in range(N_POSES)])
            fk = [joint_fk(mj_model, q) for q in qs]
            out.append(dict(betas=betas, pure=pure, q=qs, joints=np.stack([f[0] for f in fk]),
                            frames=np.stack([f[1] for f in fk]), mj_model=mj_model))
    return out


def test_local_rotations_match_mujoco_frames(cases):
    """q_to_rotations (and scipy's Euler) compose to MuJoCo's global frames: G_i = G_pa(i) R_i."""
    c = cases[1]
    R = np.asarray(ik.q_to_rotations(c["q"]))
    np.testing.assert_allclose(R, _scipy_rotations(c["q"]), atol=1e-12)
    for i in range(C.N_JOINTS):
        parent = C.PARENTS[i]
        G_parent = np.eye(3) if parent < 0 else c["frames"][:, parent]
        np.testing.assert_allclose(G_parent @ R[:, i], c["frames"][:, i], atol=1e-12,
                                   err_msg=f"joint {C.JOINT_NAMES[i]}")


def _angle(R1, R2):
    """Geodesic angle between rotation stacks by scipy.  (..., 3, 3) → (...)."""
    rel = np.swapaxes(R1, -1, -2) @ R2
    return Rotation.from_matrix(rel.reshape(-1, 3, 3)).magnitude().reshape(rel.shape[:-2])


def test_ik_inverts_fk(cases, solve, fns):
    """IK(FK(q), true twist) = q: every joint's rotation within 1e-4 rad, on random shapes."""
    twist_fn, to_q = fns
    worst = 0.0
    for c in cases:
        if not c["pure"]:
            continue
        R_true = _scipy_rotations(c["q"])
        twist = twist_fn(jnp.asarray(R_true), jnp.asarray(c["betas"]))
        R = solve(jnp.asarray(c["joints"]), ik.twist_to_cos_sin(twist), jnp.asarray(c["betas"]))
        err = _angle(np.asarray(R), R_true)  # (N, 24)
        worst = max(worst, err.max())
        assert err.max() < ROT_TOL, f"joint {C.JOINT_NAMES[int(err.max(0).argmax())]}: {err.max()}"
        q = to_q(R, jnp.asarray(c["joints"][:, C.JOINT["pelvis"]]))  # what ik.hybrik returns
        np.testing.assert_allclose(np.asarray(q), c["q"], atol=1e-8)  # same Euler branch here
    assert worst < 1e-9  # float64 should be at rounding level


def test_ik_general_pose(cases, solve, fns):
    """Fully random leaves: non-leaf joints exact, leaves get the twist about their own bone,
    and the FK of the IK pose reproduces every joint position (MuJoCo C)."""
    twist_fn, _ = fns
    for c in cases:
        if c["pure"]:
            continue
        R_true = _scipy_rotations(c["q"])
        twist = twist_fn(jnp.asarray(R_true), jnp.asarray(c["betas"]))
        R = np.asarray(solve(jnp.asarray(c["joints"]), ik.twist_to_cos_sin(twist), jnp.asarray(c["betas"])))
        err = _angle(R, R_true)
        non_leaf = [i for i in range(C.N_JOINTS) if i not in ik.LEAVES]
        assert err[:, non_leaf].max() < ROT_TOL
        axes = np.asarray(ik.twist_axes(c["betas"]))
        for leaf in ik.LEAVES:
            ref = Rotation.from_rotvec(axes[leaf - 1][None] * np.asarray(twist)[:, leaf - 1, None])
            np.testing.assert_allclose(R[:, leaf], ref.as_matrix(), atol=1e-10)
        for n in range(N_POSES):
            q = np.asarray(ik.rotations_to_q(R[n], c["joints"][n, 0]))
            joints, _ = joint_fk(c["mj_model"], q)
            np.testing.assert_allclose(joints, c["joints"][n], atol=1e-9)


def test_twist_from_rotations_against_scipy():
    """R = swing(axis ⟂ t) · Rot(t, φ) built by scipy: the twist read back is φ."""
    rng = np.random.default_rng(1)
    axes = np.asarray(ik.twist_axes())
    phi = rng.uniform(-3.0, 3.0, (4, ik.N_TWIST))
    R = np.tile(np.eye(3), (4, C.N_JOINTS, 1, 1))
    for i in range(1, C.N_JOINTS):
        t = axes[i - 1]
        perp = np.cross(t, rng.normal(size=(4, 3)))
        perp /= np.linalg.norm(perp, axis=-1, keepdims=True)
        swing = Rotation.from_rotvec(perp * rng.uniform(0.0, 2.5, (4, 1)))
        twist = Rotation.from_rotvec(t[None] * phi[:, i - 1, None])
        R[:, i] = (swing * twist).as_matrix()
    got = np.asarray(jax.jit(ik.twist_from_rotations)(jnp.asarray(R)))
    np.testing.assert_allclose(got, phi, atol=1e-10)


def test_swing_and_procrustes_against_scipy():
    """Swing = scipy's shortest-arc rotation; Procrustes = scipy's Kabsch (align_vectors)."""
    rng = np.random.default_rng(2)
    t = rng.normal(size=(16, 3))
    t /= np.linalg.norm(t, axis=-1, keepdims=True)
    p = rng.normal(size=(16, 3))
    p /= np.linalg.norm(p, axis=-1, keepdims=True)
    axis = np.cross(t, p)
    angle = np.arctan2(np.linalg.norm(axis, axis=-1), np.sum(t * p, -1))
    ref = Rotation.from_rotvec(axis / np.linalg.norm(axis, axis=-1, keepdims=True) * angle[:, None])
    np.testing.assert_allclose(np.asarray(ik.swing_rotation(t, p)), ref.as_matrix(), atol=1e-10)
    np.testing.assert_allclose(np.asarray(ik.swing_rotation(t, t)), np.tile(np.eye(3), (16, 1, 1)), atol=1e-15)

    for _ in range(4):  # noisy targets: a least-squares fit, not an exact one
        rest = rng.normal(size=(3, 3))
        rest /= np.linalg.norm(rest, axis=-1, keepdims=True)
        target = Rotation.random(random_state=rng).apply(rest) + 0.1 * rng.normal(size=(3, 3))
        ref, _ = Rotation.align_vectors(target, rest)
        np.testing.assert_allclose(np.asarray(ik.procrustes_rotation(rest, target)), ref.as_matrix(),
                                   atol=1e-10)


def test_ik_gradient_matches_finite_differences(cases):
    """d(IK)/d(joints, twist) is finite and matches central differences (float64)."""
    c = cases[2]
    joints = jnp.asarray(c["joints"][0])
    twist = ik.twist_from_rotations(ik.q_to_rotations(c["q"][0]), c["betas"])
    rng = np.random.default_rng(3)
    w = jnp.asarray(rng.normal(size=(C.N_JOINTS, 3, 3)))

    def f(j, tw):
        return jnp.sum(w * ik.solve_rotations(j, ik.twist_to_cos_sin(tw), c["betas"]))

    f_jit = jax.jit(f)
    grad = jax.jit(jax.grad(f, argnums=(0, 1)))
    gj, gt = grad(joints, twist)
    assert np.all(np.isfinite(gj)) and np.all(np.isfinite(gt))
    # At the rest pose every swing is exactly zero (the closed form has no axis to normalise).
    rest, _ = joint_fk(c["mj_model"], np.zeros(C.NQ))
    assert all(np.all(np.isfinite(g)) for g in grad(jnp.asarray(rest), jnp.zeros(ik.N_TWIST)))
    h = 1e-6
    for _ in range(3):
        dj = jnp.asarray(rng.normal(size=joints.shape))
        dt = jnp.asarray(rng.normal(size=twist.shape))
        fd = (f_jit(joints + h * dj, twist + h * dt) - f_jit(joints - h * dj, twist - h * dt)) / (2 * h)
        an = jnp.sum(gj * dj) + jnp.sum(gt * dt)
        np.testing.assert_allclose(float(an), float(fd), rtol=1e-6, atol=1e-7)


def test_ik_output_is_a_rotation_for_noisy_joints(cases, solve):
    """Joints off the skeleton (noise of 3 cm): every output is a proper rotation, finite."""
    c = cases[3]
    rng = np.random.default_rng(4)
    joints = c["joints"] + 0.03 * rng.normal(size=c["joints"].shape)
    cs = rng.normal(size=(N_POSES, ik.N_TWIST, 2))  # unnormalised: normalised inside
    R = np.asarray(solve(jnp.asarray(joints), jnp.asarray(cs), jnp.asarray(c["betas"])))
    assert np.all(np.isfinite(R))
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-10)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-10)


def test_ik_input_checks():
    with pytest.raises(ValueError, match="joints"):
        ik.hybrik(jnp.zeros((23, 3)), jnp.zeros(ik.N_TWIST))
    with pytest.raises(ValueError, match="twist"):
        ik.hybrik(jnp.zeros((C.N_JOINTS, 3)), jnp.zeros(24))
    with pytest.raises(ValueError, match="twist_cos_sin"):
        ik.solve_rotations(jnp.zeros((C.N_JOINTS, 3)), jnp.zeros((ik.N_TWIST, 3)))
    with pytest.raises(ValueError, match="local_rotations"):
        ik.twist_from_rotations(jnp.zeros((23, 3, 3)))
    with pytest.raises(ValueError, match="q"):
        ik.q_to_rotations(jnp.zeros(74))


def _fit_cases(rng, n):
    """Kabsch problems (rest, target) of 3 unit directions, scipy's fit for each: noisy rotations,
    a planar rest set (2 directions), and targets mirrored (det H < 0, a reflection fits best)."""
    out = []
    for i in range(n):
        k = 2 if i % 4 == 1 else 3
        rest = rng.normal(size=(k, 3))
        rest /= np.linalg.norm(rest, axis=-1, keepdims=True)
        target = Rotation.random(random_state=rng).apply(rest) + 0.1 * rng.normal(size=(k, 3))
        if i % 4 == 2:
            target = target * [-1.0, 1.0, 1.0]
        target /= np.linalg.norm(target, axis=-1, keepdims=True)
        if k == 2:  # a third row of zeros: same fit, one shape for the batch
            rest, target = np.vstack([rest, np.zeros(3)]), np.vstack([target, np.zeros(3)])
        out.append((rest, target, Rotation.align_vectors(target[:k], rest[:k])[0].as_matrix()))
    return [np.stack(x) for x in zip(*out)]


def test_procrustes_horn_against_scipy():
    """The opt-in Horn fit = scipy's Kabsch (align_vectors): float64 to round-off; in float32 its
    worst error over the problems no larger than the SVD form's (the planar sets are the
    ill-conditioned ones: ≈ 2e-5 for the SVD)."""
    rest, target, ref = _fit_cases(np.random.default_rng(8), 64)
    worst = {}
    for dtype in (jnp.float64, jnp.float32):
        for method in ik.KABSCH_METHODS:
            fit = jax.jit(jax.vmap(lambda a, b, m=method: ik.procrustes_rotation(a, b, method=m)))
            got = np.asarray(fit(jnp.asarray(rest, dtype), jnp.asarray(target, dtype)), np.float64)
            worst[method, dtype] = np.abs(got - ref).max()
    assert worst["horn", jnp.float64] < 1e-10 and worst["svd", jnp.float64] < 1e-10, worst
    assert worst["horn", jnp.float32] <= max(worst["svd", jnp.float32], 1e-6) < 1e-4, worst
    with pytest.raises(ValueError, match="method"):
        ik.procrustes_rotation(rest[0], target[0], method="qr")


def test_procrustes_horn_derivative():
    """The Horn fit's JVP (implicit, of the maximum) = central differences and = autodiff of the
    SVD form (float64)."""
    rest, target, _ = _fit_cases(np.random.default_rng(9), 4)
    rng = np.random.default_rng(10)
    for a, b in zip(rest, target):
        a, b = jnp.asarray(a), jnp.asarray(b)
        db = jnp.asarray(rng.normal(size=b.shape))
        horn = lambda t: ik.procrustes_rotation(a, t, method="horn")  # noqa: E731
        svd = lambda t: ik.procrustes_rotation(a, t, method="svd")  # noqa: E731
        _, d_horn = jax.jvp(horn, (b,), (db,))
        _, d_svd = jax.jvp(svd, (b,), (db,))
        h = 1e-6
        fd = (horn(b + h * db) - horn(b - h * db)) / (2 * h)
        np.testing.assert_allclose(np.asarray(d_horn), np.asarray(fd), atol=1e-7)
        np.testing.assert_allclose(np.asarray(d_horn), np.asarray(d_svd), atol=1e-9)


def test_ik_with_horn_kabsch_matches_svd(cases, monkeypatch):
    """The whole IK with ``KABSCH_METHOD = "horn"`` gives the SVD form's rotations (float64)."""
    c = cases[3]
    rng = np.random.default_rng(11)
    joints = jnp.asarray(c["joints"] + 0.03 * rng.normal(size=c["joints"].shape))
    cs = ik.twist_to_cos_sin(jnp.asarray(rng.uniform(-1, 1, (len(joints), ik.N_TWIST))))
    ref = jax.jit(jax.vmap(ik.solve_rotations, in_axes=(0, 0, None)))(joints, cs, c["betas"])
    monkeypatch.setattr(ik, "KABSCH_METHOD", "horn")
    got = jax.jit(jax.vmap(ik.solve_rotations, in_axes=(0, 0, None)))(joints, cs, c["betas"])
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), atol=1e-10)


def test_ik_by_levels_equals_joint_by_joint(cases, monkeypatch):
    """The default order (``SOLVE_ORDER = "levels"``: each depth of the tree at once) gives the
    rotations of solving one joint after another in SMPL order, on noisy joints of a random
    shape (float64); the levels hold every non-leaf joint once, each after its parent's."""
    c = cases[3]
    rng = np.random.default_rng(12)
    joints = jnp.asarray(c["joints"] + 0.03 * rng.normal(size=c["joints"].shape))
    cs = ik.twist_to_cos_sin(jnp.asarray(rng.uniform(-3, 3, (len(joints), ik.N_TWIST))))
    solve = lambda: jax.jit(jax.vmap(ik.solve_rotations, in_axes=(0, 0, None)))(joints, cs, c["betas"])  # noqa: E731
    assert ik.SOLVE_ORDER == "levels"
    by_levels = solve()
    monkeypatch.setattr(ik, "SOLVE_ORDER", "joints")
    np.testing.assert_allclose(np.asarray(by_levels), np.asarray(solve()), atol=1e-12)
    flat = [i for level in ik.SOLVE_LEVELS for i in level]
    assert sorted(flat + list(ik.LEAVES)) == list(range(C.N_JOINTS))
    depth_of = {i: d for d, level in enumerate(ik.SOLVE_LEVELS) for i in level}
    assert all(depth_of[C.PARENTS[i]] == depth_of[i] - 1 for i in flat if i)
    monkeypatch.setattr(ik, "SOLVE_ORDER", "tree")
    with pytest.raises(ValueError, match="ik.SOLVE_ORDER"):
        ik.solve_rotations(joints[0], cs[0], c["betas"])
