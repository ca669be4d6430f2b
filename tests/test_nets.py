"""Networks (dnd_jax.nets): shapes, output ranges at initialisation, purity, geometry.

References nobody here wrote: OpenCV (projectPoints, warpAffine), MuJoCo C (FK, mass matrix),
scipy (generalised eigenvalues). Small configs; every compiled function is shared by a module
fixture. Keys use the "rbg" PRNG: on this CPU, XLA takes 30–45 s to compile threefry for the
~30 parameter draws of an init, rbg about 5 s; the networks do not depend on the key's kind.
"""

import cv2
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import scipy.linalg
from scipy.spatial.transform import Rotation

from dnd_jax import body, ik
from dnd_jax import constants as C
from dnd_jax.nets import (BackboneOutputs, NetConfig, backbone_to_motion, crop_affine,
                          encode_motion, make_networks, motion_to_targets, reference_inertia,
                          soft_argmax_3d)
from dnd_jax.nets.backbone import bin_centres

T = 16
MASS = 75.0
WEIGHT = MASS * C.GRAVITY


def _key(seed=0):
    return jax.random.key(seed, impl="rbg")


def _window(T=T, seed=0):
    """A camera-frame window: a person 4 m in front, upright (body y-up → camera −y), facing
    the camera, swinging its joints slowly."""
    rng = np.random.default_rng(seed)
    t = np.arange(T)[:, None] / 30.0
    q = np.zeros((T, C.NQ))
    q[:, C.ROOT_TRANS] = [0.1, 0.2, 4.0] + 0.3 * t * np.array([1.0, 0.0, 0.0])
    q[:, C.ROOT_ROT] = [np.pi, 0.0, 0.0]  # Rx(π): y → −y, z → −z
    q[:, C.joint_slice(1).start:] = 0.3 * np.sin(2.0 * t + rng.uniform(0, 6, 3 * (C.N_JOINTS - 1)))
    return jnp.asarray(q, jnp.float32)


def _build(config):
    """One compile per network: init and apply together."""
    nets = make_networks(config)

    def run(net):
        def f(key, q, m):
            params = net.init(key, q, m)
            return params, net.apply(params, q, m)
        return jax.jit(f)(_key(), _window(), jnp.float32(MASS))

    dyn = run(nets.dynamics)
    ctrl = None if nets.controller is None else run(nets.controller)
    return nets, dyn, ctrl


@pytest.fixture(scope="module")
def dnd():
    return _build(NetConfig.small())


@pytest.fixture(scope="module")
def variants():
    base = NetConfig.small()
    return {name: _build(base.replace(**kw)) for name, kw in
            [("no_ifc", dict(ifc=False)), ("meta_pd", dict(attentive_pd=False)),
             ("accnet", dict(variant="accnet")), ("velnet", dict(variant="velnet"))]}


@pytest.fixture(scope="module")
def backbone():
    cfg = NetConfig.small()
    net = make_networks(cfg).backbone
    crops = jnp.asarray(np.random.default_rng(0).integers(0, 256, (2, 64, 64, 3)), jnp.uint8)
    params = jax.jit(net.init)(_key(), crops)
    apply = jax.jit(net.apply)
    return cfg, net, params, apply, crops


def _shapes(tree):
    return jax.tree.map(lambda x: (x.shape, x.dtype), tree)


# ---------------------------------------------------------------------------------------------
# DyNet


