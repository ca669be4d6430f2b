"""Physics core (issue 3): forces, the rollout, the constrained update — claims about the world.

References: MuJoCo C (mj_step with the same generalized forces), Newton's first law seen from a
moving camera, free fall, frame covariance, and finite differences for the gradient.
Compiled functions are shared: one rollout config without the QP (4 substeps, T = 8) serves the
free-fall, MuJoCo-C, camera-invariance and moving-camera tests; one with the QP and Gumbel
contacts (T = 16) serves the projection and gradient tests.
"""

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from dnd_jax import body as B
from dnd_jax import constants as C
from dnd_jax import dynamics, forces
from dnd_jax import rollout as R
from dnd_jax.rotations import euler_to_matrix, matrix_to_axis_angle, matrix_to_euler, so3_exp

FPS = 30.0
T_FREE = 16
FPS_FREE = 120.0  # fine frames: per-frame constant inputs (α below) track a fast-moving camera well
CFG_FREE = R.RolloutConfig(fps=FPS_FREE, substeps=2, qp=False, contact_mode="hard")
T_QP = 16
CFG_QP = R.RolloutConfig(fps=FPS, substeps=1, qp=True, contact_mode="gumbel", temperature=0.5)
PF = C.PAPER_FROM_QPOS


@functools.lru_cache(maxsize=None)
def _run(cfg):
    return jax.jit(lambda b, i, s, k: R.rollout(b, i, s, cfg, key=k))


@pytest.fixture(scope="module")
def body():
    return B.load(np.array([0.5, -0.3, 0.2, 0.1, -0.2, 0.3, 0.0, 0.1, -0.1, 0.2]))


def _c_state(mj, d):
    return B.qpos_to_paper(d.qpos.copy()), B.qpos_to_paper(d.qvel.copy())


def _c_bias(mj, d, gravity):
    """MuJoCo C's RNE bias at d's state with the given gravity (paper layout)."""
    saved = mj.opt.gravity.copy()
    mj.opt.gravity[:] = gravity
    mujoco.mj_kinematics(mj, d)
    mujoco.mj_comPos(mj, d)
    mujoco.mj_comVel(mj, d)
    out = np.zeros(mj.nv)
    mujoco.mj_rne(mj, d, 0, out)
    mj.opt.gravity[:] = saved
    return B.qpos_to_paper(out)


def _c_full_m(mj, d):
    mujoco.mj_kinematics(mj, d)
    mujoco.mj_comPos(mj, d)
    mujoco.mj_crb(mj, d)
    M = np.zeros((mj.nv, mj.nv))
    mujoco.mj_fullM(mj, d, M)
    return M[np.ix_(PF, PF)]


def _c_site_jac(mj, d, site_ids):
    out = []
    for s in site_ids:
        jp = np.zeros((3, mj.nv))
        mujoco.mj_jacSite(mj, d, jp, None, s)
        out.append(jp[:, PF])
    return np.stack(out)


def _inputs(T, **kw):
    base = R.RolloutInputs.zeros(T, jnp.float64)
    return base.replace(**{k: jnp.asarray(v, jnp.float64) for k, v in kw.items()})


# ---------------------------------------------------------------------------------------------


def test_free_fall_at_g(body):
    """No contact, no torques: the root and the world trajectory fall at g (semi-implicit Euler)."""
    q0 = np.asarray(B.standing_q(body)) + np.r_[np.zeros(6), 0.1 * np.sin(np.arange(69))]
    g_dir = np.array([0.0, 0.0, -1.0])  # camera frame = world frame here
    inp = _inputs(T_FREE, g=np.tile(g_dir, (T_FREE, 1)), q_kin=np.tile(q0, (T_FREE, 1)))
    st = R.initial_state(q0, np.zeros(75), q0[:3], np.eye(3))
    _, out = _run(CFG_FREE)(body, inp, st, None)
    n = np.arange(T_FREE) * CFG_FREE.substeps
    dt = CFG_FREE.dt
    z_expect = q0[2] - 9.81 * dt**2 * n * (n + 1) / 2  # z_n = z_0 − g dt² n(n+1)/2
    np.testing.assert_allclose(np.asarray(out.q_trans)[:, 2], z_expect, atol=1e-9)
    np.testing.assert_allclose(np.asarray(out.q)[:, 2], z_expect, atol=1e-9)
    # No rotation is induced: every joint angle stays put.
    np.testing.assert_allclose(np.asarray(out.q)[:, 3:], np.tile(q0[3:], (T_FREE, 1)), atol=1e-9)


