"""Peers of our rollout: the same window computed the way others would (DESIGN.md §8; issue 7).

``mujoco_c_rollout`` is ``dnd_jax.rollout.rollout`` written as a plain Python loop: per step,
MuJoCo C computes the dynamics quantities (``mj_kinematics``, ``mj_comPos``, ``mj_crb``,
``mj_fullM``, ``mj_comVel``, ``mj_rne``, ``mj_jacBodyCom`` × 24, ``mj_jacSite`` × 4) and NumPy
does the rest by the same equations as ``dnd_jax.forces`` (Eq. 3–10, cited beside the code), the
forward dynamics by a LAPACK Cholesky solve, and the constrained update (Eq. 15) by

- ``QPProjection``: our QP (``dnd_jax.contact.build_qp``, rebuilt here in NumPy by
  ``build_qp_numpy``) solved by a ``qpsolvers`` backend (daqp by default), or
- ``PaperSOCP``: the paper's own problem, main Eq. 15 exactly,

      min ‖q̇* − q̇'‖ + ‖q̇*_trans − q̇'_trans‖
      s.t. ‖R_camᵀ (J_{v,j} q̇* − q̇*[0:3]) + q̇*_trans‖ ≤ ε   for every contact j with b̂_j > ½,

  through cvxpylayers (the authors' choice; diffcp/SCS under it) or a direct cvxpy solve
  (Clarabel) that checks it.

Work inside the loop is in MuJoCo's dof order (the Jacobians come that way); inputs are permuted
once on entry and the records once on exit with ``body.paper_to_qpos`` / ``qpos_to_paper``.
Everything is float64. ``contact_mode`` "hard" and "expectation" are supported (no Gumbel draws:
a peer could not reproduce our random numbers).
"""

from __future__ import annotations

import copy
from typing import NamedTuple

import mujoco
import numpy as np
import scipy.linalg

from dnd_jax import constants as C
from dnd_jax.body import paper_to_qpos, qpos_to_paper
from dnd_jax.contact import ContactQPConfig
from dnd_jax.rollout import RolloutConfig, RolloutInputs, RolloutState

# MuJoCo's dof order keeps the three root slides first (qpos = q[QPOS_FROM_PAPER]), so the
# root-translation columns of a Jacobian are 0:3 in both orders; the QP builder relies on it.
ROOT_TRANS_DOF = C.PAPER_FROM_QPOS[C.ROOT_TRANS]
if not np.array_equal(ROOT_TRANS_DOF, np.arange(3)):
    raise AssertionError(f"root slides are expected first in MuJoCo's dof order, got {ROOT_TRANS_DOF}")
N_TRAJ = 3  # q̇_trans
PEER_CONTACT_MODES = ("hard", "expectation")


class PeerOutputs(NamedTuple):
    """Per-frame records of a peer rollout, paper layout, time-major (as ``RolloutOutputs``)."""

    q: np.ndarray         # (T, 75) camera frame, state at the start of frame t
    qd: np.ndarray        # (T, 75)
    q_trans: np.ndarray   # (T, 3) world root trajectory
    qd_trans: np.ndarray  # (T, 3)
    R_cam: np.ndarray     # (T, 3, 3) world→camera


class PeerState(NamedTuple):
    """The state after the window (the ``RolloutState`` fields as NumPy arrays, paper layout)."""

    q: np.ndarray
    qd: np.ndarray
    q_trans: np.ndarray
    qd_trans: np.ndarray
    R_cam: np.ndarray


# ---------------------------------------------------------------------------------------------
# MuJoCo C dynamics quantities


