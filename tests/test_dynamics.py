"""Dynamics quantities (``dnd_jax.dynamics``: the fixed-tree path and MJX's passes) against
MuJoCo C and the supplement's §A.

References nobody here wrote: MuJoCo C (``mj_fullM``, ``qfrc_bias`` by ``mj_rne``, ``mj_jacSite``,
``mj_jacBodyCom``, ``mj_jac``, ``mj_objectVelocity``, ``mj_applyFT``, ``xpos``, ``xipos``, ``ximat``,
``body_inertia``) on the model it
compiles from ``write_mjcf(betas)``, with the paper ↔ dof map read off that model by joint name
(``mujoco_reference``); numpy's Cholesky and eigenvalues; the rotation formulas that
test_rotations checks against scipy.

Compiling MJX is the main cost here (≈ 30 s of CPU per function), so each check runs one jitted,
vmapped function over every sample (module-scoped fixtures): 20 random states, each with its own
random betas, once with gravity off and once with the model's gravity. By default ``quantities``
runs in float64 and the public entry points (``mass_matrix``, ``bias_force``, ``site_jacobians``,
``joint_positions``) in float32; ``-m slow`` adds the other two combinations and the remaining
wrappers.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from dnd_jax import body, constants as C, dynamics, rotations
from dnd_jax.mjx_backend import mjx
from mujoco_reference import body_ids, paper_dof_index, set_state, site_ids

N_SAMPLES = 20
ATOL_F64 = 1e-6  # issue 2: MJX = MuJoCo C to 1e-6 in float64 ...
ATOL_QUANTITIES = 1e-10  # issue 7: every field of ``quantities`` = MuJoCo C to 1e-10 in float64
ATOL_JAC_MJX = 1e-12  # issue 7: ``point_jacobians`` = ``mjx.jac`` on the same MJX data
RTOL_F32 = 1e-4  # ... and to 1e-4 relative in float32: max |Δ| ≤ 1e-4 · max |reference|, per sample and field
TRANS = C.ROOT_TRANS  # paper columns of the root translation
EULER_BETA = 1  # (α, β, γ): index of β within a joint's three angles
LOCK_SAMPLE = 1  # the sample with joints at gimbal lock
LOCKED_JOINTS = (C.JOINT["pelvis"], C.JOINT["L_knee"], C.JOINT["L_shoulder"], C.JOINT["R_elbow"])
FIELDS = ("M", "bias", "bias_g", "jac_site", "jac_com", "jacr_com", "joints", "com", "site_pos",
          "xmat", "mass", "inertia")  # Quantities fields compared with MuJoCo C (bias_g: the bias with gravity)
PUBLIC_FIELDS = ("M", "bias", "bias_g", "jac_site", "joints")
# Arbitrary world points "attached" to bodies for the batched Jacobian: MuJoCo body ids (0 is
# the world, which no dof moves), and points anywhere, off the bodies too.
N_POINTS = 8
N_WRENCHES = 3  # columns of random per-body forces and torques for ``generalized_force``
POINT_BODIES = np.array([0, 1, 2, 5, 9, 13, 19, 24])
POINTS = np.random.default_rng(7).uniform(-1.0, 1.0, (N_POINTS, 3))


# ---------------------------------------------------------------------------------------------
# Samples and the two sides


@pytest.fixture(scope="module")
def template() -> body.Body:
    return body.load()


@pytest.fixture(scope="module")
def samples():
    """Random betas (N, 10), q (N, 75), q̇ (N, 75); sample 0 is the template standing, sample 1
    has several joints at gimbal lock (β = ±π/2), where Eq. 9's W is singular."""
    rng = np.random.default_rng(2022)
    betas = rng.uniform(-2.0, 2.0, (N_SAMPLES, body.N_BETAS))
    q = np.concatenate([rng.uniform(-1.0, 1.0, (N_SAMPLES, 3)),       # root translation, m
                        rng.uniform(-np.pi, np.pi, (N_SAMPLES, 3)),   # root orientation
                        rng.uniform(-1.2, 1.2, (N_SAMPLES, 69))], 1)  # joint Euler angles
    qd = rng.normal(0.0, 1.5, (N_SAMPLES, C.NQ))
    betas[0] = 0.0
    q[0] = np.asarray(body.standing_q(body.load()))
    for i, lock in zip(LOCKED_JOINTS, (np.pi / 2, -np.pi / 2, np.pi / 2, -np.pi / 2)):
        q[LOCK_SAMPLE, C.joint_slice(i).start + EULER_BETA] = lock
    return betas, q, qd


