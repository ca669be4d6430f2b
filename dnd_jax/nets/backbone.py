"""Kinematics backbone (supplement §C.1): an extended HybrIK on person crops.

The network (``Backbone``) maps crops (B, S, S, 3) to, per crop,

==========  ===========  ====================================================================
field       shape        meaning
==========  ===========  ====================================================================
``uvd``     (B, 24, 3)   2.5D joints by soft-argmax of 3D heatmaps: (x_n, y_n) normalised crop
                         coordinates in [−1, 1], d_n root-relative depth in [−1, 1]
``twist``   (B, 23, 2)   (cos φ_i, sin φ_i), unit pairs, row i − 1 for joint i (``dnd_jax.ik``)
``betas``   (B, 10)      shape, ``3 tanh(raw / 3)``: |β| < 3, the shape space's checked range
``cam``     (B, 3)       weak-perspective camera (s, t_x, t_y)
==========  ===========  ====================================================================

and the pure function ``backbone_to_motion`` turns one frame's outputs, its crop box and the
camera intrinsics into 3D joints in the camera frame and, through ``ik.hybrik_cos_sin``, into
q_kin (75,). Conventions, every normalisation in one place:

- **Image pixels** (u, v): OpenCV's, the centre of pixel (i, j) at integer coordinates, so
  ``u = fx X/Z + px`` (``cv2.projectPoints``). Intrinsics ``K`` (3, 3).
- **Crop box** ``(c_x, c_y, b)``: a square of side b pixels centred at (c_x, c_y) (pixels),
  resampled to S × S (``crop_affine`` gives the matrix for ``cv2.warpAffine``).
  Normalised crop coordinates ``x_n = 2 (u − c_x) / b``, ``y_n = 2 (v − c_y) / b``: the crop's
  edges are ±1, and crop pixel k's centre (and heatmap cell k's, at 1/4 resolution) sits at
  ``(2k + 1) / N − 1`` for N pixels (cells) across.
- **Depth**: heatmap depth bin k of D has centre ``(2k + 1) / D − 1``; the root's value is
  subtracted, and ``d = d_n · depth_half_range_m`` is the joint's depth minus the root's, in
  metres (HybrIK's 2.2 m depth box: ±1.1 m).
- **Camera** (s, t): ``t = (t_x, t_y)`` is the root (pelvis) position in normalised crop
  coordinates; ``s`` (1/m) is the weak-perspective scale at the root's depth, the normalised
  crop distance per metre of lateral offset: ``s = 2 f / (b Z_root)`` with ``f = (fx + fy)/2``,
  hence ``Z_root = 2 f / (b s)``. A 1.7 m person spanning the crop has s ≈ 1 (the initial
  value, ``s = init_cam_scale · exp(raw)``).
- **Back-projection**: ``X(u, v, Z) = Z · K⁻¹ (u, v, 1)``. Joint j's 3D position is
  ``X(u_j, v_j, Z_root + d_j) − X(u_0, v_0, Z_root) + X(u_t, v_t, Z_root)``: the heatmaps give
  the body relative to its root by perspective back-projection, the camera (s, t) gives where
  the root is (for consistent predictions, ``u_0 = u_t`` and this is plain back-projection of
  every joint at its own depth).

Network layout (``BackboneConfig``): stem conv (stride 2) + 3×3 max-pool (stride 2) → H/4;
residual stages (basic blocks, GroupNorm, the first stage at H/4, each later one stride 2);
``len(stages) − 1`` transposed convolutions (×2 each) back to H/4; a 1×1 conv to 24·D heatmap
channels (SimpleBaseline/HybrIK). Twist, betas and camera come from an MLP on the globally
average-pooled last-stage features. No batch statistics: GroupNorm only.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn
from flax import struct

from dnd_jax import constants as C
from dnd_jax import ik
from dnd_jax import rotations as rot
from dnd_jax.body import N_BETAS
from dnd_jax.nets.config import BackboneConfig

# ImageNet statistics (RGB), applied after scaling pixels to [0, 1].
IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)
BETA_BOUND = 3.0  # |β| < 3: every length and radius scale stays inside [0.5, 1.5]


@struct.dataclass
class BackboneOutputs:
    """Per-crop outputs (module table). Leading dims ``(...)``: (B,) from ``Backbone``."""

    uvd: jax.Array    # (..., 24, 3) normalised (x_n, y_n, d_n)
    twist: jax.Array  # (..., 23, 2) unit (cos φ, sin φ)
    betas: jax.Array  # (..., 10)
    cam: jax.Array    # (..., 3) (s, t_x, t_y)


@struct.dataclass
class KinematicMotion:
    """One frame of kinematic estimate in the camera frame (``backbone_to_motion``)."""

    q: jax.Array          # (75,) paper layout, q[0:3] = pelvis position, m
    joints_cam: jax.Array  # (24, 3) joints in the camera frame, m
    betas: jax.Array      # (10,)
    root_depth: jax.Array  # () Z of the pelvis, m


def _num_groups(channels: int, max_groups: int) -> int:
    """The largest divisor of ``channels`` not above ``max_groups`` (GroupNorm needs one)."""
    return max(g for g in range(1, min(channels, max_groups) + 1) if channels % g == 0)


def _head_init(scale: float):
    """Kernel init giving raw outputs of std ≈ ``scale`` for unit-variance inputs."""
    return nn.initializers.variance_scaling(scale * scale, "fan_in", "truncated_normal")


def preprocess(crops, dtype=jnp.float32):
    """Crops (..., S, S, 3) uint8 in [0, 255] or float in [0, 1] → ImageNet-normalised ``dtype``."""
    crops = jnp.asarray(crops)
    if crops.dtype == jnp.uint8:
        x = crops.astype(dtype) / 255.0
    elif jnp.issubdtype(crops.dtype, jnp.floating):
        x = crops.astype(dtype)
    else:
        raise TypeError(f"crops: expected uint8 or float pixels, got dtype {crops.dtype}")
    mean = jnp.asarray(IMAGE_MEAN, x.dtype)
    std = jnp.asarray(IMAGE_STD, x.dtype)
    return (x - mean) / std


def bin_centres(n: int, dtype=jnp.float32):
    """Centres of n equal cells spanning [−1, 1]: ``(2k + 1)/n − 1``.  → (n,)."""
    return (2.0 * jnp.arange(n, dtype=dtype) + 1.0) / n - 1.0


def soft_argmax_3d(logits):
    """Integral regression (Sun et al. 2018, as HybrIK): expected (x, y, d) of each heatmap.

    logits (..., J, D, H, W) (depth bins, rows, columns) → (..., J, 3) = (x_n, y_n, d_n), each
    the softmax-weighted mean of the cell centres (``bin_centres``) along its axis."""
    *lead, J, D, H, W = logits.shape
    flat = logits.reshape(*lead, J, D * H * W)
    prob = jax.nn.softmax(flat, axis=-1).reshape(*lead, J, D, H, W)
    dt = prob.dtype
    px = jnp.sum(prob, axis=(-3, -2))  # (..., J, W) marginal over columns
    py = jnp.sum(prob, axis=(-3, -1))  # (..., J, H)
    pz = jnp.sum(prob, axis=(-2, -1))  # (..., J, D)
    x = px @ bin_centres(W, dt)
    y = py @ bin_centres(H, dt)
    z = pz @ bin_centres(D, dt)
    return jnp.stack([x, y, z], axis=-1)


class _BasicBlock(nn.Module):
    """ResNet basic block with GroupNorm: conv3×3 → GN → ReLU → conv3×3 → GN, + skip, ReLU."""

    channels: int
    stride: int
    groups: int

    @nn.compact
    def __call__(self, x):
        g = _num_groups(self.channels, self.groups)
        y = nn.Conv(self.channels, (3, 3), strides=self.stride, padding="SAME", use_bias=False)(x)
        y = nn.relu(nn.GroupNorm(num_groups=g)(y))
        y = nn.Conv(self.channels, (3, 3), padding="SAME", use_bias=False)(y)
        y = nn.GroupNorm(num_groups=g)(y)
        if self.stride != 1 or x.shape[-1] != self.channels:
            x = nn.Conv(self.channels, (1, 1), strides=self.stride, use_bias=False)(x)
            x = nn.GroupNorm(num_groups=g)(x)
        return nn.relu(x + y)


class Backbone(nn.Module):
    """Crops (B, S, S, 3) (uint8 or float in [0, 1]) → ``BackboneOutputs`` with leading (B,)."""

    config: BackboneConfig

    @nn.compact
    def __call__(self, crops) -> BackboneOutputs:
        cfg = self.config
        crops = jnp.asarray(crops)
        expect = (cfg.image_size, cfg.image_size, 3)
        if crops.ndim != 4 or crops.shape[1:] != expect:
            raise ValueError(f"crops: expected shape (B, {cfg.image_size}, {cfg.image_size}, 3), "
                             f"got {crops.shape}")
        x = preprocess(crops, jnp.dtype(cfg.dtype))
        x = nn.Conv(cfg.stem_channels, (cfg.stem_kernel,) * 2, strides=2, padding="SAME",
                    use_bias=False)(x)
        x = nn.relu(nn.GroupNorm(num_groups=_num_groups(cfg.stem_channels, cfg.norm_groups))(x))
        x = nn.max_pool(x, (3, 3), strides=(2, 2), padding="SAME")  # (B, S/4, S/4, C)
        for s, (ch, n_blocks) in enumerate(zip(cfg.stage_channels, cfg.blocks_per_stage)):
            for b in range(n_blocks):
                stride = 2 if (s > 0 and b == 0) else 1
                x = _BasicBlock(ch, stride, cfg.norm_groups)(x)
        features = x  # (B, S/2^(stages+1), ·, C_last)

        # 2.5D heatmaps back at S/4 (SimpleBaseline deconvolution head).
        h = features
        for _ in range(len(cfg.stage_channels) - 1):
            h = nn.ConvTranspose(cfg.deconv_channels, (4, 4), strides=(2, 2), padding="SAME",
                                 use_bias=False)(h)
            h = nn.relu(nn.GroupNorm(num_groups=_num_groups(cfg.deconv_channels, cfg.norm_groups))(h))
        h = nn.Conv(C.N_JOINTS * cfg.depth_bins, (1, 1))(h)  # (B, S/4, S/4, 24·D)
        B, Hh, Wh, _ = h.shape
        logits = h.reshape(B, Hh, Wh, C.N_JOINTS, cfg.depth_bins).transpose(0, 3, 4, 1, 2)
        uvd = soft_argmax_3d(logits)  # (B, 24, 3)

        # Global heads: twist, betas, camera.
        g = jnp.mean(features, axis=(1, 2))  # (B, C_last)
        g = nn.relu(nn.Dense(cfg.head_hidden)(g))
        init = _head_init(cfg.head_init_scale)
        raw_twist = nn.Dense(ik.N_TWIST * 2, kernel_init=init, name="twist_head")(g)
        twist = raw_twist.reshape(B, ik.N_TWIST, 2) + jnp.asarray([1.0, 0.0], g.dtype)  # prior φ = 0
        twist = twist / jnp.sqrt(jnp.maximum(jnp.sum(twist * twist, -1, keepdims=True), 1e-12))
        raw_betas = nn.Dense(N_BETAS, kernel_init=init, name="betas_head")(g)
        betas = BETA_BOUND * jnp.tanh(raw_betas / BETA_BOUND)
        raw_cam = nn.Dense(3, kernel_init=init, name="cam_head")(g)
        s = cfg.init_cam_scale * jnp.exp(raw_cam[:, :1])
        cam = jnp.concatenate([s, raw_cam[:, 1:]], axis=-1)
        return BackboneOutputs(uvd=uvd, twist=twist, betas=betas, cam=cam)


def _check_shape(name, x, shape):
    if jnp.shape(x) != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {jnp.shape(x)}")


def crop_affine(box, crop_size: int):
    """The 2×3 affine taking image pixels to crop pixels (for ``cv2.warpAffine``), numpy.

    box (..., 3) = (c_x, c_y, b) pixels → (..., 2, 3) float64 (one box, or a clip's at once).
    Crop pixel k's centre ↔ image ``c − b/2 + (k + ½) b/S``, the convention under which the
    normalised coordinates of the module docstring hold."""
    box = np.asarray(box, dtype=np.float64)
    cx, cy, b = box[..., 0], box[..., 1], box[..., 2]
    k = crop_size / b
    out = np.zeros(box.shape[:-1] + (2, 3))
    out[..., 0, 0] = out[..., 1, 1] = k
    out[..., 0, 2] = crop_size / 2.0 - 0.5 - k * cx
    out[..., 1, 2] = crop_size / 2.0 - 0.5 - k * cy
    return out


def _focal(intrinsics):
    return 0.5 * (intrinsics[0, 0] + intrinsics[1, 1])


def _inverse3(K):
    """K⁻¹ of a 3×3 matrix by its adjugate (rows r_i: K⁻¹ = [r₁×r₂, r₂×r₀, r₀×r₁] / det), in
    elementwise ops: a batched LAPACK solve can hang on the CPU (``dnd_jax.linalg``).  → (3, 3)"""
    r0, r1, r2 = K[0], K[1], K[2]
    adj = jnp.stack([rot.cross3(r1, r2), rot.cross3(r2, r0), rot.cross3(r0, r1)], axis=1)
    return adj / jnp.dot(r0, rot.cross3(r1, r2))


def backbone_to_motion(outputs: BackboneOutputs, box, intrinsics, depth_half_range_m: float):
    """One frame: 2.5D joints + camera → 3D joints in the camera frame → q_kin by HybrIK.

    outputs: ``BackboneOutputs`` of one crop (uvd (24, 3), twist (23, 2), betas (10,), cam (3,));
    box (3,) = (c_x, c_y, b) pixels; intrinsics (3, 3) K; depth_half_range_m as in the config.
    Returns ``KinematicMotion`` (module docstring: normalisations and back-projection).
    Callers ``vmap`` over frames."""
    _check_shape("outputs.uvd", outputs.uvd, (C.N_JOINTS, 3))
    _check_shape("outputs.cam", outputs.cam, (3,))
    _check_shape("box", box, (3,))
    _check_shape("intrinsics", intrinsics, (3, 3))
    uvd = outputs.uvd
    dt = uvd.dtype
    box = jnp.asarray(box, dt)
    K = jnp.asarray(intrinsics, dt)
    cx, cy, b = box[0], box[1], box[2]
    s, t = outputs.cam[0], outputs.cam[1:]

    root_depth = 2.0 * _focal(K) / (b * s)  # Z_root = 2 f / (b s)
    rel_depth = (uvd[:, 2] - uvd[C.JOINT["pelvis"], 2]) * depth_half_range_m  # (24,) m

    def pixels(xy_n):  # normalised crop coordinates → image pixels (homogeneous)
        u = cx + 0.5 * b * xy_n[..., 0]
        v = cy + 0.5 * b * xy_n[..., 1]
        return jnp.stack([u, v, jnp.ones_like(u)], axis=-1)

    K_inv = _inverse3(K)
    rays = pixels(uvd[:, :2]) @ K_inv.T  # (24, 3) K⁻¹ (u, v, 1), z = 1
    root_ray = K_inv @ pixels(t)  # (3,) where the camera puts the root
    placed = rays * (root_depth + rel_depth)[:, None]  # each joint at its own depth
    joints = placed - placed[C.JOINT["pelvis"]] + root_ray * root_depth
    q = ik.hybrik_cos_sin(joints, outputs.twist, outputs.betas)
    return KinematicMotion(q=q, joints_cam=joints, betas=outputs.betas, root_depth=root_depth)


def motion_to_targets(joints_cam, box, intrinsics, depth_half_range_m: float):
    """The inverse map, for training targets: camera-frame joints → (uvd (24, 3), cam (3,)).

    joints_cam (24, 3) m, box (3,), intrinsics (3, 3). Exact perspective projection of each
    joint; d_n = (Z_j − Z_root) / depth_half_range_m; s = 2 f / (b Z_root); t = the root's
    normalised crop position."""
    _check_shape("joints_cam", joints_cam, (C.N_JOINTS, 3))
    _check_shape("box", box, (3,))
    _check_shape("intrinsics", intrinsics, (3, 3))
    joints_cam = jnp.asarray(joints_cam)
    dt = joints_cam.dtype
    box = jnp.asarray(box, dt)
    K = jnp.asarray(intrinsics, dt)
    proj = joints_cam @ K.T
    uv = proj[:, :2] / proj[:, 2:3]
    xy_n = 2.0 * (uv - box[:2]) / box[2]
    root = C.JOINT["pelvis"]
    z = joints_cam[:, 2]
    d_n = (z - z[root]) / depth_half_range_m
    s = 2.0 * _focal(K) / (box[2] * z[root])
    uvd = jnp.concatenate([xy_n, d_n[:, None]], axis=-1)
    return uvd, jnp.concatenate([s[None], xy_n[root]])
