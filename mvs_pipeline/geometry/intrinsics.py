"""The pinhole camera as numpy data, every rescaling of intrinsics to another image size, and the
nearest pixel of world points in a camera.

One type for a camera anywhere in the package: registered images read from COLMAP, cameras given
with an MVSNet folder, virtual cameras of the report's previews.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K [3,3] for an image resized by (sx, sy): fx, cx scale with sx; fy, cy with sy.

    >>> scale_intrinsics(np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]]), 0.5, 0.25)[:2].tolist()
    [[50.0, 0.0, 25.0], [0.0, 25.0, 10.0]]
    """
    K = np.array(K, dtype=np.float64, copy=True)
    K[0, :] *= sx
    K[1, :] *= sy
    return K


@dataclass
class PinholeCamera:
    """An image with a pinhole camera.

    K [3,3] at the image's stored resolution (width, height); cam_from_world [4,4] maps world points to
    camera coordinates (x right, y down, z forward).
    """

    name: str
    K: np.ndarray
    cam_from_world: np.ndarray
    width: int
    height: int

    @property
    def world_from_cam(self) -> np.ndarray:
        return np.linalg.inv(self.cam_from_world)

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates [3]."""
        R, t = self.cam_from_world[:3, :3], self.cam_from_world[:3, 3]
        return -R.T @ t

    def K_at(self, height: int, width: int) -> np.ndarray:
        """K [3,3] rescaled per axis to an image (or map) of size (height, width)."""
        return scale_intrinsics(self.K, width / self.width, height / self.height)

    def check_map_size(self, shape: tuple[int, int], what: str = "depth map") -> None:
        """Refuse a map whose aspect ratio cannot belong to this image (transposed, another image)."""
        h, w = shape
        sx, sy = w / self.width, h / self.height
        if h < 2 or w < 2 or max(sx, sy) / min(sx, sy) > 1.25:
            raise InputError(
                f"{what} of {self.name} is {w}x{h} but the image is {self.width}x{self.height} (aspect "
                "ratios differ); the maps do not belong to these cameras: rerun the depth stage with --overwrite"
            )


def nearest_pixels(points: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray, width: int, height: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The pixel world points [N,3] fall on in a pinhole camera K [3,3], cam_from_world [4,4] with an
    image ``width`` x ``height`` (nearest pixel, centres at integers): inside [N] bool (in front of the
    camera and in the frame), x [N] and y [N] int64 (0 where not inside), depth z [N].

    >>> inside, x, y, z = nearest_pixels(np.array([[0.0, 0, 2], [0.4, 0, 2], [0, 0, -1]]),
    ...                                  np.array([[10.0, 0, 1], [0, 10, 1], [0, 0, 1]]), np.eye(4), 3, 3)
    >>> inside.tolist(), x.tolist(), y.tolist()
    ([True, False, False], [1, 0, 0], [1, 0, 0])
    """
    points = np.asarray(points, np.float64).reshape(-1, 3)
    pc = points @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = pc[:, 2]
    front = z > 1e-9
    uv = np.zeros((len(points), 2))
    uv[front] = (pc[front] @ K.T)[:, :2] / z[front, None]
    x, y = np.rint(uv[:, 0]), np.rint(uv[:, 1])
    inside = front & (x >= 0) & (y >= 0) & (x <= width - 1) & (y <= height - 1)
    return inside, np.where(inside, x, 0).astype(np.int64), np.where(inside, y, 0).astype(np.int64), z

