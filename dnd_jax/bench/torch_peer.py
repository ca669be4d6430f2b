"""Supplement Alg. 1 in eager PyTorch, the authors' framework: an optional peer (issue 7).

As the authors' code did on the CPU (its ``get_jacobian``), MuJoCo C computes M, C(q, q̇) and the
Jacobians at each step (``peers.CDynamics``); they become torch tensors (``torch.from_numpy``,
no copy) and everything else — gravity (Eq. 4), contact (Eq. 5–6), PD (Eq. 7–8), inertial
force (Eq. 3), the Cholesky solve of Eq. 9 (``torch.linalg.cholesky`` + ``cholesky_solve``),
the camera and trajectory updates (Eq. 10), semi-implicit Euler (Eq. 11–14) — runs op by op in
torch float64, with ``torch.no_grad`` (the forward pass is what is timed). The constrained update
(Eq. 15), when ``cfg.qp``, is a projection callable of ``dnd_jax.bench.peers``: the paper's
cvxpylayers SOCP (``PaperSOCP("cvxpylayers")``, torch-native) or our QP by qpsolvers.

Same equations and records as ``peers.mujoco_c_rollout``; requires ``torch``.
"""

from __future__ import annotations

import numpy as np
import torch

from dnd_jax import constants as C
from dnd_jax.bench import peers
from dnd_jax.body import paper_to_qpos
from dnd_jax.rollout import RolloutConfig, RolloutInputs, RolloutState

TorchDynamics = peers.CDynamics  # the quantities come from MuJoCo C, as in the authors' code
ROOT = torch.as_tensor(peers.ROOT_TRANS_DOF)


def _t(x) -> torch.Tensor:
    a = np.ascontiguousarray(x, dtype=np.float64)
    return torch.from_numpy(a if a.flags.writeable else a.copy())  # torch wants writable memory


def so3_exp_torch(w: torch.Tensor) -> torch.Tensor:
    """Rodrigues, (3,) → (3, 3)."""
    theta = torch.linalg.vector_norm(w)
    K = torch.zeros(3, 3, dtype=w.dtype)
    K[0, 1], K[0, 2], K[1, 0], K[1, 2], K[2, 0], K[2, 1] = -w[2], w[1], w[2], -w[0], -w[1], w[0]
    eye = torch.eye(3, dtype=w.dtype)
    if float(theta) < 1e-8:
        return eye + K + 0.5 * K @ K
    return eye + torch.sin(theta) / theta * K + (1.0 - torch.cos(theta)) / theta**2 * (K @ K)


def inertial_force_torch(jac_com, jacr_com, mass, com, inertia, qd, a_ine, omega, omega_dot, rotation: bool):
    """Eq. 3 (``forces.inertial_force``) in torch.  → (nv,)."""
    nb, _, nv = jac_com.shape
    Jc = jac_com.reshape(nb * 3, nv)
    v = (Jc @ qd).reshape(nb, 3)
    w = omega.expand(nb, 3)
    acc = a_ine + torch.linalg.cross(w, torch.linalg.cross(w, com)) + 2.0 * torch.linalg.cross(w, v)
    if omega_dot is not None:
        acc = acc + torch.linalg.cross(omega_dot.expand(nb, 3), com)
    out = -(mass[:, None] * acc).reshape(-1) @ Jc
    if rotation:
        Jr = jacr_com.reshape(nb * 3, nv)
        wb = (Jr @ qd).reshape(nb, 3)
        Iw = inertia @ omega
        Iwb = (inertia @ wb[:, :, None])[:, :, 0]
        torque = (torch.linalg.cross(w, Iw) + torch.linalg.cross(w, Iwb) + torch.linalg.cross(wb, Iw)
                  - (inertia @ torch.linalg.cross(wb, w)[:, :, None])[:, :, 0])
        if omega_dot is not None:
            torque = torque + inertia @ omega_dot
        out = out - torque.reshape(-1) @ Jr
    return out