def test_dynet_outputs_at_initialisation(dnd):
    """Shapes, dtypes and the documented initial ranges: |g| = 9.81 near +y, p ≈ ½, contact
    forces ≈ ¼ of the weight each against gravity, a_ine, ω_ine below 1, η below 0.1 W."""
    _, (_, out), _ = dnd
    f32 = jnp.dtype(jnp.float32)
    assert _shapes(out).__dict__ == {
        "g": ((T, 3), f32), "a_ine": ((T, 3), f32), "omega_ine": ((T, 3), f32),
        "lam": ((T, 4, 3), f32), "p": ((T, 4), f32), "eta": ((T, 3), f32),
        "root_residual": ((T, 6), f32)}
    g = np.asarray(out.g)
    np.testing.assert_allclose(np.linalg.norm(g, axis=-1), C.GRAVITY, rtol=1e-5)
    assert np.all(g[:, 1] / C.GRAVITY > 0.9)  # OpenCV y is down
    p = np.asarray(out.p)
    assert np.all((p > 0) & (p < 1)) and np.all(np.abs(p - 0.5) < 0.2)
    assert np.abs(np.asarray(out.a_ine)).max() < 1.0 and np.abs(np.asarray(out.omega_ine)).max() < 1.0
    lam = np.asarray(out.lam)
    per_contact = np.linalg.norm(lam, axis=-1) / WEIGHT
    assert np.all((per_contact > 0.1) & (per_contact < 0.5)), per_contact
    up = -g / np.linalg.norm(g, axis=-1, keepdims=True)
    support = np.einsum("tkc,tc->t", lam, up) / WEIGHT  # all four contacts: ≈ the body weight
    assert np.all((support > 0.8) & (support < 1.2)), support
    assert np.abs(np.asarray(out.eta)).max() < 0.1 * WEIGHT
    assert np.all(np.asarray(out.root_residual) == 0)


def test_unrolled_gru_gives_the_same_outputs(dnd, monkeypatch):
    """The GPU's setting (the GRU's 16 frames unrolled, ``dynet.RNN_UNROLL``) against the plain
    scan on this CPU: the same parameters give the same outputs, to float32 rounding (XLA fuses
    the unrolled steps differently)."""
    from dnd_jax.nets import dynet

    nets, (params, out), _ = dnd
    monkeypatch.setitem(dynet.RNN_UNROLL, jax.default_backend(), T)
    assert dynet.rnn_unroll(T) == T
    unrolled = jax.jit(nets.dynamics.apply)(params, _window(), jnp.float32(MASS))
    for a, b in zip(jax.tree_util.tree_leaves(unrolled), jax.tree_util.tree_leaves(out)):
        b = np.asarray(b)
        np.testing.assert_allclose(np.asarray(a), b, rtol=1e-4, atol=1e-5 * max(1.0, np.abs(b).max()))


def test_dynet_forces_scale_with_body_weight(dnd):
    """λ, η are in units of the body's weight: a 90 kg body gets 90/75 of the forces."""
    nets, (params, out), _ = dnd
    heavy = jax.jit(nets.dynamics.apply)(params, _window(), jnp.float32(90.0))
    tol = 1e-6 * WEIGHT  # float32 rounding of forces of order the weight
    np.testing.assert_allclose(np.asarray(heavy.lam), np.asarray(out.lam) * 90.0 / MASS, atol=tol)
    np.testing.assert_allclose(np.asarray(heavy.eta), np.asarray(out.eta) * 90.0 / MASS, atol=tol)
    np.testing.assert_allclose(np.asarray(heavy.g), np.asarray(out.g), rtol=1e-6)


def test_dynet_without_ifc(variants):
    """w/o IFC: no a_ine/ω_ine heads (zeros), a 6D root residual instead, in range."""
    _, (params, out), _ = variants["no_ifc"]
    assert "a_ine_head" not in params and "omega_ine_head" not in params
    assert "root_residual_head" in params
    assert np.all(np.asarray(out.a_ine) == 0) and np.all(np.asarray(out.omega_ine) == 0)
    rr = np.asarray(out.root_residual)
    assert rr.shape == (T, 6) and np.abs(rr).max() > 0 and np.abs(rr).max() < 0.1 * WEIGHT


def test_batched_windows_match_single_windows(dnd):
    """(B, T, 75) with mass (B,) gives the per-window results (the GRU and convs batch)."""
    nets, (params, _), _ = dnd
    qs = jnp.stack([_window(seed=1), _window(seed=2)])
    masses = jnp.asarray([60.0, 80.0], jnp.float32)
    apply = jax.jit(nets.dynamics.apply)
    batched = apply(params, qs, masses)
    for b in range(2):
        single = apply(params, qs[b], masses[b])
        for name in ("g", "lam", "p", "eta"):
            np.testing.assert_allclose(np.asarray(getattr(batched, name)[b]),
                                       np.asarray(getattr(single, name)), rtol=1e-4, atol=1e-4,
                                       err_msg=name)


