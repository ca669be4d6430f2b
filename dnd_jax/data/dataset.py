"""The embedded default data set: real mocap seen by simulated moving cameras, cut into windows.

``build(out_dir)`` makes it from nothing but the five CMU clips beside the repository
(``../shared/data/mocap/cmu``; DESIGN §7, supplement §D): each clip is retargeted onto our body
(``bvh.load``), labelled with foot contacts (``contacts.from_motion``, §D's 4 cm rule), filmed by
``cameras_per_clip`` random smooth cameras (``camera.simulate_camera``; kinds cycled through
``camera.KINDS`` over the clips × cameras in order), rendered into person-centred crops
(``render.render_crops``, MuJoCo's offscreen renderer) and cut into windows of ``window``
frames. ``load_split`` reads a split back as a ``WindowSet``; ``iterate`` batches it.

Splits are by clip, so that no test motion is seen in training (``DEFAULT_SPLIT``):

=========  ============================  ======================================================
split      clips                         why
=========  ============================  ======================================================
train      01_01, 02_04, 06_10           playground jumps and turns, jumping in place, dribble
                                         walk with turns: 36 s, the widest variety
val        09_01                         running (1.2 s): a gait the test clip does not have
test       07_01                         straight walking (2.6 s): the evaluation's contact-force
                                         plot needs a walking clip never seen in training
=========  ============================  ======================================================

Clips not named in the split mapping (another CMU folder, an AMASS-style folder) are assigned by
``assign_splits``: a seeded permutation of their sorted ids, cut by ``split_fractions``.

Per window (W frames; float32 unless noted; "cam" = the OpenCV camera frame, DESIGN §2):

================  ==============  ============================================================
key               shape           meaning
================  ==============  ============================================================
``q_cam``         (W, 75)         motion in the camera frame (root rotation and translation in
                                  the camera frame, joint angles as in the world), paper layout
``q_world``       (W, 75)         motion in the world (z-up, ground z = 0)
``trans_world``   (W, 3)          world root (pelvis) translation, ``q_world[:, 0:3]``
``R_cam``         (W, 3, 3)       world → camera rotation: ``x_cam = R_cam (x_world − cam_pos)``
``cam_pos``       (W, 3)          camera centre in the world, m
``a_ine``         (W, 3)          camera linear acceleration, camera frame, m/s²
``omega_ine``     (W, 3)          camera angular velocity, camera frame, rad/s
                                  (``R_cam[t+1] = so3_exp(−ω[t] dt) R_cam[t]``, ``camera.py``)
``g_cam``         (W, 3)          gravity in the camera frame, m/s²
``contacts``      (W, 4) bool     L_toe, R_toe, L_heel, R_heel within 4 cm of the ground (§D)
``joints_cam``    (W, 24, 3)      our body's joints (MuJoCo C FK), camera frame, m
``joints_world``  (W, 24, 3)      the same in the world
``sites_world``   (W, 4, 3)       contact sites in the world
``betas``         (10,)           our shape space (``body.py``; not SMPL's)
``K``             (3, 3)          full-frame intrinsics, pixels (OpenCV: pixel centres integer)
``image_size``    (2,) int32      full-frame (width, height), pixels
``boxes``         (W, 3)          person crop box (c_x, c_y, b): a b-pixel square centred at
                                  (c_x, c_y), full-frame pixels (``nets.backbone``'s convention)
``crops``         (W, S, S, 3)    the rendered crops, uint8 RGB (only when rendered)
``clip``          () unicode      clip id, e.g. ``"07_01"``
``kind``          () unicode      camera kind (``camera.KINDS``)
``camera``        () int32        camera index within the clip
``start``         () int32        first frame of the window in the clip (at ``fps``)
================  ==============  ============================================================

Storage (folder ``out_dir``): ``{split}_{k:03d}.npz`` shards, each ``shard_windows`` windows
stacked along a leading axis, plain arrays only (strings as fixed-width unicode; readable with
``allow_pickle=False``), zlib-compressed by default (the crops shrink ≈ 5×); ``manifest.json``
(format, arrays with their shapes and dtypes, splits with their clips and shards, per-clip
sources, seeds and camera kinds, settings, versions, git commit, the CMU licence note and
acknowledgement); ``LICENSE-CMU-mocap.txt``, copied from the clips' folder; a ``README.md``.
The folder is built under a temporary name beside ``out_dir`` and renamed at the end, so a
failure leaves nothing half-written.

Determinism: camera ``k`` of clip ``c`` draws from ``SeedSequence(seed, spawn_key=(crc32(c), k))``,
independent of the other clips, the worker count and the order jobs finish in; shards are
written in the canonical order (split, clip order, camera, start). Rendering through Mesa's
llvmpipe is deterministic for the same inputs: ``tests/test_dataset.py`` checks two quick builds,
one in-process and one over two worker processes, array for array, and the default set built
with 1 and 2 workers was identical too. Not guaranteed: bit equality across machines or
across JAX's precision flag (``bvh.load`` differs by ≈ 2e-7 rad with ``jax_enable_x64`` on or
off).

Workers: ``workers > 1`` runs the clips × cameras over that many *spawned* processes (each with
its own MuJoCo renderer, ``MUJOCO_GL=egl`` unless set, and JAX on the CPU so that sixteen
workers do not each claim the GPU); longest clips are started first.

Measured on this 2-core CPU shared with other jobs (load average 6–9), 2026-12-13:

- default (5 clips, 20 cameras, 256-pixel crops): **171 s in one process**, 243 s with
  ``workers=2`` (llvmpipe already renders on both cores, and each spawned worker pays ≈ 10 s of
  imports and JIT warm-up); 552 windows (train 528, val 8, test 16); 243 MB of compressed
  shards, ≈ 1.8 GB of arrays once loaded (the train crops: 528 × 16 × 256² × 3 bytes);
- ``quick`` (3 clips, 6 cameras, 64-pixel crops): 8–15 s in one process, 19–27 s with 2 workers;
  40 windows (train 28, val 4, test 8).
"""

