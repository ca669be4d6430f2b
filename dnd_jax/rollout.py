"""The forward-dynamics rollout: ``jax.lax.scan`` over a window (supplement Alg. 1; Eq. 7–15).

One step (camera frame unless marked; DESIGN.md §4):

1. dynamics quantities at (q_t, q̇_t) (``dynamics.quantities``, the fixed-tree pass over the body's
   MJX model): M, h_c, COM and contact Jacobians;
2. forces: PD torque with the attentive target (Eq. 7–8; by default evaluated at the next state,
   ``forces.stable_pd``, so every gain the controller predicts is stable), gravity (Eq. 4),
   inertial force of the camera (Eq. 3), probabilistic contact torque (Eq. 5–6); h_c, gravity
   and the inertial force as per-body forces and torques mapped to the dofs in one
   ``dynamics.generalized_force`` (no product with the COM Jacobians);
3. inertial forward dynamics ``q̈ = M⁻¹ (τ + ĥ_grf − h_g − h_c + I)`` (Eq. 9; ``linalg.spd_solve``:
   Cholesky, or on a GPU one Pallas kernel, ``dnd_jax.linalg_pallas``; the same pass also
   gives the contact QP's A_q M⁻¹ A_qᵀ and later its update M⁻¹ A_qᵀ y,
   ``linalg.solve_with_gram``, ``contact.shares_mass_solve``);
4. camera orientation ``R_cam ← exp(−[ω_ine dt]) R_cam``;
5. trajectory forward dynamics ``q̈_trans = R_camᵀ (η + ĥ_grf[0:3] − h_g[0:3]) / m`` (Eq. 10,
   world frame; m = total mass by default, the paper's root mass as an option);
6. semi-implicit Euler ``q̇' = q̇ + q̈ dt`` (Eq. 11–12), the constrained update (Eq. 15,
   ``dnd_jax.contact``), then ``q ← q + q̇* dt``, ``q_trans ← q_trans + q̇*_trans dt`` (Eq. 13–14).

Frame t's outputs describe the state at t and the forces applied from t to t+1, so a window of
T frames takes T steps and its final carry is the first state of the next window (``infer``
chains windows this way). The last step uses the last attention row (there is no frame T).

The scan runs ``RolloutConfig.unroll`` frames per compiled loop iteration (auto: 4 on a GPU,
where each iteration of a loop is a trip to the host; 1 elsewhere): the same motion.
Under differentiation, ``RolloutConfig.remat`` = "quantities" (auto) recomputes
step 1 in the backward pass (``jax.checkpoint``) instead of keeping its ≈ 250 intermediates
per step for it: the same motion and gradient, less memory traffic.

Modes (``RolloutConfig.mode``): ``"dynamics"`` (D&D), ``"acc"`` (AccNet: q̈ given) and ``"vel"``
(VelNet: q̇ given) drive the same integrator (supplement §E).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dnd_jax import constants as C
from dnd_jax import contact, dynamics, forces, linalg
from dnd_jax.body import Body
from dnd_jax.precision import physics
from dnd_jax.rotations import matmul3, matvec3, so3_exp

MODES = ("dynamics", "acc", "vel")
REMATS = ("auto", "quantities", "none")
GPU_UNROLL = 4  # RolloutConfig.unroll's auto value on a GPU (H100, 2026-12-14: 4.17 ms/window vs 4.73 at 1; 16: slower, benchmarks/NOTES.md)


@struct.dataclass
class RolloutConfig:
    """Static settings of the rollout (defaults commented)."""

    fps: float = struct.field(pytree_node=False, default=30.0)         # frames per second
    substeps: int = struct.field(pytree_node=False, default=1)         # integration steps per frame
    contact_mode: str = struct.field(pytree_node=False, default="hard")  # gumbel | expectation | hard
    temperature: float = struct.field(pytree_node=False, default=0.5)  # Gumbel-softmax τ
    qp: bool = struct.field(pytree_node=False, default=True)           # the constrained update
    qp_cfg: contact.ContactQPConfig = struct.field(pytree_node=False, default=contact.ContactQPConfig())
    ifc: bool = struct.field(pytree_node=False, default=True)          # inertial force control
    euler_term: bool = struct.field(pytree_node=False, default=True)   # −m ω̇×r, ω̇ by differences
    inertial_rotation: bool = struct.field(pytree_node=False, default=True)  # rigid-body part of I
    traj_mass: str = struct.field(pytree_node=False, default="total")  # total | root (the paper's)
    grad_truncate: int = struct.field(pytree_node=False, default=0)    # stop gradients every K steps
    mode: str = struct.field(pytree_node=False, default="dynamics")    # dynamics | acc | vel
    gain_scaling: str = struct.field(pytree_node=False, default="inertia")  # inertia | torque (Eq. 8 as printed)
    pd: str = struct.field(pytree_node=False, default="implicit")  # implicit (stable PD) | explicit (inertia gains)
    # frames per iteration of the compiled scan (jax.lax.scan's unroll; the motion is the same):
    # 0 = auto, 4 on a GPU (fewer loop trips to the host: benchmarks/NOTES.md), 1 elsewhere
    unroll: int = struct.field(pytree_node=False, default=0)
    # Eq. 9's solve with M (linalg.spd_solve): "auto" = the symmetric-sweep Pallas kernel on a
    # GPU in float32 (linalg.AUTO_KERNEL_ON_GPU, up to linalg.KERNEL_MAX_BATCH systems), else
    # the Cholesky route; or "xla" (Cholesky), "pallas_sweep", "pallas" (Gauss–Jordan),
    # "pallas_blocked" (dnd_jax.linalg_pallas), "interpret", "interpret_blocked", "interpret_sweep"
    solve_kernel: str = struct.field(pytree_node=False, default="auto")
    # under differentiation, what each step recomputes in the backward pass rather than keeps
    # from the forward (jax.checkpoint; the same motion and gradient): "quantities" (step 1 of
    # the module docstring), "none", or "auto" = "quantities" on every backend measured: the
    # training step 13–17 % faster on the 2-core CPU in two same-run A/Bs (2026-12-22), 6 %
    # faster on an H100 in calls interleaved with "none"'s (21.26 → 19.95 ms; the rollout's
    # fwd+bwd 3 % at batch 1, 8 % at 256 windows; 2026-12-23, benchmarks/NOTES.md)
    remat: str = struct.field(pytree_node=False, default="auto")

    @property
    def dt(self) -> float:
        return 1.0 / (self.fps * self.substeps)

    def scan_unroll(self) -> int:
        """``unroll`` resolved for the backend being traced for (0 → 4 on a GPU, else 1)."""
        if self.unroll:
            return self.unroll
        return GPU_UNROLL if jax.default_backend() == "gpu" else 1

    def remat_resolved(self) -> str:
        """``remat`` resolved ("auto" → "quantities": faster on the CPU and the H100 measured)."""
        return "quantities" if self.remat == "auto" else self.remat


@struct.dataclass
class RolloutState:
    """The carry of the scan.  q, qd (75,) camera frame; q_trans, qd_trans (3,) world; R_cam (3,3)."""

    q: jax.Array
    qd: jax.Array
    q_trans: jax.Array
    qd_trans: jax.Array
    R_cam: jax.Array


@struct.dataclass
class RolloutInputs:
    """Per-frame network outputs of one window, time-major (DESIGN.md §1).

    ``g``         (T, 3)      gravity direction, camera frame (normalised to 9.81 here, Eq. 4)
    ``a_ine``     (T, 3)      camera linear acceleration, camera frame, m/s²
    ``omega_ine`` (T, 3)      camera angular velocity, camera frame, rad/s
    ``lam``       (T, 4, 3)   contact forces λ, camera frame, N
    ``p``         (T, 4)      contact probabilities
    ``eta``       (T, 3)      residual force on the trajectory, camera frame, N
    ``kp, kd``    (T, 75)     PD gains (positive)
    ``alpha``     (T, 75)     torque offsets (``alpha[:, 0:6]`` = direct root actuation)
    ``attn``      (T, T)      attention rows (each sums to 1)
    ``q_kin``     (T, 75)     kinematic motion, camera frame (the PD targets' basis)
    ``root_force``(T, 6)      extra generalized force on the root (w/o IFC's residual), else 0
    ``qdd``       (T, 75)     AccNet's q̈ (mode "acc") / VelNet's q̇ (mode "vel"), else 0
    """

    g: jax.Array
    a_ine: jax.Array
    omega_ine: jax.Array
    lam: jax.Array
    p: jax.Array
    eta: jax.Array
    kp: jax.Array
    kd: jax.Array
    alpha: jax.Array
    attn: jax.Array
    q_kin: jax.Array
    root_force: jax.Array
    qdd: jax.Array

    @classmethod
    def zeros(cls, T: int, dtype=jnp.float32) -> "RolloutInputs":
        """All-zero inputs (no forces, gravity straight down the camera's y axis)."""
        z = lambda *s: jnp.zeros((T,) + s, dtype)
        g = z(3).at[:, 1].set(1.0)
        return cls(g=g, a_ine=z(3), omega_ine=z(3), lam=z(C.N_CONTACTS, 3), p=z(C.N_CONTACTS),
                   eta=z(3), kp=z(C.NQ), kd=z(C.NQ), alpha=z(C.NQ), attn=jnp.eye(T, dtype=dtype),
                   q_kin=z(C.NQ), root_force=z(6), qdd=z(C.NQ))


@struct.dataclass
class RolloutOutputs:
    """Per-frame outputs, time-major (T, ...)."""

    q: jax.Array             # (T, 75) camera frame
    qd: jax.Array            # (T, 75)
    q_trans: jax.Array       # (T, 3) world root trajectory
    qd_trans: jax.Array      # (T, 3)
    R_cam: jax.Array         # (T, 3, 3) world→camera
    contact_weight: jax.Array  # (T, 4) b̂ used
    contact_force: jax.Array   # (T, 4, 3) b̂ λ, camera frame
    contact_force_world: jax.Array  # (T, 4, 3) R_camᵀ b̂ λ
    torque: jax.Array        # (T, 75) τ (Eq. 8)
    joints_cam: jax.Array    # (T, 24, 3)
    joints_world: jax.Array  # (T, 24, 3)
    contact_pos_world: jax.Array  # (T, 4, 3) contact sites in the world
    contact_vel_world: jax.Array  # (T, 4, 3) their world velocity after the update, A_j x* (Eq. 15)
    constraint_force_world: jax.Array  # (T, 4, 3) the projection's reaction at each site, N (contact.constraint_force)


def _check_inputs(inputs: RolloutInputs, state: RolloutState):
    T = inputs.p.shape[0]
    expect = {"g": (T, 3), "a_ine": (T, 3), "omega_ine": (T, 3), "lam": (T, C.N_CONTACTS, 3),
              "p": (T, C.N_CONTACTS), "eta": (T, 3), "kp": (T, C.NQ), "kd": (T, C.NQ),
              "alpha": (T, C.NQ), "attn": (T, T), "q_kin": (T, C.NQ), "root_force": (T, 6),
              "qdd": (T, C.NQ)}
    for name, shape in expect.items():
        got = getattr(inputs, name).shape
        if got != shape:
            raise ValueError(f"inputs.{name}: expected shape {shape} (window length T={T} from "
                             f"inputs.p), got {got}")
    for name, shape in {"q": (C.NQ,), "qd": (C.NQ,), "q_trans": (3,), "qd_trans": (3,), "R_cam": (3, 3)}.items():
        got = getattr(state, name).shape
        if got != shape:
            raise ValueError(f"state.{name}: expected shape {shape}, got {got}")
    leaves = {f"inputs.{k}": v for k, v in vars(inputs).items()} | {f"state.{k}": v for k, v in vars(state).items()}
    for name, x in leaves.items():
        if not isinstance(x, jax.core.Tracer):
            if not np.all(np.isfinite(np.asarray(x))):
                raise ValueError(f"{name}: expected finite values, got NaN or inf")


def step(body: Body, cfg: RolloutConfig, state: RolloutState, x: dict, q_kin, key=None):
    """One integration step (module docstring). ``x``: one frame of the inputs (dict of arrays).

    Returns (new_state, per-frame record)."""
    dt = cfg.dt
    q, qd, R_cam = state.q, state.qd, state.R_cam
    quantities = dynamics.quantities
    if cfg.remat_resolved() == "quantities":  # recomputed in the backward pass (module docstring)
        quantities = jax.checkpoint(quantities, prevent_cse=False)
    Qs = quantities(body, q, qd)
    g = forces.normalize_gravity(x["g"])
    b = forces.contact_weights(x["p"], cfg.contact_mode, key, cfg.temperature)
    lam = x["lam"]
    h_grf = forces.contact_torque(Qs.jac_site, b, lam)
    # h_c (the bias, gravity off), h_g (Eq. 4) and I (Eq. 3) are each Σ_b J_bᵀ f_b + J_{r,b}ᵀ n_b
    # of per-body forces and torques: one ``generalized_force`` of the three side by side.
    f_g = -Qs.mass[:, None] * g  # h_g = −Σ_b J_bᵀ m_b g
    zero = jnp.zeros_like(f_g)
    f_ine, n_ine = zero, None
    if cfg.ifc:
        f_ine, n_ine = forces.inertial_wrench(
            Qs.mass, Qs.com, Qs.com_vel, x["a_ine"], x["omega_ine"],
            x["omega_dot"] if cfg.euler_term else None,
            *((Qs.inertia, Qs.body_omega) if cfg.inertial_rotation else ()))
    wrench_f = jnp.stack([Qs.bias_force, f_g, f_ine], -1)                     # (24, 3, 3)
    wrench_n = jnp.stack([Qs.bias_torque, zero, zero if n_ine is None else n_ine], -1)
    h_c, h_g, inertial = jnp.moveaxis(dynamics.generalized_force(Qs, wrench_f, wrench_n), -1, 0)
    q_target = forces.attentive_target(x["attn_row"], q_kin)
    implicit = cfg.pd == "implicit" and cfg.gain_scaling == "inertia" and cfg.mode == "dynamics"
    if implicit:  # Eq. 8 at the next state (forces.stable_pd): PD torque M e now, q̈ / s below
        e, s_pd = forces.stable_pd(x["kp"], x["kd"], q_target, q, qd, dt)
        tau = dynamics.mass_matvec(body, Qs, e) + x["alpha"] + h_c
    else:
        tau = forces.pd_torque(x["kp"], x["kd"], x["alpha"], q_target, q, qd, h_c,
                               Qs.M if cfg.gain_scaling == "inertia" else None)
    tau = tau.at[0:6].add(x["root_force"])
    # Camera orientation from ω_ine (the pseudocode's rot_cam + w_ine·dt, exactly).
    R_next = matmul3(so3_exp(-x["omega_ine"] * dt), R_cam)
    mass_solve = None
    if cfg.mode == "dynamics":
        rhs = tau + h_grf - h_g - h_c + inertial  # Eq. 9
        if cfg.qp and contact.shares_mass_solve(cfg.qp_cfg):
            # One pass with M for Eq. 9 and the QP's A_q M⁻¹ A_qᵀ; its update M⁻¹ A_qᵀ y later.
            A_qT = contact.world_velocity_rows(Qs.jac_site, R_next)[..., :C.NQ].reshape(-1, C.NQ).T
            qdd, gram_q, MinvA = linalg.solve_with_gram(Qs.M, rhs, A_qT, cfg.solve_kernel, tree_sparse=True,
                                                         symmetric=True)  # dynamics' M: exactly symmetric
            mass_solve = (gram_q, lambda y: MinvA @ y)
        else:
            qdd = linalg.spd_solve(Qs.M, rhs, cfg.solve_kernel, tree_sparse=True, symmetric=True)
        if implicit:
            qdd = qdd / s_pd
            tau = tau - dynamics.mass_matvec(body, Qs, (s_pd - 1.0) * qdd)  # the PD torque applied: M (e − (s − 1) q̈)
        qd_new = qd + qdd * dt  # Eq. 11
    elif cfg.mode == "acc":
        qd_new = qd + x["qdd"] * dt
    else:  # "vel"
        qd_new = x["qdd"]
    # Eq. 10: trajectory forward dynamics in the world frame.
    m = jnp.sum(Qs.mass) if cfg.traj_mass == "total" else Qs.mass[C.JOINT["pelvis"]]
    if cfg.mode == "dynamics":
        f_cam = x["eta"] + h_grf[C.ROOT_TRANS] - h_g[C.ROOT_TRANS]
        qd_trans_new = state.qd_trans + matvec3(R_next.T, f_cam) / m * dt  # Eq. 12
    else:  # the baselines: the world root follows the camera-frame root velocity
        qd_trans_new = matvec3(R_next.T, qd_new[C.ROOT_TRANS])
    sites_world = contact.world_points(Qs.site_pos, q[C.ROOT_TRANS], state.q_trans, R_cam)
    if cfg.qp:  # Eq. 15; the projection also returns the points' world velocities A x*
        qd_new, qd_trans_new, vel_world, impulse = contact.project(
            Qs.jac_site, sites_world[:, 2], R_next, qd_new, qd_trans_new, b, dt, Qs.M, cfg.qp_cfg,
            mass_solve=mass_solve)
        f_qp = contact.constraint_force(impulse, jnp.sum(Qs.mass), dt)
    else:
        rows = contact.world_velocity_rows(Qs.jac_site, R_next)  # (nc, 3, nv + 3)
        vel_world = rows @ jnp.concatenate([qd_new, qd_trans_new])
        f_qp = jnp.zeros_like(sites_world)
    new = RolloutState(q=q + qd_new * dt, qd=qd_new, q_trans=state.q_trans + qd_trans_new * dt,
                       qd_trans=qd_trans_new, R_cam=R_next)  # Eq. 13–14
    new = jax.tree_util.tree_map(lambda a, ref: a.astype(ref.dtype), new, state)  # the carry's dtype
    f_b = b[:, None] * lam
    joints_world = contact.world_points(Qs.joints, q[C.ROOT_TRANS], state.q_trans, R_cam)
    rec = dict(q=q, qd=qd, q_trans=state.q_trans, qd_trans=state.qd_trans, R_cam=R_cam,
               contact_weight=b, contact_force=f_b, contact_force_world=matvec3(R_cam.T, f_b),
               torque=tau, joints_cam=Qs.joints, joints_world=joints_world,
               contact_pos_world=sites_world, contact_vel_world=vel_world, constraint_force_world=f_qp)
    return new, rec


@physics
def rollout(body: Body, inputs: RolloutInputs, init: RolloutState, cfg: RolloutConfig = RolloutConfig(),
            key=None):
    """Roll one window of T frames forward (module docstring).

    Returns (final RolloutState — the first state of the next window, RolloutOutputs (T, ...)).
    ``key`` is needed for ``contact_mode="gumbel"`` (one Gumbel draw per substep)."""
    if cfg.gain_scaling not in ("inertia", "torque"):
        raise ValueError(f"cfg.gain_scaling: expected 'inertia' or 'torque', got {cfg.gain_scaling!r}")
    if cfg.pd not in ("implicit", "explicit"):
        raise ValueError(f"cfg.pd: expected 'implicit' or 'explicit', got {cfg.pd!r}")
    if cfg.mode not in MODES:
        raise ValueError(f"cfg.mode: expected one of {MODES}, got {cfg.mode!r}")
    if cfg.contact_mode not in forces.CONTACT_MODES:
        raise ValueError(f"cfg.contact_mode: expected one of {forces.CONTACT_MODES}, got {cfg.contact_mode!r}")
    if not isinstance(cfg.unroll, int) or isinstance(cfg.unroll, bool) or cfg.unroll < 0:
        raise ValueError(f"cfg.unroll: expected an int ≥ 0 (0 = auto), got {cfg.unroll!r}")
    if cfg.remat not in REMATS:
        raise ValueError(f"cfg.remat: expected one of {REMATS}, got {cfg.remat!r}")
    if cfg.solve_kernel not in linalg.SOLVE_KERNELS:
        raise ValueError(f"cfg.solve_kernel: expected one of {linalg.SOLVE_KERNELS}, got {cfg.solve_kernel!r}")
    if cfg.contact_mode == "gumbel" and key is None:
        raise ValueError("key: contact_mode 'gumbel' needs a PRNG key, got None")
    _check_inputs(inputs, init)
    T = inputs.p.shape[0]
    dtype = init.q.dtype
    fps_dt = 1.0 / cfg.fps
    # ω̇ by forward differences of the predicted ω_ine (the Euler term of Eq. 3); 0 at the end.
    omega_dot = jnp.concatenate([jnp.diff(inputs.omega_ine, axis=0) / fps_dt,
                                 jnp.zeros((1, 3), dtype)], axis=0)
    next_row = jnp.minimum(jnp.arange(T) + 1, T - 1)
    xs = dict(g=inputs.g, a_ine=inputs.a_ine, omega_ine=inputs.omega_ine, omega_dot=omega_dot,
              lam=inputs.lam, p=inputs.p, eta=inputs.eta, kp=inputs.kp, kd=inputs.kd,
              alpha=inputs.alpha, attn_row=inputs.attn[next_row], root_force=inputs.root_force,
              qdd=inputs.qdd, t=jnp.arange(T))
    if key is not None:
        keys = jax.random.split(key, T * cfg.substeps)  # typed (n,) or raw (n, 2) keys
        keys = keys.reshape((T, cfg.substeps) + keys.shape[1:])
    else:
        keys = jnp.zeros((T, cfg.substeps, 2), jnp.uint32)
    xs["keys"] = keys

    def frame(state, x):
        if cfg.grad_truncate > 0:
            cut = (x["t"] % cfg.grad_truncate == 0) & (x["t"] > 0)
            state = jax.tree_util.tree_map(lambda a: jnp.where(cut, jax.lax.stop_gradient(a), a), state)

        def sub(st, k):
            return step(body, cfg, st, x, inputs.q_kin, k if key is not None else None)

        if cfg.substeps == 1:
            return sub(state, x["keys"][0])
        # Substeps share the frame's inputs; an inner scan keeps the compiled program one step long.
        state, recs = jax.lax.scan(sub, state, x["keys"])
        return state, jax.tree_util.tree_map(lambda r: r[0], recs)  # record the frame's first substep

    final, recs = jax.lax.scan(frame, init, xs, unroll=min(cfg.scan_unroll(), T))
    return final, RolloutOutputs(**recs)


def initial_state(q0, qd0, q_trans0, R_cam0, qd_trans0=None) -> RolloutState:
    """A ``RolloutState`` from its parts (qd_trans0 defaults to R_cam0ᵀ qd0[0:3])."""
    q0 = jnp.asarray(q0)
    if qd_trans0 is None:
        qd_trans0 = jnp.asarray(R_cam0).T @ jnp.asarray(qd0)[C.ROOT_TRANS]
    return RolloutState(q=q0, qd=jnp.asarray(qd0, q0.dtype), q_trans=jnp.asarray(q_trans0, q0.dtype),
                        qd_trans=jnp.asarray(qd_trans0, q0.dtype), R_cam=jnp.asarray(R_cam0, q0.dtype))
