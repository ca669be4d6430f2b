"""The MediaPipe frontend (dnd_jax.frontends.mediapipe): landmark map + IK against MuJoCo C FK,
PnP against a synthetic camera and OpenCV's solvePnP, the single-person track, the real video.

Synthetic landmarks are our body's own anchor points placed by MuJoCo C forward kinematics
(``body.load(betas).mj_model``), in the camera frame; the frontend sees them as BlazePose gives
its output: world landmarks centred at the hips (camera axes) and their image projections.
"""

import importlib.util
from pathlib import Path

import cv2
import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dnd_jax import body, ik
from dnd_jax import constants as C
from dnd_jax.frontends import mediapipe as fm
from mujoco_reference import joint_fk

DEG = np.pi / 180.0
ROT_TOL_DEG = 2.0   # the bound per joint
POS_TOL_M = 0.02    # PnP root placement bound
HAVE_MEDIAPIPE = importlib.util.find_spec("mediapipe") is not None
# The real clip, bundled with the package (a copy of shared/data/video's), so CI needs no shared/.
VIDEO = (Path(__file__).resolve().parent.parent / "dnd_jax" / "assets" / "real_video"
         / "pose2sim_demo_singleperson_cam01.mp4")


def _euler(R):
    """Paper Euler (R = Rz Ry Rx) of a scipy rotation: scipy's extrinsic "xyz"."""
    return R.as_euler("xyz")


def _rv(v):
    return Rotation.from_rotvec(v)


def _perp(rng, axis, angle_max):
    """A rotation about a random axis perpendicular to ``axis`` (a pure swing off it)."""
    a = np.cross(axis, rng.normal(size=3))
    return _rv(a / np.linalg.norm(a) * rng.uniform(-angle_max, angle_max))


def _prior_pose(rng, straight=False):
    """A random camera-frame pose that follows the frontend's priors (module docstring of
    fm): even spine bend, collars/toes/fingers at rest, neck = swing + half the head twist,
    hinge knees (x) and elbows (forward flexion about y, forearm roll about x), wrists pure
    swings off the hand bone. ``straight``: knees and elbows straight (the fallbacks)."""
    q = np.zeros(C.NQ)
    q[C.ROOT_TRANS] = rng.uniform(-0.6, 0.6, 3) + [0.0, 0.0, 4.0]
    q[C.ROOT_ROT] = _euler(Rotation.random(random_state=rng.integers(1 << 31)))
    js = lambda n: C.joint_slice(C.JOINT[n])  # noqa: E731
    bend = _rv(rng.uniform(-0.3, 0.3, 3) / 3.0)
    for n in ("spine1", "spine2", "spine3"):
        q[js(n)] = _euler(bend)
    psi = rng.uniform(-0.8, 0.8)
    q[js("neck")] = _euler(_perp(rng, [0, 1, 0], 0.5) * _rv([0, psi / 2, 0]))
    q[js("head")] = _euler(_rv([0, psi / 2, 0]))
    for n in ("L_hip", "R_hip", "L_shoulder", "R_shoulder"):
        q[js(n)] = rng.uniform(-0.6, 0.6, 3)
    for side, sgn in (("L_", -1.0), ("R_", 1.0)):
        if straight:
            q[js(side + "ankle")] = [rng.uniform(-0.5, 0.5), 0.0, 0.0]  # no yaw about the shank
            q[js(side + "wrist")] = _euler(_perp(rng, [1, 0, 0], 0.5))
            continue
        q[js(side + "knee")] = [rng.uniform(0.45, 1.8), 0.0, 0.0]
        q[js(side + "elbow")] = [rng.uniform(-1.0, 1.0), sgn * rng.uniform(0.45, 1.8), 0.0]
        q[js(side + "ankle")] = rng.uniform(-0.5, 0.5, 3)
        q[js(side + "wrist")] = _euler(_perp(rng, [1, 0, 0], 0.6))
    return q