@pytest.mark.parametrize("pd", ["implicit", pytest.param("explicit", marks=pytest.mark.slow)])
def test_rollout_matches_mujoco_c(body, pd):
    """Same generalized forces, same integrator: our rollout equals MuJoCo C's mj_step (float64).

    ``pd="implicit"`` (the default, ``forces.stable_pd``): the C reference solves the PD at the
    next state itself, q̈ = (e + M⁻¹ (α + h_c − qfrc_bias)) / s with C's M and bias, and applies
    τ = M (e − (s − 1) q̈) + α + h_c; mj_step must then reproduce that q̈."""
    cfg = CFG_FREE.replace(pd=pd)
    rng = np.random.default_rng(3)
    q0 = np.asarray(B.standing_q(body)) + rng.normal(size=75) * 0.1
    qd0 = rng.normal(size=75) * 0.3
    mj = body.mj_model
    mj.opt.timestep = CFG_FREE.dt
    d = mujoco.MjData(mj)
    d.qpos[:] = B.paper_to_qpos(q0)
    d.qvel[:] = B.paper_to_qpos(qd0)
    M0 = _c_full_m(mj, d)
    kp = np.abs(rng.normal(size=(T_FREE, 75))) * 30
    kd = np.abs(rng.normal(size=(T_FREE, 75))) * 3
    alpha = (M0 @ rng.normal(size=(75, T_FREE))).T
    q_kin = q0 + rng.normal(size=(T_FREE, 75)) * 0.1
    logits = rng.normal(size=(T_FREE, T_FREE))
    attn = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
    g = rng.normal(size=(T_FREE, 3))
    inp = _inputs(T_FREE, g=g, kp=kp, kd=kd, alpha=alpha, q_kin=q_kin, attn=attn)
    _, out = _run(cfg)(body, inp, R.initial_state(q0, qd0, q0[:3], np.eye(3)), None)

    dt = cfg.dt
    qs = []
    for t in range(T_FREE):
        qs.append(_c_state(mj, d)[0])
        g_t = 9.81 * g[t] / np.linalg.norm(g[t])
        mj.opt.gravity[:] = g_t
        target = attn[min(t + 1, T_FREE - 1)] @ q_kin
        for _ in range(cfg.substeps):
            q, qd = _c_state(mj, d)
            h_c = _c_bias(mj, d, np.zeros(3))
            M = _c_full_m(mj, d)
            if pd == "implicit":
                e = kp[t] * (target - q - dt * qd) - kd[t] * qd
                s_pd = 1.0 + dt * kd[t] + dt * dt * kp[t]
                qdd = (e + np.linalg.solve(M, alpha[t] + h_c - _c_bias(mj, d, g_t))) / s_pd
                tau = M @ (e - (s_pd - 1.0) * qdd) + alpha[t] + h_c
            else:
                tau = M @ (kp[t] * (target - q) - kd[t] * qd) + alpha[t] + h_c
            d.qfrc_applied[:] = B.paper_to_qpos(tau)
            mujoco.mj_step(mj, d)
    np.testing.assert_allclose(np.asarray(out.q), np.array(qs), atol=1e-6, rtol=0)
    assert np.abs(np.array(qs)[-1] - q0).max() > 0.05  # the motion is not trivial


def _camera_track(T, dt):
    """A camera that spins (≈1 rad/s about changing axes) and accelerates (≈1.5 m/s²), smooth
    and analytic: R_cam(t) = exp(−[φ(t)]) R0, c(t) = c0 + A sin(w t). Per-frame ω_ine follows the
    rollout's convention R_cam[k+1] = exp(−ω_ine[k] dt) R_cam[k] exactly."""
    R0 = np.asarray(euler_to_matrix(jnp.array([-1.75, 0.15, 0.1])))  # looks roughly along world +y
    amp, w = np.array([0.4, 0.3, 0.2]), np.array([2.0, 3.0, 2.5])

    def R_at(t):
        phi = np.array([0.5 * np.sin(1.3 * t + 0.2), 0.4 * np.sin(0.9 * t), 0.9 * t])
        return np.asarray(so3_exp(jnp.asarray(-phi))) @ R0

    def c(t):
        return np.array([0.3, -3.5, 1.2]) + amp * np.sin(w * t)

    def cdd(t):
        return -amp * w**2 * np.sin(w * t)

    omega = np.stack([-np.asarray(matrix_to_axis_angle(jnp.asarray(R_at((k + 1) * dt) @ R_at(k * dt).T))) / dt
                      for k in range(T)])
    return omega, c, cdd, R_at