def _c_reference(betas, q, qd, seed: int = 0) -> dict:
    """Every quantity from MuJoCo C for one sample, in the paper's layout; with three random
    columns of per-body forces at the COMs and torques (``seed``) and their generalized forces
    by ``mj_applyFT``."""
    m = mujoco.MjModel.from_xml_string(body.write_mjcf(betas))
    dof, bid, sid = paper_dof_index(m), body_ids(m), site_ids(m)
    d = mujoco.MjData(m)
    set_state(m, d, q, qd)
    # The position and velocity stages of mj_forward, without factorising M (singular at the
    # root's gimbal lock, where mj_factorM would only warn).
    for stage in (mujoco.mj_kinematics, mujoco.mj_comPos, mujoco.mj_crb, mujoco.mj_comVel):
        stage(m, d)
    gravity = m.opt.gravity.copy()
    out = {"gravity": gravity}
    for key, g in (("bias", np.zeros(3)), ("bias_g", gravity)):
        m.opt.gravity[:] = g
        mujoco.mj_rne(m, d, 0, d.qfrc_bias)  # flg_acc = 0: qfrc_bias = C(q, q̇), as in mj_fwdVelocity
        out[key] = d.qfrc_bias[dof].copy()
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    out["M"] = full[np.ix_(dof, dof)]
    jacs = {"jac_site": [], "jac_com": [], "jacr_com": []}
    for s in sid:
        jp = np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, None, int(s))
        jacs["jac_site"].append(jp[:, dof])
    for b in bid:
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacBodyCom(m, d, jp, jr, int(b))
        jacs["jac_com"].append(jp[:, dof])
        jacs["jacr_com"].append(jr[:, dof])
    for p, b in zip(POINTS, POINT_BODIES):
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jac(m, d, jp, jr, p, int(b))
        jacs.setdefault("jac_points", []).append(jp[:, dof])
        jacs.setdefault("jacr_points", []).append(jr[:, dof])
    out.update({k: np.stack(v) for k, v in jacs.items()})
    jp = np.zeros((3, m.nv))  # linear Jacobian of the pelvis origin (Eq. 14)
    mujoco.mj_jac(m, d, jp, None, d.xpos[bid[0]].copy(), int(bid[0]))
    out["jac_pelvis_origin"] = jp[:, dof]
    out.update(joints=d.xpos[bid].copy(), com=d.xipos[bid].copy(), site_pos=d.site_xpos[sid].copy(),
               xmat=d.xmat[bid].reshape(-1, 3, 3).copy(), ximat=d.ximat[bid].reshape(-1, 3, 3).copy(),
               mass=m.body_mass[bid].copy(), principal_inertia=m.body_inertia[bid].copy(),
               armature=m.dof_armature[dof].copy())
    # Each body's 6D velocity at its COM, world axes (rot, lin), from MuJoCo's own cvel pass.
    vel = np.zeros((len(bid), 6))
    for i, b in enumerate(bid):
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, int(b), vel[i], 0)
    out.update(body_omega=vel[:, :3], com_vel=vel[:, 3:])
    force, torque = np.random.default_rng(100 + seed).normal(size=(2, len(bid), 3, N_WRENCHES))
    qfrc = np.zeros((N_WRENCHES, m.nv))
    for c in range(N_WRENCHES):
        for i, b in enumerate(bid):
            mujoco.mj_applyFT(m, d, force[i, :, c], torque[i, :, c], d.xipos[b].copy(), int(b), qfrc[c])
    out.update(applied_force=force, applied_torque=torque, qfrc_applied=qfrc[:, dof].T)  # (75, c)
    # Supplement Eq. 15: I_c = R I Rᵀ, R = ximat (MuJoCo's principal-axis inertial frame).
    out["inertia"] = np.einsum("bij,bj,bkj->bik", out["ximat"], out["principal_inertia"], out["ximat"])
    return out


@pytest.fixture(scope="module")
def reference(samples):
    """MuJoCo C's quantities, one dict per sample."""
    return [_c_reference(*s, seed=k) for k, s in enumerate(zip(*samples))]


def _quantities(b, q, qd, gravity):
    return dynamics.quantities(b, q, qd, gravity=gravity)


def _quantities_mjx(b, q, qd, gravity):
    return dynamics.quantities_mjx(b, q, qd, gravity=gravity)


def _public(b, q, qd, gravity):
    """The entry points other code calls by name (issue 2), one state."""
    return {"M": dynamics.mass_matrix(b, q), "bias": dynamics.bias_force(b, q, qd, gravity=gravity),
            "jac_site": dynamics.site_jacobians(b, q), "joints": dynamics.joint_positions(b, q)}


def _wrappers(b, q):
    """The remaining thin wrappers, one state."""
    jac_com, jacr_com = dynamics.com_jacobians(b, q)
    com, mass = dynamics.body_coms(b, q)
    return {"site_pos": dynamics.site_positions(b, q), "jac_com": jac_com, "jacr_com": jacr_com,
            "com": com, "mass": mass, "joints": dynamics.joint_frames(b, q)[0],
            "xmat": dynamics.joint_frames(b, q)[1]}


def _run_batch(fn, samples, reference, dtype) -> dict:
    """``fn`` jitted and vmapped over the N samples twice: gravity off, then the model's gravity
    (one compile for both). Returns numpy fields; ``bias_g`` is the second half's bias."""
    betas, q, qd = samples
    gravity = np.stack([np.zeros((N_SAMPLES, 3)), np.tile(reference[0]["gravity"], (N_SAMPLES, 1))]).reshape(-1, 3)
    twice = lambda x: jnp.asarray(np.concatenate([x, x]), dtype)  # noqa: E731
    bodies = body.load_batch(np.concatenate([betas, betas]), dtype=dtype)
    out = jax.jit(jax.vmap(fn))(bodies, twice(q), twice(qd), jnp.asarray(gravity, dtype))
    fields = out if isinstance(out, dict) else {k: v for k, v in vars(out).items() if v is not None}
    dtypes = {k: v.dtype for k, v in fields.items()}
    arrays = {k: np.asarray(v, np.float64) for k, v in fields.items()}
    result = {k: v[:N_SAMPLES] for k, v in arrays.items()}
    if "bias" in arrays:
        result["bias_g"] = arrays["bias"][N_SAMPLES:]
    result["dtypes"] = dtypes
    return result