def _observe(mj_model, q, betas):
    """BlazePose-like observations of our body at q (camera frame): hip-centred world
    landmarks (33, 3), normalised image landmarks (33, 2), FK joints and frames."""
    J, G = joint_fk(mj_model, q)
    Xc = fm.world_landmarks_from_frames(J, G, betas)
    hips = 0.5 * (Xc[fm.LM["left_hip"]] + Xc[fm.LM["right_hip"]])
    return Xc - hips, Xc[:, :2] / Xc[:, 2:], J, G


def _local_rotations(q):
    return Rotation.from_euler("xyz", np.asarray(q)[C.POSE].reshape(-1, 3)).as_matrix()


def _angle_deg(A, B):
    return np.degrees(np.linalg.norm(Rotation.from_matrix(np.swapaxes(A, -1, -2) @ B).as_rotvec(), axis=-1))


def _globals(local):
    G = [None] * C.N_JOINTS
    for i, p in enumerate(C.PARENTS):
        G[i] = local[i] if p < 0 else G[p] @ local[i]
    return np.stack(G)


@pytest.fixture(scope="module")
def shapes():
    rng = np.random.default_rng(11)
    out = []
    for betas in (np.zeros(body.N_BETAS), rng.uniform(-1.5, 1.5, body.N_BETAS)):
        out.append((betas, body.load(betas).mj_model))
    return out


def _solve(cases, betas, bend_prior=fm.BEND_PRIOR_M):
    X = np.stack([c[0] for c in cases])
    xn = np.stack([c[1] for c in cases])
    return fm.solve_frames(X, xn, np.ones(X.shape[:2]), betas, "full", bend_prior=bend_prior)


TORSO = tuple(C.JOINT[n] for n in ("pelvis", "spine1", "spine2", "spine3", "L_collar", "R_collar"))


def test_map_and_ik_recover_prior_following_poses(shapes):
    """Landmarks of poses that follow the priors → every joint rotation within 2°, the joints
    within 1 mm and the root placed within 2 cm (PnP), against MuJoCo C's FK — with the bend
    prior off (the map then inverts our landmark model exactly). With the default prior the
    limbs' global frames stay exact and the pelvis→thorax bend only shrinks (keeping ≥ 70 % of
    it on average; its weakest direction shrinks most)."""
    rng = np.random.default_rng(0)
    ratios = []
    for betas, mj_model in shapes:
        qs = [_prior_pose(rng, straight=k % 3 == 2) for k in range(9)]
        obs = [_observe(mj_model, q, betas) for q in qs]
        exact = _solve(obs, betas, bend_prior=0.0)
        default = _solve(obs, betas)
        for k, q in enumerate(qs):
            q_est, J_raw, err = (a[k] for a in exact)
            ang = _angle_deg(_local_rotations(q_est), _local_rotations(q))
            worst = int(np.argmax(ang))
            assert ang.max() < ROT_TOL_DEG, f"pose {k}: {C.JOINT_NAMES[worst]} off by {ang[worst]:.2f}°"
            assert np.linalg.norm(q_est[C.ROOT_TRANS] - q[C.ROOT_TRANS]) < POS_TOL_M
            np.testing.assert_allclose(J_raw, obs[k][2], atol=1e-3, err_msg=f"pose {k}: joints")
            assert err < 1e-6  # exact landmarks reproject exactly (normalised units)
            G, G_fk = _globals(_local_rotations(default[0][k])), obs[k][3]
            limbs = [i for i in range(C.N_JOINTS) if i not in TORSO + (C.JOINT["neck"],)]
            g_ang = _angle_deg(G[limbs], G_fk[limbs])
            assert g_ang.max() < ROT_TOL_DEG, f"pose {k}: limb frames {g_ang.round(2)}"
            pelvis, thorax = C.JOINT["pelvis"], C.JOINT["spine3"]
            bend, bend_fk = _angle_deg(G[pelvis], G[thorax]), _angle_deg(G_fk[pelvis], G_fk[thorax])
            assert bend <= bend_fk + 0.5, f"pose {k}: bend {bend:.2f}° for {bend_fk:.2f}°"
            ratios.append(bend / max(bend_fk, 1.0))
    assert np.mean(ratios) >= 0.7, ratios