# ---------------------------------------------------------------------------------------------
# PD controllers


def _mj_mass_matrix(q):
    """MuJoCo C mass matrix of the template at paper-layout q, paper order (75, 75)."""
    model = mujoco.MjModel.from_xml_string(body.write_mjcf())
    data = mujoco.MjData(model)
    data.qpos[:] = np.asarray(q, np.float64)[C.QPOS_FROM_PAPER]
    mujoco.mj_forward(model, data)
    M = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, M)
    return M[C.PAPER_FROM_QPOS][:, C.PAPER_FROM_QPOS]


def test_attentive_pd_at_initialisation(dnd):
    """kp, kd > 0 near ω0² I_ref and 2ζω0 I_ref; attention rows sum to 1 and peak on their own
    frame; the initial gains are stable for semi-implicit Euler at 30 fps: the stiffest mode
    of M⁻¹ K (MuJoCo C's M at the window's first pose) has ω·dt < 1."""
    _, _, (_, out) = dnd
    cfg = NetConfig.small()
    assert _shapes(out).__dict__ == {"kp": ((T, 75), jnp.float32), "kd": ((T, 75), jnp.float32),
                                     "alpha": ((T, 75), jnp.float32), "attn": ((T, T), jnp.float32)}
    kp, kd, attn = np.asarray(out.kp), np.asarray(out.kd), np.asarray(out.attn)
    assert np.all(kp > 0) and np.all(kd > 0)
    ref = reference_inertia()
    assert np.all(ref > 0) and ref.shape == (C.NQ,)
    ratio_p = kp / (cfg.pd_omega0**2 * ref)
    ratio_d = kd / (2 * cfg.pd_zeta * cfg.pd_omega0 * ref)
    assert np.all((ratio_p > 0.5) & (ratio_p < 2)) and np.all((ratio_d > 0.5) & (ratio_d < 2))
    np.testing.assert_allclose(attn.sum(-1), 1.0, rtol=1e-5)
    assert np.all(attn >= 0) and np.all(attn.argmax(-1) == np.arange(T))
    M = _mj_mass_matrix(np.asarray(_window()[0]))
    omega_max = np.sqrt(scipy.linalg.eigh(np.diag(kp[0].astype(np.float64)), M, eigvals_only=True).max())
    assert omega_max / cfg.fps < 1.0, omega_max


def test_meta_pd_uses_the_current_state_only(variants):
    """w/o attentive PD: identity attention, positive gains, and frame t's outputs depend on
    frames t and t − 1 only (pose and backward-difference velocity: the current state)."""
    nets, _, (params, out) = variants["meta_pd"]
    np.testing.assert_array_equal(np.asarray(out.attn), np.eye(T, dtype=np.float32))
    assert np.all(np.asarray(out.kp) > 0) and np.all(np.asarray(out.kd) > 0)
    q = _window()
    moved = q.at[8, C.joint_slice(4)].add(0.2)  # L_knee at frame 8
    out2 = jax.jit(nets.controller.apply)(params, moved, jnp.float32(MASS))
    changed = np.any(np.asarray(out2.kp) != np.asarray(out.kp), axis=-1)
    assert list(np.flatnonzero(changed)) == [8, 9]


# ---------------------------------------------------------------------------------------------
# Baselines, factory, purity


def test_baselines(variants):
    """AccNet predicts q̈, VelNet q̇ (T, 75), finite and small at init; no PD controller."""
    for name, field in (("accnet", "qdd"), ("velnet", "qd")):
        nets, (_, out), ctrl = variants[name]
        assert nets.controller is None and ctrl is None
        x = np.asarray(getattr(out, field))
        assert x.shape == (T, C.NQ) and x.dtype == np.float32 and np.all(np.isfinite(x))
        assert np.abs(x).max() < 0.5 * getattr(NetConfig(), f"{field}_scale")


