"""Atomic file writes: a hidden temporary name in the target folder, renamed over the target
on success and removed on any error, so a reader never sees half a file (``os.replace`` is
atomic within one file system). Used by every writer of the package (export, plots, viz, video,
the data set's shards, AMASS-style npz)."""

from __future__ import annotations

import contextlib
import os
import secrets
from pathlib import Path
from typing import Iterator


@contextlib.contextmanager
def atomic_path(path) -> Iterator[Path]:
    """Yield a hidden temporary path beside ``path`` (same suffix); on success rename it over
    ``path``, on any error remove it. The folder must exist."""
    p = Path(path)
    if not p.parent.is_dir():
        raise FileNotFoundError(f"path: the folder {str(p.parent)!r} does not exist")
    tmp = p.parent / f".{p.stem}.{secrets.token_hex(6)}.tmp{p.suffix}"
    try:
        yield tmp
        if not tmp.exists():
            raise RuntimeError(f"atomic_path: nothing was written for {str(p)!r}")
        os.replace(tmp, p)
    except BaseException:
        if tmp.exists():
            tmp.unlink()
        raise