def test_general_poses_recover_what_landmarks_observe(shapes):
    """Unconstrained random poses break the priors; what the 33 points do observe must still
    come out: every limb bone direction, and the ankle, wrist and head frames (heel+toe,
    hand points and face points each fix a frame). Exceptions, by design: hip and shoulder
    twist (need a hinge knee/elbow), spine split, collars, the neck/head and elbow/wrist splits."""
    rng = np.random.default_rng(1)
    betas, mj_model = shapes[1]
    qs = []
    for _ in range(8):
        q = np.zeros(C.NQ)
        q[C.ROOT_TRANS] = [0.2, -0.1, 4.5]
        q[C.ROOT_ROT] = _euler(Rotation.random(random_state=rng.integers(1 << 31)))
        q[C.joint_slice(1).start:] = rng.uniform(-0.6, 0.6, 3 * (C.N_JOINTS - 1))
        for n in ("L_foot", "R_foot", "L_hand", "R_hand"):  # their anchors assume rest
            q[C.joint_slice(C.JOINT[n])] = 0.0
        qs.append(q)
    obs = [_observe(mj_model, q, betas) for q in qs]
    q_est, _, _ = _solve(obs, betas)
    bones = [(C.JOINT[s + a], C.JOINT[s + b]) for s in ("L_", "R_")
             for a, b in (("hip", "knee"), ("knee", "ankle"), ("shoulder", "elbow"), ("elbow", "wrist"))]
    frames = [C.JOINT[n] for n in ("L_ankle", "R_ankle", "L_wrist", "R_wrist", "head")]
    for k, q in enumerate(qs):
        J_fk, G_fk = obs[k][2], obs[k][3]
        G_est = _globals(_local_rotations(q_est[k]))
        ang = _angle_deg(G_est[frames], G_fk[frames])
        assert ang.max() < ROT_TOL_DEG, f"pose {k}: frames {ang.round(2)}"
        J_est, _ = joint_fk(mj_model, q_est[k])
        for a, b in bones:
            u, v = J_est[b] - J_est[a], J_fk[b] - J_fk[a]
            cos = u @ v / np.linalg.norm(u) / np.linalg.norm(v)
            assert np.degrees(np.arccos(min(1.0, cos))) < 0.5, f"pose {k}: bone {C.JOINT_NAMES[b]}"


def test_twist_walk_matches_hybrik(shapes):
    """solve_twist walks the tree with ik's swings: its global frames are ik.hybrik's."""
    rng = np.random.default_rng(2)
    betas, mj_model = shapes[1]
    X, _, _, _ = _observe(mj_model, _prior_pose(rng), betas)
    with jax.enable_x64(True):
        fn = jax.jit(lambda X, w, b: (fm.landmarks_to_joints(X, w, b), ))
        (J, D), = fn(X, np.ones(fm.N_LANDMARKS), betas)
        twist, G = jax.jit(fm.solve_twist)(J, D, betas)
        R = jax.jit(ik.solve_rotations)(J, ik.twist_to_cos_sin(twist), betas)
    np.testing.assert_allclose(np.asarray(G), _globals(np.asarray(R)), atol=1e-9)