class CDynamics:
    """Per-step dynamics quantities from MuJoCo C, dof order, into preallocated buffers.

    ==========  =============  ==========================================================
    ``M``       (nv, nv)       mass matrix (``mj_crb`` + ``mj_fullM``, armature included)
    ``h_c``     (nv,)          C(q, q̇), gravity off (``mj_rne``, flg_acc = 0)
    ``com``     (nb, 3)        body COMs (``xipos``), SMPL order
    ``mass``    (nb,)          body masses
    ``jac_com`` (nb, 3, nv)    linear COM Jacobians (``mj_jacBodyCom``)
    ``jacr_com`` (nb, 3, nv)   angular Jacobians
    ``jac_site`` (nc, 3, nv)   contact-site Jacobians (``mj_jacSite``)
    ``site_pos`` (nc, 3)       contact-site positions
    ``inertia`` (nb, 3, 3)     R I Rᵀ about each COM (supplement Eq. 15)
    ==========  =============  ==========================================================
    """

    def __init__(self, mj_model: mujoco.MjModel):
        if not isinstance(mj_model, mujoco.MjModel):
            raise TypeError(f"mj_model: expected a mujoco.MjModel, got {type(mj_model).__name__}")
        if mj_model.nv != C.NQ or mj_model.nq != C.NQ:
            raise ValueError(f"mj_model: expected nq = nv = {C.NQ}, got nq = {mj_model.nq}, nv = {mj_model.nv}")
        m = copy.deepcopy(mj_model)
        m.opt.gravity[:] = 0.0  # h_c is RNE with gravity off; gravity enters as h_g (Eq. 4)
        self.m, self.d = m, mujoco.MjData(m)
        self.bid = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n) for n in C.JOINT_NAMES])
        self.sid = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, n) for n in C.CONTACT_SITES])
        if np.any(self.bid < 0) or np.any(self.sid < 0):
            raise ValueError("mj_model: expected bodies named by SMPL joint and sites "
                             f"{C.CONTACT_SITES}, got body ids {self.bid}, site ids {self.sid}")
        nv, nb, nc = m.nv, len(self.bid), len(self.sid)
        self.mass = m.body_mass[self.bid].copy()
        self._inertia_diag = m.body_inertia[self.bid].copy()
        self.M = np.zeros((nv, nv))
        self.h_c = np.zeros(nv)
        self.jac_com = np.zeros((nb, 3, nv))
        self.jacr_com = np.zeros((nb, 3, nv))
        self.jac_site = np.zeros((nc, 3, nv))
        self.com = np.zeros((nb, 3))
        self.site_pos = np.zeros((nc, 3))
        self.inertia = np.zeros((nb, 3, 3))

    def compute(self, qpos, qvel):
        """Fill every buffer at (qpos, qvel) (nv,) each, MuJoCo order."""
        m, d = self.m, self.d
        d.qpos[:] = qpos
        d.qvel[:] = qvel
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_crb(m, d)
        mujoco.mj_fullM(m, d, self.M)
        mujoco.mj_comVel(m, d)
        mujoco.mj_rne(m, d, 0, self.h_c)
        for k, b in enumerate(self.bid):
            mujoco.mj_jacBodyCom(m, d, self.jac_com[k], self.jacr_com[k], b)
        for k, s in enumerate(self.sid):
            mujoco.mj_jacSite(m, d, self.jac_site[k], None, s)
        self.com = d.xipos[self.bid]
        self.site_pos = d.site_xpos[self.sid]
        R = d.ximat[self.bid].reshape(-1, 3, 3)
        self.inertia = (R * self._inertia_diag[:, None, :]) @ R.transpose(0, 2, 1)  # Eq. 15


# ---------------------------------------------------------------------------------------------
# NumPy twins of the pieces of dnd_jax.forces / dnd_jax.contact


def so3_exp_np(w):
    """Rodrigues: rotation vector (3,) → (3, 3) (``rotations.so3_exp``)."""
    theta = float(np.sqrt(w @ w))
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if theta < 1e-8:  # second order: the first neglected term is O(θ³)
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + (np.sin(theta) / theta) * K + ((1.0 - np.cos(theta)) / theta**2) * (K @ K)


def contact_weights_np(p, mode: str):
    """b̂ from p (supplement §B): "hard" 1(p > ½), "expectation" p.  (nc,) → (nc,)."""
    if mode == "hard":
        return (p > 0.5).astype(np.float64)
    if mode == "expectation":
        return np.asarray(p, np.float64)
    raise ValueError(f"contact_mode: the peers support {PEER_CONTACT_MODES}, got {mode!r}")


def world_velocity_rows_np(jac_site, R_cam):
    """A_j = [R_camᵀ (J_{v,j} − S), I₃] (``contact.world_velocity_rows``).  → (nc, 3, nv + 3)."""
    nc, _, nv = jac_site.shape
    rel = jac_site.copy()
    rel[:, :, ROOT_TRANS_DOF] -= np.eye(3)  # J − S
    rows = np.empty((nc, 3, nv + N_TRAJ))
    rows[:, :, :nv] = R_cam.T @ rel          # R_camᵀ (J − S), (3,3) @ (nc,3,nv)
    rows[:, :, nv:] = np.eye(3)
    return rows


