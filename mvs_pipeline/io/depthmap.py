"""Depth and confidence maps: float32 ``[H,W]`` ``.npy`` files, 0 = invalid."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError
from .atomic import save_npy_atomic


def save_map(path: Path | str, array: np.ndarray) -> None:
    """Save a float32 [H,W] map atomically."""
    array = np.asarray(array, dtype=np.float32)
    if array.ndim != 2:
        raise ValueError(f"depth/confidence maps are [H,W], got {array.shape}")
    save_npy_atomic(path, array)


def load_map(path: Path | str) -> np.ndarray:
    """Load a float32 [H,W] map; a clear error if missing or malformed."""
    path = Path(path)
    try:
        array = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read map {path}: {exc}") from None
    if array.ndim != 2:
        raise InputError(f"map {path} has shape {array.shape}, expected [H,W]")
    return array.astype(np.float32, copy=False)