@pytest.fixture(scope="module")
def tree64(samples, reference):
    """float64 ``quantities`` (the fixed-tree path) for every sample: one jitted, vmapped function (bodies from ``load_batch``)."""
    return _run_batch(_quantities, samples, reference, jnp.float64)


@pytest.fixture(scope="module")
def mjx_ref64(samples, reference):
    """The same through MJX's own passes (``quantities_mjx``), float64."""
    return _run_batch(_quantities_mjx, samples, reference, jnp.float64)


@pytest.fixture(scope="module")
def public32(samples, reference):
    """float32 bodies (``load_batch(betas, dtype=float32)``) and states through the public functions."""
    return _run_batch(_public, samples, reference, jnp.float32)


def _stack(reference, field) -> np.ndarray:
    return np.stack([r[field] for r in reference])


# ---------------------------------------------------------------------------------------------
# MJX = MuJoCo C


def _assert_f64(got, ref, field, atol=ATOL_F64):
    assert got.shape == ref.shape, field
    for k in range(N_SAMPLES):
        np.testing.assert_allclose(got[k], ref[k], rtol=0, atol=atol, err_msg=f"{field}, sample {k}")


def _assert_f32(got, ref, field):
    assert got.shape == ref.shape, field
    for k in range(N_SAMPLES):
        err, scale = np.abs(got[k] - ref[k]).max(), np.abs(ref[k]).max()
        assert err <= RTOL_F32 * scale, f"{field}, sample {k}: max error {err:.3g} vs scale {scale:.3g}"


@pytest.mark.parametrize("field", FIELDS)
def test_quantities_match_mujoco_c_float64(tree64, reference, field):
    """Every field, 20 states each with its own random shape, gravity off and on: ≤ 1e-10."""
    _assert_f64(tree64[field], _stack(reference, field), field, atol=ATOL_QUANTITIES)


@pytest.mark.parametrize("field", FIELDS)
def test_quantities_mjx_match_mujoco_c_float64(mjx_ref64, reference, field):
    """The MJX path (the reference of the fixed-tree path) = MuJoCo C, the same tolerance."""
    _assert_f64(mjx_ref64[field], _stack(reference, field), field, atol=ATOL_QUANTITIES)


@pytest.mark.parametrize("field", FIELDS)
def test_fixed_tree_matches_mjx(tree64, mjx_ref64, field):
    """``quantities`` (dnd_jax.kinematic_tree + Eq. 1 + Newton–Euler) = MJX's passes on the
    same states and shapes: agreement to rounding (relative 1e-12 of each field's scale)."""
    got, ref = tree64[field], mjx_ref64[field]
    assert np.abs(got - ref).max() <= 1e-12 * max(1.0, np.abs(ref).max()), field


@pytest.mark.parametrize("field", PUBLIC_FIELDS)
def test_public_functions_match_mujoco_c_float32(public32, reference, field):
    """``mass_matrix``, ``bias_force`` (with and without gravity), ``site_jacobians``,
    ``joint_positions`` on float32 bodies and states: ≤ 1e-4 relative."""
    _assert_f32(public32[field], _stack(reference, field), field)


def test_float32_body_gives_float32_outputs(public32):
    """(MJX's com_pos and rne promote a float32 model to float64 under jax_enable_x64; the
    tree path keeps the body's dtype.)"""
    assert all(dt == jnp.float32 for dt in public32["dtypes"].values()), public32["dtypes"]


@pytest.mark.slow
@pytest.mark.parametrize("field", FIELDS)
def test_quantities_match_mujoco_c_float32(samples, reference, field):
    got = _run_batch(_quantities, samples, reference, jnp.float32)  # a second float32 compile: slow
    _assert_f32(got[field], _stack(reference, field), field)


@pytest.mark.slow
def test_public_functions_and_wrappers_match_mujoco_c_float64(samples, reference):
    public = _run_batch(_public, samples, reference, jnp.float64)
    for field in PUBLIC_FIELDS:
        _assert_f64(public[field], _stack(reference, field), field, atol=ATOL_QUANTITIES)
    wrappers = _run_batch(lambda b, q, qd, g: _wrappers(b, q), samples, reference, jnp.float64)
    for field in ("site_pos", "jac_com", "jacr_com", "com", "mass", "joints", "xmat"):
        _assert_f64(wrappers[field], _stack(reference, field), field, atol=ATOL_QUANTITIES)


def test_shapes(tree64):
    shapes = {"M": (75, 75), "bias": (75,), "jac_site": (4, 3, 75), "jac_com": (24, 3, 75),
              "jacr_com": (24, 3, 75), "joints": (24, 3), "com": (24, 3), "site_pos": (4, 3),
              "xmat": (24, 3, 3), "mass": (24,), "inertia": (24, 3, 3)}
    for field, shape in shapes.items():
        assert tree64[field].shape == (N_SAMPLES, *shape), field