def build_qp_numpy(jac_site, height, R_cam, qd, qd_trans, b, dt, M=None,
                   cfg: ContactQPConfig = ContactQPConfig()):
    """NumPy twin of ``contact.build_qp``: (Q, c, A, l, u) of the constrained update.

    jac_site (nc, 3, nv), height (nc,), R_cam (3, 3), qd (nv,), qd_trans (3,), b (nc,), M (nv, nv)
    → Q (n, n), c (n,), A (3 nc, n), l, u (3 nc,), n = nv + 3 (``contact`` module docstring)."""
    nc, _, nv = jac_site.shape
    n = nv + N_TRAJ
    x0 = np.concatenate([qd, qd_trans])
    if cfg.weight == "identity":
        W = np.eye(n)
    elif cfg.weight == "mass":
        if M is None:
            raise ValueError("M: weight 'mass' needs the mass matrix, got None")
        W = np.zeros((n, n))
        W[:nv, :nv] = M / M[0, 0]  # kinetic-energy metric, root block of M = m_total I
        W[nv:, nv:] = np.eye(N_TRAJ)
        W += cfg.w_identity * np.eye(n)
    else:
        raise ValueError(f"weight: expected 'identity' or 'mass', got {cfg.weight!r}")
    A = world_velocity_rows_np(jac_site, R_cam).reshape(nc * 3, n)
    half = cfg.eps / np.maximum(b, cfg.b_min)  # ε_j = ε / max(b̂_j, b_min)
    lo = -np.repeat(half[:, None], 3, axis=1)
    hi = np.repeat(half[:, None], 3, axis=1)
    if cfg.nonpenetration:  # merged into the vertical row: max(−ε_j, −h_j/dt) ≤ e_zᵀA_j x
        lo[:, 2] = np.maximum(lo[:, 2], -height / dt)
        hi[:, 2] = np.maximum(hi[:, 2], lo[:, 2])
    return W, -W @ x0, A, lo.reshape(-1), hi.reshape(-1)


class QPProjection:
    """Our constrained update (``contact.project``) with a ``qpsolvers`` backend.

    ``l ≤ A x ≤ u`` is passed as ``G x ≤ h`` with ``G = [A; −A]``, ``h = [u; −l]``."""

    def __init__(self, solver: str = "daqp"):
        import qpsolvers

        if solver not in qpsolvers.available_solvers:
            raise ValueError(f"qp_solver: expected one of {qpsolvers.available_solvers}, got {solver!r}")
        self.solver = solver
        self.name = f"qpsolvers-{solver}"
        self._solve = qpsolvers.solve_qp

    def __call__(self, jac_site, height, R_cam, qd, qd_trans, b, dt, M, cfg: ContactQPConfig):
        Q, c, A, l, u = build_qp_numpy(jac_site, height, R_cam, qd, qd_trans, b, dt, M, cfg)
        x = self._solve(Q, c, np.vstack([A, -A]), np.concatenate([u, -l]), solver=self.solver)
        if x is None:
            raise RuntimeError(f"qpsolvers ({self.solver}) found no solution of the contact QP")
        nv = qd.shape[0]
        return x[:nv], x[nv:]