def _cam_q(q_w, Rc, c):
    """World-frame q → camera-frame q (joint angles unchanged; the root moves)."""
    q = q_w.copy()
    q[C.ROOT_TRANS] = Rc @ (q_w[C.ROOT_TRANS] - c)
    q[C.ROOT_ROT] = np.asarray(matrix_to_euler(jnp.asarray(Rc @ np.asarray(euler_to_matrix(jnp.asarray(q_w[C.ROOT_ROT]))))))
    return q


@pytest.mark.parametrize("ifc", [True, False])
def test_body_at_rest_in_world_seen_from_moving_camera(body, ifc):
    """A body standing still in the world, seen from a camera that accelerates and spins, stays
    still when the inertial force (true a_ine, ω_ine) and matching contact forces are applied.
    Without the inertial force (ifc=False) it does not: this pins the signs of Eq. 3."""
    rng = np.random.default_rng(7)
    dt = 1.0 / FPS_FREE
    omega, c, cdd, R_at = _camera_track(T_FREE, dt)
    q_w = np.asarray(B.standing_q(body, heading=0.4)) + np.r_[np.zeros(6), 0.05 * np.cos(np.arange(69))]
    mj = body.mj_model
    d = mujoco.MjData(mj)
    m_tot = float(np.sum(mj.body_mass))
    h = 1e-6

    def q_cam(t):
        return _cam_q(q_w, R_at(t), c(t))

    a_ine, g_cam, lam, alpha, q_true = [], [], [], [], []
    for k in range(T_FREE):
        t = k * dt
        Rc = R_at(t)
        qc = q_cam(t)
        qdc = (q_cam(t + h) - q_cam(t)) / h if k < T_FREE else None
        a_ine.append(Rc @ cdd(t))
        g = Rc @ np.array([0, 0, -9.81])
        g_cam.append(g / 9.81)
        lam_k = np.tile(-m_tot * g / 4.0, (4, 1))  # Σλ = −m g: balances gravity (Eq. 10)
        lam.append(lam_k)
        d.qpos[:] = B.paper_to_qpos(qc)
        d.qvel[:] = B.paper_to_qpos(qdc)
        h_c = _c_bias(mj, d, np.zeros(3))
        d.qvel[:] = 0
        h_g = _c_bias(mj, d, g)  # at rest: gravity's bias only
        d.qvel[:] = B.paper_to_qpos(qdc)
        h_grf = np.einsum("jkv,jk->v", _c_site_jac(mj, d, body.site_id), lam_k)
        alpha.append(h_g - h_c - h_grf)  # so that τ + ĥ_grf − h_g − h_c = −h_c (real forces cancel)
        q_true.append(qc)
    q0 = q_cam(0.0)
    qd0 = (q_cam(h) - q_cam(0.0)) / h
    # Without IFC the camera's motion is unknown to the dynamics: a_ine = ω_ine = 0.
    scale = 1.0 if ifc else 0.0
    # Joint PD to the (constant) true joint angles keeps the light segments from tipping over under
    # open-loop torques; the root has no PD, so its camera-frame motion must come from I alone.
    kp = np.r_[np.zeros(6), np.full(69, 2500.0)]
    kd = np.r_[np.zeros(6), np.full(69, 100.0)]
    inp = _inputs(T_FREE, g=np.array(g_cam), a_ine=scale * np.array(a_ine), omega_ine=scale * omega,
                  lam=np.array(lam), p=np.ones((T_FREE, 4)), alpha=np.array(alpha), q_kin=np.array(q_true),
                  kp=np.tile(kp, (T_FREE, 1)), kd=np.tile(kd, (T_FREE, 1)))
    st = R.initial_state(q0, qd0, q_w[C.ROOT_TRANS], R_at(0.0), qd_trans0=np.zeros(3))
    _, out = _run(CFG_FREE)(body, inp, st, None)
    # The rollout's camera is the true one (ω integrated exactly), so compare camera-frame joints.
    joints_true = []
    for k in range(T_FREE):
        d.qpos[:] = B.paper_to_qpos(q_true[k])
        mujoco.mj_kinematics(mj, d)
        joints_true.append(d.xpos[list(body.body_id)].copy())
    err = np.linalg.norm(np.asarray(out.joints_cam) - np.array(joints_true), axis=-1).max()
    if ifc:
        np.testing.assert_allclose(np.asarray(out.R_cam), np.array([R_at(k * dt) for k in range(T_FREE)]), atol=1e-9)
        assert err < 0.008, f"body drifted {err:.4f} m in the world"
        np.testing.assert_allclose(np.asarray(out.q_trans), np.tile(q_w[C.ROOT_TRANS], (T_FREE, 1)), atol=1e-9)
    else:
        assert err > 0.02, f"without the inertial force the body should drift; drift {err:.4f} m"