def test_params_are_pure_and_apply_is_deterministic(dnd):
    """Same key → equal params; another key → different; params are a plain dict pytree of
    arrays; apply twice → identical outputs."""
    nets, (params, _), _ = dnd
    again = jax.jit(nets.dynamics.init)(_key(), _window(), jnp.float32(MASS))
    other = jax.jit(nets.dynamics.init)(_key(1), _window(), jnp.float32(MASS))
    assert jax.tree.structure(again) == jax.tree.structure(params)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(again)))
    assert not all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(other)))
    assert isinstance(params, dict) and all(isinstance(x, jax.Array) for x in jax.tree.leaves(params))
    apply = jax.jit(nets.dynamics.apply)
    once = apply(params, _window(), jnp.float32(MASS))
    twice = apply(params, _window(), jnp.float32(MASS))
    for a, b in zip(jax.tree.leaves(once), jax.tree.leaves(twice)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_gradients_reach_every_parameter(dnd):
    """A loss on every DyNet and PD output has finite gradients, non-zero for every parameter
    array (no dead head at initialisation)."""
    nets, (dyn_params, _), (pd_params, _) = dnd

    def loss(dyn_p, pd_p, q):
        d = nets.dynamics.apply(dyn_p, q, jnp.float32(MASS))
        c = nets.controller.apply(pd_p, q, jnp.float32(MASS))
        terms = [d.g, d.a_ine, d.omega_ine, d.lam / WEIGHT, d.p, d.eta / WEIGHT, jnp.log(c.kp),
                 jnp.log(c.kd), c.alpha, c.attn]
        return sum(jnp.sum(jnp.sin(t)) for t in terms)

    grads = jax.jit(jax.grad(loss, argnums=(0, 1)))(dyn_params, pd_params, _window())
    for path, g in jax.tree_util.tree_leaves_with_path(grads):
        g = np.asarray(g)
        assert np.all(np.isfinite(g)), jax.tree_util.keystr(path)
        assert np.any(g != 0), jax.tree_util.keystr(path)


def test_jit_apply_compiles_once(dnd):
    """Repeated calls of the same shapes (new values) reuse one compiled executable."""
    nets, _, (params, _) = dnd
    apply = jax.jit(nets.controller.apply)
    for seed in range(3):
        jax.block_until_ready(apply(params, _window(seed=seed), jnp.float32(MASS + seed)))
    assert apply._cache_size() == 1


def test_paper_preset_builds():
    """paper(): kernel-3 convs of 256 channels, a bidirectional GRU of hidden 1024, 256×256
    crops (parameter shapes by abstract evaluation; nothing is compiled)."""
    cfg = NetConfig.paper()
    nets = make_networks(cfg)
    q = jax.ShapeDtypeStruct((T, C.NQ), jnp.float32)
    m = jax.ShapeDtypeStruct((), jnp.float32)
    params = jax.eval_shape(nets.dynamics.init, _key(), q, m)
    paths = {jax.tree_util.keystr(k): v.shape for k, v in jax.tree_util.tree_leaves_with_path(params)}
    conv = [s for k, s in paths.items() if "Conv" in k and k.endswith("['kernel']")]
    assert conv and all(s[0] == 3 and s[-1] == 256 for s in conv)
    gru = [s for k, s in paths.items() if "GRUCell" in k and k.endswith("['kernel']")]
    assert len(gru) >= 2 and all(s[-1] == 1024 for s in gru)
    out = jax.eval_shape(nets.dynamics.apply, params, q, m)
    assert out.lam.shape == (T, 4, 3)
    crops = jax.ShapeDtypeStruct((1, 256, 256, 3), jnp.uint8)
    bb = jax.eval_shape(nets.backbone.apply, jax.eval_shape(nets.backbone.init, _key(), crops), crops)
    assert bb.uvd.shape == (1, 24, 3) and bb.twist.shape == (1, 23, 2)


def test_config_and_input_checks(dnd):
    nets, (params, _), _ = dnd
    with pytest.raises(ValueError, match="variant"):
        NetConfig.small(variant="transformer")
    with pytest.raises(ValueError, match="image_size"):
        NetConfig.small().backbone.__class__(image_size=100)
    with pytest.raises(TypeError, match="config"):
        make_networks({"variant": "dnd"})
    with pytest.raises(ValueError, match="q_kin"):
        nets.dynamics.apply(params, jnp.zeros((T, 72)), jnp.float32(MASS))
    with pytest.raises(ValueError, match="total_mass"):
        nets.dynamics.apply(params, _window(), jnp.zeros(2))
    with pytest.raises(TypeError, match="q_kin"):
        nets.dynamics.apply(params, jnp.zeros((T, 75), jnp.int32), jnp.float32(MASS))


def test_encode_motion_velocities():
    """A joint turning at a constant 3 rad/s about its x axis and a root moving at 1 m/s:
    the velocity features read exactly those (scaled as documented); the rest are zero."""
    cfg = NetConfig.small()
    t = np.arange(T) / cfg.fps
    q = np.zeros((T, C.NQ))
    q[:, C.ROOT_TRANS] = np.stack([t, 0 * t, 4 + 0 * t], -1)
    q[:, C.joint_slice(C.JOINT["L_elbow"]).start] = 3.0 * t
    f = np.asarray(jax.jit(lambda x: encode_motion(x, cfg))(jnp.asarray(q)))
    # Layout: 6D rotations (24 × 6), root translation (3), root velocity (3), joint ω (24 × 3).
    lin_at = C.N_JOINTS * 6 + 3
    ang_at = lin_at + 3
    assert f.shape == (T, ang_at + C.N_JOINTS * 3)
    lin = f[:, lin_at:ang_at] * cfg.lin_vel_scale
    ang = f[:, ang_at:].reshape(T, C.N_JOINTS, 3) * cfg.ang_vel_scale
    np.testing.assert_allclose(lin, np.tile([1.0, 0, 0], (T, 1)), atol=1e-9)
    expect = np.zeros((T, 24, 3))
    expect[:, C.JOINT["L_elbow"], 0] = 3.0
    np.testing.assert_allclose(ang, expect, atol=1e-7)


# ---------------------------------------------------------------------------------------------
# Backbone and its geometry


def test_backbone_outputs(backbone):
    """Shapes and dtypes from uint8 crops; unit twist pairs, s > 0, uvd in [−1, 1], bounded
    betas; float crops in [0, 1] give the same result as uint8."""
    cfg, _, params, apply, crops = backbone
    out = apply(params, crops)
    f32 = jnp.dtype(jnp.float32)
    assert _shapes(out).__dict__ == {"uvd": ((2, 24, 3), f32), "twist": ((2, 23, 2), f32),
                                     "betas": ((2, 10), f32), "cam": ((2, 3), f32)}
    np.testing.assert_allclose(np.linalg.norm(np.asarray(out.twist), axis=-1), 1.0, rtol=1e-5)
    assert np.all(np.asarray(out.cam[:, 0]) > 0)
    assert np.all(np.abs(np.asarray(out.uvd)) <= 1.0) and np.all(np.abs(np.asarray(out.betas)) < 3)
    as_float = apply(params, crops.astype(jnp.float32) / 255.0)
    np.testing.assert_allclose(np.asarray(as_float.uvd), np.asarray(out.uvd), atol=1e-5)
    with pytest.raises(ValueError, match="crops"):
        apply(params, crops[:, :32])
    with pytest.raises(TypeError, match="crops"):
        apply(params, crops.astype(jnp.int32))


def test_soft_argmax_of_one_hot_heatmaps():
    """A one-hot heatmap returns that cell's centre; two equal peaks return their midpoint."""
    rng = np.random.default_rng(0)
    J, D, H, W = 5, 8, 12, 10
    cells = np.stack([rng.integers(0, n, J) for n in (D, H, W)], -1)
    logits = np.full((J, D, H, W), -1e4)
    logits[np.arange(J), cells[:, 0], cells[:, 1], cells[:, 2]] = 0.0
    got = np.asarray(soft_argmax_3d(jnp.asarray(logits)))
    centre = lambda k, n: (2 * k + 1) / n - 1  # noqa: E731, the cell-centre convention
    expect = np.stack([centre(cells[:, 2], W), centre(cells[:, 1], H), centre(cells[:, 0], D)], -1)
    np.testing.assert_allclose(got, expect, atol=1e-12)
    two = np.full((1, D, H, W), -1e4)
    two[0, 1, 2, 3] = two[0, 5, 6, 7] = 0.0
    np.testing.assert_allclose(np.asarray(soft_argmax_3d(jnp.asarray(two)))[0],
                               [(centre(3, W) + centre(7, W)) / 2, (centre(2, H) + centre(6, H)) / 2,
                                (centre(1, D) + centre(5, D)) / 2], atol=1e-12)
    np.testing.assert_allclose(np.asarray(bin_centres(4)), [-0.75, -0.25, 0.25, 0.75])


def _camera_frame_pose(rng, betas):
    """A random camera-frame pose ~5 m ahead, its joints by MuJoCo C FK, and its twist."""
    q = np.zeros(C.NQ)
    q[C.ROOT_TRANS] = [0.3, -0.2, 5.0]
    q[C.ROOT_ROT] = (Rotation.from_euler("x", np.pi) * Rotation.from_euler("y", rng.uniform(-1, 1))).as_euler("xyz")
    q[C.joint_slice(1).start:] = rng.uniform(-0.5, 0.5, 3 * (C.N_JOINTS - 1))
    axes = np.asarray(ik.twist_axes(betas))
    for leaf in ik.LEAVES:  # leaves as pure twists: all the IK can recover there
        q[C.joint_slice(leaf)] = Rotation.from_rotvec(axes[leaf - 1] * rng.uniform(-1, 1)).as_euler("xyz")
    model = mujoco.MjModel.from_xml_string(body.write_mjcf(betas))
    data = mujoco.MjData(model)
    data.qpos[:] = q[C.QPOS_FROM_PAPER]
    mujoco.mj_kinematics(model, data)
    bid = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n) for n in C.JOINT_NAMES]
    R = Rotation.from_euler("xyz", q[C.POSE].reshape(-1, 3)).as_matrix()
    twist = np.asarray(jax.jit(ik.twist_from_rotations)(jnp.asarray(R), jnp.asarray(betas)))
    return q, data.xpos[bid].copy(), twist