# ---------------------------------------------------------------------------------------------
# The batched Jacobian (``point_jacobians``) = ``mjx.jac`` = MuJoCo C's ``mj_jac``


def _point_jacobians_and_mjx_jac(b, q, dof):
    """On MJX data built here (qpos by joint name, not by ``dynamics``): ``point_jacobians`` and
    ``mjx.jac`` (one call per point, columns mapped to paper order by ``dof``) at the 24 COMs,
    the 4 sites and ``POINTS`` on ``POINT_BODIES``.  → dict of (36, 3, 75)"""
    m = b.model
    d = mjx.make_data(m)
    d = d.replace(qpos=jnp.zeros(C.NQ, q.dtype).at[dof].set(q))
    d = mjx.com_pos(m, mjx.kinematics(m, d))
    bid, sid = np.asarray(b.body_id), np.asarray(b.site_id)
    points = jnp.concatenate([d.xipos[bid], d.site_xpos[sid], jnp.asarray(POINTS, q.dtype)])
    bodies = np.concatenate([bid, np.asarray(m.site_bodyid)[sid], POINT_BODIES])
    jacp, jacr = dynamics.point_jacobians(m, d, points, bodies)
    ref_p, ref_r = jax.vmap(lambda p, i: mjx.jac(m, d, p, i))(points, jnp.asarray(bodies))  # (n, nv, 3)
    to_paper = lambda j: jnp.swapaxes(j, -1, -2)[..., dof]  # noqa: E731
    return {"jacp": jacp, "jacr": jacr, "mjx_jacp": to_paper(ref_p), "mjx_jacr": to_paper(ref_r)}


@pytest.fixture(scope="module")
def point_jac64(samples, template):
    """float64, every sample (own shape): one jitted, vmapped function."""
    betas, q, _ = samples
    dof = paper_dof_index(template.mj_model)
    bodies = body.load_batch(betas, dtype=jnp.float64)
    fn = jax.jit(jax.vmap(lambda b, x: _point_jacobians_and_mjx_jac(b, x, dof)))
    return {k: np.asarray(v) for k, v in fn(bodies, jnp.asarray(q, jnp.float64)).items()}


def test_point_jacobians_match_mjx_jac(point_jac64):
    """All points at once = ``mjx.jac`` point by point, ≤ 1e-12, linear and angular."""
    for ours, ref in (("jacp", "mjx_jacp"), ("jacr", "mjx_jacr")):
        assert point_jac64[ours].shape == (N_SAMPLES, C.N_JOINTS + 4 + N_POINTS, 3, C.NQ)
        for k in range(N_SAMPLES):
            np.testing.assert_allclose(point_jac64[ours][k], point_jac64[ref][k], rtol=0, atol=ATOL_JAC_MJX,
                                       err_msg=f"{ours}, sample {k}")


def test_point_jacobians_match_mujoco_c(point_jac64, reference):
    """The same Jacobians against MuJoCo C: ``mj_jacBodyCom`` (COMs), ``mj_jacSite`` (sites),
    ``mj_jac`` (arbitrary points on any body, the world included), ≤ 1e-10."""
    com, site, pts = slice(0, C.N_JOINTS), slice(C.N_JOINTS, C.N_JOINTS + 4), slice(C.N_JOINTS + 4, None)
    checks = (("jacp", com, "jac_com"), ("jacr", com, "jacr_com"), ("jacp", site, "jac_site"),
              ("jacp", pts, "jac_points"), ("jacr", pts, "jacr_points"))
    for ours, rows, ref in checks:
        _assert_f64(point_jac64[ours][:, rows], _stack(reference, ref), ref, atol=ATOL_QUANTITIES)
    np.testing.assert_array_equal(point_jac64["jacp"][:, C.N_JOINTS + 4], 0.0)  # the world's point


def test_dof_mask_is_mujoco_c_chain(template, samples):
    """``dof_mask[b]`` = the dofs with a nonzero column in MuJoCo C's ``mj_jacBody`` of body b
    (linear or angular) at a generic state: b's own dofs and its ancestors'."""
    m = template.mj_model
    d = mujoco.MjData(m)
    set_state(m, d, samples[1][2])
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    mask = dynamics.dof_mask(template.model)
    assert mask.shape == (m.nbody, m.nv)
    for b in range(m.nbody):
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacBody(m, d, jp, jr, b)
        moved = np.any(np.abs(np.concatenate([jp, jr])) > 1e-12, axis=0)
        np.testing.assert_array_equal(mask[b], moved, err_msg=f"body {b}")