class PaperSOCP:
    """Main Eq. 15 exactly (module docstring), as the paper's ``cvx_layer``.

    ``backend``: "cvxpylayers" (a ``CvxpyLayer`` on torch float64 tensors, its default solver,
    as the authors ran it) or "cvxpy" (``Problem.solve`` with ``solver``, default Clarabel).
    The problem is built once (DPP: the rows ``A_j`` and the target ``x'`` are parameters);
    contacts with b̂_j ≤ ½ get ``A_j = 0``, which drops their constraint (‖0‖ ≤ ε)."""

    def __init__(self, backend: str = "cvxpylayers", nv: int = C.NQ, nc: int = C.N_CONTACTS,
                 eps: float = 0.01, solver: str | None = None, solver_args: dict | None = None):
        import cvxpy as cp

        if backend not in ("cvxpylayers", "cvxpy"):
            raise ValueError(f"backend: expected 'cvxpylayers' or 'cvxpy', got {backend!r}")
        self.backend, self.nv, self.eps = backend, nv, eps
        self.x = cp.Variable(nv + N_TRAJ)
        self.x_target = cp.Parameter(nv + N_TRAJ)
        self.rows = [cp.Parameter((3, nv + N_TRAJ)) for _ in range(nc)]
        objective = cp.norm(self.x[:nv] - self.x_target[:nv]) + cp.norm(self.x[nv:] - self.x_target[nv:])
        self.problem = cp.Problem(cp.Minimize(objective), [cp.norm(a @ self.x) <= eps for a in self.rows])
        self.solver_args = dict(solver_args or {})
        if backend == "cvxpylayers":
            import torch
            from cvxpylayers.torch import CvxpyLayer

            self._torch = torch
            self.layer = CvxpyLayer(self.problem, parameters=[self.x_target, *self.rows],
                                    variables=[self.x], solver=solver)
            self.name = "cvxpylayers"
        else:
            self.solver = solver or cp.CLARABEL
            self.name = f"cvxpy-{self.solver.lower()}"

    def solve(self, x_target, rows):
        """x* of Eq. 15 for the target (nv + 3,) and the masked rows (nc, 3, nv + 3)."""
        if self.backend == "cvxpylayers":
            t = self._torch
            (x,) = self.layer(t.from_numpy(x_target), *[t.from_numpy(a) for a in rows],
                              solver_args=self.solver_args or None)
            return x.detach().numpy()
        self.x_target.value = x_target
        for p, a in zip(self.rows, rows):
            p.value = a
        self.problem.solve(solver=self.solver, **self.solver_args)
        if self.x.value is None:
            raise RuntimeError(f"cvxpy ({self.solver}) found no solution of Eq. 15: {self.problem.status}")
        return np.asarray(self.x.value)

    def __call__(self, jac_site, height, R_cam, qd, qd_trans, b, dt, M, cfg: ContactQPConfig):
        rows = world_velocity_rows_np(jac_site, R_cam) * (b > 0.5)[:, None, None]
        x = self.solve(np.concatenate([qd, qd_trans]), rows)
        return x[:self.nv], x[self.nv:]


def make_projection(qp_solver):
    """``None`` → daqp; a ``qpsolvers`` backend name → ``QPProjection``; a callable as it is."""
    if qp_solver is None:
        return QPProjection("daqp")
    if isinstance(qp_solver, str):
        return QPProjection(qp_solver)
    if callable(qp_solver):
        return qp_solver
    raise TypeError(f"qp_solver: expected None, a qpsolvers backend name or a projection callable, "
                    f"got {type(qp_solver).__name__}")


# ---------------------------------------------------------------------------------------------
# Inputs


class WindowArrays(NamedTuple):
    """One window's inputs as float64 NumPy arrays in MuJoCo's dof order (see ``window_arrays``)."""

    g: np.ndarray           # (T, 3)
    a_ine: np.ndarray       # (T, 3)
    omega_ine: np.ndarray   # (T, 3)
    omega_dot: np.ndarray   # (T, 3) forward differences of ω_ine, 0 in the last frame
    lam: np.ndarray         # (T, nc, 3)
    p: np.ndarray           # (T, nc)
    eta: np.ndarray         # (T, 3)
    kp: np.ndarray          # (T, nv) dof order
    kd: np.ndarray          # (T, nv)
    alpha: np.ndarray       # (T, nv)
    target: np.ndarray      # (T, nv) the attentive PD target of step t, Σ_j w[t+1, j] q_kin[j] (Eq. 7)
    root_force: np.ndarray  # (T, nv) the root's extra generalized force, embedded in nv
    qdd: np.ndarray         # (T, nv)


def window_arrays(inputs: RolloutInputs, fps: float) -> WindowArrays:
    """Convert ``RolloutInputs`` (jax or NumPy leaves) once: float64, dof order, Eq. 7 targets."""
    a = {k: np.asarray(v, np.float64) for k, v in vars(inputs).items()}
    T = a["p"].shape[0]
    if a["attn"].shape != (T, T) or a["q_kin"].shape != (T, C.NQ):
        raise ValueError(f"inputs: expected attn (T, T) and q_kin (T, {C.NQ}) with T = {T}, got "
                         f"{a['attn'].shape} and {a['q_kin'].shape}")
    next_row = np.minimum(np.arange(T) + 1, T - 1)  # the last step reuses the last row
    target = a["attn"][next_row] @ a["q_kin"]  # Eq. 7
    omega_dot = np.concatenate([np.diff(a["omega_ine"], axis=0) * fps, np.zeros((1, 3))])
    root = np.zeros((T, C.NQ))
    root[:, 0:6] = a["root_force"]  # generalized force on q[0:6], paper layout
    dof = paper_to_qpos
    return WindowArrays(g=a["g"], a_ine=a["a_ine"], omega_ine=a["omega_ine"], omega_dot=omega_dot,
                        lam=a["lam"], p=a["p"], eta=a["eta"], kp=dof(a["kp"]), kd=dof(a["kd"]),
                        alpha=dof(a["alpha"]), target=dof(target), root_force=dof(root),
                        qdd=dof(a["qdd"]))


