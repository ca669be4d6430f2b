"""DyNet (supplement §C.2): the kinematic motion → per-frame physical quantities of Eq. 3–10.

Architecture: per-frame motion features (``encode_motion``) → ``conv_depth`` 1D convolutions
(kernel 3, ``conv_channels``; LayerNorm, ReLU, residual after the first) → a bidirectional GRU
(``gru_hidden`` per direction, outputs concatenated) → linear heads. The convolution + GRU
trunk (``MotionTrunk``) is shared with AccNet and VelNet (``baselines``).

Inputs: one window ``q_kin`` (T, 75), camera frame, paper layout, and the body's total mass
(scalar, kg). Leading batch dims are carried through — (B, T, 75) with mass (B,) works too —
but the rollout consumes one window, so the documented contract is one window, callers
``vmap``. Outputs ``DynOutputs`` are time-major (T, ...):

=================  ==========  ===============================================================
field              shape       meaning (camera frame; scalings in ``nets.config``)
=================  ==========  ===============================================================
``g``              (T, 3)      gravity, m/s², already of magnitude 9.81 (Eq. 4)
``a_ine``          (T, 3)      the camera's linear acceleration term of the inertial force, m/s²
``omega_ine``      (T, 3)      the camera's angular velocity, rad/s (Eq. 3)
``lam``            (T, 4, 3)   contact forces at L_toe, R_toe, L_heel, R_heel, N (Eq. 5)
``p``              (T, 4)      contact probabilities, in (0, 1) (Eq. 6)
``eta``            (T, 3)      residual force on the root trajectory, N (Eq. 10)
``root_residual``  (T, 6)      "w/o IFC" only: generalised force on the root's 6 dofs
                               (3 translation, N; 3 Euler, N·m); zeros when ``ifc`` is on
=================  ==========  ===============================================================

With ``ifc=False`` ("w/o IFC", main Tab. 3) the a_ine and ω_ine heads do not exist (their
fields are zeros) and the ``root_residual`` head replaces them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import linen as nn
from flax import struct

from dnd_jax import constants as C
from dnd_jax import ik
from dnd_jax import rotations as rot
from dnd_jax.nets import gru
from dnd_jax.nets.config import NetConfig

ROT6D = slice(0, 2)  # the first two columns of a rotation matrix (Zhou et al., CVPR 2019)
UP_PRIOR = (0.0, 1.0, 0.0)  # gravity of an upright OpenCV camera (y down) as the prior of g


@struct.dataclass
class DynOutputs:
    """DyNet's per-frame physical quantities (module table), time-major."""

    g: jax.Array              # (..., T, 3)
    a_ine: jax.Array          # (..., T, 3)
    omega_ine: jax.Array      # (..., T, 3)
    lam: jax.Array            # (..., T, 4, 3)
    p: jax.Array              # (..., T, 4)
    eta: jax.Array            # (..., T, 3)
    root_residual: jax.Array  # (..., T, 6)


def head_init(scale: float):
    """Kernel init whose outputs have std ≈ ``scale`` for unit-variance inputs."""
    return nn.initializers.variance_scaling(scale * scale, "fan_in", "truncated_normal")


def check_window(q_kin, total_mass, dtype=None):
    """Shape checks shared by every temporal network → (q_kin, total_mass) as ``dtype`` arrays."""
    q_kin = jnp.asarray(q_kin)
    if q_kin.ndim < 2 or q_kin.shape[-1] != C.NQ:
        raise ValueError(f"q_kin: expected shape (T, {C.NQ}) (or (B, T, {C.NQ})), got {q_kin.shape}")
    if not jnp.issubdtype(q_kin.dtype, jnp.floating):
        raise TypeError(f"q_kin: expected a float array, got dtype {q_kin.dtype}")
    dtype = q_kin.dtype if dtype is None else jnp.dtype(dtype)
    q_kin = q_kin.astype(dtype)
    total_mass = jnp.asarray(total_mass, dtype)
    if total_mass.shape != q_kin.shape[:-2]:
        raise ValueError(f"total_mass: expected shape {q_kin.shape[:-2]} (one per window), "
                         f"got {total_mass.shape}")
    return q_kin, total_mass


def encode_motion(q_kin, config: NetConfig):
    """Per-frame features of a window.  (..., T, 75) → (..., T, F).

    Each rotation (root + 23 joints) as the 6D representation (its matrix's first two columns,
    continuous, unlike Euler angles): 144; root translation / ``trans_scale_m``: 3. With
    ``use_velocity``: root velocity (backward difference × fps / ``lin_vel_scale``): 3, and each
    joint's local angular velocity, the axis-angle of ``R_{t−1}ᵀ R_t`` × fps / ``ang_vel_scale``:
    72; frame 0 repeats frame 1's difference (zeros if T = 1). F = 222, or 147 without
    velocity."""
    T = q_kin.shape[-2]
    R = ik.q_to_rotations(q_kin)  # (..., T, 24, 3, 3)
    six_d = R[..., ROT6D].reshape(q_kin.shape[:-1] + (C.N_JOINTS * 6,))
    trans = q_kin[..., C.ROOT_TRANS]
    feats = [six_d, trans / config.trans_scale_m]
    if config.use_velocity:
        if T > 1:
            lin = jnp.diff(trans, axis=-2) * config.fps  # (..., T−1, 3)
            rel = jnp.swapaxes(R[..., :-1, :, :, :], -1, -2) @ R[..., 1:, :, :, :]
            ang = rot.matrix_to_axis_angle(rel) * config.fps  # (..., T−1, 24, 3)
            ang = ang.reshape(ang.shape[:-2] + (C.N_JOINTS * 3,))
            lin = jnp.concatenate([lin[..., :1, :], lin], axis=-2)
            ang = jnp.concatenate([ang[..., :1, :], ang], axis=-2)
        else:
            lin = jnp.zeros_like(trans)
            ang = jnp.zeros(trans.shape[:-1] + (C.N_JOINTS * 3,), trans.dtype)
        feats += [lin / config.lin_vel_scale, ang / config.ang_vel_scale]
    return jnp.concatenate(feats, axis=-1)


