"""COLMAP dense-workspace arrays (``stereo/depth_maps/*.bin``, ``stereo/normal_maps/*.bin``).

Format: an ASCII header ``width&height&channels&`` followed by float32 little-endian data with x
fastest, then y, then channel (column-major over (width, height, channels)).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from .atomic import write_bytes_atomic


def write_colmap_array(path: Path | str, array: np.ndarray) -> None:
    """Write a [H,W] or [H,W,C] float array in COLMAP's binary array format (atomically)."""
    a = np.asarray(array, dtype=np.float32)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3:
        raise ValueError(f"COLMAP arrays are [H,W] or [H,W,C], got {a.shape}")
    h, w, c = a.shape
    header = f"{w}&{h}&{c}&".encode("ascii")
    write_bytes_atomic(path, header + np.ascontiguousarray(a.transpose(2, 0, 1)).astype("<f4").tobytes())


def read_colmap_array(path: Path | str) -> np.ndarray:
    """Read a COLMAP binary array as [H,W] (one channel) or [H,W,C]."""
    path = Path(path)
    data = path.read_bytes()
    parts = data.split(b"&", 3)
    try:
        w, h, c = (int(p) for p in parts[:3])
    except (ValueError, IndexError):
        raise InputError(f"{path} is not a COLMAP array file (header width&height&channels&)") from None
    body = np.frombuffer(parts[3], dtype="<f4")
    if body.size != w * h * c:
        raise InputError(f"{path}: header says {w}x{h}x{c} but holds {body.size} values")
    a = body.reshape(c, h, w).transpose(1, 2, 0)
    return a[..., 0].copy() if c == 1 else a.copy()