@torch.no_grad()
def torch_rollout(mj_model, inputs: RolloutInputs, init: RolloutState,
                  cfg: RolloutConfig = RolloutConfig(), qp_solver=None, *,
                  dynamics: peers.CDynamics | None = None):
    """Alg. 1 in eager torch over one window (module docstring); arguments as
    ``peers.mujoco_c_rollout``. Returns (PeerState, PeerOutputs) as NumPy float64, paper layout."""
    peers._check_peer_cfg(cfg)
    Qs = dynamics if dynamics is not None else peers.CDynamics(mj_model)
    x = peers.window_arrays(inputs, cfg.fps)
    xt = {k: _t(v) for k, v in x._asdict().items()}
    project = peers.make_projection(qp_solver) if cfg.qp else None
    T, dt = x.p.shape[0], cfg.dt
    q = _t(paper_to_qpos(np.asarray(init.q, np.float64)))
    qd = _t(paper_to_qpos(np.asarray(init.qd, np.float64)))
    q_trans, qd_trans, R_cam = _t(init.q_trans), _t(init.qd_trans), _t(init.R_cam)
    mass = _t(Qs.mass)
    m_traj = mass.sum() if cfg.traj_mass == "total" else mass[C.JOINT["pelvis"]]
    rec = {k: [] for k in peers.PeerOutputs._fields}
    nb, nc, nv = len(Qs.bid), len(Qs.sid), C.NQ
    for t in range(T):
        g = xt["g"][t]
        n2 = g @ g
        g = g * (C.GRAVITY / torch.sqrt(n2)) if float(n2) > 0 else torch.zeros(3, dtype=torch.float64)  # Eq. 4
        b = _t(peers.contact_weights_np(x.p[t], cfg.contact_mode))
        f_b = (b[:, None] * xt["lam"][t]).reshape(-1)
        for s in range(cfg.substeps):
            if s == 0:
                for k, v in zip(peers.PeerOutputs._fields, (q, qd, q_trans, qd_trans, R_cam)):
                    rec[k].append(v.numpy())
            Qs.compute(q.numpy(), qd.numpy())  # MuJoCo C, as the authors' get_jacobian
            M, h_c = _t(Qs.M), _t(Qs.h_c)
            jac_com, jacr_com, jac_site = _t(Qs.jac_com), _t(Qs.jacr_com), _t(Qs.jac_site)
            h_grf = f_b @ jac_site.reshape(nc * 3, nv)                                # Eq. 5–6
            h_g = -(mass[:, None] * g).reshape(-1) @ jac_com.reshape(nb * 3, nv)       # Eq. 4
            implicit = cfg.pd == "implicit" and cfg.gain_scaling == "inertia" and cfg.mode == "dynamics"
            if implicit:                                                               # Eq. 8, next state
                e = xt["kp"][t] * (xt["target"][t] - q - dt * qd) - xt["kd"][t] * qd
                s_pd = 1.0 + dt * xt["kd"][t] + dt * dt * xt["kp"][t]
            else:
                e = xt["kp"][t] * (xt["target"][t] - q) - xt["kd"][t] * qd             # Eq. 7–8
            tau = (M @ e if cfg.gain_scaling == "inertia" else e) + xt["alpha"][t] + h_c + xt["root_force"][t]
            if cfg.ifc:
                inertial = inertial_force_torch(jac_com, jacr_com, mass, _t(Qs.com), _t(Qs.inertia), qd,
                                                xt["a_ine"][t], xt["omega_ine"][t],
                                                xt["omega_dot"][t] if cfg.euler_term else None,
                                                cfg.inertial_rotation)                 # Eq. 3
            else:
                inertial = torch.zeros(nv, dtype=torch.float64)
            if cfg.mode == "dynamics":
                rhs = tau + h_grf - h_g - h_c + inertial                               # Eq. 9
                L = torch.linalg.cholesky(M)
                qdd = torch.cholesky_solve(rhs[:, None], L)[:, 0]
                if implicit:
                    qdd = qdd / s_pd
                qd_new = qd + qdd * dt                                                 # Eq. 11
            elif cfg.mode == "acc":
                qd_new = qd + xt["qdd"][t] * dt
            else:
                qd_new = xt["qdd"][t].clone()
            R_next = so3_exp_torch(-xt["omega_ine"][t] * dt) @ R_cam
            if cfg.mode == "dynamics":                                                 # Eq. 10, 12
                f_cam = xt["eta"][t] + h_grf[ROOT] - h_g[ROOT]
                qd_trans_new = qd_trans + (R_next.T @ f_cam) / m_traj * dt
            else:
                qd_trans_new = R_next.T @ qd_new[ROOT]
            if project is not None:                                                    # Eq. 15
                height = ((Qs.site_pos - q.numpy()[peers.ROOT_TRANS_DOF]) @ R_cam.numpy() + q_trans.numpy())[:, 2]
                qd_p, qdt_p = project(Qs.jac_site, height, R_next.numpy(), qd_new.numpy(),
                                      qd_trans_new.numpy(), b.numpy(), dt, Qs.M, cfg.qp_cfg)
                qd_new, qd_trans_new = _t(qd_p), _t(qdt_p)
            q = q + qd_new * dt                                                        # Eq. 13
            q_trans = q_trans + qd_trans_new * dt                                      # Eq. 14
            qd, qd_trans, R_cam = qd_new, qd_trans_new, R_next
    return peers.pack(rec, peers.PeerState(q=q.numpy(), qd=qd.numpy(), q_trans=q_trans.numpy(),
                                           qd_trans=qd_trans.numpy(), R_cam=R_cam.numpy()))


__all__ = ["TorchDynamics", "inertial_force_torch", "so3_exp_torch", "torch_rollout"]