def test_inertial_force_explains_camera_frame_acceleration(body):
    """Instantaneous form of the claim above: for a body at rest in the world, its camera-frame
    acceleration q̈ (finite differences of the analytic motion) satisfies M q̈ + h_c = I(a, ω, ω̇)
    — exactly with our rigid-body term; the paper's point-mass Eq. 3 alone leaves a residual."""
    dt = 1.0 / FPS_FREE
    omega, c, cdd, R_at = _camera_track(T_FREE, dt)
    q_w = np.asarray(B.standing_q(body, heading=0.4)) + np.r_[np.zeros(6), 0.05 * np.cos(np.arange(69))]
    h = 1e-4

    def q_cam(t):
        return _cam_q(q_w, R_at(t), c(t))

    def w_at(t):  # ω(t) = −log(R(t+h) R(t−h)ᵀ)/2h
        return -np.asarray(matrix_to_axis_angle(jnp.asarray(R_at(t + h) @ R_at(t - h).T))) / (2 * h)

    f = jax.jit(lambda q, qd: dynamics.quantities(body, q, qd))
    # The armature (body.ARMATURE, ROOT_ARMATURE) is a numerical regulariser, not a rigid body:
    # the claim is about the bodies, so take it off M.
    armature = np.diag(body.mj_model.dof_armature[PF])
    res_full, res_point, scale = [], [], []
    for t in (0.01, 0.05, 0.09):
        q = q_cam(t)
        qd = (q_cam(t + h) - q_cam(t - h)) / (2 * h)
        qdd = (q_cam(t + h) - 2 * q + q_cam(t - h)) / h**2
        Qs = f(jnp.asarray(q), jnp.asarray(qd))
        w = w_at(t)
        wd = (w_at(t + h) - w_at(t - h)) / (2 * h)
        args = (Qs.jac_com, Qs.mass, Qs.com, jnp.einsum("bkv,v->bk", Qs.jac_com, qd),
                jnp.asarray(R_at(t) @ cdd(t)), jnp.asarray(w), jnp.asarray(wd))
        I_full = forces.inertial_force(*args, jacr_com=Qs.jacr_com, inertia=Qs.inertia,
                                       body_omega=jnp.einsum("bkv,v->bk", Qs.jacr_com, qd))
        I_point = forces.inertial_force(*args)
        lhs = (np.asarray(Qs.M) - armature) @ qdd + np.asarray(Qs.bias)
        res_full.append(np.abs(lhs - np.asarray(I_full)).max())
        res_point.append(np.abs(lhs - np.asarray(I_point)).max())
        scale.append(np.abs(lhs).max())
    assert max(res_full) < 1e-4 * max(scale), f"M q̈ + h_c − I residual {max(res_full):.2e} N(·m)"
    assert min(res_point) > 20 * max(res_full), "the rigid-body term should matter"