from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing
import numbers
import os
import platform
import shutil
import subprocess
import tempfile
import time
import zipfile
import zlib
from collections.abc import Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from dnd_jax import constants as C
from dnd_jax.atomic import atomic_path
from dnd_jax.data import amass, bvh, camera, contacts as contacts_mod, render
from dnd_jax.data.motion import MocapMotion

__all__ = [
    "SPLITS", "DEFAULT_SPLIT", "QUICK_CLIPS", "FORMAT", "MANIFEST", "LICENSE_FILE", "CMU_ACKNOWLEDGEMENT",
    "WindowSet", "build", "load_split", "load_manifest", "iterate", "window_spec", "window_starts",
    "assign_splits", "default_cmu_dir", "simulate_sequence", "cut_windows", "make_sample", "SAMPLE_DIR",
]

SPLITS = ("train", "val", "test")
DEFAULT_SPLIT = {"01_01": "train", "02_04": "train", "06_10": "train", "09_01": "val", "07_01": "test"}
QUICK_CLIPS = ("02_04", "07_01", "09_01")  # 4.0 s, 2.6 s, 1.2 s: one clip per split
FORMAT = "dnd_jax.windows/1"
MANIFEST = "manifest.json"
LICENSE_FILE = "LICENSE-CMU-mocap.txt"
CMU_ACKNOWLEDGEMENT = ("The data used in this project was obtained from mocap.cs.cmu.edu. "
                       "The database was created with funding from NSF EIA-0196217.")
REPO_ROOT = Path(__file__).resolve().parents[2]
SAMPLE_DIR = Path(__file__).resolve().parents[1] / "assets" / "sample"
CMU_ENV = "DND_JAX_CMU_DIR"
_CMU_CANDIDATES = (REPO_ROOT.parent / "shared" / "data" / "mocap" / "cmu",
                   REPO_ROOT / "shared" / "data" / "mocap" / "cmu")
_KIND_DTYPE = f"<U{max(len(k) for k in camera.KINDS)}"
_FLOAT = "float32"

# Per-frame keys (leading W), per-window keys (no W), metadata keys — in storage order.
FRAME_KEYS = ("q_cam", "q_world", "trans_world", "R_cam", "cam_pos", "a_ine", "omega_ine", "g_cam",
              "contacts", "joints_cam", "joints_world", "sites_world", "boxes", "crops")
STATIC_KEYS = ("betas", "K", "image_size")
META_KEYS = ("clip", "kind", "camera", "start")


# ---------------------------------------------------------------------------------------------
# Array layout


def window_spec(window: int, crop_size: int, rendered: bool, clip_dtype: str = "<U16") -> dict:
    """Name → (per-window shape, dtype string) of every stored array (module docstring)."""
    W, S = int(window), int(crop_size)
    spec = {
        "q_cam": ((W, C.NQ), _FLOAT),
        "q_world": ((W, C.NQ), _FLOAT),
        "trans_world": ((W, 3), _FLOAT),
        "R_cam": ((W, 3, 3), _FLOAT),
        "cam_pos": ((W, 3), _FLOAT),
        "a_ine": ((W, 3), _FLOAT),
        "omega_ine": ((W, 3), _FLOAT),
        "g_cam": ((W, 3), _FLOAT),
        "contacts": ((W, C.N_CONTACTS), "bool"),
        "joints_cam": ((W, C.N_JOINTS, 3), _FLOAT),
        "joints_world": ((W, C.N_JOINTS, 3), _FLOAT),
        "sites_world": ((W, C.N_CONTACTS, 3), _FLOAT),
        "boxes": ((W, 3), _FLOAT),
    }
    if rendered:
        spec["crops"] = ((W, S, S, 3), "uint8")
    spec.update({
        "betas": ((10,), _FLOAT),
        "K": ((3, 3), _FLOAT),
        "image_size": ((2,), "int32"),
        "clip": ((), clip_dtype),
        "kind": ((), _KIND_DTYPE),
        "camera": ((), "int32"),
        "start": ((), "int32"),
    })
    return spec


def window_starts(n_frames: int, window: int, stride: int) -> np.ndarray:
    """First frames of the windows of a clip: 0, stride, 2·stride, … while a whole window fits.

    Returns (n,) int; empty when the clip is shorter than a window."""
    if n_frames < window:
        return np.zeros(0, np.int64)
    return np.arange(0, n_frames - window + 1, stride, dtype=np.int64)


def _corners_to_centre(boxes: np.ndarray) -> np.ndarray:
    """Square boxes (T, 4) (x0, y0, x1, y1) → (T, 3) (c_x, c_y, b)."""
    x0, y0, x1, y1 = (boxes[:, i] for i in range(4))
    return np.stack([0.5 * (x0 + x1), 0.5 * (y0 + y1), x1 - x0], axis=1)


# ---------------------------------------------------------------------------------------------
# One clip seen by one camera


