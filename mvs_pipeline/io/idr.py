"""Cameras of the IDR / NeuS layout (``cameras_sphere.npz``), as DTU scenes are often shipped.

``world_mat_i`` is a 4x4 whose top 3x4 is the projection K [R | t] of image i (images sorted by
name); ``scale_mat_i`` (not used here) maps the unit sphere onto the object region.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import InputError


def read_idr_cameras(path: Path | str) -> tuple[np.ndarray, np.ndarray]:
    """(K [N,3,3], cam_from_world [N,4,4]) of every ``world_mat_i`` in ``path``, i = 0..N-1.

    Each projection is split by an RQ decomposition (``cv2.decomposeProjectionMatrix``) into an
    upper-triangular K with K[2,2] = 1 and a rotation, and the camera centre c gives t = -R c.
    """
    import cv2

    path = Path(path)
    try:
        data = np.load(path)
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read IDR cameras {path}: {exc}") from None
    ids = sorted(int(m.group(1)) for k in data.files if (m := re.fullmatch(r"world_mat_(\d+)", k)))
    if not ids or ids != list(range(len(ids))):
        raise InputError(f"{path} has no world_mat_0..N-1 entries")
    Ks, poses = [], []
    for i in ids:
        K, R, c = cv2.decomposeProjectionMatrix(np.asarray(data[f"world_mat_{i}"], np.float64)[:3, :4])[:3]
        c = (c[:3] / c[3]).reshape(3)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, -R @ c
        Ks.append(K / K[2, 2])
        poses.append(T)
    return np.stack(Ks), np.stack(poses)