def test_pnp_against_cv2_and_a_synthetic_camera(shapes):
    """Weighted Gauss–Newton PnP: equal to cv2.solvePnP with equal weights, the root within
    2 cm on a camera with a random pose and 0.5 px noise, and down-weighting five corrupted
    points (60 px off, weight 0.05) removes most of their pull on the root."""
    rng = np.random.default_rng(3)
    betas, mj_model = shapes[0]
    K = fm.intrinsics(1280, 720, 60.0)
    pnp = jax.jit(fm.pnp, static_argnames="mode")
    for trial in range(4):
        q = _prior_pose(rng)
        q[C.ROOT_TRANS] = [0.0, 0.0, 0.0]
        J, G = joint_fk(mj_model, q)
        X = fm.world_landmarks_from_frames(J, G, betas)
        X = X - 0.5 * (X[fm.LM["left_hip"]] + X[fm.LM["right_hip"]])
        R_true = _rv(rng.uniform(-0.4, 0.4, 3)).as_matrix()
        t_true = np.array([rng.uniform(-0.8, 0.8), rng.uniform(-0.4, 0.4), rng.uniform(3.0, 6.0)])
        Xc = X @ R_true.T + t_true
        uv = Xc @ K.T
        uv = uv[:, :2] / uv[:, 2:]
        noisy = uv + rng.normal(0.0, 0.5, uv.shape)
        xn = (np.concatenate([noisy, np.ones((fm.N_LANDMARKS, 1))], 1) @ np.linalg.inv(K).T)[:, :2]
        w = np.ones(fm.N_LANDMARKS)
        with jax.enable_x64(True):
            R, t, _ = (np.asarray(a) for a in pnp(X, xn, w, mode="full"))
        ok, rvec, tvec = cv2.solvePnP(X, noisy, K, None, flags=cv2.SOLVEPNP_ITERATIVE)
        assert ok
        np.testing.assert_allclose(t, tvec.ravel(), atol=1e-5)
        np.testing.assert_allclose(R, cv2.Rodrigues(rvec)[0], atol=1e-5)
        pelvis = J[0] - 0.5 * (J[C.JOINT["L_hip"]] + J[C.JOINT["R_hip"]])  # in X's hip-centred frame
        root_true = R_true @ pelvis + t_true
        assert np.linalg.norm(R @ pelvis + t - root_true) < POS_TOL_M
        bad = rng.choice(fm.N_LANDMARKS, 5, replace=False)
        corrupt = noisy.copy()
        corrupt[bad] += rng.normal(0.0, 60.0, (5, 2))
        xc = (np.concatenate([corrupt, np.ones((fm.N_LANDMARKS, 1))], 1) @ np.linalg.inv(K).T)[:, :2]
        w_bad = w.copy()
        w_bad[bad] = 0.05
        with jax.enable_x64(True):
            Rw, tw, _ = (np.asarray(a) for a in pnp(X, xc, w_bad, mode="full"))
            Ru, tu, _ = (np.asarray(a) for a in pnp(X, xc, w, mode="full"))
        err_w = np.linalg.norm(Rw @ pelvis + tw - root_true)
        err_u = np.linalg.norm(Ru @ pelvis + tu - root_true)
        assert err_w < 0.15 * err_u, (err_w, err_u)  # measured: 2.8 cm against 31.5 cm


@pytest.mark.parametrize("mode", ["none", "ray"])
def test_pnp_translation_modes(shapes, mode):
    """With R fixed the fit recovers t: exactly for R = I; for "ray" R is the swing onto the
    ray through the mean of the two hips' image points, which perspective moves ≈ 0.01° off
    the ray through their midpoint (where the camera truly looks here)."""
    betas, mj_model = shapes[0]
    K = fm.intrinsics(640, 480, 55.0)
    J, G = joint_fk(mj_model, _prior_pose(np.random.default_rng(4)))
    X = fm.world_landmarks_from_frames(J, G, betas)
    X = X - 0.5 * (X[fm.LM["left_hip"]] + X[fm.LM["right_hip"]])
    t_true = np.array([0.7, -0.3, 4.0])
    ray = t_true / np.linalg.norm(t_true)
    R_true = np.eye(3) if mode == "none" else np.asarray(ik.swing_rotation(np.array([0.0, 0.0, 1.0]), ray))
    Xc = X @ R_true.T + t_true
    xn = Xc[:, :2] / Xc[:, 2:]
    with jax.enable_x64(True):
        R, t, err = (np.asarray(a) for a in jax.jit(fm.pnp, static_argnames="mode")(X, xn, np.ones(33), mode=mode))
    exact = mode == "none"
    np.testing.assert_allclose(R, R_true, atol=1e-9 if exact else 1e-3)
    np.testing.assert_allclose(t, t_true, atol=1e-7 if exact else 5e-3)