def simulate_sequence(motion: MocapMotion, kind: str, rng, *, labels=None, crop_size: int = 256,
                      render_crops: bool = True, intrinsics: camera.Intrinsics | None = None,
                      config: camera.TrajectoryConfig = camera.TrajectoryConfig(), samples: int = 4,
                      box_scale: float = 1.3) -> tuple[dict, camera.CameraTrack]:
    """A whole clip filmed by one random camera: every per-frame array of the module docstring.

    motion   world-frame clip (T frames)
    kind     camera kind (``camera.KINDS``)
    rng      ``np.random.Generator`` or int seed for ``camera.simulate_camera``
    labels   (T, 4) bool contact labels (default: ``contacts.from_motion(motion)``)
    crop_size, samples, box_scale  crops (``render.render_crops``; ``samples``: multisampling)

    Returns (arrays, track): arrays holds the FRAME_KEYS (T, ...) and STATIC_KEYS in float64
    (crops uint8), track the ``camera.CameraTrack``. The camera must keep all 24 joints and 4
    contact sites in view (``camera.simulate_camera`` redraws until it does)."""
    if not isinstance(motion, MocapMotion):
        raise TypeError(f"motion: expected a MocapMotion, got {type(motion).__name__}")
    kin = motion.kinematics()
    T = motion.n_frames
    if labels is None:
        labels = contacts_mod.from_motion(motion).labels
    labels = np.asarray(labels, bool)
    if labels.shape != (T, C.N_CONTACTS):
        raise ValueError(f"labels: expected shape ({T}, {C.N_CONTACTS}), got {labels.shape}")
    points = np.concatenate([kin.joints, kin.sites], axis=1)  # (T, 28, 3)
    track = camera.simulate_camera(motion.trans, motion.fps, kind, rng, joints_world=points,
                                   intrinsics=intrinsics, config=config)
    K = track.intrinsics
    out = {
        "q_cam": camera.world_to_camera(motion.q, track),
        "q_world": motion.q,
        "trans_world": motion.trans,
        "R_cam": track.R_cam,
        "cam_pos": track.c,
        "a_ine": track.a_ine,
        "omega_ine": track.omega_ine,
        "g_cam": track.g_cam,
        "contacts": labels,
        "joints_cam": camera.world_to_camera_points(kin.joints, track),
        "joints_world": kin.joints,
        "sites_world": kin.sites,
        "betas": motion.betas,
        "K": K.matrix,
        "image_size": np.array([K.width, K.height], np.int32),
    }
    if render_crops:
        with render.SceneRenderer(render.body_model(motion.betas), crop_size, crop_size, samples=samples) as r:
            crops, corners = render.render_crops(motion.q, motion.betas, track, crop_size, box_scale, renderer=r)
        out["crops"] = crops
    else:
        corners = render.crop_boxes(motion.q, motion.betas, track, box_scale)
    out["boxes"] = _corners_to_centre(corners)
    return out, track


def cut_windows(arrays: dict, starts, window: int, spec: dict, meta: dict) -> dict:
    """Stack windows ``[s, s + window)`` of a sequence (``simulate_sequence``) in storage dtypes.

    arrays: FRAME_KEYS (T, ...) and STATIC_KEYS; starts (n,); meta: clip, kind, camera.
    Returns name → (n, *spec shape) for every key of ``spec``."""
    starts = np.asarray(starts, np.int64)
    n = len(starts)
    idx = starts[:, None] + np.arange(window)[None]  # (n, W)
    out = {}
    for name, (shape, dtype) in spec.items():
        if name in FRAME_KEYS:
            value = np.asarray(arrays[name])[idx]
        elif name in STATIC_KEYS:
            value = np.broadcast_to(np.asarray(arrays[name]), (n,) + shape)
        elif name == "start":
            value = starts
        else:
            value = np.full(n, meta[name])
        out[name] = np.ascontiguousarray(value, dtype=np.dtype(dtype)).reshape((n,) + shape)
    return out


@dataclasses.dataclass(frozen=True)
class _Job:
    """One clip × camera: everything a worker needs (picklable, no renderer)."""

    order: int             # canonical position (split, clip order, camera)
    clip: str
    q: np.ndarray          # (T, 75) world
    betas: np.ndarray      # (10,)
    fps: float
    source: str
    labels: np.ndarray     # (T, 4) bool
    camera: int
    kind: str
    seed: tuple            # (entropy, (crc32(clip), camera))
    starts: np.ndarray     # (n,)
    window: int
    crop_size: int
    render: bool
    samples: int
    box_scale: float
    config: camera.TrajectoryConfig
    spec: dict


def _run_job(job: _Job) -> dict:
    """Film, render and cut one clip × camera; name the clip and camera in any error."""
    motion = MocapMotion.create(job.q, job.betas, fps=job.fps, source=job.source)
    rng = np.random.default_rng(np.random.SeedSequence(job.seed[0], spawn_key=job.seed[1]))
    try:
        arrays, _ = simulate_sequence(motion, job.kind, rng, labels=job.labels, crop_size=job.crop_size,
                                      render_crops=job.render, config=job.config, samples=job.samples,
                                      box_scale=job.box_scale)
    except Exception as err:
        raise RuntimeError(f"clip {job.clip} ({job.source}), camera {job.camera} ({job.kind}): "
                           f"{type(err).__name__}: {err}") from None  # a plain message crosses processes
    return cut_windows(arrays, job.starts, job.window, job.spec,
                       {"clip": job.clip, "kind": job.kind, "camera": job.camera})


# ---------------------------------------------------------------------------------------------
# Sources and splits


def default_cmu_dir() -> Path:
    """The folder of the five CMU clips: ``$DND_JAX_CMU_DIR``, else ``shared/data/mocap/cmu``
    beside the repository (or inside it, as on the GPU machine's copy)."""
    env = os.environ.get(CMU_ENV)
    candidates = (Path(env),) if env else _CMU_CANDIDATES
    for c in candidates:
        if c.is_dir() and any(c.glob("*.bvh")):
            return c
    raise FileNotFoundError(f"CMU clips: no folder with .bvh files at {', '.join(map(str, candidates))}; "
                            f"pass cmu_dir (--cmu DIR) or set {CMU_ENV}")