def test_static_camera_frame_equals_world_frame(body):
    """With zero camera motion, a camera-frame rollout equals the world-frame rollout mapped
    into the camera (joint PD only: root Euler angles are not frame-invariant, joint angles are).

    Equal to first order in dt: the integrator steps the root's *Euler angles* linearly
    (Eq. 13), and two parametrisations of the same rotation stepped that way differ at O(dt²)
    per step (measured here: 2e-10 m after one frame, 5e-6 m after 16)."""
    rng = np.random.default_rng(11)
    Rc = np.asarray(euler_to_matrix(jnp.array([-1.6, 0.3, -0.2])))
    cpos = np.array([0.5, -3.0, 1.4])
    q_w = np.asarray(B.standing_q(body, heading=-0.3)) + np.r_[np.zeros(6), 0.1 * rng.normal(size=69)]
    qd_w = np.r_[np.zeros(6), 0.3 * rng.normal(size=69)]
    q_kin_w = q_w + np.r_[np.zeros(6), 0.1 * rng.normal(size=69)]
    kp = np.r_[np.zeros(6), 20 * np.ones(69)]
    kd = np.r_[np.zeros(6), 2 * np.ones(69)]
    lam_w = rng.normal(size=(4, 3)) * 10
    p = np.array([1.0, 0.0, 1.0, 1.0])

    def run(q0, qd0, qk, g, lam, R0):
        inp = _inputs(T_FREE, g=np.tile(g, (T_FREE, 1)), kp=np.tile(kp, (T_FREE, 1)),
                      kd=np.tile(kd, (T_FREE, 1)), q_kin=np.tile(qk, (T_FREE, 1)),
                      lam=np.tile(lam, (T_FREE, 1, 1)), p=np.tile(p, (T_FREE, 1)))
        st = R.initial_state(q0, qd0, q_w[C.ROOT_TRANS], R0, qd_trans0=np.zeros(3))
        return _run(CFG_FREE)(body, inp, st, None)[1]

    out_w = run(q_w, qd_w, q_kin_w, np.array([0, 0, -1.0]), lam_w, np.eye(3))
    q_c = _cam_q(q_w, Rc, cpos)
    qd_c = qd_w.copy()
    qd_c[C.ROOT_TRANS] = Rc @ qd_w[C.ROOT_TRANS]
    out_c = run(q_c, qd_c, _cam_q(q_kin_w, Rc, cpos), Rc @ np.array([0, 0, -1.0]), lam_w @ Rc.T, Rc)
    jw = np.asarray(out_w.joints_cam)  # world frame in this run
    jc = np.asarray(out_c.joints_cam)
    np.testing.assert_allclose(jc[:2], ((jw - cpos) @ Rc.T)[:2], atol=1e-9)
    np.testing.assert_allclose(jc, (jw - cpos) @ Rc.T, atol=1e-4)
    np.testing.assert_allclose(np.asarray(out_c.q)[:, 6:], np.asarray(out_w.q)[:, 6:], atol=1e-4)
    np.testing.assert_allclose(np.asarray(out_c.q_trans), np.asarray(out_w.q_trans), atol=1e-4)
    np.testing.assert_allclose(np.asarray(out_c.joints_world), np.asarray(out_w.joints_world), atol=1e-4)
    assert np.abs(jw[-1] - jw[0]).max() > 0.01  # and the motion is not trivial


# --- contact weights (supplement §B) ---------------------------------------------------------


def test_gumbel_softmax_statistics():
    p = jnp.array([0.05, 0.3, 0.5, 0.8])
    keys = jax.random.split(jax.random.PRNGKey(0), 20000)
    cold = jax.vmap(lambda k: forces.contact_weights(p, "gumbel", k, temperature=0.05))(keys)
    np.testing.assert_allclose(np.asarray(cold.mean(0)), np.asarray(p), atol=0.015)  # E[b̂] → p as τ → 0
    warm = jax.vmap(lambda k: forces.contact_weights(p, "gumbel", k, temperature=1.0))(keys)
    np.testing.assert_allclose(np.asarray((warm > 0.5).mean(0)), np.asarray(p), atol=0.015)  # P(b̂>½) = p
    hard = forces.contact_weights(jnp.array([0.2, 0.5, 0.51, 0.9]), "hard")
    np.testing.assert_array_equal(np.asarray(hard), [0.0, 0.0, 1.0, 1.0])
    np.testing.assert_array_equal(np.asarray(forces.contact_weights(p, "expectation")), np.asarray(p))
    with pytest.raises(ValueError, match="key"):
        forces.contact_weights(p, "gumbel", None)


# --- the constrained update and the gradient (QP config) --------------------------------------