def test_clip_betas_recover_the_long_bones(shapes):
    """fit_clip_betas on our own landmarks gives back the bone lengths it fits (long bones,
    shoulder width, torso) — checked against body.bone_lengths of the true betas."""
    rng = np.random.default_rng(5)
    betas = np.array([0.8, -0.7, 1.1, 0.6, 0.0, 0.0, 0.0, 0.0, 0.0, 0.4])
    mj_model = body.load(betas).mj_model
    obs = [_observe(mj_model, _prior_pose(rng), betas) for _ in range(6)]
    lm = fm.Landmarks(image=np.zeros((6, 33, 2)), world=np.stack([o[0] for o in obs]),
                      visibility=np.ones((6, 33)), detected=np.ones(6, bool), image_size=(640, 480))
    fitted = fm.fit_clip_betas(lm)
    true_l, fit_l = np.asarray(body.bone_lengths(betas)), np.asarray(body.bone_lengths(fitted))
    for n in ("L_knee", "L_ankle", "L_elbow", "L_wrist", "L_shoulder", "spine1"):
        i = C.JOINT[n]
        assert abs(fit_l[i] / true_l[i] - 1.0) < 0.02, (n, fit_l[i], true_l[i])


def _person(mj_model, betas, q, K):
    """Landmarks (world, pixel image) of our body at camera-frame pose q."""
    J, G = joint_fk(mj_model, q)
    Xc = fm.world_landmarks_from_frames(J, G, betas)
    uv = Xc @ K.T
    hips = 0.5 * (Xc[fm.LM["left_hip"]] + Xc[fm.LM["right_hip"]])
    return Xc - hips, uv[:, :2] / uv[:, 2:]


def _clip(shapes, who, K):
    """Synthetic Landmarks: ``who[t]`` is "A" (walking slowly right), "B" (another person,
    elsewhere, another pose) or None (no detection)."""
    betas, mj_model = shapes[0]
    rng = np.random.default_rng(6)
    qa, qb = _prior_pose(rng), _prior_pose(rng)
    qa[C.ROOT_TRANS], qb[C.ROOT_TRANS] = [-1.0, 0.0, 4.0], [1.2, 0.1, 5.0]
    T = len(who)
    world, image = np.full((T, 33, 3), np.nan), np.full((T, 33, 2), np.nan)
    for t, w in enumerate(who):
        if w is None:
            continue
        q = (qa if w == "A" else qb).copy()
        q[0] += 0.01 * t if w == "A" else -0.01 * t
        world[t], image[t] = _person(mj_model, betas, q, K)
    det = np.array([w is not None for w in who])
    return fm.Landmarks(image=image, world=world, visibility=np.where(det[:, None], 0.9, 0.0),
                        detected=det, image_size=(1280, 720))


def test_track_keeps_one_person(shapes):
    """A second person taking over the detection is rejected; the first is kept on both sides."""
    K = fm.intrinsics(1280, 720, 60.0)
    who = ["A"] * 12 + ["B"] * 8 + [None] + ["A"] * 19
    valid = fm.track(_clip(shapes, who, K))
    np.testing.assert_array_equal(valid, [w == "A" for w in who])
    who = ["B"] * 5 + ["A"] * 30  # the other person first
    np.testing.assert_array_equal(fm.track(_clip(shapes, who, K)), [w == "A" for w in who])
    # a long empty stretch: whoever enters next is taken (documented), a short one is not
    who = ["A"] * 10 + [None] * 20 + ["B"] * 10
    np.testing.assert_array_equal(fm.track(_clip(shapes, who, K)), [w is not None for w in who])
    who = ["A"] * 20 + [None] * 3 + ["B"] * 10
    np.testing.assert_array_equal(fm.track(_clip(shapes, who, K)), [w == "A" for w in who])


def test_intrinsics_field_of_view_spans_the_longer_side():
    """A ray at half the field of view lands on the edge of the longer side (pixel −½ / W−½)."""
    for W, H in ((1920, 1080), (1080, 1920)):
        K = fm.intrinsics(W, H, 60.0)
        u = K @ np.array([np.tan(30 * DEG), np.tan(30 * DEG), 1.0])
        edge = u[0] if W >= H else u[1]
        assert abs(edge - (max(W, H) - 0.5)) < 1e-9
    with pytest.raises(ValueError, match="fov_deg"):
        fm.intrinsics(640, 480, 180.0)
    with pytest.raises(ValueError, match="mode"):
        fm.pnp(np.zeros((33, 3)), np.zeros((33, 2)), np.ones(33), mode="affine")


