"""The assembled D&D model as pure functions (DESIGN.md §1; supplement Alg. 1).

    crops ──► backbone ──► q_kin, betas ──► DyNet, PD controller ──► RolloutInputs ──► rollout

``params`` is a dict ``{"backbone", "dynamics", "controller"}`` of Flax parameter pytrees
(``controller`` is ``None`` for AccNet/VelNet). ``ModelConfig`` (frozen, hashable) selects the
widths, the variant and every ablation switch:

============================  =================================================================
paper name                    ``ModelConfig``
============================  =================================================================
D&D                           ``net.variant="dnd"``
AccNet / VelNet (supp. §E)    ``net.variant="accnet" / "velnet"`` (rollout mode "acc" / "vel")
w/o IFC (Tab. 3)              ``net.ifc=False``: a 6-D root residual instead of a_ine, ω_ine
w/o PCT (Tab. 3)              ``train_contact_mode="hard"``
w/o attentive PD (Tab. 3)     ``net.attentive_pd=False`` (meta-PD from the current state)
QP on/off, non-penetration    ``rollout.qp``, ``rollout.qp_cfg.nonpenetration``
============================  =================================================================

The PD controller's gains come out in torque units (``I_ref ω0²``, ``nets.pd_controller``);
the rollout scales gains by the mass matrix (``RolloutConfig.gain_scaling="inertia"``, stable
for every dof at 30 fps), so ``pd_gains`` divides by the same reference inertia: kp, kd enter
the rollout in 1/s² and 1/s, α stays a torque.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dnd_jax import body as body_lib
from dnd_jax import constants as C
from dnd_jax import contact, dynamics, forces, rollout
from dnd_jax import rotations as rot
from dnd_jax.nets import baselines, pd_controller
from dnd_jax.nets.backbone import backbone_to_motion
from dnd_jax.nets.config import BackboneConfig, NetConfig


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Everything static about one model (hashable: a jit static argument)."""

    net: NetConfig = NetConfig.small(pd_omega0=16.0)
    rollout: rollout.RolloutConfig = rollout.RolloutConfig()
    window: int = 16                     # frames per window (supplement §H)
    train_contact_mode: str = "gumbel"   # contact sampling in training ("hard" = w/o PCT)

    @classmethod
    def small(cls, **changes) -> "ModelConfig":
        """Tiny networks for tests and the CPU."""
        return cls(net=NetConfig.small(pd_omega0=16.0), **changes)

    @classmethod
    def paper(cls, **changes) -> "ModelConfig":
        """The supplement's widths (256-channel convs, GRU 1024, 256×256 crops)."""
        return cls(net=NetConfig.paper(pd_omega0=16.0), **changes)

    def replace(self, **changes) -> "ModelConfig":
        return dataclasses.replace(self, **changes)

    @property
    def crop_size(self) -> int:
        return self.net.backbone.image_size

    @property
    def networks(self) -> baselines.Networks:
        return baselines.make_networks(self.net)

    def to_dict(self) -> dict:
        """JSON-serialisable form (``from_dict`` inverts it)."""
        return {"net": dataclasses.asdict(self.net),
                "rollout": {f.name: (dataclasses.asdict(getattr(self.rollout, f.name))
                                     if f.name == "qp_cfg" else getattr(self.rollout, f.name))
                            for f in dataclasses.fields(self.rollout)},
                "window": self.window, "train_contact_mode": self.train_contact_mode}

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        net = dict(d["net"])
        net["backbone"] = BackboneConfig(**{k: tuple(v) if isinstance(v, list) else v
                                            for k, v in net["backbone"].items()})
        net = NetConfig(**net)
        ro = dict(d["rollout"])
        ro["qp_cfg"] = contact.ContactQPConfig(**ro["qp_cfg"])
        # Checkpoints written before RolloutConfig.pd existed were trained with Eq. 8 at the
        # current state: keep them on the rule they were trained with.
        ro.setdefault("pd", "explicit")
        return cls(net=net, rollout=rollout.RolloutConfig(**ro), window=int(d["window"]),
                   train_contact_mode=d["train_contact_mode"])