@pytest.fixture(scope="module")
def to_motion():
    """backbone_to_motion for one frame at the small config's depth range, compiled once."""
    half_range = NetConfig.small().backbone.depth_half_range_m
    return jax.jit(lambda out, box, K: backbone_to_motion(out, box, K, half_range))


def test_backbone_to_motion_inverts_the_projection(to_motion):
    """Exact 2.5D joints and camera, made with cv2.projectPoints, give back the 3D joints in
    the camera frame and, with the true twist, the pose q."""
    rng = np.random.default_rng(7)
    betas = rng.uniform(-1, 1, body.N_BETAS)
    q, joints, twist = _camera_frame_pose(rng, betas)
    K = np.array([[1100.0, 0.0, 650.0], [0.0, 1000.0, 350.0], [0.0, 0.0, 1.0]])
    uv, _ = cv2.projectPoints(joints, np.zeros(3), np.zeros(3), K, None)
    uv = uv[:, 0]
    box = np.array([uv[:, 0].mean() + 7.0, uv[:, 1].mean() - 5.0, 1.3 * np.ptp(uv, 0).max()])
    half_range = NetConfig.small().backbone.depth_half_range_m
    root = C.JOINT["pelvis"]
    xy_n = 2.0 * (uv - box[:2]) / box[2]
    d_n = (joints[:, 2] - joints[root, 2]) / half_range
    f = 0.5 * (K[0, 0] + K[1, 1])
    cam = np.array([2.0 * f / (box[2] * joints[root, 2]), *xy_n[root]])
    outputs = BackboneOutputs(uvd=jnp.asarray(np.concatenate([xy_n, d_n[:, None]], -1)),
                              twist=ik.twist_to_cos_sin(jnp.asarray(twist)),
                              betas=jnp.asarray(betas), cam=jnp.asarray(cam))
    motion = to_motion(outputs, jnp.asarray(box), jnp.asarray(K))
    np.testing.assert_allclose(np.asarray(motion.joints_cam), joints, atol=1e-9)
    np.testing.assert_allclose(float(motion.root_depth), joints[root, 2], rtol=1e-12)
    R_true = Rotation.from_euler("xyz", q[C.POSE].reshape(-1, 3))
    R_got = Rotation.from_matrix(np.asarray(ik.q_to_rotations(motion.q)))
    assert (R_true.inv() * R_got).magnitude().max() < 1e-4
    np.testing.assert_allclose(np.asarray(motion.q[C.ROOT_TRANS]), q[C.ROOT_TRANS], atol=1e-9)
    # The inverse map (training targets) agrees with the hand-made ones.
    uvd_t, cam_t = motion_to_targets(jnp.asarray(joints), jnp.asarray(box), jnp.asarray(K), half_range)
    np.testing.assert_allclose(np.asarray(uvd_t), np.asarray(outputs.uvd), atol=1e-12)
    np.testing.assert_allclose(np.asarray(cam_t), cam, rtol=1e-12)