@pytest.mark.parametrize("sums", ["products", "written"])
def test_tree_sums_match_mujoco_c(template, monkeypatch, sums):
    """``kinematic_tree.subtree_sum`` of the body masses is MuJoCo C's ``body_subtreemass``, and
    ``ancestor_sum`` of the bodies' offsets is their positions ``xpos`` at qpos = 0 (identity
    body_quat and hinges at 0: every rotation is the identity, so a body's position is the sum
    of its own and its ancestors' offsets); ``strict`` leaves the body's own offset out."""
    from dnd_jax import kinematic_tree as kt
    monkeypatch.setattr(kt, "SUMS", sums)
    m = template.mj_model
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    bid = np.asarray(template.body_id)
    np.testing.assert_allclose(kt.subtree_sum(jnp.asarray(m.body_mass[bid])), m.body_subtreemass[bid], rtol=1e-6)
    offsets = jnp.asarray(m.body_pos[bid])
    np.testing.assert_allclose(kt.ancestor_sum(offsets), d.xpos[bid], atol=1e-6)
    parent_pos = np.concatenate([np.zeros((1, 3)), d.xpos[bid][np.asarray(C.PARENTS[1:])]])
    np.testing.assert_allclose(kt.ancestor_sum(offsets, strict=True), parent_pos, atol=1e-6)
    with pytest.raises(ValueError, match="x: expected one row per body"):
        kt.subtree_sum(jnp.zeros((23, 3)))


def test_tree_sums_reject_an_unknown_form(monkeypatch):
    from dnd_jax import kinematic_tree as kt
    monkeypatch.setattr(kt, "SUMS", "rows")
    with pytest.raises(ValueError, match="kinematic_tree.SUMS: expected one of"):
        kt.subtree_sum(jnp.zeros((24, 3)))


def test_dof_mask_rejects_child_before_parent():
    from types import SimpleNamespace
    bad = SimpleNamespace(body_parentid=np.array([0, 2, 0]), dof_bodyid=np.array([1, 2]))
    with pytest.raises(ValueError, match="body_parentid"):
        dynamics.dof_mask(bad)


def test_point_jacobians_bad_input(template):
    m = template.model
    d = mjx.make_data(m)  # the arguments are checked before d is read
    with pytest.raises(ValueError, match=r"points: expected shape \(2, 3\)"):
        dynamics.point_jacobians(m, d, np.zeros((3, 3)), [1, 2])
    with pytest.raises(ValueError, match=r"body_ids: expected ids in \[0, 25\)"):
        dynamics.point_jacobians(m, d, np.zeros((1, 3)), [25])
    with pytest.raises(TypeError, match="body_ids: expected a static 1-D integer array"):
        dynamics.point_jacobians(m, d, np.zeros((1, 3)), [1.0])


def test_mass_matrix_is_dense(template):
    """``full_m`` returns ``crb``'s M as it is only for a dense model: MuJoCo C and MJX agree."""
    assert template.mj_model.opt.jacobian == mujoco.mjtJacobian.mjJAC_DENSE
    assert not mjx.is_sparse(template.model)


# ---------------------------------------------------------------------------------------------
# The supplement's equations (§A) and properties of M


def test_eq1_mass_matrix_from_jacobians(tree64, reference):
    """Eq. 1: M = Σ_i m_i J_vᵀ J_v + J_ωᵀ I_c J_ω with I_c = R I Rᵀ (Eq. 15), R = ximat (MuJoCo's
    principal-axis inertial frame) and I = diag(body_inertia), all from MuJoCo C; MuJoCo adds the
    joints' armature (rotor inertia) to the diagonal, so it is added here too. The Jacobians are
    MJX's; the result must be MuJoCo C's M."""
    for k, ref in enumerate(reference):
        jv, jw = tree64["jac_com"][k], tree64["jacr_com"][k]  # (24, 3, 75)
        m_eq1 = (np.einsum("b,bia,bic->ac", ref["mass"], jv, jv)
                 + np.einsum("bia,bij,bjc->ac", jw, ref["inertia"], jw) + np.diag(ref["armature"]))
        np.testing.assert_allclose(m_eq1, ref["M"], rtol=0, atol=ATOL_F64, err_msg=f"sample {k}")


def test_eq9_relative_angular_jacobian(tree64, samples):
    """Eq. 8–9: R_parentᵀ (J_ω(child) − J_ω(parent)) = [0 … W(β_i, γ_i) … 0], W in joint i's three
    columns; for the root (Eq. 10: its parent's J_ω is 0) J_ω(pelvis) = W(β_0, γ_0) in the world."""
    _, q, _ = samples
    for k in range(N_SAMPLES):
        jw, xmat = tree64["jacr_com"][k], tree64["xmat"][k]
        w = np.asarray(rotations.euler_rate_matrix(jnp.asarray(q[k, C.POSE].reshape(C.N_JOINTS, 3))))
        for i, parent in enumerate(C.PARENTS):
            if parent < 0:
                rel = jw[i]
            else:
                rel = xmat[parent].T @ (jw[i] - jw[parent])
            expect = np.zeros((3, C.NQ))
            expect[:, C.joint_slice(i)] = w[i]
            np.testing.assert_allclose(rel, expect, rtol=0, atol=1e-9,
                                       err_msg=f"sample {k}, joint {C.JOINT_NAMES[i]}")