@struct.dataclass
class WindowOutputs:
    """Everything one window produces (time-major, T frames)."""

    rollout: rollout.RolloutOutputs
    q_kin: jax.Array      # (T, 75)
    joints_kin: jax.Array  # (T, 24, 3) backbone joints (camera frame); FK of q_kin in motion-only mode
    betas: jax.Array      # (10,)
    p: jax.Array          # (T, 4) contact probabilities
    g: jax.Array          # (T, 3) predicted gravity, camera frame
    eta: jax.Array        # (T, 3)
    uvd: jax.Array        # (T, 24, 3) backbone 2.5D joints (zeros in motion-only mode)
    cam: jax.Array        # (T, 3) backbone camera (zeros in motion-only mode)


def init_params(key, cfg: ModelConfig, dtype=jnp.float32) -> dict:
    """Fresh parameters of every network of ``cfg``."""
    nets = cfg.networks
    k1, k2, k3 = jax.random.split(key, 3)
    S, T = cfg.crop_size, cfg.window
    crops = jnp.zeros((1, S, S, 3), jnp.uint8)
    q = jnp.zeros((T, C.NQ), dtype)
    m = jnp.asarray(body_lib.TEMPLATE_MASS, dtype)
    params = {"backbone": nets.backbone.init(k1, crops), "dynamics": nets.dynamics.init(k2, q, m),
              "controller": nets.controller.init(k3, q, m) if nets.controller is not None else None}
    return params


def kinematics(params, cfg: ModelConfig, crops, boxes, K):
    """Backbone on a window of crops → (q_kin (T, 75), betas (10,), joints (T, 24, 3), uvd, cam).

    crops (T, S, S, 3) uint8; boxes (T, 3) = (c_x, c_y, b) pixels; K (3, 3). The window's shape
    is the mean of the per-frame betas (one body per window)."""
    out = cfg.networks.backbone.apply(params["backbone"], crops)
    dt = out.uvd.dtype
    km = jax.vmap(lambda o, b: backbone_to_motion(o, b, jnp.asarray(K, dt), cfg.net.backbone.depth_half_range_m))(
        out, jnp.asarray(boxes, dt))
    return km.q, jnp.mean(out.betas, axis=0), km.joints_cam, out.uvd, out.cam


def pd_gains(pd: pd_controller.PDOutputs, total_mass):
    """Torque-unit gains → the rollout's inertia-scaled gains (module docstring)."""
    inertia = jnp.asarray(pd_controller.reference_inertia(), pd.kp.dtype) * (total_mass / body_lib.TEMPLATE_MASS)
    return pd.kp / inertia, pd.kd / inertia


def rollout_inputs(params, cfg: ModelConfig, q_kin, total_mass):
    """DyNet + PD controller (or AccNet/VelNet) on one window → (RolloutInputs, p, g, eta)."""
    nets = cfg.networks
    T = q_kin.shape[0]
    dt = q_kin.dtype
    base = rollout.RolloutInputs.zeros(T, dt).replace(q_kin=q_kin)
    dyn = nets.dynamics.apply(params["dynamics"], q_kin, total_mass)
    cast = lambda x: jnp.asarray(x, dt)  # noqa: E731 — networks may run in float32
    if cfg.net.variant == "dnd":
        pd = nets.controller.apply(params["controller"], q_kin, total_mass)
        kp, kd = pd_gains(pd, total_mass)
        inputs = base.replace(g=cast(dyn.g), a_ine=cast(dyn.a_ine), omega_ine=cast(dyn.omega_ine),
                              lam=cast(dyn.lam), p=cast(dyn.p), eta=cast(dyn.eta), kp=cast(kp),
                              kd=cast(kd), alpha=cast(pd.alpha), attn=cast(pd.attn),
                              root_force=cast(dyn.root_residual))
        return inputs, inputs.p, inputs.g, inputs.eta
    # AccNet / VelNet: q̈ or q̇ drive the integrator; no physical quantities (supplement §E).
    drive = dyn.qdd if cfg.net.variant == "accnet" else dyn.qd
    inputs = base.replace(qdd=cast(drive))
    zeros = jnp.zeros((T, C.N_CONTACTS), dt)
    return inputs, zeros, inputs.g, inputs.eta