def test_camera_translation_moves_the_root(to_motion):
    """When the camera's t disagrees with the heatmap root, the body keeps its shape and its
    root goes where (s, t) put it: on the ray through t, at depth 2f/(b s)."""
    rng = np.random.default_rng(8)
    uvd = np.concatenate([rng.uniform(-0.5, 0.5, (24, 2)), rng.uniform(-0.3, 0.3, (24, 1))], -1)
    K = np.array([[900.0, 0, 320], [0, 900.0, 240], [0, 0, 1]])
    box = np.array([300.0, 250.0, 200.0])
    twist = ik.twist_to_cos_sin(jnp.asarray(rng.uniform(-1, 1, 23)))
    base = BackboneOutputs(uvd=jnp.asarray(uvd), twist=twist, betas=jnp.asarray(rng.uniform(-1, 1, 10)),
                           cam=jnp.asarray([1.2, uvd[0, 0], uvd[0, 1]]))
    moved = base.replace(cam=jnp.asarray([1.2, 0.3, -0.1]))
    a = to_motion(base, jnp.asarray(box), jnp.asarray(K)).joints_cam
    b = to_motion(moved, jnp.asarray(box), jnp.asarray(K)).joints_cam
    np.testing.assert_allclose(np.asarray(b - b[0]), np.asarray(a - a[0]), atol=1e-12)
    uv, _ = cv2.projectPoints(np.asarray(b[:1]), np.zeros(3), np.zeros(3), K, None)
    np.testing.assert_allclose(2 * (uv[0, 0] - box[:2]) / box[2], [0.3, -0.1], atol=1e-9)
    np.testing.assert_allclose(float(b[0, 2]), 2 * 900.0 / (200.0 * 1.2), rtol=1e-12)


