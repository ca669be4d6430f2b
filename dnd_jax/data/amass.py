"""AMASS-format motion (``.npz``) ↔ ``MocapMotion``.

An AMASS file holds ``poses`` (T, ≥ 72) axis-angle, ``trans`` (T, 3), ``betas`` (≥ 10) and
``mocap_framerate`` (newer releases: ``mocap_frame_rate``). What carries over, and what not:

- **Rotations carry over as they are.** AMASS's world is z-up; its root orientation turns SMPL's
  y-up body frame into that world, and our body frames are SMPL's canonical frames (``body.py``),
  so ``poses[:, 3i:3i+3]`` is our joint i's rotation relative to its parent (root: to the
  world). Each is converted to paper Euler angles, continuous along time.
- **Which columns are the 24 SMPL joints.** ``layout="smpl"``: the first 72 columns, as SMPL
  (and the brief of this format) lists them. ``"smplh"``/``"smplx"``: AMASS's SMPL+H (156
  columns) and SMPL-X (165) files store 22 body joints, then jaw/eyes/fingers; joints 0–21 come
  from the first 66 columns and our hand joints (22, 23), which those models replace by
  fingers, are set to the identity. ``"auto"`` (default) picks ``smplh`` for 156 columns,
  ``smplx`` for 165, else ``smpl``.
- **``trans`` is not the pelvis position.** SMPL's ``trans`` moves the model origin; the root
  rotation pivots about the pelvis joint, which sits at a shape-dependent point ``J_0(β)`` of
  the rest mesh (for the mean shape roughly 0.2 m below the origin along SMPL's y, which in
  AMASS's world is a *horizontal* offset, plus ≈ 3 cm up), *not* rotated with the body: pelvis =
  ``trans + J_0(β)``. We have no SMPL model, so we take ``pelvis = trans + pelvis_offset``
  with ``pelvis_offset`` (3,) a world-frame constant, zero by default (a constant horizontal
  shift of the whole clip is harmless; pass SMPL's ``J_0`` if you have it). ``save_npz`` writes
  ``trans = pelvis − pelvis_offset`` so that the round trip is exact.
- **Betas.** SMPL's betas are not our betas (different shape spaces, ``body.py``), so they are
  not used. A ``dnd_betas`` key (10,), which ``save_npz`` writes, gives our betas; otherwise
  the ``betas`` argument, else zeros (the 1.70 m template).
- **Ground.** Our body's feet differ from the SMPL mesh's, so ``ground="auto"`` (default) puts
  the lowest contact site over the clip at z = 0 as the BVH importer does; ``ground=None``
  keeps the file's heights.

``save_npz`` writes the same keys (``poses`` (T, 72), ``trans``, ``betas`` = 10 zeros (SMPL's
mean shape: ours is not SMPL's), ``mocap_framerate``, ``gender`` = "neutral") plus ``dnd_betas``
and ``source``, atomically (a temporary file in the same folder, then ``os.replace``).
Malformed files raise ``ValueError`` naming the file and the key.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np

from dnd_jax import body as body_mod
from dnd_jax import constants as C
from dnd_jax import rotations
from dnd_jax.atomic import atomic_path
from dnd_jax.data.motion import MocapMotion, continuous_euler, forward_kinematics, rotations_f64

__all__ = ["load", "load_folder", "save_npz", "to_motion", "LAYOUTS"]

N_SMPL_POSE = 3 * C.N_JOINTS  # 72
_N_BODY_SMPLH = 22  # SMPL+H / SMPL-X body joints (no SMPL hand joints 22, 23)
LAYOUTS = ("auto", "smpl", "smplh", "smplx")
_FRAMERATE_KEYS = ("mocap_framerate", "mocap_frame_rate")
_SHAPE_FILE = "shape.npz"  # AMASS's per-subject shape files: no motion, skipped by load_folder


def _err(path, key: str, message: str) -> ValueError:
    return ValueError(f"{path}: key {key!r}: {message}")


def _layout_joints(layout: str, width: int) -> int:
    """How many leading joints of ``poses`` are SMPL's joints 0.. (24 or 22)."""
    if layout not in LAYOUTS:
        raise ValueError(f"layout: expected one of {LAYOUTS}, got {layout!r}")
    if layout == "auto":
        layout = {156: "smplh", 165: "smplx"}.get(width, "smpl")
    return C.N_JOINTS if layout == "smpl" else _N_BODY_SMPLH


def to_motion(poses, trans, fps: float, *, betas=None, source: str = "", layout: str = "auto",
              pelvis_offset=None, ground: str | None = "auto") -> MocapMotion:
    """AMASS arrays → ``MocapMotion`` (module docstring).  poses (T, ≥ 72), trans (T, 3)."""
    poses = np.asarray(poses, dtype=np.float64)
    trans = np.asarray(trans, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] < N_SMPL_POSE or poses.shape[0] < 1:
        raise ValueError(f"poses: expected shape (T, ≥{N_SMPL_POSE}), got {poses.shape}")
    if trans.shape != (poses.shape[0], 3):
        raise ValueError(f"trans: expected shape ({poses.shape[0]}, 3) (one row per poses row), got {trans.shape}")
    if ground not in ("auto", None):
        raise ValueError(f"ground: expected 'auto' or None, got {ground!r}")
    offset = np.zeros(3) if pelvis_offset is None else np.asarray(pelvis_offset, dtype=np.float64)
    if offset.shape != (3,):
        raise ValueError(f"pelvis_offset: expected shape (3,), got {offset.shape}")
    n_joints = _layout_joints(layout, poses.shape[1])
    T = poses.shape[0]
    aa = np.zeros((T, C.N_JOINTS, 3))
    aa[:, :n_joints] = poses[:, : 3 * n_joints].reshape(T, n_joints, 3)
    R = rotations_f64(rotations.axis_angle_to_matrix, aa, core=(1,))  # (T, 24, 3, 3)
    q = np.zeros((T, C.NQ))
    q[:, C.ROOT_TRANS] = trans + offset
    q[:, C.POSE] = continuous_euler(R).reshape(T, -1)
    b = np.zeros(body_mod.N_BETAS) if betas is None else np.asarray(betas, dtype=np.float64)
    if ground == "auto":
        q[:, 2] -= forward_kinematics(q, b).sites[..., 2].min()
    return MocapMotion.create(q, b, fps=fps, source=source)