def rollout_config(cfg: ModelConfig, train: bool) -> rollout.RolloutConfig:
    """The rollout settings for training or inference (contact sampling, variant mode)."""
    mode = {"dnd": "dynamics", "accnet": "acc", "velnet": "vel"}[cfg.net.variant]
    contact_mode = cfg.train_contact_mode if train else "hard"
    return cfg.rollout.replace(mode=mode, contact_mode=contact_mode, ifc=cfg.rollout.ifc and cfg.net.ifc)


def gravity_aligned_camera(g_cam):
    """World→camera rotation whose world z is opposite to gravity and whose world x is the
    camera's x made horizontal.  g_cam (3,) camera frame → R_cam (3, 3)."""
    z = -g_cam / jnp.linalg.norm(g_cam)
    ex = jnp.asarray([1.0, 0.0, 0.0], g_cam.dtype)
    x = ex - jnp.dot(ex, z) * z
    x = x / jnp.linalg.norm(x)
    y = rot.cross3(z, x)
    return jnp.stack([x, y, z], axis=1)  # columns: the world axes in camera coordinates


def estimate_initial_state(body, q_kin, g_cam0, fps: float) -> rollout.RolloutState:
    """The first window's state when nothing else is known (inference).

    q₀ = q_kin[0], q̇₀ by a forward difference; the world frame is gravity-aligned from the
    predicted g (``gravity_aligned_camera``), with the camera above the origin at the height
    that puts the lowest contact site of the window's kinematic motion on the ground z = 0."""
    R0 = gravity_aligned_camera(g_cam0)
    sites = jax.vmap(lambda q: dynamics.site_positions(body, q))(q_kin)  # (T, 4, 3) camera frame
    height = jnp.einsum("ij,tki->tkj", R0, sites)[..., 2]  # world z with the camera at the origin
    cam_height = -jnp.min(height)
    q0 = q_kin[0]
    qd0 = (q_kin[1] - q_kin[0]) * fps if q_kin.shape[0] > 1 else jnp.zeros_like(q0)
    trans0 = R0.T @ q0[C.ROOT_TRANS] + jnp.asarray([0.0, 0.0, 1.0], q0.dtype) * cam_height
    return rollout.initial_state(q0, qd0, trans0, R0)


def _motion_inputs(params, cfg: ModelConfig, q_kin, betas):
    """One window's body and the networks' rollout inputs.  → (Body, RolloutInputs, p, g, eta)"""
    body = body_lib.from_betas(betas, dtype=q_kin.dtype)
    inputs, p, g, eta = rollout_inputs(params, cfg, q_kin, body.total_mass)
    return body, inputs, p, g, eta


def _start_state(body, cfg: ModelConfig, q_kin, g, state, first):
    """``state``, or (where the traced ``first`` is True) ``estimate_initial_state``."""
    if first is None:
        return state
    est = estimate_initial_state(body, q_kin, forces.normalize_gravity(g[0]), cfg.rollout.fps)
    return jax.tree_util.tree_map(lambda a, b: jnp.where(first, a, b), est, state)


def _motion_outputs(body, out, q_kin, betas, p, g, eta) -> WindowOutputs:
    """A motion-only window's outputs (``joints_kin`` by FK of q_kin, no backbone fields)."""
    T = q_kin.shape[0]
    joints_kin = jax.vmap(lambda q: dynamics.joint_positions(body, q))(q_kin)
    zeros = jnp.zeros((T, C.N_JOINTS, 3), q_kin.dtype)
    return WindowOutputs(rollout=out, q_kin=q_kin, joints_kin=joints_kin, betas=betas, p=p,
                         g=g, eta=eta, uvd=zeros, cam=jnp.zeros((T, 3), q_kin.dtype))


def forward_motion(params, cfg: ModelConfig, q_kin, betas, state, key=None, *, train: bool = False,
                   first=None):
    """Motion-only mode: q_kin (T, 75) camera frame and betas (10,) from any estimator → the window.

    ``state`` is the carried ``RolloutState``; ``first`` (a traced bool) replaces it by
    ``estimate_initial_state`` (the first window of a clip). Returns (final state, WindowOutputs)."""
    body, inputs, p, g, eta = _motion_inputs(params, cfg, q_kin, betas)
    state = _start_state(body, cfg, q_kin, g, state, first)
    rc = rollout_config(cfg, train)
    final, out = rollout.rollout(body, inputs, state, rc, key=key if rc.contact_mode == "gumbel" else None)
    return final, _motion_outputs(body, out, q_kin, betas, p, g, eta)