def test_crop_affine_matches_the_normalised_coordinates():
    """cv2.warpAffine with crop_affine puts an image point at the crop pixel whose normalised
    coordinate is 2 (u − c) / b (intensity centroid of a Gaussian blob), for one box and for
    each of a stack of boxes given at once."""
    H, W, S = 480, 640, 64
    u0, v0 = 301.3, 207.8
    vv, uu = np.mgrid[0:H, 0:W]
    image = np.exp(-((uu - u0) ** 2 + (vv - v0) ** 2) / (2 * 8.0**2)).astype(np.float32)
    boxes = np.array([[320.0, 240.0, 150.0], [290.5, 215.0, 90.0]])
    ys, xs = np.mgrid[0:S, 0:S]
    stacked = crop_affine(boxes, S)
    assert stacked.shape == (2, 2, 3)
    for box, A in [(boxes[0], crop_affine(boxes[0], S))] + list(zip(boxes, stacked)):
        crop = cv2.warpAffine(image, A, (S, S), flags=cv2.INTER_LINEAR)
        centroid = np.array([(crop * xs).sum(), (crop * ys).sum()]) / crop.sum()
        normalised = (2 * centroid + 1) / S - 1  # crop pixel k's centre is at (2k + 1)/S − 1
        np.testing.assert_allclose(normalised, 2 * (np.array([u0, v0]) - box[:2]) / box[2], atol=2e-3)