def _walk_inputs(body, rng):
    """A stance-like window: feet on the ground, gravity, contact forces, PD to a kinematic motion."""
    T = T_QP
    Rc = np.asarray(euler_to_matrix(jnp.array([-1.7, 0.1, 0.05])))
    cpos = np.array([0.0, -3.5, 1.3])
    q_w = np.array(B.standing_q(body, heading=0.2))
    q_w[2] += 0.003
    t = np.arange(T) / FPS
    q_kin_w = np.tile(q_w, (T, 1))
    q_kin_w[:, 6:] += 0.15 * np.sin(2 * np.pi * 1.2 * t)[:, None] * np.cos(np.arange(69))[None]
    q_kin_w[:, 0] += 0.5 * t  # walking forward-ish: feet must not slide if in contact
    q_kin = np.array([_cam_q(qk, Rc, cpos) for qk in q_kin_w])
    m_tot = float(np.sum(body.mj_model.body_mass))
    g_cam = Rc @ np.array([0, 0, -1.0])
    p = np.tile([0.999, 0.001, 0.999, 0.001], (T, 1))  # left foot down, right foot free
    p[T // 2:] = [0.001, 0.999, 0.001, 0.999]
    # Small contact forces: body weight at the sites of the light foot bodies, held by open-loop
    # torques, is a follower-force instability (e^{60 t}); the QP test needs no large λ.
    lam = (0.05 * m_tot * 9.81) * (p > 0.5)[..., None] * (-g_cam)
    # Feed-forward torques that hold the kinematic pose against gravity and the contact forces
    # (light distal bodies cannot carry body weight at their sites without them).
    mj = body.mj_model
    d = mujoco.MjData(mj)
    alpha = []
    for k in range(T):
        d.qpos[:] = B.paper_to_qpos(q_kin[k])
        d.qvel[:] = 0
        h_g = _c_bias(mj, d, 9.81 * g_cam)
        alpha.append(h_g - np.einsum("jkv,jk->v", _c_site_jac(mj, d, body.site_id), lam[k]))
    logits = rng.normal(size=(T, T)) * 0.3 + 4 * np.eye(T)
    attn = np.exp(logits) / np.exp(logits).sum(1, keepdims=True)
    inp = _inputs(T, g=np.tile(g_cam, (T, 1)) + 0.02 * rng.normal(size=(T, 3)), lam=lam, p=p,
                  kp=np.full((T, 75), 40.0), kd=np.full((T, 75), 6.0), q_kin=q_kin, attn=attn,
                  alpha=np.array(alpha),
                  eta=rng.normal(size=(T, 3)) * 5, a_ine=rng.normal(size=(T, 3)) * 0.2,
                  omega_ine=rng.normal(size=(T, 3)) * 0.1)
    st = R.initial_state(q_kin[0], np.zeros(75), q_w[C.ROOT_TRANS], Rc, qd_trans0=np.zeros(3))
    return inp, st


def test_projection_keeps_contacts_still_and_above_ground(body):
    inp, st = _walk_inputs(body, np.random.default_rng(5))
    key = jax.random.PRNGKey(1)
    _, out = _run(CFG_QP)(body, inp, st, key)
    b = np.asarray(out.contact_weight)
    v = np.asarray(out.contact_vel_world)
    in_contact = b > 0.99
    assert in_contact.any() and (~in_contact).any()
    half = CFG_QP.qp_cfg.eps / np.maximum(b, CFG_QP.qp_cfg.b_min)  # the box ε / b̂ (contact.py)
    tol = 1e-6 * half + 1e-9
    horiz = np.abs(v[..., :2]) - half[..., None]
    assert horiz[in_contact].max() <= tol[in_contact].max(), "in-contact horizontal velocity exceeds ε"
    # Vertically: within ε, except that a point below the ground may rise out (−h/dt, contact.py).
    rise = -np.asarray(out.contact_pos_world)[..., 2] * FPS
    lo, hi = np.maximum(-half, rise), np.maximum(half, rise)
    assert np.all((v[..., 2] >= lo - tol) & (v[..., 2] <= hi + tol)), "vertical velocity outside its bounds"
    # Non-penetration at the next step (linearised in the QP; the true heights to second order).
    z = np.asarray(out.contact_pos_world)[1:, :, 2]
    print("lowest contact point over the window:", z.min())
    assert z.min() > -2e-3, f"a contact point went {z.min():.4f} m below the ground"
    # Without the projection the same window slides and penetrates: the constraint does work.
    _, free = _run(CFG_QP.replace(qp=False))(body, inp, st, key)
    vf = np.asarray(free.contact_vel_world)
    assert np.abs(vf[in_contact]).max() > 10 * CFG_QP.qp_cfg.eps


@pytest.mark.parametrize("solve_kernel", ["interpret", "interpret_blocked", "interpret_sweep"])
def test_gpu_settings_change_no_motion(body, solve_kernel):
    """The GPU's speed settings — the scan unrolled 4 frames per iteration, Eq. 9's solve (each
    of its Pallas programs: the sweep, the default, and the opt-in Gauss–Jordan and blocked
    ones) and the box QP as Pallas kernels (run by Pallas's interpreter here) — give the
    default program's motion, whose QPs match qpsolvers and whose dynamics match MuJoCo C (the
    tests around this one)."""
    inp, st = _walk_inputs(body, np.random.default_rng(5))
    key = jax.random.PRNGKey(1)
    _, ref = _run(CFG_QP)(body, inp, st, key)
    fast = CFG_QP.replace(unroll=4, solve_kernel=solve_kernel, qp_cfg=CFG_QP.qp_cfg.replace(box_kernel="interpret"))
    _, out = _run(fast)(body, inp, st, key)
    assert CFG_QP.scan_unroll() == 1 and fast.scan_unroll() == 4  # this CPU: auto is 1
    np.testing.assert_allclose(np.asarray(out.q), np.asarray(ref.q), rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(out.q_trans), np.asarray(ref.q_trans), rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(out.constraint_force_world), np.asarray(ref.constraint_force_world),
                               rtol=1e-8, atol=1e-8)


def test_rollout_gradient_finite_and_matches_fd(body):
    """∂loss/∂(every input) through a 16-frame rollout with QP and Gumbel contacts: finite, and
    equal to central finite differences along random directions (float64)."""
    inp, st = _walk_inputs(body, np.random.default_rng(9))
    key = jax.random.PRNGKey(2)
    run = _run(CFG_QP)
    wj = jnp.asarray(np.random.default_rng(1).normal(size=(T_QP, 24, 3)))

    def loss(inputs):
        _, out = run(body, inputs, st, key)
        return (jnp.sum(out.joints_world * wj) + 0.1 * jnp.sum(out.q_trans ** 2)
                + 1e-3 * jnp.sum(out.contact_force ** 2) + 1e-4 * jnp.sum(out.torque[:, 6:] ** 2))

    grads = jax.jit(jax.grad(loss))(inp)
    rng = np.random.default_rng(4)
    loss_j = jax.jit(loss)
    for name in ("g", "a_ine", "omega_ine", "lam", "p", "eta", "kp", "kd", "alpha", "attn", "q_kin"):
        gx = np.asarray(getattr(grads, name))
        assert np.all(np.isfinite(gx)), f"gradient wrt {name} is not finite"
        x = np.asarray(getattr(inp, name))
        d = rng.normal(size=x.shape) * (np.abs(x).mean() + 1e-3)
        if name == "p":  # stay inside (0, 1)
            d = d * 1e-3
        h = 1e-6
        lp = float(loss_j(inp.replace(**{name: jnp.asarray(x + h * d)})))
        lm = float(loss_j(inp.replace(**{name: jnp.asarray(x - h * d)})))
        fd = (lp - lm) / (2 * h)
        an = float(np.sum(gx * d))
        assert abs(fd - an) <= 1e-3 * max(abs(fd), abs(an)) + 1e-6, f"{name}: FD {fd} vs grad {an}"


def test_recomputed_quantities_change_no_gradient(body):
    """``RolloutConfig.remat``: the dynamics quantities recomputed in the backward pass
    ("quantities", the auto, the program the finite-difference test above checks) give
    the gradient of the program that keeps them ("none"), to float64 rounding (T = 4)."""
    inp, st = _walk_inputs(body, np.random.default_rng(9))
    inp = jax.tree_util.tree_map(lambda a: a[:4, :4] if a.ndim == 2 and a.shape == (T_QP, T_QP) else a[:4], inp)
    inp = inp.replace(attn=inp.attn / jnp.sum(inp.attn, -1, keepdims=True))
    key = jax.random.PRNGKey(2)
    assert CFG_QP.remat_resolved() == "quantities"  # the auto

    def grad_of(remat):
        cfg = CFG_QP.replace(remat=remat)
        return jax.jit(jax.value_and_grad(
            lambda i: jnp.sum(R.rollout(body, i, st, cfg, key=key)[1].joints_world ** 2)))(inp)

    (l_re, g_re), (l_keep, g_keep) = grad_of("quantities"), grad_of("none")
    assert float(l_re) == pytest.approx(float(l_keep), rel=1e-14)
    for name in ("lam", "kp", "kd", "alpha", "q_kin", "omega_ine"):
        a, b = np.asarray(getattr(g_re, name)), np.asarray(getattr(g_keep, name))
        assert np.abs(b).max() > 0, name
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12 * np.abs(b).max(), err_msg=name)