def assign_splits(ids: Sequence[str], split: Mapping[str, str] | None = None,
                  fractions: tuple[float, float, float] = (0.8, 0.1, 0.1), seed: int = 0) -> dict[str, str]:
    """Clip id → split. Ids in ``split`` keep theirs; the others, sorted and permuted by ``seed``,
    fill train, val, test by ``fractions`` (rounded; with ≥ 3 such clips every split with a
    positive fraction gets at least one)."""
    split = dict(split or {})
    for k, v in split.items():
        if v not in SPLITS:
            raise ValueError(f"split: expected values in {SPLITS}, got {v!r} for clip {k!r}")
    f = np.asarray(fractions, np.float64)
    if f.shape != (3,) or np.any(f < 0) or not np.isclose(f.sum(), 1.0):
        raise ValueError(f"fractions: expected three non-negative fractions (train, val, test) "
                         f"summing to 1, got {fractions}")
    rest = sorted(i for i in ids if i not in split)
    n = len(rest)
    counts = [int(math.floor(n * x + 0.5)) for x in f[1:]]
    if n >= 3:
        counts = [max(c, 1) if x > 0 else c for c, x in zip(counts, f[1:])]
    n_val, n_test = counts
    n_val = min(n_val, n)
    n_test = min(n_test, n - n_val)
    perm = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0x5B117,))).permutation(n)
    out = {i: split[i] for i in ids if i in split}
    for rank, j in enumerate(perm):
        out[rest[j]] = "val" if rank < n_val else "test" if rank < n_val + n_test else "train"
    return out


@dataclasses.dataclass(frozen=True)
class _Clip:
    id: str
    motion: MocapMotion
    path: Path
    dataset: str           # "CMU" or "AMASS-format"


def _bvh_paths(clips, cmu_dir) -> list[Path]:
    if clips is None:
        folder = Path(cmu_dir) if cmu_dir is not None else default_cmu_dir()
        if not folder.is_dir():
            raise FileNotFoundError(f"cmu_dir: {folder} is not a directory")
        paths = sorted(folder.glob("*.bvh"))
        if not paths:
            raise FileNotFoundError(f"cmu_dir: no .bvh files in {folder}")
        return paths
    paths = []
    for c in clips:
        p = Path(c)
        if not p.suffix and cmu_dir is not None:
            p = Path(cmu_dir) / f"{c}.bvh"
        elif not p.suffix:
            p = default_cmu_dir() / f"{c}.bvh"
        if not p.is_file():
            raise FileNotFoundError(f"clips: {p} does not exist")
        paths.append(p)
    return paths


def _load_clips(bvh_paths: list[Path], amass_dir, fps: float) -> list[_Clip]:
    out = [_Clip(p.stem, bvh.load(p, fps), p, "CMU") for p in bvh_paths]
    if amass_dir is not None:
        folder = Path(amass_dir)
        motions = amass.load_folder(folder, fps)
        files = sorted(p for p in folder.rglob("*.npz") if p.name != "shape.npz")  # load_folder's order
        if len(files) != len(motions):
            raise RuntimeError(f"amass_dir: {len(motions)} motions for {len(files)} files in {folder}")
        for p, m in zip(files, motions):
            out.append(_Clip("amass/" + p.relative_to(folder).with_suffix("").as_posix(), m, p, "AMASS-format"))
    if not out:
        raise ValueError("clips: no motion to build from (no BVH clips and no amass_dir)")
    ids = [c.id for c in out]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise ValueError(f"clips: clip ids must be unique, got duplicates {dup}")
    return out


def _licence(bvh_paths: list[Path]) -> Path | None:
    """The CMU licence file beside the clips, else the copy shipped with the sample."""
    for folder in dict.fromkeys(p.parent for p in bvh_paths):
        if (folder / LICENSE_FILE).is_file():
            return folder / LICENSE_FILE
    shipped = SAMPLE_DIR / LICENSE_FILE
    return shipped if shipped.is_file() else None


def _acknowledgement(licence: Path | None) -> str:
    """The acknowledgement paragraph of the licence file (the lines after its heading)."""
    if licence is None:
        return CMU_ACKNOWLEDGEMENT
    lines = licence.read_text(encoding="utf-8").splitlines()
    heads = [i for i, s in enumerate(lines) if s.strip().lower().startswith("acknowledgement to keep")]
    if not heads:
        return CMU_ACKNOWLEDGEMENT
    body = []
    for s in lines[heads[0] + 1:]:
        if not s.strip():
            break
        body.append(s.strip())
    return " ".join(body) or CMU_ACKNOWLEDGEMENT