def _check_peer_cfg(cfg: RolloutConfig):
    if cfg.contact_mode not in PEER_CONTACT_MODES:
        raise ValueError(f"cfg.contact_mode: the peers support {PEER_CONTACT_MODES}, got {cfg.contact_mode!r}")
    if cfg.gain_scaling not in ("inertia", "torque"):
        raise ValueError(f"cfg.gain_scaling: expected 'inertia' or 'torque', got {cfg.gain_scaling!r}")
    if cfg.mode not in ("dynamics", "acc", "vel"):
        raise ValueError(f"cfg.mode: expected 'dynamics', 'acc' or 'vel', got {cfg.mode!r}")


# ---------------------------------------------------------------------------------------------
# The rollout


def inertial_force_np(Qs: CDynamics, qd, a_ine, omega, omega_dot, rotation: bool):
    """Eq. 3 with the physically right signs, point-mass and rigid-body parts (``forces.inertial_force``).

    → (nv,) dof order."""
    nb, _, nv = Qs.jac_com.shape
    Jc = Qs.jac_com.reshape(nb * 3, nv)
    r = Qs.com
    v = (Jc @ qd).reshape(nb, 3)
    w = np.broadcast_to(omega, r.shape)
    acc = a_ine + np.cross(w, np.cross(w, r)) + 2.0 * np.cross(w, v)
    if omega_dot is not None:
        acc = acc + np.cross(np.broadcast_to(omega_dot, r.shape), r)  # Euler term
    out = -(Qs.mass[:, None] * acc).reshape(-1) @ Jc
    if rotation:
        Jr = Qs.jacr_com.reshape(nb * 3, nv)
        wb = (Jr @ qd).reshape(nb, 3)
        I = Qs.inertia
        Iw = I @ omega                           # (nb, 3)
        Iwb = (I @ wb[:, :, None])[:, :, 0]
        torque = (np.cross(w, Iw) + np.cross(w, Iwb) + np.cross(wb, Iw)
                  - (I @ np.cross(wb, w)[:, :, None])[:, :, 0])
        if omega_dot is not None:
            torque = torque + I @ omega_dot
        out = out - torque.reshape(-1) @ Jr
    return out