def test_joint_rotation_is_paper_euler(reference, samples):
    """The relative rotation R_parentᵀ R_child that MuJoCo C composes from the z, y, x hinges is
    the paper's Rz(γ) Ry(β) Rx(α) of that joint's q (the root's: in the world)."""
    _, q, _ = samples
    for k, ref in enumerate(reference):
        euler = jnp.asarray(q[k, C.POSE].reshape(C.N_JOINTS, 3))
        expect = np.asarray(rotations.euler_to_matrix(euler))
        for i, parent in enumerate(C.PARENTS):
            rel = ref["xmat"][i] if parent < 0 else ref["xmat"][parent].T @ ref["xmat"][i]
            np.testing.assert_allclose(rel, expect[i], atol=1e-12, err_msg=f"sample {k}, {C.JOINT_NAMES[i]}")


def test_eq14_root_linear_jacobian(tree64, reference, samples):
    """Eq. 14: the pelvis origin's linear Jacobian is [E, 0 … 0]: it moves 1:1 with the slide dofs
    and not at all with any hinge (the root hinges turn about it). Also q[0:3] is its position."""
    _, q, _ = samples
    expect = np.zeros((3, C.NQ))
    expect[:, TRANS] = np.eye(3)
    for k, ref in enumerate(reference):
        np.testing.assert_allclose(ref["jac_pelvis_origin"], expect, atol=1e-12, err_msg=f"C, sample {k}")
        # The same from MJX's COM Jacobians (Eq. 3 from COM to origin): J_o = J_c − [o − c]× J_ω.
        o, c = tree64["joints"][k, 0], tree64["com"][k, 0]
        j_origin = tree64["jac_com"][k, 0] - np.asarray(rotations.skew(jnp.asarray(o - c))) @ tree64["jacr_com"][k, 0]
        np.testing.assert_allclose(j_origin, expect, atol=1e-12, err_msg=f"MJX, sample {k}")
        np.testing.assert_allclose(tree64["joints"][k, 0], q[k, TRANS], atol=1e-12)
        # The slides translate the whole body: every point's translation columns are E.
        np.testing.assert_allclose(tree64["jac_com"][k][:, :, TRANS], np.broadcast_to(np.eye(3), (24, 3, 3)), atol=1e-12)
        np.testing.assert_allclose(tree64["jac_site"][k][:, :, TRANS], np.broadcast_to(np.eye(3), (4, 3, 3)), atol=1e-12)


def test_mass_matrix_symmetric_positive_definite(tree64, reference):
    """Exactly symmetric (each entry of the lower triangle from the same products as its mirror:
    ``linalg.spd_solve(symmetric=True)`` factorises it unsymmetrised); positive definite away from
    the root's gimbal lock (every sample but ``LOCK_SAMPLE``)."""
    for k in range(N_SAMPLES):
        m = tree64["M"][k]
        np.testing.assert_array_equal(m, m.T, err_msg=f"sample {k}")
        # The translation block is the total mass times E (every body moves 1:1 with the slides).
        np.testing.assert_allclose(m[TRANS, TRANS], reference[k]["mass"].sum() * np.eye(3), atol=1e-9)
        if k == LOCK_SAMPLE:
            continue
        np.linalg.cholesky(m)  # raises LinAlgError unless positive definite
        assert np.linalg.eigvalsh(m).min() > 0, f"sample {k}"


def test_float32_mass_matrix_is_exactly_symmetric(public32):
    """float32 too: symmetry is by construction, not by the rounding being small."""
    for k, m in enumerate(public32["M"]):
        np.testing.assert_array_equal(m, m.T, err_msg=f"sample {k}")


def test_mass_matvec_matches_mujoco_c(samples, reference):
    """``mass_matvec`` (M v from M's two (75, 6) factors, never M) = MuJoCo C's ``mj_fullM`` times
    v, 20 random states and shapes, float64 to 1e-10 of the product's scale."""
    betas, q, qd = samples
    v = np.random.default_rng(5).normal(size=q.shape)
    bodies = body.load_batch(betas, dtype=jnp.float64)
    matvec = jax.jit(jax.vmap(lambda b, q, qd, v: dynamics.mass_matvec(b, dynamics.quantities(b, q, qd), v)))
    got = np.asarray(matvec(bodies, *(jnp.asarray(x) for x in (q, qd, v))))
    for k in range(N_SAMPLES):
        want = reference[k]["M"] @ v[k]
        np.testing.assert_allclose(got[k], want, rtol=0, atol=1e-10 * np.abs(want).max(), err_msg=f"sample {k}")


def _written(fn):
    """``fn`` traced with ``kinematic_tree.SUMS = "written"`` (the opt-in: the step's fixed sums
    written out as additions)."""
    from dnd_jax import kinematic_tree as kt

    def traced(*args):
        before, kt.SUMS = kt.SUMS, "written"
        try:
            return fn(*args)
        finally:
            kt.SUMS = before
    return traced


@pytest.mark.parametrize("field", ("M", "bias", "bias_g", "com_vel", "body_omega"))
def test_written_sums_match_mujoco_c_float64(samples, reference, field, written64):
    """The opt-in's quantities (every sum over the tree, a body's dofs and a 6-vector written
    out) = MuJoCo C, as the default's: M, the bias with gravity off and on, the velocities."""
    _assert_f64(written64[field], _stack(reference, field), field, atol=ATOL_QUANTITIES)


@pytest.fixture(scope="module")
def written64(samples, reference):
    return _run_batch(_written(_quantities), samples, reference, jnp.float64)