@pytest.mark.skipif(not HAVE_MEDIAPIPE, reason=f"mediapipe is not installed (`{fm.INSTALL_COMMAND}`)")
def test_real_video_smoke():
    """The real clip, 30 frames at 480 px: tracked, plausible body, in front of the camera."""
    from dnd_jax import video

    frames, fps = video.read_video(VIDEO, max_frames=30)
    res = fm.estimate(frames, max_side=480, fps=fps)
    assert res.q_kin.shape == (30, C.NQ) and np.all(np.isfinite(res.q_kin))
    assert res.valid.mean() >= 0.9
    assert np.nanmedian(res.reproj_px) < 0.02 * frames.shape[1]  # < 2 % of the frame height
    depth = res.joints_cam[res.valid, 0, 2]
    assert np.all((depth > 1.5) & (depth < 8.0)), depth
    lengths, _ = fm.landmark_bone_lengths(res.landmarks, np.flatnonzero(res.valid))
    assert 0.3 < np.median(lengths["thigh"]) < 0.55
    assert np.all(np.abs(res.betas) <= 3.0)
    # the tracked person stands on the force plates, in the lower 2/3 of the frame
    hips = res.landmarks.image[res.valid][:, fm.LM["left_hip"]]
    assert np.all(hips[:, 1] > frames.shape[1] / 3)


