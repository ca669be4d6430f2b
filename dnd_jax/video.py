"""Video files through OpenCV: read any file OpenCV opens, write ``.mp4`` with the ``mp4v`` codec.

Frames are ``(T, H, W, 3)`` uint8 **RGB** on our side (OpenCV's BGR stays inside this module).
``write_video`` writes to a temporary file in the target folder and renames it over the target
only when every frame is written and the file reads back with the right frame count, so an
error never leaves a half-written video (nor clobbers an existing one). ``mp4v`` (MPEG-4 Part 2)
is the codec this OpenCV build can encode; ``avc1``/H.264 are not available here.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Iterator, NamedTuple

import cv2
import numpy as np

from dnd_jax.atomic import atomic_path

FOURCC = "mp4v"


class VideoInfo(NamedTuple):
    """What the container says: frame count (may be approximate), size, frame rate."""

    n_frames: int
    width: int
    height: int
    fps: float | None  # None when the container gives no rate


def _open(path) -> tuple[Path, cv2.VideoCapture]:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"video: no such file {str(p)!r}")
    cap = cv2.VideoCapture(str(p))
    if not cap.isOpened():
        cap.release()
        raise ValueError(f"video: OpenCV cannot open {str(p)!r} (not a video, or a codec it lacks)")
    return p, cap


def _fps(cap: cv2.VideoCapture) -> float | None:
    fps = cap.get(cv2.CAP_PROP_FPS)
    return float(fps) if math.isfinite(fps) and fps > 0 else None


def video_info(path) -> VideoInfo:
    """Frame count, width, height and fps from the container, without decoding."""
    _, cap = _open(path)
    try:
        return VideoInfo(int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
                         int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)), _fps(cap))
    finally:
        cap.release()


def _resize(frame: np.ndarray, max_side: int | None) -> np.ndarray:
    if max_side is None or max(frame.shape[:2]) <= max_side:
        return frame
    s = max_side / max(frame.shape[:2])
    size = (max(1, round(frame.shape[1] * s)), max(1, round(frame.shape[0] * s)))
    return cv2.resize(frame, size, interpolation=cv2.INTER_AREA)


def iter_video(path, max_frames: int | None = None, max_side: int | None = None) -> Iterator[np.ndarray]:
    """Decoded frames one at a time, (H, W, 3) uint8 RGB, optionally shrunk so that the longer
    side is at most ``max_side`` pixels (aspect kept, area interpolation)."""
    if max_frames is not None and (not isinstance(max_frames, (int, np.integer)) or max_frames < 1):
        raise ValueError(f"max_frames: expected a positive integer or None, got {max_frames!r}")
    if max_side is not None and (not isinstance(max_side, (int, np.integer)) or max_side < 1):
        raise ValueError(f"max_side: expected a positive integer or None, got {max_side!r}")
    _, cap = _open(path)
    try:
        n = 0
        while max_frames is None or n < max_frames:
            ok, bgr = cap.read()
            if not ok:
                break
            n += 1
            yield _resize(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), max_side)
    finally:
        cap.release()


def read_video(path, max_frames: int | None = None, max_side: int | None = None) -> tuple[np.ndarray, float | None]:
    """All frames (up to ``max_frames``) of a video file and its frame rate.

    Returns frames (T, H, W, 3) uint8 RGB and fps (None when the container gives none).
    Raises FileNotFoundError / ValueError naming the file when it is missing, does not open, or
    has no decodable frame."""
    frames = list(iter_video(path, max_frames, max_side))
    if not frames:
        raise ValueError(f"video: {str(path)!r} opened but has no decodable frames")
    return np.stack(frames), video_info(path).fps


def _check_frames(frames) -> np.ndarray:
    if not isinstance(frames, np.ndarray):
        raise TypeError(f"frames: expected a numpy array (T, H, W, 3) uint8, got {type(frames).__name__}")
    if frames.dtype != np.uint8:
        raise TypeError(f"frames: expected dtype uint8, got {frames.dtype}")
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames: expected shape (T, H, W, 3), got {frames.shape}")
    T, H, W, _ = frames.shape
    if T < 1:
        raise ValueError("frames: expected at least one frame, got 0")
    if H % 2 or W % 2:
        # The MPEG-4 encoder silently drops an odd row/column; refuse rather than change the size.
        raise ValueError(f"frames: {FOURCC} needs an even width and height, got {W}×{H}")
    return frames


def write_video(path, frames, fps: float) -> Path:
    """Write frames (T, H, W, 3) uint8 RGB to ``path`` (``.mp4``, codec mp4v) at ``fps``, atomically.

    Returns the path written. The folder must exist."""
    frames = _check_frames(frames)
    if not (isinstance(fps, (int, float, np.integer, np.floating)) and math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps: expected a positive finite number, got {fps!r}")
    p = Path(path)
    if p.suffix.lower() != ".mp4":
        raise ValueError(f"path: expected a .mp4 file name, got {str(p)!r}")
    T, H, W, _ = frames.shape
    # ``atomic_path``: a hidden unique name in the same folder that keeps the suffix (OpenCV picks
    # the container from it); OpenCV creates the file, so the umask applies.
    with atomic_path(p) as tmp_path:
        tmp = str(tmp_path)
        writer = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*FOURCC), float(fps), (W, H))
        if not writer.isOpened():
            raise RuntimeError(f"write_video: OpenCV cannot open a {FOURCC} writer for {str(p)!r}")
        try:
            for frame in frames:
                writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
        finally:
            writer.release()
        info = video_info(tmp)
        if info.n_frames != T or (info.width, info.height) != (W, H):
            raise RuntimeError(f"write_video: {str(p)!r} read back as {info.n_frames} frames of "
                               f"{info.width}×{info.height}, expected {T} of {W}×{H}")
    return p