def _read(path: Path) -> dict:
    if not path.is_file():
        raise ValueError(f"{path}: not a readable npz file (no such file)")
    if not zipfile.is_zipfile(path):
        raise ValueError(f"{path}: not a readable npz file (not a zip archive)")
    try:
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except (OSError, zipfile.BadZipFile, EOFError) as err:
        raise ValueError(f"{path}: not a readable npz file ({err})") from err
    except ValueError as err:  # object arrays need pickle, which we never allow
        raise ValueError(f"{path}: cannot read without pickle ({err})") from err


def load(path, fps: float | None = 30.0, *, betas=None, layout: str = "auto", pelvis_offset=None,
         ground: str | None = "auto") -> MocapMotion:
    """One AMASS-format ``.npz`` → ``MocapMotion``, resampled to ``fps`` (None: the file's rate)."""
    path = Path(path)
    data = _read(path)
    for key in ("poses", "trans"):
        if key not in data:
            raise _err(path, key, f"missing (an AMASS npz needs poses, trans, mocap_framerate; has {sorted(data)})")
    rate_key = next((k for k in _FRAMERATE_KEYS if k in data), None)
    if rate_key is None:
        raise _err(path, _FRAMERATE_KEYS[0], f"missing (an AMASS npz needs poses, trans, mocap_framerate; has {sorted(data)})")
    poses, trans = data["poses"], data["trans"]
    for key, arr in (("poses", poses), ("trans", trans)):
        if not np.issubdtype(arr.dtype, np.number):
            raise _err(path, key, f"expected a numeric array, got dtype {arr.dtype}")
        if not np.all(np.isfinite(arr)):
            raise _err(path, key, "expected finite values, got NaN or inf")
    if poses.ndim != 2 or poses.shape[1] < N_SMPL_POSE or poses.shape[0] < 1:
        raise _err(path, "poses", f"expected shape (T, ≥{N_SMPL_POSE}), got {poses.shape}")
    if trans.shape != (poses.shape[0], 3):
        raise _err(path, "trans", f"expected shape ({poses.shape[0]}, 3) to match poses, got {trans.shape}")
    rate = np.asarray(data[rate_key])
    if rate.size != 1 or not np.issubdtype(rate.dtype, np.number) or not (np.isfinite(rate) and rate > 0).all():
        raise _err(path, rate_key, f"expected one positive frame rate, got {rate!r}")
    if "betas" in data:
        sb = np.asarray(data["betas"])
        if sb.ndim != 1 or sb.shape[0] < 10:
            raise _err(path, "betas", f"expected shape (≥10,), got {sb.shape}")
    if betas is None and "dnd_betas" in data:
        betas = np.asarray(data["dnd_betas"], dtype=np.float64)
        if betas.shape != (body_mod.N_BETAS,):
            raise _err(path, "dnd_betas", f"expected shape ({body_mod.N_BETAS},), got {betas.shape}")
        try:
            body_mod._check_betas(betas)
        except ValueError as err:
            raise _err(path, "dnd_betas", str(err)) from None
    source = str(data["source"]) if "source" in data and data["source"].dtype.kind == "U" else f"{path.parent.name}/{path.name}"
    motion = to_motion(poses, trans, float(rate.reshape(())), betas=betas, source=source, layout=layout,
                       pelvis_offset=pelvis_offset, ground=ground)
    return motion if fps is None else motion.resample(fps)


def load_folder(folder, fps: float | None = 30.0, **kwargs) -> list[MocapMotion]:
    """Every ``*.npz`` under ``folder`` (recursively, sorted by path; AMASS's ``shape.npz`` skipped)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"folder: {folder} is not a directory")
    files = sorted(p for p in folder.rglob("*.npz") if p.name != _SHAPE_FILE)
    if not files:
        raise ValueError(f"folder: no .npz motion files under {folder}")
    return [load(p, fps, **kwargs) for p in files]


def save_npz(motion: MocapMotion, path, *, pelvis_offset=None) -> Path:
    """Write ``motion`` as an AMASS-format npz (module docstring), atomically.  Returns the path."""
    path = Path(path)
    offset = np.zeros(3) if pelvis_offset is None else np.asarray(pelvis_offset, dtype=np.float64)
    if offset.shape != (3,):
        raise ValueError(f"pelvis_offset: expected shape (3,), got {offset.shape}")
    aa = rotations_f64(rotations.euler_to_axis_angle, motion.euler, core=(1,))  # (T, 24, 3)
    arrays = {
        "poses": aa.reshape(motion.n_frames, N_SMPL_POSE),
        "trans": motion.trans - offset,
        "betas": np.zeros(10),
        "mocap_framerate": np.asarray(motion.fps),
        "gender": np.asarray("neutral"),
        "dnd_betas": np.asarray(motion.betas, dtype=np.float64),
        "source": np.asarray(motion.source),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    return path