def test_measure_jitter_separates_white_noise_from_motion():
    """A smooth motion plus white noise of known σ: the jitter is σ·√(1 − c₀) with c₀ the centre
    weight of the Savitzky–Golay filter (scipy's coefficients), the motion itself ≈ 0."""
    from scipy.signal import savgol_coeffs

    rng = np.random.default_rng(7)
    T, fps, sigma = 600, 30.0, 0.03
    t = np.arange(T) / fps
    q = np.zeros((T, C.NQ))
    q[:, C.POSE] = 0.5 * np.sin(2 * np.pi * 0.5 * t)[:, None]  # 0.5 Hz: far below the 0.25 s split
    q[:, C.ROOT_TRANS] = np.stack([t, 0 * t, 4 + 0 * t], 1)
    noisy = q + rng.normal(0.0, sigma, q.shape)
    valid = np.ones(T, bool)
    valid[300:305] = False  # two runs
    base = dict(betas=np.zeros(10), joints_cam=np.zeros((T, 24, 3)), sites_cam=np.zeros((T, 4, 3)),
                joints_raw=np.zeros((T, 24, 3)), valid=valid, K=np.eye(3), reproj_px=np.zeros(T),
                landmarks=None, fps=fps)
    window = int(round(0.25 * fps)) | 1
    keep = 1.0 - savgol_coeffs(window, fm.JITTER_ORDER)[window // 2]
    got = fm.measure_jitter(fm.FrontendResult(q_kin=noisy, **base))
    s = np.asarray(list(got["sigma_euler_jitter_rad"].values()))
    np.testing.assert_allclose(s, sigma * np.sqrt(keep), rtol=0.15)
    clean = fm.measure_jitter(fm.FrontendResult(q_kin=q, **base))
    assert np.max(list(clean["sigma_euler_jitter_rad"].values())) < 0.1 * sigma


def test_noise_model_feeds_the_augmentation():
    """The stored noise model builds data.augment's NoiseConfig (which checks its σ) for every
    part; q_sigmas has add_noise's layout and its group RMS is the config's σ."""
    from dnd_jax.data import augment

    for part in fm.NOISE_PARTS:
        cfg = fm.noise_config(part)
        assert isinstance(cfg, augment.NoiseConfig)
        s = fm.q_sigmas(part)
        assert s.shape == (C.NQ,) and np.all(np.isfinite(s)) and np.all(s >= 0)
        per_joint = s[C.POSE].reshape(C.N_JOINTS, 3)
        for names, sigma in ((augment.HIPS_SHOULDERS, cfg.sigma_hips_shoulders),
                             (augment.KNEES_ELBOWS, cfg.sigma_knees_elbows), (("pelvis",), cfg.sigma_root)):
            rows = [C.JOINT[n] for n in names]
            np.testing.assert_allclose(np.sqrt(np.mean(per_joint[rows] ** 2)), sigma, rtol=1e-9)
        noisy = augment.add_noise(np.zeros((4, C.NQ)), np.random.default_rng(0), cfg)
        assert noisy.shape == (4, C.NQ)
    with pytest.raises(ValueError, match="part"):
        fm.noise_config("white")


# ---------------------------------------------------------------------------------------------
# The whole path on the real clip, experiments/real_video.py, the frontend's checkpoint


def test_resolve_params_prefers_the_frontend_checkpoint(tmp_path, monkeypatch):
    """infer's param resolution: frontend="mediapipe" loads assets/checkpoints/mediapipe when that
    folder exists (here a copy of the bundled one saved with another window length, so the two
    can be told apart), the bundled default otherwise; given params are passed through."""
    import importlib

    from dnd_jax import checkpoint

    infer_mod = importlib.import_module("dnd_jax.infer")
    params, cfg = checkpoint.load_bundled()
    own = tmp_path / "mediapipe"
    monkeypatch.setitem(infer_mod.FRONTEND_CHECKPOINTS, "mediapipe", own)
    assert infer_mod._resolve_params(None, None, "mediapipe")[1] == cfg  # not shipped: the default
    checkpoint.save(own, params, cfg.replace(window=cfg.window // 2))
    assert infer_mod._resolve_params(None, None, "mediapipe")[1].window == cfg.window // 2
    assert infer_mod._resolve_params(None, None, "backbone")[1] == cfg
    assert infer_mod._resolve_params(None, None)[1] == cfg
    given = {"dynamics": None}
    assert infer_mod._resolve_params(given, cfg, "mediapipe") == (given, cfg)
    with pytest.raises(ValueError, match="config"):
        infer_mod._resolve_params(given, None, "mediapipe")


def test_real_video_report_measures():
    """The report's jitter on a known trajectory (constant acceleration a: every second
    difference is a/fps², so the mean is |a| whatever the rate) and bone stability of a rigid
    and of a stretching skeleton."""
    from experiments import real_video as rv

    T, fps = 20, 30.0
    t = np.arange(T) / fps
    a = np.array([0.0, 3.0, 4.0])  # |a| = 5 m/s²
    base = np.asarray(body.rest_offsets(np.zeros(body.N_BETAS)))
    J = np.zeros((T, C.N_JOINTS, 3))
    for i, p in enumerate(C.PARENTS):
        J[:, i] = (0.0 if p < 0 else J[:, p]) + base[i]
    J = J + (0.5 * t[:, None] ** 2 * a)[:, None, :]
    valid = np.ones(T, bool)
    got = rv.jitter(J, valid, fps)
    np.testing.assert_allclose(got["abs_m_s2"], 5.0, rtol=1e-9)
    np.testing.assert_allclose(got["abs_mm_per_frame2"], 5.0 / fps ** 2 * 1000.0, rtol=1e-9)
    assert got["rel_m_s2"] < 1e-9  # every joint has the same acceleration
    valid[[5, 12]] = False  # runs 0–4, 6–11, 13–19: the same mean
    np.testing.assert_allclose(rv.jitter(J, valid, fps)["abs_m_s2"], 5.0, rtol=1e-9)
    assert rv.bone_cv(J, np.ones(T, bool))["max"] < 1e-12
    stretch = J.copy()
    k = C.JOINT["L_knee"]
    for tt in range(T):  # the left shank's length alternates ±10 %
        stretch[tt, C.JOINT["L_ankle"]] = J[tt, k] + (1.0 + 0.1 * (-1) ** tt) * (J[tt, C.JOINT["L_ankle"]] - J[tt, k])
    cv = rv.bone_cv(stretch, np.ones(T, bool))
    np.testing.assert_allclose(cv["per_bone"]["L_ankle"], 0.1, rtol=1e-9)  # std/mean of 1 ± 0.1
    np.testing.assert_allclose(cv["long_bones"]["shank"], 0.05, rtol=1e-9)


@pytest.fixture(scope="module")
def real_slice(tmp_path_factory):
    """experiments.real_video.run on the clip's first 48 frames (0.8 s at 60 fps → 24 at 30)."""
    from experiments import real_video as rv

    out = tmp_path_factory.mktemp("real_video")
    rep = rv.run(VIDEO, out, max_frames=48, overlay_side=160, verbose=False)
    return rep, out


@pytest.mark.skipif(not HAVE_MEDIAPIPE, reason=f"mediapipe is not installed (`{fm.INSTALL_COMMAND}`)")
def test_real_video_experiment_writes_its_outputs(real_slice):
    """The script on a short slice: frontend → resample → physics; its report, overlay (before |
    after), rerun recording and npz are written whole (no temporary file left), and the
    measures are what they claim: q_kin on one fitted body and the physics body are rigid."""
    import json

    from dnd_jax import export, video

    rep, out = real_slice
    assert rep["frames"]["total"] == 48 and rep["frames"]["tracked"] / 48 > 0.9
    assert rep["resampled"] and rep["rate_compared_fps"] == 30.0 and rep["frames"]["model_rate"] == 24
    names = {p.name for p in out.iterdir()}
    assert names == {"report.json", "report.md", "overlay.mp4", "recording.rrd", "motion.npz"}, names
    assert json.loads((out / "report.json").read_text())["verdict"] == rep["verdict"]
    assert "| jitter, absolute joints (mm/frame²) |" in (out / "report.md").read_text()
    info = video.video_info(out / "overlay.mp4")
    assert info.n_frames == 24 and info.height == 160 and info.width == 2 * 90  # two 90×160 panels
    assert (out / "recording.rrd").stat().st_size > 10_000
    m = export.load_npz(out / "motion.npz")
    assert m.n_frames == 24 and np.all(np.isfinite(m.q)) and np.all(np.isfinite(m.joints_world))
    for side in ("before", "after"):
        assert rep[side]["bone_cv"]["max"] < 1e-4, (side, rep[side]["bone_cv"]["max"])
        for key, v in rep[side]["jitter"].items():
            assert np.isfinite(v) and v > 0, (side, key, v)
        for frame in ("own", "feet_plane"):
            assert rep[side]["feet"][frame]["GP_mm"] >= 0.0
    assert 0.005 < rep["landmark_bone_cv_long"] < 0.3  # BlazePose's raw bones do vary
    g = rep["ground_gravity"]
    assert 0.0 <= g["model_vs_image_vertical_deg"] < 90.0 and 0.0 <= g["feet_vs_image_vertical_deg"] < 90.0


@pytest.mark.skipif(not HAVE_MEDIAPIPE, reason=f"mediapipe is not installed (`{fm.INSTALL_COMMAND}`)")
def test_infer_mediapipe_on_the_real_clip(real_slice):
    """``infer(frames, frontend="mediapipe")`` end to end on the clip's first 32 frames: a
    Motion of finite values spanning the slice at its own rate, the track kept on > 90 % of the
    frames (after ``real_slice``, so the physics step is compiled once)."""
    import dnd_jax
    from dnd_jax import video

    frames, fps = video.read_video(VIDEO, max_frames=32)
    m = dnd_jax.infer(frames, fps=fps, frontend="mediapipe").to_numpy()
    assert m.n_frames == int(np.floor((32 - 1) * m.fps / fps + 1e-9)) + 1, (m.n_frames, m.fps)
    assert np.asarray(m.valid).mean() > 0.9
    for name in ("q", "q_kin", "joints_cam", "joints_world", "trans_world", "contact_prob", "gravity_cam"):
        assert np.all(np.isfinite(getattr(m, name))), name
    assert np.all(m.joints_cam[:, 0, 2] > 1.0)  # in front of the camera