def mujoco_c_rollout(mj_model, inputs: RolloutInputs, init: RolloutState,
                     cfg: RolloutConfig = RolloutConfig(), qp_solver=None, *,
                     dynamics: CDynamics | None = None, arrays: WindowArrays | None = None):
    """``rollout.rollout`` as a Python loop over MuJoCo C with NumPy (module docstring).

    mj_model: the body's ``mujoco.MjModel`` (``Body.mj_model``). inputs, init: as ``rollout``
    (jax or NumPy leaves; paper layout). cfg: ``RolloutConfig`` (contact modes "hard" and
    "expectation"). qp_solver (used when ``cfg.qp``): None (daqp), a ``qpsolvers`` backend
    name, or a projection callable such as ``PaperSOCP()``. ``dynamics`` (a ``CDynamics`` of
    this model) and ``arrays`` (``window_arrays(inputs, cfg.fps)``) may be passed to keep their
    one-off set-up out of a timing loop.

    Returns (PeerState after the window, PeerOutputs (T, ...)), float64, paper layout."""
    _check_peer_cfg(cfg)
    Qs = dynamics if dynamics is not None else CDynamics(mj_model)
    x = arrays if arrays is not None else window_arrays(inputs, cfg.fps)
    project = make_projection(qp_solver) if cfg.qp else None
    T = x.p.shape[0]
    dt = cfg.dt
    q = paper_to_qpos(np.asarray(init.q, np.float64))
    qd = paper_to_qpos(np.asarray(init.qd, np.float64))
    q_trans = np.asarray(init.q_trans, np.float64)
    qd_trans = np.asarray(init.qd_trans, np.float64)
    R_cam = np.asarray(init.R_cam, np.float64)
    nb, nc, nv = len(Qs.bid), len(Qs.sid), C.NQ
    rec = {k: [] for k in PeerOutputs._fields}
    m_traj = Qs.mass.sum() if cfg.traj_mass == "total" else Qs.mass[C.JOINT["pelvis"]]
    for t in range(T):
        g = x.g[t]
        n2 = g @ g
        g = g * (C.GRAVITY / np.sqrt(n2)) if n2 > 0 else np.zeros(3)  # Eq. 4 normalisation
        b = contact_weights_np(x.p[t], cfg.contact_mode)
        f_b = (b[:, None] * x.lam[t]).reshape(-1)
        for s in range(cfg.substeps):
            if s == 0:
                for k, v in zip(PeerOutputs._fields, (q, qd, q_trans, qd_trans, R_cam)):
                    rec[k].append(v)
            Qs.compute(q, qd)
            Jc = Qs.jac_com.reshape(nb * 3, nv)
            Js = Qs.jac_site.reshape(nc * 3, nv)
            h_c = Qs.h_c
            h_grf = f_b @ Js                                      # Eq. 5–6
            h_g = -(Qs.mass[:, None] * g).reshape(-1) @ Jc        # Eq. 4
            implicit = cfg.pd == "implicit" and cfg.gain_scaling == "inertia" and cfg.mode == "dynamics"
            if implicit:                                          # Eq. 8 at the next state
                e = x.kp[t] * (x.target[t] - q - dt * qd) - x.kd[t] * qd
                s_pd = 1.0 + dt * x.kd[t] + dt * dt * x.kp[t]
            else:
                e = x.kp[t] * (x.target[t] - q) - x.kd[t] * qd    # Eq. 8
            tau = (Qs.M @ e if cfg.gain_scaling == "inertia" else e) + x.alpha[t] + h_c
            tau = tau + x.root_force[t]
            if cfg.ifc:
                inertial = inertial_force_np(Qs, qd, x.a_ine[t], x.omega_ine[t],
                                             x.omega_dot[t] if cfg.euler_term else None,
                                             cfg.inertial_rotation)  # Eq. 3
            else:
                inertial = 0.0
            if cfg.mode == "dynamics":
                rhs = tau + h_grf - h_g - h_c + inertial          # Eq. 9
                qdd = scipy.linalg.cho_solve(scipy.linalg.cho_factor(Qs.M, lower=True, check_finite=False),
                                             rhs, check_finite=False)
                if implicit:
                    qdd = qdd / s_pd
                qd_new = qd + qdd * dt                            # Eq. 11
            elif cfg.mode == "acc":
                qd_new = qd + x.qdd[t] * dt
            else:
                qd_new = x.qdd[t].copy()
            R_next = so3_exp_np(-x.omega_ine[t] * dt) @ R_cam
            if cfg.mode == "dynamics":                            # Eq. 10 (world frame)
                f_cam = x.eta[t] + h_grf[ROOT_TRANS_DOF] - h_g[ROOT_TRANS_DOF]
                qd_trans_new = qd_trans + (R_next.T @ f_cam) / m_traj * dt  # Eq. 12
            else:
                qd_trans_new = R_next.T @ qd_new[ROOT_TRANS_DOF]
            if project is not None:                               # Eq. 15
                height = ((Qs.site_pos - q[ROOT_TRANS_DOF]) @ R_cam + q_trans)[:, 2]
                qd_new, qd_trans_new = project(Qs.jac_site, height, R_next, qd_new, qd_trans_new,
                                               b, dt, Qs.M, cfg.qp_cfg)
            q = q + qd_new * dt                                   # Eq. 13
            q_trans = q_trans + qd_trans_new * dt                 # Eq. 14
            qd, qd_trans, R_cam = qd_new, qd_trans_new, R_next
    return pack(rec, PeerState(q=q, qd=qd, q_trans=q_trans, qd_trans=qd_trans, R_cam=R_cam))


def pack(rec: dict, final: PeerState) -> tuple[PeerState, PeerOutputs]:
    """A peer loop's per-frame records (lists, q and q̇ in qpos order) and final state (numpy, qpos
    order) → (final state, outputs), both in the paper's q order as ours."""
    out = {k: np.stack(v) for k, v in rec.items()}
    for k in ("q", "qd"):
        out[k] = qpos_to_paper(out[k])
    return final._replace(q=qpos_to_paper(final.q), qd=qpos_to_paper(final.qd)), PeerOutputs(**out)


__all__ = ["CDynamics", "PaperSOCP", "PeerOutputs", "PeerState", "QPProjection", "WindowArrays",
           "build_qp_numpy", "inertial_force_np", "make_projection", "mujoco_c_rollout",
           "so3_exp_np", "window_arrays", "world_velocity_rows_np"]
