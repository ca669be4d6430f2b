"""Stage "backbone" of ``python -m experiments.train``: the kinematic backbone on rendered crops.

Supervised training of ``params["backbone"]`` (``nets.backbone.Backbone``) on a data set's
crops, with the backbone's own outputs as targets, computed per frame from the ground truth
through the normalisations of ``nets.backbone``'s module docstring (``backbone_targets``):

==========  ====================================================================  ===========
output      target                                                                loss
==========  ====================================================================  ===========
uvd         joints_cam projected by K into the (jittered) box: x_n = 2(u − c_x)/b,  L1, w_uvd
            y_n = 2(v − c_y)/b; d_n = (Z_j − Z_root)/depth_half_range_m
            (``motion_to_targets``; HybrIK's integral loss on the soft-argmax)
twist       (cos φ_i, sin φ_i) of the ground-truth local rotations R(q_cam)          L2, w_twist
            (``ik.twist_from_rotations`` with the window's betas)
betas       the window's betas                                                     L1, w_betas
cam         s = 2 f / (b Z_root), t = the root's (x_n, y_n)                         L1, w_cam
joints      ``backbone_to_motion``'s 3D joints relative to the pelvis vs the        L1, w_joints
            ground truth's, m (the back-projection the model uses)
==========  ====================================================================  ===========

Frames, not windows: the windows of a split are flattened to frames (N·W) and each step draws
``frame_batch`` of them (one permutation per epoch). Light augmentation on the device:
a box jitter (centre ± ``aug_box_shift``·b, side × exp(± ``aug_box_scale``)), applied by
resampling the stored crop bilinearly (edges replicated; ``resample_crops``) and moving the box
with it so the targets follow; a colour jitter (brightness and per-channel gains in
1 ± ``aug_color``).

Only the backbone is trained: the gradient and the Adam state cover ``params["backbone"]``
alone and every other subtree (``dynamics``, ``controller``, as loaded from ``--init``) is
passed through the step untouched, so the saved checkpoint is a complete model
(``dnd_jax.infer``) whose dynamics networks are bit-identical to the init's. The loop (mesh,
checkpoints, resume, best-on-validation, metrics.jsonl) is ``train.fit``.

Validation (no augmentation): the loss terms and the backbone's own 3D error,
``MPJPE_mm`` (pelvis-aligned, after back-projection: ``backbone_to_motion``'s joints vs
joints_cam) and ``root_mm`` (the camera's root position error).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P

from dnd_jax import constants as C
from dnd_jax import ik
from dnd_jax import model as model_lib
from dnd_jax import train as train_lib
from dnd_jax.nets import backbone as bb
from dnd_jax.nets.config import BackboneConfig

FRAME_KEYS = ("crops", "boxes", "K", "joints_cam", "q_cam", "betas")  # per-frame batch arrays
PELVIS = C.JOINT["pelvis"]

# Backbone sizes selectable from the CLI (``--backbone``); "small"/"paper" are BackboneConfig's.
BACKBONE_PRESETS = {
    "small": BackboneConfig.small(),
    # 64-pixel crops, a ResNet-10-like encoder: ≈ 30× the small one's width², still fast.
    "medium": BackboneConfig(image_size=64, stem_channels=32, stage_channels=(32, 64, 128),
                             blocks_per_stage=(2, 2, 2), stem_kernel=5, deconv_channels=64, depth_bins=32,
                             head_hidden=256, norm_groups=8),
    "paper": BackboneConfig.paper(),
}


def flatten_frames(windows) -> dict:
    """A ``WindowSet`` (or its arrays) → per-frame arrays (N·W, ...) of ``FRAME_KEYS``.

    crops (N, W, S, S, 3) uint8 → (N·W, S, S, 3); K (N, 3, 3) and betas (N, 10) repeated over
    the W frames of their window."""
    get = (lambda k: getattr(windows, k)) if not isinstance(windows, dict) else windows.get
    crops = get("crops")
    if crops is None:
        raise ValueError("windows: stage 'backbone' needs rendered crops; this data set was built without "
                         "them (make it with `python -m experiments.make_data` without --no-render)")
    N, W = crops.shape[:2]
    out = {"crops": np.asarray(crops).reshape((N * W,) + crops.shape[2:]),
           "boxes": np.asarray(get("boxes"), np.float32).reshape(N * W, 3),
           "K": np.repeat(np.asarray(get("K"), np.float32), W, axis=0),
           "joints_cam": np.asarray(get("joints_cam"), np.float32).reshape(N * W, C.N_JOINTS, 3),
           "q_cam": np.asarray(get("q_cam"), np.float32).reshape(N * W, C.NQ),
           "betas": np.repeat(np.asarray(get("betas"), np.float32), W, axis=0)}
    return out


def backbone_targets(joints_cam, q_cam, betas, box, K, depth_half_range_m: float) -> bb.BackboneOutputs:
    """One frame's targets (module table): joints_cam (24, 3) m, q_cam (75,), betas (10,),
    box (3,) = (c_x, c_y, b) px, K (3, 3) → ``BackboneOutputs`` (uvd (24, 3), twist (23, 2),
    betas (10,), cam (3,)). ``backbone_to_motion`` of the result gives joints_cam back."""
    uvd, cam = bb.motion_to_targets(joints_cam, box, K, depth_half_range_m)
    phi = ik.twist_from_rotations(ik.q_to_rotations(q_cam), betas)  # (23,)
    return bb.BackboneOutputs(uvd=uvd, twist=ik.twist_to_cos_sin(phi).astype(uvd.dtype),
                              betas=jnp.asarray(betas, uvd.dtype), cam=cam)


def _interp_matrix(n: int, scale, offset, dtype):
    """(n, n) bilinear weights: row k samples the input at ``scale·k + offset`` (pixel
    coordinates, centres at integers), clamped to [0, n − 1] (edge replication)."""
    pos = jnp.clip(scale * jnp.arange(n, dtype=dtype) + offset, 0.0, n - 1.0)
    lo = jnp.floor(pos)
    frac = pos - lo
    lo_i = lo.astype(jnp.int32)
    hi_i = jnp.minimum(lo_i + 1, n - 1)
    return (jax.nn.one_hot(lo_i, n, dtype=dtype) * (1.0 - frac)[:, None]
            + jax.nn.one_hot(hi_i, n, dtype=dtype) * frac[:, None])


def resample_crops(crops, boxes, new_boxes):
    """Re-crop: the S×S crops of ``boxes`` → the crops of ``new_boxes``, bilinear, edges replicated.

    crops (B, S, S, 3) float; boxes, new_boxes (B, 3) (c_x, c_y, b) px → (B, S, S, 3). Output
    pixel k sits at image ``c' − b'/2 + (k + ½) b'/S`` (``crop_affine``'s convention), i.e. at
    input crop pixel ``(k + ½) b'/b + (c' − c)·S/b + S/2 (1 − b'/b) − ½``. Axis-aligned, so
    separable: two small matrix products per crop."""
    S = crops.shape[-2]
    dt = crops.dtype
    ratio = new_boxes[:, 2] / boxes[:, 2]  # (B,)

    def mats(r, dcx, dcy, b):
        ox = (0.5 * r - 0.5) + dcx * S / b + 0.5 * S * (1.0 - r)
        oy = (0.5 * r - 0.5) + dcy * S / b + 0.5 * S * (1.0 - r)
        return _interp_matrix(S, r, ox, dt), _interp_matrix(S, r, oy, dt)

    Mx, My = jax.vmap(mats)(ratio, new_boxes[:, 0] - boxes[:, 0], new_boxes[:, 1] - boxes[:, 1], boxes[:, 2])
    return jnp.einsum("byi,bixc,bkx->bykc", My, crops, Mx)


def augment(crops, boxes, key, tc: train_lib.TrainConfig):
    """Box and colour jitter (module docstring). crops (B, S, S, 3) uint8, boxes (B, 3) →
    (crops (B, S, S, 3) float in [0, 1], boxes (B, 3)), the boxes the new crops show."""
    B = crops.shape[0]
    dt = jnp.float32
    x = crops.astype(dt) / 255.0
    boxes = boxes.astype(dt)
    k_shift, k_scale, k_bright, k_gain = jax.random.split(key, 4)
    shift = jax.random.uniform(k_shift, (B, 2), dt, -1.0, 1.0) * tc.aug_box_shift * boxes[:, 2:3]
    side = boxes[:, 2:3] * jnp.exp(jax.random.uniform(k_scale, (B, 1), dt, -1.0, 1.0) * tc.aug_box_scale)
    new_boxes = jnp.concatenate([boxes[:, :2] + shift, side], axis=-1)
    if tc.aug_box_shift > 0 or tc.aug_box_scale > 0:
        x = resample_crops(x, boxes, new_boxes)
    bright = 1.0 + tc.aug_color * jax.random.uniform(k_bright, (B, 1, 1, 1), dt, -1.0, 1.0)
    gain = 1.0 + tc.aug_color * jax.random.uniform(k_gain, (B, 1, 1, 3), dt, -1.0, 1.0)
    return jnp.clip(x * bright * gain, 0.0, 1.0), new_boxes


def frame_losses(out: bb.BackboneOutputs, frames: dict, boxes, cfg: model_lib.ModelConfig, tc):
    """Per-frame loss terms (B,) each, and the back-projected joints (B, 24, 3) (module table)."""
    dhr = cfg.net.backbone.depth_half_range_m
    dt = out.uvd.dtype
    K = frames["K"].astype(dt)
    tgt = jax.vmap(lambda j, q, b, bx, k: backbone_targets(j, q, b, bx, k, dhr))(
        frames["joints_cam"].astype(dt), frames["q_cam"].astype(dt), frames["betas"].astype(dt), boxes, K)
    motion = jax.vmap(lambda o, bx, k: bb.backbone_to_motion(o, bx, k, dhr))(out, boxes, K)
    gt = frames["joints_cam"].astype(dt)
    rel = lambda j: j - j[:, PELVIS:PELVIS + 1]  # noqa: E731 — pelvis-aligned
    terms = {"Luvd": jnp.mean(jnp.abs(out.uvd - tgt.uvd), axis=(1, 2)),
             "Ltwist": jnp.mean(jnp.sum((out.twist - tgt.twist) ** 2, -1), -1),
             "Lbetas": jnp.mean(jnp.abs(out.betas - tgt.betas), -1),
             "Lcam": jnp.mean(jnp.abs(out.cam - tgt.cam), -1),
             "Ljoints": jnp.mean(jnp.abs(rel(motion.joints_cam) - rel(gt)), axis=(1, 2))}
    return terms, motion.joints_cam


def total_loss(terms: dict, tc) -> jax.Array:
    return (tc.w_uvd * terms["Luvd"] + tc.w_twist * terms["Ltwist"] + tc.w_betas * terms["Lbetas"]
            + tc.w_cam * terms["Lcam"] + tc.w_joints * terms["Ljoints"])


def make_train_step(cfg: model_lib.ModelConfig, tc, opt, augment_on: bool = True):
    """jit(params, opt_state, frames, key) → (params, opt_state, loss, terms).

    ``params`` is the whole model's dict; the gradient, ``opt_state`` (built on
    ``params["backbone"]``) and the update touch only ``params["backbone"]``; the other
    subtrees are returned as they came (module docstring). frames: ``FRAME_KEYS`` → (B, ...)."""
    net = cfg.networks.backbone

    def loss_fn(bparams, frames, key):
        if augment_on:
            x, boxes = augment(frames["crops"], frames["boxes"], key, tc)
        else:
            x, boxes = frames["crops"], frames["boxes"].astype(jnp.float32)
        out = net.apply(bparams, x)
        terms, _ = frame_losses(out, frames, boxes, cfg, tc)
        return jnp.mean(total_loss(terms, tc)), {k: jnp.mean(v) for k, v in terms.items()}

    def step(params, opt_state, frames, key):
        (loss, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(params["backbone"], frames, key)
        new_b, opt_state, finite = train_lib.finite_update(opt, grads, opt_state, params["backbone"])
        return dict(params) | {"backbone": new_b}, opt_state, loss, terms | {"finite": finite.astype(loss.dtype)}

    return jax.jit(step, donate_argnums=(0, 1))


def make_eval_step(cfg: model_lib.ModelConfig, tc):
    """jit(backbone params, frames) → per-frame dict (B,) of loss terms, loss, MPJPE_mm, root_mm."""
    net = cfg.networks.backbone

    def ev(bparams, frames):
        boxes = frames["boxes"].astype(jnp.float32)
        out = net.apply(bparams, frames["crops"])
        terms, joints = frame_losses(out, frames, boxes, cfg, tc)
        gt = frames["joints_cam"].astype(joints.dtype)
        rel = lambda j: j - j[:, PELVIS:PELVIS + 1]  # noqa: E731
        mpjpe = 1000.0 * jnp.mean(jnp.linalg.norm(rel(joints) - rel(gt), axis=-1), -1)
        root = 1000.0 * jnp.linalg.norm(joints[:, PELVIS] - gt[:, PELVIS], axis=-1)
        return terms | {"loss": total_loss(terms, tc), "MPJPE_mm": mpjpe, "root_mm": root}

    return jax.jit(ev)


def evaluate_frames(eval_fn, bparams, frames: dict, chunk: int, sharding=None) -> dict:
    """Means over every frame of ``frames`` of ``eval_fn``'s per-frame values, in chunks of
    ``chunk`` frames (the last padded by repeating frame 0 and the padding left out)."""
    n = frames["crops"].shape[0]
    sums = {}
    for s in range(0, n, chunk):
        idx = np.arange(s, s + chunk)
        valid = idx < n
        batch = {k: v[np.where(valid, idx, 0)] for k, v in frames.items()}
        if sharding is not None:
            batch = train_lib._shard(batch, sharding)
        vals = jax.device_get(eval_fn(bparams, batch))
        for k, v in vals.items():
            sums[k] = sums.get(k, 0.0) + float(np.sum(np.asarray(v)[valid]))
    return {k: v / n for k, v in sums.items()}


def frame_batches(frames: dict, batch: int, rng: np.random.Generator):
    """One epoch of per-frame batches (one permutation of ``rng``)."""
    return train_lib.batches(frames, batch, rng)


def with_backbone(params, cfg: model_lib.ModelConfig, backbone: BackboneConfig, key):
    """(params, cfg) with the backbone replaced by a fresh one of ``backbone`` (other subtrees kept)."""
    cfg = cfg.replace(net=cfg.net.replace(backbone=backbone))
    crops = jnp.zeros((1, backbone.image_size, backbone.image_size, 3), jnp.uint8)
    return dict(params) | {"backbone": cfg.networks.backbone.init(key, crops)}, cfg


def train(cfg: model_lib.ModelConfig, tc, train_windows, val_windows, out_dir, *, params=None, init_dir=None,
          resume: bool = False, log=print, time_limit_s=None, stop_after_epochs=None) -> dict:
    """Stage "backbone" (module docstring). ``train_windows``/``val_windows``: ``WindowSet``s
    (or dicts of their arrays) with crops of ``cfg.crop_size``; ``params``: the whole model
    (e.g. ``checkpoint.load(init_dir)[0]``: its dynamics networks are kept), else a fresh init
    (then the saved model's dynamics networks are untrained). Returns the last epoch's record."""
    if tc.stage != "backbone":
        raise ValueError(f"tc.stage: expected 'backbone', got {tc.stage!r}")
    tr = flatten_frames(train_windows)
    va = flatten_frames(val_windows)
    for name, f in (("train_windows", tr), ("val_windows", va)):
        if f["crops"].shape[1] != cfg.crop_size:
            raise ValueError(f"{name}: crops of {f['crops'].shape[1]} px, but the backbone takes "
                             f"{cfg.crop_size} px (make the data with --crop {cfg.crop_size})")
    if params is None:
        params = model_lib.init_params(jax.random.key(tc.seed, impl="rbg"), cfg)
    params = jax.tree_util.tree_map(np.asarray, params)
    n_dev = len(jax.devices())
    n_train = tr["crops"].shape[0]
    bs = max(n_dev, (min(tc.frame_batch, n_train) // n_dev) * n_dev)
    steps_per_epoch = max(1, n_train // bs)
    opt = train_lib.make_optimizer(tc, steps_per_epoch * tc.epochs)
    step_fn = make_train_step(cfg, tc, opt, augment_on=True)
    eval_fn = make_eval_step(cfg, tc)
    data_sh = NamedSharding(train_lib.make_mesh(), P("data"))
    info = {"stage": "backbone", "init": str(init_dir) if init_dir else None,
            "trained": sorted(set(train_lib._inherited(init_dir)) | {"backbone"}),
            "n_train_frames": int(n_train), "n_val_frames": int(va["crops"].shape[0])}
    return train_lib.fit(cfg, tc, params, opt, step_fn,
                         lambda p: evaluate_frames(eval_fn, p["backbone"], va, bs, data_sh),
                         lambda rng: frame_batches(tr, bs, rng), n_train, steps_per_epoch, out_dir,
                         resume=resume, log=log, info=info, opt_params=lambda p: p["backbone"],
                         time_limit_s=time_limit_s, stop_after_epochs=stop_after_epochs)