# --- bad input ----------------------------------------------------------------------------------


def test_bad_inputs_raise(body):
    inp = R.RolloutInputs.zeros(4, jnp.float64)
    st = R.initial_state(np.zeros(75), np.zeros(75), np.zeros(3), np.eye(3))
    with pytest.raises(ValueError, match=r"inputs\.kp"):
        R.rollout(body, inp.replace(kp=jnp.zeros((5, 75))), st)
    with pytest.raises(ValueError, match=r"inputs\.attn"):
        R.rollout(body, inp.replace(attn=jnp.eye(3)), st)
    with pytest.raises(ValueError, match=r"inputs\.lam.*finite"):
        R.rollout(body, inp.replace(lam=inp.lam.at[0, 0, 0].set(jnp.nan)), st)
    with pytest.raises(ValueError, match=r"state\.q"):
        R.rollout(body, inp, st.replace(q=jnp.zeros(74)))
    with pytest.raises(ValueError, match="key"):
        R.rollout(body, inp, st, R.RolloutConfig(contact_mode="gumbel"))
    with pytest.raises(ValueError, match="cfg.mode"):
        R.rollout(body, inp, st, R.RolloutConfig(mode="teleport"))
    with pytest.raises(ValueError, match="cfg.unroll"):
        R.rollout(body, inp, st, R.RolloutConfig(unroll=-1))
    with pytest.raises(ValueError, match="cfg.remat"):
        R.rollout(body, inp, st, R.RolloutConfig(remat="everything"))


