"""``dnd_jax.infer(video)``: a video → physically plausible 3D motion (DESIGN.md §1).

Sliding windows of ``cfg.window`` (16) frames with stride 16 (supplement §H); the last window
is padded by repeating its last frame and the padding is dropped. The physical state (q, q̇,
q_trans, q̇_trans, R_cam) is carried from one window into the next, so the motion is
continuous; the first window's state comes from ``model.estimate_initial_state`` inside the same
compiled function (selected by a traced flag), so **one jit-compiled function does the whole
video-to-motion step** of a chunk of windows (``model.forward_clip``: the networks on all the
chunk's frames at once, the rollouts chained inside the call). A clip goes in chunks of
``CLIP_CHUNKS`` windows (8, 4, 2, 1, largest first), so at most four shapes are compiled per
config whatever the clip's length.

Host-side preparation (OpenCV): reading the file, person crops by ``cv2.warpAffine`` with the
backbone's ``crop_affine`` convention. Frontends: ``"backbone"`` (ours, trained on rendered
people) or ``"mediapipe"`` (BlazePose, ``dnd_jax.frontends.mediapipe``, the motion-only path).
"""

from __future__ import annotations

import functools
import itertools
import math
import operator
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from dnd_jax import checkpoint as ckpt_lib
from dnd_jax import model as model_lib
from dnd_jax import xla_options
from dnd_jax.motion import Motion
from dnd_jax.nets.backbone import crop_affine

FRONTENDS = ("backbone", "mediapipe")


