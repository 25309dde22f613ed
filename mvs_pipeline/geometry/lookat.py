"""Camera placement: the cam_from_world pose of a camera looking at a point (numpy)."""

from __future__ import annotations

import numpy as np


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0]),
            roll: float = 0.0) -> np.ndarray:
    """cam_from_world [4,4] of an OpenCV camera (x right, y down, z forward) at ``eye`` [3] looking
    at ``target`` [3]; image x is ``z cross up`` (so ``up`` points up in the image), then ``roll``
    radians about the optical axis. Looking along ``up``, the world y axis takes its place (the x axis
    when looking along y too).

    >>> T = look_at(np.array([0.0, -5, 0]), np.zeros(3))
    >>> np.round(T[:3, :3] @ np.zeros(3) + T[:3, 3], 6).tolist()
    [0.0, 0.0, 5.0]
    """
    z = np.asarray(target, np.float64) - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, np.array([0.0, 1.0, 0.0]))
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_wc = np.stack([x, y, z], axis=1)
    if roll:
        c, s = np.cos(roll), np.sin(roll)
        R_wc = R_wc @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = R_wc.T
    T[:3, 3] = -R_wc.T @ eye
    return T