def test_written_sums_mass_matvec_and_its_derivatives(samples, reference):
    """The opt-in's ``mass_matvec`` = MuJoCo C's M v, and its derivatives (forward: the tree
    sums' product rule; reverse: its transpose) = those of the default's, to float64 rounding."""
    from dnd_jax import kinematic_tree as kt

    betas, q, qd = samples
    v = np.random.default_rng(5).normal(size=q.shape)
    b0 = body.load(betas[0], dtype=jnp.float64)
    mv = lambda q, v: dynamics.mass_matvec(b0, dynamics.quantities(b0, q, qd[0]), v)  # noqa: E731
    args = (jnp.asarray(q[0]), jnp.asarray(v[0]))
    got = jax.jit(_written(mv))(*args)
    want = reference[0]["M"] @ v[0]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-10 * np.abs(want).max())
    loss = lambda q, v: jnp.sum(jnp.sin(mv(q, v)))  # noqa: E731
    assert kt.SUMS == "products"
    for d in (jax.grad(loss, argnums=(0, 1)), lambda q, v: jax.jvp(mv, (q, v), (jnp.ones_like(q), v))[1]):
        ref = jax.jit(d)(*args)
        new = jax.jit(_written(d))(*args)
        for a, b in zip(jax.tree_util.tree_leaves(new), jax.tree_util.tree_leaves(ref)):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9 * float(jnp.abs(b).max()))


def test_body_velocities_match_mujoco_c(tree64, reference):
    """``quantities``' COM and angular velocities (the dofs' spatial axes summed over the tree, no
    Jacobian) = MuJoCo C's ``mj_objectVelocity`` at each body's COM (its recursive ``cvel``),
    float64 to 1e-10."""
    for field in ("com_vel", "body_omega"):
        _assert_f64(tree64[field], _stack(reference, field), field, atol=ATOL_QUANTITIES)


def test_generalized_force_matches_mujoco_c(samples, reference):
    """``generalized_force`` of random forces at the COMs and torques on the bodies = MuJoCo C's
    ``mj_applyFT`` summed over the bodies, float64 to 1e-10 of its scale: from the spatial axes
    (``quantities``), stacked wrenches (24, 3, c) column by column, and from the Jacobians (its
    fallback, the same state without the axes; the first column alone, (24, 3))."""
    betas, q, qd = samples
    bodies = body.load_batch(betas, dtype=jnp.float64)
    f, n = (jnp.asarray(_stack(reference, k)) for k in ("applied_force", "applied_torque"))

    def both(b, q, qd, f, n):
        Qs = dynamics.quantities(b, q, qd)
        return (dynamics.generalized_force(Qs, f, n),
                dynamics.generalized_force(Qs.replace(crb_s=None), f[..., 0], n[..., 0]))
    tree, via_jac = (np.asarray(x) for x in jax.jit(jax.vmap(both))(bodies, jnp.asarray(q), jnp.asarray(qd), f, n))
    for k in range(N_SAMPLES):
        want = reference[k]["qfrc_applied"]  # (75, c)
        tol = 1e-10 * np.abs(want).max()
        np.testing.assert_allclose(tree[k], want, rtol=0, atol=tol, err_msg=f"spatial axes, sample {k}")
        np.testing.assert_allclose(via_jac[k], want[:, 0], rtol=0, atol=tol, err_msg=f"Jacobians, sample {k}")


def test_generalized_force_bad_input(template):
    Qs = jax.jit(lambda q, qd: dynamics.quantities(template, q, qd))(jnp.zeros(C.NQ), jnp.zeros(C.NQ))
    with pytest.raises(ValueError, match=r"force: expected shape \(24, 3, \.\.\.\), got \(23, 3\)"):
        dynamics.generalized_force(Qs, jnp.zeros((23, 3)))
    with pytest.raises(ValueError, match=r"torque: expected the force's shape \(24, 3\), got \(24, 3, 1\)"):
        dynamics.generalized_force(Qs, jnp.zeros((24, 3)), jnp.zeros((24, 3, 1)))


def test_mass_matrix_at_gimbal_lock(tree64, reference, samples):
    """At β_i = ±π/2 the Euler rates n with W(β_i, γ_i)·n = 0 move nothing (Eq. 9), so the only
    inertia left along n is the armature: (M − diag(armature)) n = 0. Without armature M would be
    singular there (a root seen side-on, body x along the frame's z, is such a pose); the root's
    armature (body.ROOT_ARMATURE) keeps M positive definite, with its smallest eigenvalue at the
    armature's scale."""
    _, q, _ = samples
    m, armature = tree64["M"][LOCK_SAMPLE], reference[LOCK_SAMPLE]["armature"]
    for i in LOCKED_JOINTS:
        e = q[LOCK_SAMPLE, C.joint_slice(i)]
        w = np.asarray(rotations.euler_rate_matrix(jnp.asarray(e)))
        null = np.linalg.svd(w)[2][-1]  # W's null direction (W has rank 2 at the lock)
        np.testing.assert_allclose(w @ null, 0.0, atol=1e-12)
        n = np.zeros(C.NQ)
        n[C.joint_slice(i)] = null
        np.testing.assert_allclose(m @ n - armature * n, 0.0, atol=1e-9, err_msg=C.JOINT_NAMES[i])
    np.testing.assert_allclose(armature[C.ROOT_ROT], body.ROOT_ARMATURE)
    rigid = m - np.diag(armature)  # the rigid bodies alone: singular at the lock
    assert np.linalg.eigvalsh(rigid).min() < 1e-9 * np.abs(m).max()
    assert np.linalg.eigvalsh(m).min() > 0.5 * min(body.ROOT_ARMATURE, body.ARMATURE)