def forward_motion_clip(params, cfg: ModelConfig, q_kin, betas, state, *, first=None):
    """``forward_motion`` (inference) on n consecutive windows in one call.

    q_kin (n, T, 75), betas (n, 10). The networks need no physical state, so they run on all n
    windows at once (``vmap``); only the rollouts are chained, by a ``lax.scan`` over the windows
    (each starts from the last one's final state; ``first`` applies to window 0). The same motion
    as n calls of ``forward_motion``, in one dispatch. Returns (final state, WindowOutputs with a
    leading window axis: (n, T, ...), betas (n, 10))."""
    body, inputs, p, g, eta = jax.vmap(lambda q, b: _motion_inputs(params, cfg, q, b))(q_kin, betas)
    body0 = jax.tree_util.tree_map(lambda a: a[0], body)
    state = _start_state(body0, cfg, q_kin[0], g[0], state, first)
    rc = rollout_config(cfg, False)
    final, out = jax.lax.scan(lambda st, xs: rollout.rollout(xs[0], xs[1], st, rc), state, (body, inputs))
    return final, jax.vmap(_motion_outputs)(body, out, q_kin, betas, p, g, eta)


def forward_window(params, cfg: ModelConfig, crops, boxes, K, state, key=None, *, train: bool = False,
                   first=None, dtype=jnp.float32):
    """The whole per-window video-to-motion step: crops → backbone → nets → rollout.

    crops (T, S, S, 3) uint8, boxes (T, 3), K (3, 3). Returns (final state, WindowOutputs)."""
    q_kin, betas, joints, uvd, cam = kinematics(params, cfg, crops, boxes, K)
    q_kin = jnp.asarray(q_kin, dtype)
    betas = jnp.asarray(betas, dtype)
    final, out = forward_motion(params, cfg, q_kin, betas, state, key, train=train, first=first)
    return final, out.replace(joints_kin=jnp.asarray(joints, dtype), uvd=uvd, cam=cam)


# How ``forward_clip`` runs the backbone over a chunk's windows, per backend: "vmap" (all n·T
# crops as one batch: a GPU's parallelism) or "map" (window after window, ``lax.map``: on the
# 2-core CPU a batch of 128 crops costs 10.4 ms per 16 frames against 6.0 ms in batches of 16,
# benchmarks/NOTES.md).
BACKBONE_OVER_WINDOWS = {"gpu": "vmap", "cpu": "map"}


def forward_clip(params, cfg: ModelConfig, crops, boxes, K, state, *, first=None, dtype=jnp.float32):
    """``forward_window`` (inference) on n consecutive windows in one call: the backbone on the
    chunk's windows (``BACKBONE_OVER_WINDOWS``), the dynamics networks on all n windows at once,
    the rollouts chained (``forward_motion_clip``).

    crops (n, T, S, S, 3) uint8, boxes (n, T, 3), K (3, 3). Returns (final state, WindowOutputs
    with a leading window axis)."""
    kin = lambda cb: kinematics(params, cfg, cb[0], cb[1], K)  # noqa: E731
    if BACKBONE_OVER_WINDOWS.get(jax.default_backend(), "vmap") == "map":
        q_kin, betas, joints, uvd, cam = jax.lax.map(kin, (crops, boxes))
    else:
        q_kin, betas, joints, uvd, cam = jax.vmap(kin)((crops, boxes))
    final, out = forward_motion_clip(params, cfg, jnp.asarray(q_kin, dtype), jnp.asarray(betas, dtype), state,
                                     first=first)
    return final, out.replace(joints_kin=jnp.asarray(joints, dtype), uvd=uvd, cam=cam)


def blank_state(dtype=jnp.float32) -> rollout.RolloutState:
    """A placeholder carry for the first window (replaced when ``first`` is True); host (NumPy)
    arrays, so making one launches nothing on a GPU (they travel with the jitted call)."""
    z = lambda n: np.zeros(n, dtype)  # noqa: E731
    return rollout.RolloutState(q=z(C.NQ), qd=z(C.NQ), q_trans=z(3), qd_trans=z(3), R_cam=np.eye(3, dtype=dtype))


def count_params(params) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(params)))