class TemporalConv(nn.Module):
    """``depth`` 1D convolutions over time (..., T, F) → (..., T, channels).

    Each layer: edge padding (repeating the border frames: zero padding would look like a jump
    to the rest pose at the window's ends), a 'VALID' convolution, LayerNorm, ReLU; layers
    after the first add their input (residual)."""

    channels: int
    kernel: int
    depth: int

    @nn.compact
    def __call__(self, x):
        left = (self.kernel - 1) // 2
        right = self.kernel - 1 - left
        for layer in range(self.depth):
            pad = [(0, 0)] * (x.ndim - 2) + [(left, right), (0, 0)]
            y = nn.Conv(self.channels, (self.kernel,), padding="VALID")(jnp.pad(x, pad, mode="edge"))
            y = nn.relu(nn.LayerNorm()(y))
            x = y if layer == 0 else x + y
        return x


# The GRU's time loop unrolled this many frames per compiled iteration, by backend (the same
# outputs): on a GPU every iteration of a loop is driven from the host and its few small
# kernels are launches, so a 16-frame window runs as one straight sequence (not yet timed on a
# GPU: benchmarks/NOTES.md); on the CPU unrolling gained nothing (0.26 vs 0.27–0.39 ms for
# DyNet + PD, 2-core CPU) and cost 1.2 s of compile.
RNN_UNROLL = {"gpu": 16, "cpu": 1}


def rnn_unroll(T: int) -> int:
    """Frames per iteration of the GRU's scan over a window of T frames on this backend."""
    return max(1, min(RNN_UNROLL.get(jax.default_backend(), 1), T))


class MotionTrunk(nn.Module):
    """DyNet's trunk: features → 1D convs → bidirectional GRU.  (..., T, 75) → (..., T, 2H)."""

    config: NetConfig

    @nn.compact
    def __call__(self, q_kin):
        cfg = self.config
        dt = jnp.dtype(cfg.dtype)
        x = encode_motion(q_kin.astype(dt), cfg)
        x = TemporalConv(cfg.conv_channels, cfg.conv_kernel, cfg.conv_depth)(x)
        return gru.bidirectional(x, cfg.gru_hidden, dt, rnn_unroll(x.shape[-2]))


def _unit(v):
    return v / jnp.sqrt(jnp.maximum(jnp.sum(v * v, -1, keepdims=True), 1e-12))


class DyNet(nn.Module):
    """q_kin (..., T, 75), total_mass (...) kg → ``DynOutputs`` (module docstring)."""

    config: NetConfig

    @nn.compact
    def __call__(self, q_kin, total_mass) -> DynOutputs:
        cfg = self.config
        q_kin, total_mass = check_window(q_kin, total_mass, cfg.dtype)
        h = MotionTrunk(cfg, name="trunk")(q_kin)  # (..., T, 2H)
        lead = h.shape[:-1]  # (..., T)
        init = head_init(cfg.head_init_scale)
        weight = (total_mass * C.GRAVITY)[..., None, None]  # (..., 1, 1) body weight, N

        g_dir = _unit(jnp.asarray(UP_PRIOR, h.dtype) + nn.Dense(3, kernel_init=init, name="g_head")(h))
        g = C.GRAVITY * g_dir  # (..., T, 3)
        raw_lam = nn.Dense(C.N_CONTACTS * 3, kernel_init=init, name="lam_head")(h)
        raw_lam = raw_lam.reshape(lead + (C.N_CONTACTS, 3))
        # Prior: each contact carries `contact_prior` of the weight, against gravity.
        lam = weight[..., None] * (-cfg.contact_prior * g_dir[..., None, :] + cfg.force_scale * raw_lam)
        p = jax.nn.sigmoid(nn.Dense(C.N_CONTACTS, kernel_init=init, name="p_head")(h))
        eta = weight * cfg.residual_scale * nn.Dense(3, kernel_init=init, name="eta_head")(h)
        zeros3 = jnp.zeros(lead + (3,), h.dtype)
        if cfg.ifc:
            a_ine = cfg.accel_scale * nn.Dense(3, kernel_init=init, name="a_ine_head")(h)
            omega = cfg.omega_scale * nn.Dense(3, kernel_init=init, name="omega_ine_head")(h)
            root_residual = jnp.zeros(lead + (6,), h.dtype)
        else:
            a_ine, omega = zeros3, zeros3
            raw = nn.Dense(6, kernel_init=init, name="root_residual_head")(h)
            lever = 1.0  # m: the root torque is scaled as the body weight acting at 1 m
            scale = jnp.asarray([1.0] * 3 + [lever] * 3, h.dtype)
            root_residual = weight * cfg.residual_scale * scale * raw
        return DynOutputs(g=g, a_ine=a_ine, omega_ine=omega, lam=lam, p=p, eta=eta,
                          root_residual=root_residual)
