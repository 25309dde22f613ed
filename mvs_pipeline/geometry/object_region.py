"""The region most cameras look at (``--object``): what an orbit around an object is about.

A point belongs to the object region when it lies in a box and at least ``need`` of the C cameras
frame it (it projects inside their image, in front of them): the intersection of most view cones.
The box is fitted to the voxels of the cameras' frusta (over their depth ranges) that ``need``
cameras frame and, when there are sparse points, tightened to the points that ``need`` cameras
frame (their 1-99 % quantiles, padded). What lies outside (the walls and the clutter around an orbited
statue, the far background) is cut from the depth ranges, the fused cloud and the mesh.

Pure numpy. Shape key: N points, C cameras, G voxels.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .intrinsics import nearest_pixels


@dataclass(frozen=True)
class ObjectRegion:
    """box_min / box_max [3] (world), and ``need``: cameras that must frame a point, of ``cameras``."""

    box_min: np.ndarray
    box_max: np.ndarray
    need: int
    cameras: int

    def to_dict(self) -> dict:
        return {"box_min": [float(v) for v in self.box_min], "box_max": [float(v) for v in self.box_max],
                "need": int(self.need), "cameras": int(self.cameras)}

    @classmethod
    def from_dict(cls, data: dict) -> ObjectRegion:
        return cls(np.asarray(data["box_min"], float), np.asarray(data["box_max"], float), int(data["need"]),
                   int(data["cameras"]))

    def contains(self, points: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray, sizes: np.ndarray
                 ) -> np.ndarray:
        """[N] bool: points [N,3] inside the box and framed by at least ``need`` of the cameras
        (K [C,3,3], cam_from_world [C,4,4], sizes [C,2] width, height)."""
        inside = np.all((points >= self.box_min) & (points <= self.box_max), axis=1)
        out = np.zeros(len(points), bool)
        idx = np.flatnonzero(inside)
        if len(idx):
            out[idx] = frame_counts(points[idx], K, cam_from_world, sizes) >= self.need
        return out


def region_test(region: ObjectRegion, cameras: dict) -> Callable[[np.ndarray], np.ndarray]:
    """``inside(points [N,3]) -> [N] bool``: :meth:`ObjectRegion.contains` with the cameras of a model
    (``{name: PinholeCamera}``)."""
    cams = [cameras[n] for n in sorted(cameras)]
    K = np.stack([c.K for c in cams])
    T = np.stack([c.cam_from_world for c in cams])
    sizes = np.array([[c.width, c.height] for c in cams])
    return lambda points: region.contains(points, K, T, sizes)


def frame_counts(points: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray, sizes: np.ndarray,
                 depth_ranges: np.ndarray | None = None) -> np.ndarray:
    """[N] int: how many of the C cameras (K [C,3,3], cam_from_world [C,4,4], sizes [C,2] width, height)
    see each point [N,3] inside their frame, in front of them (and within depth_ranges [C,2] when given).

    >>> K = np.array([[[100.0, 0, 50], [0, 100, 50], [0, 0, 1]]]); T = np.eye(4)[None]
    >>> frame_counts(np.array([[0.0, 0, 1], [5.0, 0, 1]]), K, T, np.array([[100, 100]])).tolist()
    [1, 0]
    """
    points = np.asarray(points, float)
    counts = np.zeros(len(points), np.int64)
    for c in range(len(K)):
        pc = points @ cam_from_world[c, :3, :3].T + cam_from_world[c, :3, 3]
        z = pc[:, 2]
        front = z > 1e-9
        uv = np.full((len(points), 2), -1.0)
        uv[front] = (pc[front, :2] / z[front, None]) @ K[c, :2, :2].T + K[c, :2, 2]
        ok = front & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] <= sizes[c, 0]) & (uv[:, 1] <= sizes[c, 1])
        if depth_ranges is not None:
            ok &= (z >= depth_ranges[c, 0]) & (z <= depth_ranges[c, 1])
        counts += ok
    return counts


def frustum_corners(K: np.ndarray, cam_from_world: np.ndarray, size: tuple[int, int], near: float, far: float
                    ) -> np.ndarray:
    """[8,3] world corners of one camera's frustum (K [3,3], cam_from_world [4,4], size width, height)
    between depths ``near`` and ``far``.

    >>> frustum_corners(np.diag([1.0, 1, 1]), np.eye(4), (2, 2), 1.0, 2.0)[-1].tolist()
    [4.0, 4.0, 2.0]
    """
    w, h = size
    pix = np.array([[0, 0, 1], [w, 0, 1], [0, h, 1], [w, h, 1]], float)
    rays = pix @ np.linalg.inv(K).T
    cam = np.concatenate([rays * near, rays * far])
    world_from_cam = np.linalg.inv(cam_from_world)
    return cam @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]


def needed_cameras(cameras: int, fraction: float) -> int:
    """Cameras that must frame a point: ``fraction`` of them, rounded up, at least 1 (2 from 2).

    >>> needed_cameras(49, 0.8), needed_cameras(1, 0.8), needed_cameras(3, 0.1)
    (40, 1, 2)
    """
    return max(min(cameras, 2), math.ceil(fraction * cameras - 1e-9))


def fit_object_region(K: np.ndarray, cam_from_world: np.ndarray, sizes: np.ndarray, depth_ranges: np.ndarray,
                      fraction: float, points: np.ndarray | None = None, margin: float = 0.05,
                      resolution: int = 48) -> tuple[ObjectRegion, dict]:
    """The object region of C cameras (K [C,3,3], cam_from_world [C,4,4], sizes [C,2], depth_ranges [C,2])
    and optional sparse points [N,3]: the box of the ``resolution``^3 voxels of the frusta that
    :func:`needed_cameras` frame within their depth ranges, tightened to the 1-99 % quantiles of the
    points they frame (when at least 20), padded by ``margin`` of its diagonal. Returns the region and
    what was decided (voxels, points kept, which box).

    Raises ValueError when no voxel is framed by enough cameras (cameras that look apart).
    """
    C = len(K)
    need = needed_cameras(C, fraction)
    corners = np.concatenate([frustum_corners(K[c], cam_from_world[c], tuple(sizes[c]), *depth_ranges[c])
                              for c in range(C)])
    lo, hi = corners.min(0), corners.max(0)
    axes = [np.linspace(lo[i], hi[i], resolution) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    kept = grid[frame_counts(grid, K, cam_from_world, sizes, depth_ranges) >= need]
    if len(kept) == 0:
        raise ValueError(f"no place is framed by {need} of the {C} cameras")
    step = (hi - lo) / (resolution - 1)
    box_min, box_max = kept.min(0) - step, kept.max(0) + step
    info: dict = {"voxels": int(len(kept)), "voxels_total": int(len(grid)), "from": "view cones"}
    if points is not None and len(points):
        seen = points[np.all((points >= box_min) & (points <= box_max), axis=1)]
        seen = seen[frame_counts(seen, K, cam_from_world, sizes) >= need] if len(seen) else seen
        info.update(points=int(len(points)), points_framed=int(len(seen)))
        if len(seen) >= 20:
            q_lo, q_hi = np.quantile(seen, [0.01, 0.99], axis=0)
            box_min, box_max = np.maximum(box_min, q_lo), np.minimum(box_max, q_hi)
            info["from"] = "view cones and sparse points"
    pad = margin * float(np.linalg.norm(box_max - box_min))
    return ObjectRegion(box_min - pad, box_max + pad, need, C), info


def depth_span(region: ObjectRegion, K: np.ndarray, cam_from_world: np.ndarray, size: tuple[int, int]
               ) -> tuple[float, float] | None:
    """(near, far) depths of the region's box in one camera (K [3,3], cam_from_world [4,4]), from a grid
    of the box framed by it; None when the camera frames none of it."""
    axes = [np.linspace(region.box_min[i], region.box_max[i], 12) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    seen = frame_counts(grid, K[None], cam_from_world[None], np.asarray([size])) > 0
    if not seen.any():
        return None
    z = grid[seen] @ cam_from_world[2, :3] + cam_from_world[2, 3]
    step = float(np.linalg.norm(region.box_max - region.box_min)) / 11
    return max(float(z.min()) - step, 1e-6), float(z.max()) + step


def mask_misses(points: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray, masks: list[np.ndarray]
                ) -> np.ndarray:
    """[N] int: how many of the C cameras (K [C,3,3], cam_from_world [C,4,4], masks: C arrays [H,W] bool,
    the camera's image size; pixel centres at integer coordinates, as the depth maps') frame each point
    [N,3] outside their mask: > 0 means the point is not on the object (a point of it projects inside
    its silhouette in every view that frames it).

    >>> K = np.array([[[10.0, 0, 1.0], [0, 10, 1.0], [0, 0, 1]]]); m = np.zeros((3, 3), bool); m[1, 1] = True
    >>> mask_misses(np.array([[0.0, 0, 1], [0.1, 0, 1]]), K, np.eye(4)[None], [m]).tolist()
    [0, 1]
    """
    points = np.asarray(points, float)
    misses = np.zeros(len(points), np.int64)
    for c, mask in enumerate(masks):
        h, w = mask.shape
        framed, u, v, _ = nearest_pixels(points, K[c], cam_from_world[c], w, h)
        misses[framed] += ~mask[v[framed], u[framed]]
    return misses