def default_intrinsics(width: int, height: int, fov_deg: float = 60.0) -> np.ndarray:
    """Pinhole K: square pixels, the principal point at the centre, ``fov_deg`` across the
    longer image side (the MediaPipe frontend's convention, so a portrait phone clip and its
    landscape twin get the same focal length)."""
    f = 0.5 * max(width, height) / np.tan(np.deg2rad(fov_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def model_rate_frames(n_frames: int, fps: float, model_fps: float) -> np.ndarray:
    """Indices of the input frames nearest the model's sample times k / model_fps.  → (n,)

    The rollout integrates at the model's rate (``cfg.rollout.fps``, DyNet and the PD gains are
    trained there), so a video at another rate is sampled at that rate first; the returned
    ``Motion`` is at the model's rate (its ``fps``)."""
    if fps == model_fps:  # every frame (what the nearest-frame rule gives; without its arrays)
        return np.arange(n_frames)
    from dnd_jax.data.motion import sample_positions

    i0, w = sample_positions(n_frames, fps, model_fps)
    return np.minimum(i0 + (w >= 0.5), n_frames - 1)


def _check_video(video):
    if isinstance(video, (str, Path)):
        from dnd_jax.video import read_video

        frames, fps = read_video(video)
        return np.ascontiguousarray(frames), fps
    if isinstance(video, jax.Array):
        video = np.asarray(video)
    if not isinstance(video, np.ndarray):
        raise TypeError(f"video: expected a path or a uint8 array (T, H, W, 3), got {type(video).__name__}")
    if video.ndim != 4:
        raise ValueError(f"video: expected rank 4 (T, H, W, 3), got shape {video.shape}")
    if video.shape[-1] != 3:
        raise ValueError(f"video: expected 3 channels (RGB) in the last axis, got {video.shape[-1]}")
    if video.shape[0] == 0 or video.shape[1] == 0 or video.shape[2] == 0:
        raise ValueError(f"video: expected at least one non-empty frame, got shape {video.shape}")
    if video.dtype != np.uint8:
        raise TypeError(f"video: expected dtype uint8, got {video.dtype}")
    return video, None


def _check_boxes(boxes, T: int, width: int, height: int) -> np.ndarray:
    """Boxes (T, 4) x0, y0, x1, y1 (or None: the whole frame, letterboxed) → (T, 3) cx, cy, b."""
    if boxes is None:
        b = float(max(width, height))
        return np.tile([(width - 1) / 2.0, (height - 1) / 2.0, b], (T, 1))
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.ndim != 2 or boxes.shape[1] != 4:
        raise ValueError(f"boxes: expected shape (T, 4) as x0, y0, x1, y1, got {boxes.shape}")
    if boxes.shape[0] != T:
        raise ValueError(f"boxes: expected one box per frame ({T}), got {boxes.shape[0]}")
    if not np.all(np.isfinite(boxes)):
        raise ValueError("boxes: expected finite values, got NaN or inf")
    w, h = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
    if np.any(w <= 0) or np.any(h <= 0):
        raise ValueError("boxes: expected x1 > x0 and y1 > y0 in every row")
    side = 1.2 * np.maximum(w, h)  # a margin around the person, square
    return np.stack([(boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2, side], axis=1)


def _check_fps(fps) -> None:
    if not np.isfinite(fps) or fps <= 0:
        raise ValueError(f"fps: expected a positive number, got {fps}")


# The bundled checkpoint whose dynamics networks were trained with the MediaPipe frontend's noise
# model (``frontends.mediapipe.noise_config``); ``frontend="mediapipe"`` prefers it when shipped.
FRONTEND_CHECKPOINTS = {"mediapipe": ckpt_lib.BUNDLED.parent / "mediapipe"}


def _resolve_params(params, config, frontend: str = "backbone"):
    """(params, config), the bundled checkpoint's when params is None: for ``frontend`` its own
    bundled checkpoint (``FRONTEND_CHECKPOINTS``) if that folder exists, else the default one."""
    return _resolve_params_and_leaves(params, config, frontend)[:2]


def _resolve_params_and_leaves(params, config, frontend: str = "backbone"):
    """``_resolve_params``' (params, config) and the params' leaves, for the step's parameter
    cache (``_Step``): flattening the model's nested dict of 90 arrays takes ≈ 47 µs (the 2-core
    CPU), so ``infer`` does it once per call."""
    if params is None:
        own = FRONTEND_CHECKPOINTS.get(frontend)
        folder = own if own is not None and own.exists() else ckpt_lib.BUNDLED
        if not folder.exists():
            ckpt_lib.load_bundled()  # raises with its message: none is bundled
        params, bundled_cfg = _load_checkpoint(folder, _folder_stamp(folder))
        config = config or bundled_cfg
    if config is None:
        raise ValueError("config: expected the ModelConfig of params (dnd_jax.checkpoint.load returns it)")
    # NumPy parameters (``checkpoint.load`` returns them) go to the device once per call, not
    # once per window; device arrays are left alone, and the step packs them into one vector
    # once per params object (``_Step``). NumPy ones are copied anew in every call: they can
    # change in place between calls (``jax.device_put(params)`` once to skip the copy).
    leaves = jax.tree_util.tree_leaves(params)
    if any(map(isinstance, leaves, itertools.repeat(np.ndarray))):
        params = jax.device_put(params)
        leaves = jax.tree_util.tree_leaves(params)
    return params, config, leaves


def _folder_stamp(folder: Path) -> tuple:
    """The newest modification time and the count of the files under ``folder``: a checkpoint
    saved again in the same place gets a new stamp, so it is loaded again."""
    times = [f.stat().st_mtime_ns for f in folder.rglob("*")]
    return max(times, default=0), len(times)


@functools.lru_cache(maxsize=4)
def _load_checkpoint(folder: Path, stamp: tuple):
    """(params on the device, config) of a checkpoint folder, loaded once per process and
    ``stamp``: orbax reads the bundled checkpoint in ≈ 0.13 s (the 2-core CPU), which every
    ``infer(video)`` call without params used to pay."""
    params, cfg = ckpt_lib.load(folder)
    return jax.device_put(params), cfg


def make_crops(frames: np.ndarray, boxes3: np.ndarray, size: int, index=None) -> np.ndarray:
    """Square person crops (n, S, S, 3) uint8 of frames (T, H, W, 3) with boxes3 (T, 3) at
    ``index`` (n,) (default: all T, in order); black outside the frame (letterbox). Each crop is
    written in place into the output, and only the indexed frames are read (no copy of them)."""
    index = np.arange(frames.shape[0]) if index is None else np.asarray(index)
    out = np.empty((len(index), size, size, 3), np.uint8)
    for t, (i, A) in enumerate(zip(index, crop_affine(boxes3[index], size))):
        cv2.warpAffine(frames[i], A, (size, size), dst=out[t], flags=cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out


# Windows per compiled call: a clip's windows go in chunks of these sizes (largest first), so
# at most len(CLIP_CHUNKS) shapes are ever compiled per config, and a long clip is a few
# dispatches rather than one per window (``model.forward_clip``: the networks batched over a
# chunk's frames, the rollouts chained inside the call).
CLIP_CHUNKS = (8, 4, 2, 1)


def clip_chunks(n_windows: int, sizes=None) -> list[tuple[int, int]]:
    """(first window, windows) of each call, greedily largest first (``sizes``, default
    ``CLIP_CHUNKS``, must end with 1): 11 → (0, 8), (8, 2), (10, 1)."""
    out, w = [], 0
    for s in CLIP_CHUNKS if sizes is None else sizes:
        while n_windows - w >= s:
            out.append((w, s))
            w += s
    return out


# The arrays a ``Motion`` is built from, by its field names: each call's jitted step returns
# them raveled into one float32 vector, so the host fetches one array per call. On the H100
# host a fetch costs ≈ 35 µs to enqueue and ≈ 120 µs to wait for, and the 22 leaves of a
# window's outputs took 2.6 + 0.8 ms per call fetched one by one (``infer``'s profile,
# benchmarks/NOTES.md); the outputs no Motion field reads are not fetched at all.
MOTION_OUTPUTS = {
    "q": lambda o: o.rollout.q, "trans_world": lambda o: o.rollout.q_trans, "R_cam": lambda o: o.rollout.R_cam,
    "joints_cam": lambda o: o.rollout.joints_cam, "joints_world": lambda o: o.rollout.joints_world,
    "contact_weight": lambda o: o.rollout.contact_weight, "contact_force": lambda o: o.rollout.contact_force,
    "contact_force_world": lambda o: o.rollout.contact_force_world,
    "contact_pos_world": lambda o: o.rollout.contact_pos_world, "torque": lambda o: o.rollout.torque,
    "q_kin": lambda o: o.q_kin, "contact_prob": lambda o: o.p, "g": lambda o: o.g, "betas": lambda o: o.betas,
}


class _Spec(NamedTuple):
    """How a tuple of arrays is packed into one vector (hashable: a static argument of the jit)."""

    treedef: Any
    shapes: tuple   # per leaf
    dtypes: tuple   # per leaf (NumPy dtypes)

    @property
    def size(self) -> int:
        """Entries of the packed vector."""
        return sum(math.prod(s) for s in self.shapes)

    def unpack(self, flat):
        """The vector → the leaves, each cast back to its dtype and reshaped, in their tree."""
        sizes = [math.prod(s) for s in self.shapes]
        offsets = np.concatenate([[0], np.cumsum(sizes)])
        leaves = [flat[a:b].reshape(shape).astype(dt)
                  for a, b, shape, dt in zip(offsets[:-1], offsets[1:], self.shapes, self.dtypes)]
        return jax.tree_util.tree_unflatten(self.treedef, leaves)


def _spec(tree) -> _Spec:
    """The ``_Spec`` of a tree of arrays (NumPy or JAX: anything with a shape and a dtype)."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return _Spec(treedef, tuple(x.shape for x in leaves), tuple(np.dtype(x.dtype) for x in leaves))


def _ravel_concat(leaves):
    """The leaves raveled into one vector of their common dtype (``_Spec.unpack`` undoes it)."""
    return jnp.concatenate([jnp.ravel(x).astype(jnp.result_type(*leaves)) for x in leaves])


_concat_on_device = jax.jit(_ravel_concat)  # as a call of its own: the parameters, once per params object


class _Carry(NamedTuple):
    """The physical state (``rollout.RolloutState``) carried from one call of a ``_Step`` into
    the next, packed: one vector on the device and the static spec that unpacks it."""

    flat: Any     # (N,) on the device: the state's leaves raveled in order (``_ravel_concat``)
    spec: _Spec


class _Step(NamedTuple):
    """A config's compiled step on a chunk of windows (compiled once per chunk size).

    ``tree(params, state, *inputs) → (state, WindowOutputs (n, win, ...))`` is only traced
    (inside ``packed``, and by ``jax.eval_shape`` for the layout); ``packed(flat_params,
    params_spec, inputs_spec, state_spec, flat_state, buf) → (flat_state, flat)`` is what runs:
    flat (N,) float32, the ``MOTION_OUTPUTS`` raveled in order; the carried state in and out as
    one vector each (``_Carry``).

    Why packed: on a GPU a compiled call's host cost grows with its count of argument arrays
    (each is checked, held and given a usage event), and the model's 90 parameter leaves were
    the bulk of it — ``shard_args`` 0.73 ms and the runtime's own share of ``Execute`` outside
    the kernels 1.2–1.5 ms per call on the H100's host, ``infer``'s profile, benchmarks/NOTES.md
    (2.7 µs per leaf on the 2-core CPU). So the parameters go in as one vector, packed on the
    device once per params object (``params_cache``), and a call's host inputs as one uint8
    buffer in one transfer: the uint8 crops raveled, then the bytes of the float inputs (boxes,
    K, the first-window flag; q_kin and β in the motion-only mode) as one float32 vector
    (``_pack_inputs``; the crops' 4-D array cost 0.2 ms more to put than the same bytes flat,
    the H100's host, benchmarks/NOTES.md). The carried state (5 arrays) likewise goes in and
    comes out as one vector: 3 arguments and 2 results per call, where they were 7 and 6."""

    tree: Callable
    packed: Callable
    layouts: dict        # per state spec and input shapes and dtypes: (the output layout, the out state's spec)
    params_cache: list   # [(the params' leaves, flat, spec)], the last few params objects

    def _flat_params(self, params, leaves):
        for cached, flat, spec in self.params_cache:
            if len(cached) == len(leaves) and all(map(operator.is_, cached, leaves)):
                return flat, spec
        flat, spec = _concat_on_device(leaves), _spec(params)
        self.params_cache[:] = [(leaves, flat, spec)] + self.params_cache[:1]
        return flat, spec

    def __call__(self, params, leaves, carry: _Carry, *inputs):
        """params and their leaves (``jax.tree_util.tree_leaves(params)``, the caller's: one
        flattening per ``infer`` call), carry: the state from the last call (or
        ``_blank_state_on_device``), inputs: the call's host arrays (sent as one uint8 buffer,
        ``_pack_inputs``) → (carry, flat (N,) on the device, layout: [(name, shape)] of flat's
        pieces)."""
        arrays = [np.asarray(x) for x in inputs]
        key = (carry.spec, tuple((x.shape, x.dtype) for x in arrays))
        if key not in self.layouts:  # eval_shape costs ≈ 0.7 ms of host time a call (the CPU): once
            state = jax.tree_util.tree_unflatten(
                carry.spec.treedef, [jax.ShapeDtypeStruct(s, d) for s, d in zip(carry.spec.shapes, carry.spec.dtypes)])
            new_state, out = jax.eval_shape(self.tree, params, state, *arrays)
            self.layouts[key] = ([(name, f(out).shape) for name, f in MOTION_OUTPUTS.items()], _spec(new_state))
        layout, out_spec = self.layouts[key]
        flat_params, params_spec = self._flat_params(params, leaves)
        buf, inputs_spec = _pack_inputs(arrays)
        # The NumPy buffer straight into the jit: its C++ dispatch copies it to the device, where
        # ``jax.device_put`` first took ≈ 0.15 ms of Python (the 2-core CPU; −0.4 to −0.75 ms per
        # call with the rest of the host trim, the H100 host, benchmarks/NOTES.md).
        flat_state, flat = self.packed(flat_params, params_spec, inputs_spec, carry.spec, carry.flat, buf)
        return _Carry(flat_state, out_spec), flat, layout


def _pack_inputs(arrays) -> tuple[np.ndarray, tuple]:
    """A call's host arrays → (one uint8 buffer (N,), its static spec): the uint8 arrays raveled
    in order, then every other array cast to float32 and raveled, as bytes (``_unpack_inputs``
    undoes it inside the jit)."""
    order = tuple(x.dtype == np.uint8 for x in arrays)
    images = tuple(x for x, is_image in zip(arrays, order) if is_image)
    rest = tuple(x for x, is_image in zip(arrays, order) if not is_image)
    floats = np.concatenate([np.ravel(x).astype(np.float32) for x in rest] + [np.zeros(0, np.float32)])
    buf = np.concatenate([np.ravel(x) for x in images] + [floats.view(np.uint8)])
    return buf, (order, _spec(images), _spec(rest))


def _unpack_inputs(buf, inputs_spec) -> list:
    """``_pack_inputs``' buffer (on the device, traced) → the arrays in their order; the float
    ones in their own dtypes (``_Spec``)."""
    order, image_spec, rest_spec = inputs_spec
    n = image_spec.size
    images = iter(image_spec.unpack(buf[:n]))
    rest = iter(rest_spec.unpack(jax.lax.bitcast_convert_type(buf[n:].reshape(-1, 4), jnp.float32)))
    return [next(images) if is_image else next(rest) for is_image in order]


# XLA options of the compiled step: the CUDA graphs' nodes in data-dependency order
# (``xla_options``). H200, 2026-12-24, same process alternated (benchmarks/NOTES.md): the
# one-window infer 5.19 against 5.54 ms, the model window 3.66 against 3.96 ms; the motion
# identical.
STEP_COMPILER_OPTIONS = xla_options.CUDA_GRAPHS_CONCURRENT


def _make_step(fn) -> _Step:
    """fn(params, state, *inputs) → (state, WindowOutputs) as a ``_Step``, compiled with
    ``STEP_COMPILER_OPTIONS``."""
    tree = jax.jit(fn)

    def packed(flat_params, params_spec, inputs_spec, state_spec, flat_state, buf):
        state, out = tree(params_spec.unpack(flat_params), state_spec.unpack(flat_state),
                          *_unpack_inputs(buf, inputs_spec))
        return (_ravel_concat(jax.tree_util.tree_leaves(state)),
                jnp.concatenate([jnp.ravel(f(out)).astype(jnp.float32) for f in MOTION_OUTPUTS.values()]))

    return _Step(tree, jax.jit(packed, static_argnums=(1, 2, 3), compiler_options=STEP_COMPILER_OPTIONS), {}, [])


def _unpack(flat: np.ndarray, layout) -> dict[str, np.ndarray]:
    """One call's fetched vector → {name: (n, win, ...) or (n, 10) array}."""
    sizes = [math.prod(shape) for _, shape in layout]
    if flat.shape != (sum(sizes),):
        raise ValueError(f"flat: expected shape ({sum(sizes)},) from the layout, got {flat.shape}")
    out, a = {}, 0
    for (name, shape), n in zip(layout, sizes):
        out[name] = flat[a:a + n].reshape(shape)
        a += n
    return out


@functools.lru_cache(maxsize=8)
def _clip_step(cfg: model_lib.ModelConfig) -> _Step:
    """The step on a chunk of windows of crops for one config."""

    def step(params, state, crops, boxes, K, first):
        return model_lib.forward_clip(params, cfg, crops, boxes, K, state, first=first)

    return _make_step(step)


@functools.lru_cache(maxsize=8)
def _clip_step_motion(cfg: model_lib.ModelConfig) -> _Step:
    """The same on a chunk of windows of q_kin (motion-only mode)."""

    def step(params, state, q_kin, betas, first):
        return model_lib.forward_motion_clip(params, cfg, q_kin, betas, state, first=first)

    return _make_step(step)


@functools.lru_cache(maxsize=1)
def _blank_state_on_device() -> _Carry:
    """The first window's placeholder carry, packed and on the device like the carried states
    that follow (the same jit cache entry for every window). Made once per process: its transfer
    cost ≈ 0.3 ms per ``infer`` call on the H100's host (a profile), and device arrays are
    immutable."""
    state = model_lib.blank_state()
    leaves = jax.tree_util.tree_leaves(state)
    return _Carry(jax.device_put(np.concatenate([np.ravel(x) for x in leaves])), _spec(state))


def _windows(x: np.ndarray, w0: int, n: int, win: int) -> np.ndarray:
    """Frames of windows w0 … w0 + n − 1 as (n, win, ...), the clip's end padded by repeating
    its last frame."""
    x = x[w0 * win:(w0 + n) * win]
    if x.shape[0] < n * win:
        x = np.concatenate([x, np.repeat(x[-1:], n * win - x.shape[0], axis=0)], axis=0)
    return x.reshape((n, win) + x.shape[1:])


def infer(video, params=None, *, fps: float | None = None, boxes=None, config: model_lib.ModelConfig | None = None,
          K=None, fov_deg: float = 60.0, frontend: str = "backbone", progress: bool = False) -> Motion:
    """Video → ``Motion`` (``dnd_jax.motion``).

    video: uint8 (T, H, W, 3) RGB (numpy or JAX) or a path OpenCV can read. params: from
    ``dnd_jax.checkpoint.load`` (with ``config``; for many calls, ``jax.device_put`` them once),
    or None for the bundled checkpoint (read once per process). fps: the
    video's rate (default: the file's, else 30). The rollout integrates at the model's rate
    ``config.rollout.fps``: a video at another rate is sampled at that rate first (nearest
    frames; the MediaPipe path runs the frontend on every frame and resamples its q_kin, slerp),
    and the ``Motion`` comes back at the model's rate (``Motion.fps``). boxes: (T, 4) person
    boxes x0, y0, x1, y1 (default: the whole frame, letterboxed). K (3, 3) intrinsics (default:
    ``default_intrinsics`` with ``fov_deg``, across the longer side). frontend: "backbone" or
    "mediapipe" (the BlazePose motion-only path)."""
    if frontend not in FRONTENDS:
        raise ValueError(f"frontend: expected one of {FRONTENDS}, got {frontend!r}")
    frames, file_fps = _check_video(video)
    if fps is None:
        fps = file_fps or 30.0
    _check_fps(fps)
    params, config, leaves = _resolve_params_and_leaves(params, config, frontend)
    T, H, W, _ = frames.shape
    K = default_intrinsics(W, H, fov_deg) if K is None else np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K: expected shape (3, 3), got {K.shape}")
    boxes3 = _check_boxes(boxes, T, W, H)
    win = config.window
    model_fps = config.rollout.fps

    if frontend == "mediapipe":
        from dnd_jax.data.motion import resample_q
        from dnd_jax.frontends import mediapipe as mp_frontend

        est = mp_frontend.estimate(frames, K=K, fps=fps)  # every frame: its tracker wants them all
        q_kin_all = np.asarray(resample_q(est.q_kin, fps, model_fps), np.float32)
        valid = np.asarray(est.valid, bool)[model_rate_frames(T, fps, model_fps)]
        betas = np.asarray(est.betas, np.float32)
        T = q_kin_all.shape[0]
        step = _clip_step_motion(config)
    else:
        idx = model_rate_frames(T, fps, model_fps)
        crops_all = make_crops(frames, boxes3, config.crop_size, idx)
        T = len(idx)
        valid = np.ones(T, bool)
        step = _clip_step(config)

    if frontend == "mediapipe":
        def run(w0, n, first, carry):
            return step(params, leaves, carry, _windows(q_kin_all, w0, n, win), np.tile(betas, (n, 1)), first)
    else:
        boxes32, K32 = boxes3.astype(np.float32), K.astype(np.float32)

        def run(w0, n, first, carry):
            return step(params, leaves, carry, _windows(crops_all, w0, n, win), _windows(boxes32, w0, n, win), K32, first)
    return _run_windows(run, T, win, valid, model_fps, progress)


def _run_windows(run, T: int, win: int, valid, fps: float, progress: bool) -> Motion:
    """Roll ``run(first window, windows, first, carry) → (carry, flat, layout)`` (``_Step``)
    over the clip's windows in ``clip_chunks``; → Motion."""
    carry = _blank_state_on_device()
    flats, layouts = [], []
    n_windows = -(-T // win)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_windows, desc="windows", unit="win")
    for w0, n in clip_chunks(n_windows):
        carry, flat, layout = run(w0, n, np.asarray(w0 == 0), carry)
        flats.append(flat)  # left on the device: the calls are dispatched without waiting
        layouts.append(layout)
        if bar is not None:
            bar.update(n)
    if bar is not None:
        bar.close()
    # One transfer of one array per call (MOTION_OUTPUTS); on a GPU each fetch is a wait.
    outs = [_unpack(f, lay) for f, lay in zip(jax.device_get(flats), layouts)]

    def cat(name):  # (n, win, ...) per call → frames (T, ...), a copy; the padding at the clip's end dropped
        parts = [o[name].reshape((-1,) + o[name].shape[2:]) for o in outs]
        return parts[0][:T].copy() if len(parts) == 1 else np.concatenate(parts, axis=0)[:T]

    g = cat("g")
    return Motion(
        **{name: cat(name) for name in MOTION_OUTPUTS if name not in ("g", "betas")},
        gravity_cam=9.81 * g / np.maximum(np.linalg.norm(g, axis=-1, keepdims=True), 1e-9),
        betas=np.concatenate([o["betas"] for o in outs]).mean(axis=0), valid=np.asarray(valid, bool), fps=float(fps))


def infer_motion(q_kin, betas, params=None, *, fps: float = 30.0, config: model_lib.ModelConfig | None = None,
                 progress: bool = False) -> Motion:
    """Motion-only mode: a kinematic estimate from any other estimator → physical ``Motion``.

    q_kin (T, 75) camera-frame paper layout (e.g. from HybrIK/4D-Humans converted with
    ``dnd_jax.ik``, or ``frontends.mediapipe``) at ``fps``, betas (10,) our shape space. Same
    windows, carried state and compiled step as ``infer``; q_kin at another rate than the
    model's is resampled to it first (``data.motion.resample_q``) and the ``Motion`` is at the
    model's rate."""
    q_kin = np.asarray(q_kin, np.float32)
    if q_kin.ndim != 2 or q_kin.shape[1] != 75 or q_kin.shape[0] < 1:
        raise ValueError(f"q_kin: expected shape (T, 75) with T ≥ 1, got {q_kin.shape}")
    if not np.all(np.isfinite(q_kin)):
        raise ValueError("q_kin: expected finite values, got NaN or inf")
    betas = np.asarray(betas, np.float32)
    if betas.shape != (10,):
        raise ValueError(f"betas: expected shape (10,), got {betas.shape}")
    _check_fps(fps)
    params, config, leaves = _resolve_params_and_leaves(params, config)
    model_fps = config.rollout.fps
    if fps != model_fps:
        from dnd_jax.data.motion import resample_q

        q_kin = np.asarray(resample_q(q_kin, fps, model_fps), np.float32)
    step = _clip_step_motion(config)
    win = config.window
    T = q_kin.shape[0]

    def run(w0, n, first, carry):
        return step(params, leaves, carry, _windows(q_kin, w0, n, win), np.tile(betas, (n, 1)), first)
    return _run_windows(run, T, win, np.ones(T, bool), model_fps, progress)