def test_rollout_qps_match_qpsolvers(body):
    """The constrained-update QPs of a real rollout (its states, Jacobians, camera and contacts)
    solved by ``dnd_jax.qp.solve_qp`` (the general solver) and by ``contact.project`` (the
    rollout's own: the 12-variable box QP, ``dnd_jax.boxqp``) equal two ``qpsolvers`` backends
    (float64; the box path to 1e-8), and the projection's A x* is the rows' product."""
    import qpsolvers

    from dnd_jax import contact
    from dnd_jax.qp import solve_qp

    inp, st = _walk_inputs(body, np.random.default_rng(5))
    _, out = _run(CFG_QP)(body, inp, st, jax.random.PRNGKey(1))
    quant = jax.jit(lambda q, qd: dynamics.quantities(body, q, qd))
    solve = jax.jit(lambda *a: solve_qp(*a, iters=CFG_QP.qp_cfg.iters))
    project = jax.jit(lambda j, h, R_, v, vt, b_, M: contact.project(j, h, R_, v, vt, b_, 1.0 / FPS, M,
                                                                     CFG_QP.qp_cfg))
    rng = np.random.default_rng(0)
    checked = 0
    for t in (1, 4, 7, 10, 13):
        Qs = quant(out.q[t], out.qd[t])
        height = np.asarray(out.contact_pos_world[t])[:, 2]
        # Unconstrained velocities near the recorded ones: the projection has real work to do.
        qd_free = np.asarray(out.qd[t + 1]) + 0.2 * rng.normal(size=75)
        qdt_free = np.asarray(out.qd_trans[t + 1]) + 0.2 * rng.normal(size=3)
        Q, c, A, l, u = (np.array(x) for x in contact.build_qp(
            Qs.jac_site, jnp.asarray(height), out.R_cam[t + 1], jnp.asarray(qd_free), jnp.asarray(qdt_free),
            out.contact_weight[t], 1.0 / FPS, Qs.M, CFG_QP.qp_cfg))
        x = np.asarray(solve(Q, c, A, l, u))
        pr = project(Qs.jac_site, jnp.asarray(height), out.R_cam[t + 1], jnp.asarray(qd_free),
                     jnp.asarray(qdt_free), out.contact_weight[t], Qs.M)
        x_box = np.concatenate([np.asarray(pr.qd), np.asarray(pr.qd_trans)])
        np.testing.assert_allclose(np.asarray(pr.vel_world).reshape(-1), A @ x_box, atol=1e-12)
        fin = np.isfinite(u)
        G = np.vstack([A[fin], -A[np.isfinite(l)]])
        h = np.concatenate([u[fin], -l[np.isfinite(l)]])
        for solver in ("daqp", "quadprog"):
            ref = qpsolvers.solve_qp(Q, c, G, h, solver=solver)
            assert ref is not None, f"{solver} found no solution at frame {t}"
            err = np.linalg.norm(x - ref) / max(np.linalg.norm(ref), 1e-12)
            assert err <= 1e-5, f"frame {t}, {solver}: relative error {err:.2e}"
            err = np.linalg.norm(x_box - ref) / max(np.linalg.norm(ref), 1e-12)
            assert err <= 1e-8, f"frame {t}, {solver}, box QP: relative error {err:.2e}"
        checked += 1
        assert np.any(np.abs(A @ x - np.clip(A @ x, l, u)) < 1e-9)  # feasible
    assert checked == 5