def test_gravity_bias_is_minus_sum_jt_m_g(tree64, reference):
    """Eq. 4 through MuJoCo's convention: bias(g) − bias(0) = −Σ_i J_v,iᵀ m_i g."""
    for k, ref in enumerate(reference):
        h_g = -np.einsum("b,bia,i->a", ref["mass"], tree64["jac_com"][k], ref["gravity"])
        np.testing.assert_allclose(tree64["bias_g"][k] - tree64["bias"][k], h_g, atol=1e-9, err_msg=f"sample {k}")


# ---------------------------------------------------------------------------------------------
# Layout and bad input


def test_paper_qpos_permutation(template):
    m = template.mj_model
    dof = paper_dof_index(m)  # from joint names
    q = np.random.default_rng(3).normal(size=C.NQ)
    qpos = np.asarray(body.paper_to_qpos(jnp.asarray(q)))
    np.testing.assert_array_equal(qpos[dof], q)  # paper coordinate k lands on its named joint
    np.testing.assert_array_equal(np.asarray(body.qpos_to_paper(jnp.asarray(qpos))), q)
    np.testing.assert_array_equal(np.asarray(body.paper_to_qpos(body.qpos_to_paper(jnp.asarray(q)))), q)
    np.testing.assert_array_equal(np.sort(C.QPOS_FROM_PAPER), np.arange(C.NQ))
    batch = np.random.default_rng(4).normal(size=(2, 5, C.NQ))  # leading dims pass through
    np.testing.assert_array_equal(np.asarray(body.paper_to_qpos(jnp.asarray(batch)))[..., dof], batch)


BAD_Q = {"short": np.zeros(74), "batched": np.zeros((2, 75)), "nan": np.full(75, np.nan),
         "inf": np.where(np.arange(75) == 7, np.inf, 0.0)}
STATE_FUNCTIONS = {
    "mass_matrix": lambda b, q: dynamics.mass_matrix(b, q),
    "site_jacobians": lambda b, q: dynamics.site_jacobians(b, q),
    "joint_positions": lambda b, q: dynamics.joint_positions(b, q),
    "site_positions": lambda b, q: dynamics.site_positions(b, q),
    "com_jacobians": lambda b, q: dynamics.com_jacobians(b, q),
    "body_coms": lambda b, q: dynamics.body_coms(b, q),
    "joint_frames": lambda b, q: dynamics.joint_frames(b, q),
    "bias_force": lambda b, q: dynamics.bias_force(b, q, np.zeros(75)),
    "quantities": lambda b, q: dynamics.quantities(b, q, np.zeros(75)),
}


@pytest.mark.parametrize("bad", BAD_Q, ids=list(BAD_Q))
@pytest.mark.parametrize("fn", STATE_FUNCTIONS, ids=list(STATE_FUNCTIONS))
def test_bad_q_raises(template, fn, bad):
    match = r"q: expected shape \(75,\)" if bad in ("short", "batched") else r"q: expected finite"
    with pytest.raises(ValueError, match=match):
        STATE_FUNCTIONS[fn](template, BAD_Q[bad])


@pytest.mark.parametrize("fn", ["bias_force", "quantities"])
def test_bad_qd_raises(template, fn):
    f = getattr(dynamics, fn)
    with pytest.raises(ValueError, match=r"qd: expected shape \(75,\)"):
        f(template, np.zeros(75), np.zeros(76))
    with pytest.raises(ValueError, match="qd: expected finite"):
        f(template, np.zeros(75), np.full(75, np.nan))


@pytest.mark.parametrize("change, match", [
    (lambda mj, b: mj.body_quat.__setitem__(b, [np.cos(0.3), np.sin(0.3), 0.0, 0.0]), "body_quat"),
    (lambda mj, b: mj.jnt_axis.__setitem__(mj.body_jntadr[b], [1.0, 0.0, 0.0]), "expected joints"),
    (lambda mj, b: mj.jnt_pos.__setitem__(mj.body_jntadr[b], [0.0, 0.0, 0.01]), "anchored"),
])
def test_fixed_tree_rejects_a_tree_it_does_not_model(monkeypatch, change, match):
    """``kinematic_tree.structure`` checks the MJCF against what the fixed-tree path assumes
    (identity body frames, hinges z, y, x at the body origin): a model that differs is refused,
    not silently computed wrong."""
    import copy

    from dnd_jax import kinematic_tree

    mj, m, bid, sid = body._template("float64")
    bad = copy.deepcopy(mj)
    change(bad, int(bid[C.JOINT["L_knee"]]))
    monkeypatch.setattr(kinematic_tree, "_template", lambda _name: (bad, m, bid, sid))
    with pytest.raises(RuntimeError, match=match):
        kinematic_tree.structure.__wrapped__()