def _git_commit() -> dict:
    try:
        head = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "HEAD"], capture_output=True,
                              text=True, timeout=10)
        dirty = subprocess.run(["git", "-C", str(REPO_ROOT), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):  # no git here: the manifest says so
        return {"commit": None, "dirty": None}
    if head.returncode != 0:
        return {"commit": None, "dirty": None}
    return {"commit": head.stdout.strip(), "dirty": bool(dirty.stdout.strip()) if dirty.returncode == 0 else None}


def _versions() -> dict:
    import jax
    import mujoco
    return {"python": platform.python_version(), "numpy": np.__version__, "jax": jax.__version__,
            "mujoco": mujoco.__version__, "platform": platform.platform()}


# ---------------------------------------------------------------------------------------------
# Writing


class _ShardWriter:
    """Buffers one split's windows and writes ``{split}_{k:03d}.npz`` every ``size`` windows."""

    def __init__(self, folder: Path, split: str, size: int, compress: bool):
        self.folder, self.split, self.size, self.compress = folder, split, size, compress
        self.buffer: list[dict] = []
        self.n_buffered = 0
        self.shards: list[dict] = []

    def add(self, windows: dict) -> None:
        n = len(windows["start"])
        if n == 0:
            return
        self.buffer.append(windows)
        self.n_buffered += n
        while self.n_buffered >= self.size:
            self._write(self.size)

    def close(self) -> None:
        if self.n_buffered:
            self._write(self.n_buffered)

    def _write(self, n: int) -> None:
        merged = {k: np.concatenate([b[k] for b in self.buffer]) for k in self.buffer[0]}
        head = {k: v[:n] for k, v in merged.items()}
        tail = {k: v[n:] for k, v in merged.items()}
        name = f"{self.split}_{len(self.shards):03d}.npz"
        (np.savez_compressed if self.compress else np.savez)(self.folder / name, **head)
        self.shards.append({"file": name, "windows": int(n)})
        self.n_buffered -= n
        self.buffer = [tail] if self.n_buffered else []


def _readme(manifest: dict) -> str:
    rows = "\n".join(f"| `{k}` | {tuple(v['shape'])} | {v['dtype']} |" for k, v in manifest["arrays"].items())
    splits = manifest["splits"]
    counts = ", ".join(f"{s}: {splits[s]['windows']} windows ({', '.join(splits[s]['clips']) or '—'})"
                       for s in SPLITS)
    return (f"# dnd_jax window data set\n\nMade by `dnd_jax.data.dataset.build` (format `{manifest['format']}`): "
            f"real motion capture on our body, filmed by simulated moving cameras, {manifest['window']} frames "
            f"per window at {manifest['fps']} fps. {counts}.\n\nRead with "
            f"`dnd_jax.data.dataset.load_split(folder, split)`; every shard is a plain `.npz` "
            f"(`numpy.load(..., allow_pickle=False)`), windows stacked on the first axis:\n\n"
            f"| key | shape per window | dtype |\n|---|---|---|\n{rows}\n\n"
            f"Shapes, frames and units: the docstring of `dnd_jax/data/dataset.py`; settings, seeds and sources: "
            f"`manifest.json`.\n\n## Licence of the motion data\n\nThe motions are recordings from the CMU "
            f"Graphics Lab Motion Capture Database; terms in `{LICENSE_FILE}` (keep it with any copy).\n\n"
            f"{manifest['licence']['acknowledgement']}\n")


def _check_positive_int(name: str, v, minimum: int = 1) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < minimum:
        raise ValueError(f"{name}: expected an integer ≥ {minimum}, got {v!r}")
    return int(v)


def _strides(stride, window: int) -> dict[str, int]:
    if stride is None:
        return {"train": max(window // 2, 1), "val": window, "test": window}
    if isinstance(stride, Mapping):
        unknown = set(stride) - set(SPLITS)
        if unknown:
            raise ValueError(f"stride: expected keys in {SPLITS}, got {sorted(unknown)}")
        base = _strides(None, window)
        base.update({k: _check_positive_int(f"stride[{k!r}]", v) for k, v in stride.items()})
        return base
    s = _check_positive_int("stride", stride)
    return {k: s for k in SPLITS}


def _plan_jobs(loaded: list[_Clip], assignment: dict, strides: dict, cameras_per_clip: int,
               kinds: tuple[str, ...], seed: int, common: dict) -> tuple[list[_Job], dict]:
    """The clips × cameras in canonical order (split, clip order, camera), and per-clip manifest
    entries. Camera k of the i-th clip is of kind ``kinds[(i · cameras_per_clip + k) % len(kinds)]``."""
    jobs, info = [], {}
    for i, clip in enumerate(loaded):
        sp = assignment[clip.id]
        labels = contacts_mod.from_motion(clip.motion).labels  # (T, 4), one ground plane per clip
        starts = window_starts(clip.motion.n_frames, common["window"], strides[sp])
        cams = []
        for k in range(cameras_per_clip):
            kind = kinds[(i * cameras_per_clip + k) % len(kinds)]
            key = (zlib.crc32(clip.id.encode()), k)
            cams.append({"index": k, "kind": kind, "seed": {"entropy": int(seed), "spawn_key": list(key)}})
            jobs.append(_Job(order=-1, clip=clip.id, q=clip.motion.q, betas=clip.motion.betas,
                             fps=clip.motion.fps, source=clip.motion.source, labels=labels, camera=k,
                             kind=kind, seed=(int(seed), key), starts=starts, **common))
        info[clip.id] = {
            "id": clip.id, "split": sp, "dataset": clip.dataset, "file": clip.path.name,
            "source": clip.motion.source, "frames": clip.motion.n_frames,
            "seconds": round(clip.motion.duration, 4), "betas": [float(b) for b in clip.motion.betas],
            "windows_per_camera": int(len(starts)), "windows": int(len(starts)) * cameras_per_clip,
            "cameras": cams,
        }
    position = {c.id: i for i, c in enumerate(loaded)}
    jobs.sort(key=lambda j: (SPLITS.index(assignment[j.clip]), position[j.clip], j.camera))
    return [dataclasses.replace(j, order=n) for n, j in enumerate(jobs)], info


def _move_into_place(tmp: Path, out_dir: Path) -> None:
    """Rename the finished folder to ``out_dir``; an existing one is moved aside first, then removed."""
    if not out_dir.exists():
        os.replace(tmp, out_dir)
        return
    old = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f".{out_dir.name}.old-"))
    os.replace(out_dir, old / "data")
    os.replace(tmp, out_dir)
    shutil.rmtree(old, ignore_errors=True)


def build(out_dir, *, clips=None, cmu_dir=None, amass_dir=None, fps: float = 30.0, window: int = 16,
          stride=None, cameras_per_clip: int | None = None, kinds: Sequence[str] = camera.KINDS,
          crop_size: int | None = None, render: bool = True, samples: int = 4, box_scale: float = 1.3,
          seed: int = 0, split: Mapping[str, str] | None = None,
          split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1), workers: int = 1,
          quick: bool = False, shard_windows: int = 64, compress: bool = True, overwrite: bool = False,
          camera_config: camera.TrajectoryConfig = camera.TrajectoryConfig(), progress: bool = True) -> Path:
    """Build the window data set into ``out_dir`` (module docstring). Returns its path.

    clips             BVH files (paths, or ids such as ``"07_01"`` looked up in ``cmu_dir``);
                      None: every ``.bvh`` in ``cmu_dir`` (``QUICK_CLIPS`` with ``quick``)
    cmu_dir           folder of CMU clips (default ``default_cmu_dir()``)
    amass_dir         an AMASS-style folder of ``.npz`` motions, added to the clips (ids
                      ``amass/<relative path>``, split by file)
    fps, window       frame rate of the windows, frames per window
    stride            int, {split: int}, or None: window // 2 for train, window for val and test
    cameras_per_clip  cameras per clip (None: 4; 2 with ``quick``)
    kinds             camera kinds, cycled over clips × cameras in order
    crop_size         crop side S, pixels (None: 256; 64 with ``quick``)
    render            render crops (False: everything but ``crops``)
    samples           multisampling of the renderer (4: anti-aliased; 0: ≈ 3× faster)
    seed              every random draw derives from it (module docstring)
    split             clip id → split, overriding ``DEFAULT_SPLIT``; other clips by ``assign_splits``
    workers           processes over clips × cameras (1: in this process)
    quick             the small test set: ``QUICK_CLIPS`` (one short clip per split), 2 cameras,
                      64-pixel crops
    shard_windows     windows per shard file
    compress          zlib-compress the shards (``np.savez_compressed``)
    overwrite         replace an existing ``out_dir`` (else FileExistsError)
    camera_config     ranges of the random cameras (``camera.TrajectoryConfig``)
    """
    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise FileExistsError(f"out_dir: {out_dir} exists; pass overwrite=True (--overwrite) to replace it")
    if isinstance(fps, bool) or not (isinstance(fps, numbers.Real) and math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps: expected a positive frame rate, got {fps!r}")
    window = _check_positive_int("window", window, 2)
    strides = _strides(stride, window)
    cameras_per_clip = _check_positive_int("cameras_per_clip", cameras_per_clip if cameras_per_clip is not None
                                           else (2 if quick else 4))
    crop_size = _check_positive_int("crop_size", crop_size if crop_size is not None else (64 if quick else 256), 8)
    workers = _check_positive_int("workers", workers)
    shard_windows = _check_positive_int("shard_windows", shard_windows)
    kinds = tuple(kinds)
    bad = [k for k in kinds if k not in camera.KINDS]
    if not kinds or bad:
        raise ValueError(f"kinds: expected a non-empty sequence of {camera.KINDS}, got {kinds}")
    if quick and clips is None:
        clips = QUICK_CLIPS
    split_map = dict(DEFAULT_SPLIT)
    split_map.update(split or {})

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f".{out_dir.name}.building-"))
    try:
        tmp.chmod(0o755)  # mkdtemp makes it private; the data set is not
        bvh_paths = _bvh_paths(clips, cmu_dir)
        loaded = _load_clips(bvh_paths, amass_dir, float(fps))
        assignment = assign_splits([c.id for c in loaded], {k: v for k, v in split_map.items()
                                                            if k in {c.id for c in loaded}},
                                   split_fractions, seed)
        clip_dtype = f"<U{max(max(len(c.id) for c in loaded), 1)}"
        spec = window_spec(window, crop_size, render, clip_dtype)

        jobs, clip_info = _plan_jobs(loaded, assignment, strides, cameras_per_clip, kinds, seed, dict(
            window=window, crop_size=crop_size, render=bool(render), samples=int(samples),
            box_scale=float(box_scale), config=camera_config, spec=spec))
        writers = {s: _ShardWriter(tmp, s, shard_windows, compress) for s in SPLITS}
        bar = tqdm(total=len(jobs), desc="make_data", unit="camera", disable=not progress)
        try:
            for job, windows in _run_jobs(jobs, workers, bar):
                writers[assignment[job.clip]].add(windows)
        finally:
            bar.close()
        for w in writers.values():
            w.close()

        licence = _licence(bvh_paths)
        if licence is not None:
            shutil.copyfile(licence, tmp / LICENSE_FILE)
        manifest = {
            "format": FORMAT,
            "created_by": "dnd_jax.data.dataset.build",
            "fps": float(fps), "window": window, "stride": strides, "cameras_per_clip": cameras_per_clip,
            "camera_kinds": list(kinds), "crop_size": crop_size, "rendered": bool(render), "samples": int(samples),
            "box_scale": float(box_scale), "image_size": [camera_config.width, camera_config.height],
            "camera_config": dataclasses.asdict(camera_config), "seed": int(seed),
            "rng": "camera k of clip c: numpy SeedSequence(seed, spawn_key=(crc32(c), k))",
            "quick": bool(quick), "compressed": bool(compress), "shard_windows": shard_windows,
            "arrays": {k: {"shape": list(s), "dtype": d} for k, (s, d) in spec.items()},
            "splits": {s: {"clips": [c.id for c in loaded if assignment[c.id] == s],
                           "windows": sum(x["windows"] for x in writers[s].shards),
                           "shards": writers[s].shards} for s in SPLITS},
            "clips": [clip_info[c.id] for c in loaded],
            "licence": {"file": LICENSE_FILE if licence is not None else None,
                        "source": "CMU Graphics Lab Motion Capture Database, http://mocap.cs.cmu.edu/",
                        "note": "Free for research; may be included in products but not resold, even converted. "
                                "Keep the licence file and this acknowledgement with any copy.",
                        "acknowledgement": _acknowledgement(licence)},
            "git": _git_commit(), "versions": _versions(),
            "build_seconds": round(time.perf_counter() - t_start, 2), "workers": workers,
        }
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")
        (tmp / "README.md").write_text(_readme(manifest), encoding="utf-8")
        _move_into_place(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def _run_jobs(jobs: list[_Job], workers: int, bar) -> Iterator[tuple[_Job, dict]]:
    """Yield (job, windows) in the jobs' order; with workers > 1 computed by spawned processes."""
    if workers == 1 or len(jobs) <= 1:
        for job in jobs:
            windows = _run_job(job)
            bar.update(1)
            yield job, windows
        return
    env = {"JAX_PLATFORMS": "cpu", "XLA_PYTHON_CLIENT_PREALLOCATE": "false",
           "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)  # spawned children copy the environment when they start
    try:
        # concurrent.futures, not multiprocessing.Pool: a worker that dies (a crash in the GL
        # driver) breaks the pool with an error instead of hanging the build.
        pool = ProcessPoolExecutor(min(workers, len(jobs)), mp_context=multiprocessing.get_context("spawn"))
        longest_first = sorted(jobs, key=lambda j: -j.q.shape[0])
        pending = {}
        for j in longest_first:
            pending[j.order] = pool.submit(_run_job, j)
            pending[j.order].add_done_callback(lambda _: bar.update(1))
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    try:
        for job in jobs:
            yield job, pending.pop(job.order).result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


# ---------------------------------------------------------------------------------------------
# Reading


@dataclasses.dataclass(frozen=True)
class WindowSet:
    """One split, every window stacked (N windows; shapes per window in the module docstring).

    Arrays are numpy, as stored (float32, bool, uint8, int32, unicode); ``crops`` is None when
    the set was built without rendering. ``path``, ``split``, ``fps``, ``window``, ``crop_size``
    describe it."""

    q_cam: np.ndarray          # (N, W, 75)
    q_world: np.ndarray        # (N, W, 75)
    trans_world: np.ndarray    # (N, W, 3)
    R_cam: np.ndarray          # (N, W, 3, 3)
    cam_pos: np.ndarray        # (N, W, 3)
    a_ine: np.ndarray          # (N, W, 3)
    omega_ine: np.ndarray      # (N, W, 3)
    g_cam: np.ndarray          # (N, W, 3)
    contacts: np.ndarray       # (N, W, 4) bool
    joints_cam: np.ndarray     # (N, W, 24, 3)
    joints_world: np.ndarray   # (N, W, 24, 3)
    sites_world: np.ndarray    # (N, W, 4, 3)
    boxes: np.ndarray          # (N, W, 3) (c_x, c_y, b)
    crops: np.ndarray | None   # (N, W, S, S, 3) uint8
    betas: np.ndarray          # (N, 10)
    K: np.ndarray              # (N, 3, 3)
    image_size: np.ndarray     # (N, 2) int32
    clip: np.ndarray           # (N,) unicode
    kind: np.ndarray           # (N,) unicode
    camera: np.ndarray         # (N,) int32
    start: np.ndarray          # (N,) int32
    path: str = ""
    split: str = ""
    fps: float = 30.0
    window: int = 16
    crop_size: int = 0

    def __len__(self) -> int:
        return int(self.start.shape[0])

    def arrays(self) -> dict[str, np.ndarray]:
        """Name → stacked array of every stored key (``crops`` left out when absent)."""
        names = FRAME_KEYS + STATIC_KEYS + META_KEYS
        return {k: getattr(self, k) for k in names if getattr(self, k) is not None}

    def take(self, index) -> dict[str, np.ndarray]:
        """The windows at ``index`` (int array (B,)): name → (B, ...)."""
        index = np.asarray(index)
        return {k: v[index] for k, v in self.arrays().items()}


def load_manifest(folder) -> dict:
    """The checked ``manifest.json`` of a data set folder (ValueError naming the file)."""
    folder = Path(folder)
    path = folder / MANIFEST
    if not folder.is_dir():
        raise FileNotFoundError(f"folder: {folder} is not a directory")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no manifest; is {folder} a dataset.build folder?")
    try:
        m = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise ValueError(f"{path}: expected format {FORMAT!r}, got {m.get('format') if isinstance(m, dict) else m!r}")
    for key in ("arrays", "splits", "fps", "window", "crop_size"):
        if key not in m:
            raise ValueError(f"{path}: missing key {key!r}")
    for s, entry in m["splits"].items():
        if not isinstance(entry, dict) or "shards" not in entry or "windows" not in entry:
            raise ValueError(f"{path}: split {s!r} needs 'shards' and 'windows'")
        if sum(int(sh["windows"]) for sh in entry["shards"]) != int(entry["windows"]):
            raise ValueError(f"{path}: split {s!r} lists {entry['windows']} windows but its shards hold "
                             f"{sum(int(sh['windows']) for sh in entry['shards'])}")
    return m


def load_split(folder, split: str) -> WindowSet:
    """Every window of ``split`` ('train', 'val' or 'test') of a ``build`` folder, stacked.

    Checks each shard against the manifest (present, the listed keys, shapes, dtypes and window
    count); errors name the file."""
    folder = Path(folder)
    m = load_manifest(folder)
    if split not in m["splits"]:
        raise ValueError(f"split: expected one of {sorted(m['splits'])} ({folder / MANIFEST}), got {split!r}")
    spec = {k: (tuple(v["shape"]), np.dtype(v["dtype"])) for k, v in m["arrays"].items()}
    parts: dict[str, list[np.ndarray]] = {k: [] for k in spec}
    for shard in m["splits"][split]["shards"]:
        path = folder / shard["file"]
        if not path.is_file():
            raise FileNotFoundError(f"{path}: shard listed in {folder / MANIFEST} is missing")
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
            raise ValueError(f"{path}: unreadable shard ({err})") from None
        n = int(shard["windows"])
        for k, (shape, dtype) in spec.items():
            if k not in data:
                raise ValueError(f"{path}: missing array {k!r}")
            a = data[k]
            if a.shape != (n,) + shape or a.dtype != dtype:
                raise ValueError(f"{path}: array {k!r} expected shape {(n,) + shape} {dtype}, "
                                 f"got {a.shape} {a.dtype}")
            parts[k].append(a)
    arrays = {k: (np.concatenate(v) if v else np.zeros((0,) + spec[k][0], spec[k][1])) for k, v in parts.items()}
    return WindowSet(**{k: arrays.get(k) for k in FRAME_KEYS + STATIC_KEYS + META_KEYS},
                     path=str(folder), split=split, fps=float(m["fps"]), window=int(m["window"]),
                     crop_size=int(m["crop_size"]) if m.get("rendered", True) else 0)


def iterate(windowset: WindowSet, batch_size: int, rng=None, shuffle: bool = True,
            drop_last: bool = True) -> Iterator[dict[str, np.ndarray]]:
    """One epoch of batches: dicts name → (B, ...) (``WindowSet.take``).

    rng: ``np.random.Generator`` or int seed (used when ``shuffle``); ``drop_last`` drops a final
    batch smaller than ``batch_size``."""
    if not isinstance(windowset, WindowSet):
        raise TypeError(f"windowset: expected a WindowSet, got {type(windowset).__name__}")
    batch_size = _check_positive_int("batch_size", batch_size)
    n = len(windowset)
    if shuffle:
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
        order = gen.permutation(n)
    else:
        order = np.arange(n)
    stop = n - n % batch_size if drop_last else n
    for i in range(0, stop, batch_size):
        yield windowset.take(order[i:i + batch_size])


# ---------------------------------------------------------------------------------------------
# The bundled sample (README's main job)


def _save_npz_atomic(path: Path, arrays: dict) -> Path:
    """``np.savez_compressed`` to a temporary file beside ``path``, then rename (``atomic_path``)."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    return path


def make_sample(out_dir=SAMPLE_DIR, *, clip: str = "07_01", cmu_dir=None, n_frames: int = 64,
                size: tuple[int, int] = (320, 240), fovy_deg: float = 55.0, kind: str = "handheld",
                seed: int = 0, fps: float = 30.0,
                config: camera.TrajectoryConfig = camera.TrajectoryConfig(distance_m=(2.5, 3.0))) -> dict:
    """The bundled sample: ``walk_sample.mp4`` (``n_frames`` of ``clip`` seen by a ``kind``
    camera, full frames of ``size`` (W, H)), ``walk_sample_gt.npz`` (its ground truth: the
    per-frame keys of the module docstring with T frames instead of W, plus ``fps``, ``clip``,
    ``kind``, ``source``), ``LICENSE-CMU-mocap.txt`` and a ``README.md`` note. Returns the paths."""
    from dnd_jax import video  # noqa: PLC0415 — only here

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = (Path(cmu_dir) if cmu_dir is not None else default_cmu_dir()) / f"{clip}.bvh"
    motion = bvh.load(path, fps)
    if motion.n_frames < n_frames:
        raise ValueError(f"n_frames: {path} has {motion.n_frames} frames at {fps} fps, asked for {n_frames}")
    labels = contacts_mod.from_motion(motion).labels[:n_frames]  # the plane fitted over the whole clip
    part = motion.slice(0, n_frames)
    K = camera.Intrinsics.from_fov(fovy_deg, int(size[0]), int(size[1]))
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(zlib.crc32(clip.encode()),)))
    arrays, track = simulate_sequence(part, kind, rng, labels=labels, render_crops=False, intrinsics=K,
                                      config=config)
    with render.SceneRenderer(render.body_model(part.betas), K.width, K.height) as r:
        frames = render.render_motion(part.q, part.betas, track, renderer=r)
    spec = window_spec(n_frames, 0, False)
    gt = {k: np.asarray(arrays[k], dtype=np.dtype(spec[k][1])) for k in FRAME_KEYS + STATIC_KEYS if k in arrays}
    gt.update(fps=np.asarray(fps), clip=np.asarray(clip), kind=np.asarray(kind), source=np.asarray(part.source),
              start=np.asarray(0, np.int32))
    paths = {"video": video.write_video(out_dir / "walk_sample.mp4", frames, fps)}
    paths["gt"] = _save_npz_atomic(out_dir / "walk_sample_gt.npz", gt)
    licence = _licence([path])
    if licence is not None and licence.resolve() != (out_dir / LICENSE_FILE).resolve():
        shutil.copyfile(licence, out_dir / LICENSE_FILE)
    paths["licence"] = out_dir / LICENSE_FILE
    note = (f"# Bundled sample\n\n`walk_sample.mp4`: frames 0–{n_frames - 1} of CMU clip {clip} "
            f"(`{part.source}`, walking), retargeted onto the dnd_jax body and rendered by MuJoCo through a "
            f"simulated {kind} camera ({size[0]}×{size[1]}, {fovy_deg:g}° vertical field of view, {fps:g} fps, "
            f"seed {seed}). `walk_sample_gt.npz`: its ground truth (camera- and world-frame motion, camera "
            f"pose, a_ine, ω_ine, g, joints, contact labels, intrinsics K, person boxes (c_x, c_y, b), betas; "
            f"shapes and frames as in `dnd_jax/data/dataset.py`). Made by `dnd_jax.data.dataset.make_sample()`.\n\n"
            f"The motion is from the CMU Graphics Lab Motion Capture Database; terms in `{LICENSE_FILE}` "
            f"(keep it with any copy).\n\n{_acknowledgement(licence)}\n")
    (out_dir / "README.md").write_text(note, encoding="utf-8")
    paths["note"] = out_dir / "README.md"
    return paths
