"""Where a surface lies in space no photo's depth saw anything: distance to the cloud, free space of
depth maps. Pure numpy; the mesh stage's trimming (:mod:`mvs_pipeline.stages.mesh.trim`) calls them.

Shape key: N points or vertices, P cloud points, H, W depth map height and width.
"""

from __future__ import annotations

import numpy as np

from .intrinsics import nearest_pixels


def distance_to_cloud(points: np.ndarray, cloud: np.ndarray, max_distance: float) -> np.ndarray:
    """Distance [N] from each of points [N,3] to its nearest cloud point [P,3], ``inf`` beyond
    ``max_distance`` (the search stops there, which keeps it fast).

    >>> distance_to_cloud(np.array([[0.0, 0, 1], [0, 0, 5]]), np.zeros((1, 3)), 2.0).tolist()
    [1.0, inf]
    """
    from scipy.spatial import cKDTree

    points = np.asarray(points, np.float64).reshape(-1, 3)
    cloud = np.asarray(cloud, np.float64).reshape(-1, 3)
    if max_distance <= 0:
        raise ValueError(f"max_distance must be > 0, got {max_distance}")
    if len(cloud) == 0:
        return np.full(len(points), np.inf)
    dist, _ = cKDTree(cloud).query(points, k=1, distance_upper_bound=max_distance, workers=-1)
    return dist


def far_from_cloud(points: np.ndarray, cloud: np.ndarray, distance: float, spacing_factor: float = 3.0,
                   cap: float = 4.0) -> np.ndarray:
    """[N] bool: points [N,3] farther from the cloud [P,3] than ``distance`` and than ``spacing_factor``
    times the cloud's spacing where it is nearest (the distance from the nearest cloud point to its own
    nearest neighbour), at most ``cap * distance``: a sparsely sampled surface (far from the cameras)
    keeps the surface between its points, a dense one is held to ``distance``.

    >>> cloud = np.array([[0.0, 0, 0], [0.1, 0, 0], [5, 0, 0], [6, 0, 0]])  # dense left, sparse right
    >>> far_from_cloud(np.array([[0.0, 0.5, 0], [5.5, 0.5, 0], [5.5, 9, 0]]), cloud, 0.2).tolist()
    [True, False, True]
    """
    from scipy.spatial import cKDTree

    points = np.asarray(points, np.float64).reshape(-1, 3)
    cloud = np.asarray(cloud, np.float64).reshape(-1, 3)
    if distance <= 0:
        raise ValueError(f"distance must be > 0, got {distance}")
    if len(cloud) < 2:
        return ~np.isfinite(distance_to_cloud(points, cloud, distance))
    tree = cKDTree(cloud)
    d, idx = tree.query(points, k=1, distance_upper_bound=cap * distance, workers=-1)
    near = np.isfinite(d)
    spacing = np.zeros(len(points))
    if near.any():
        spacing[near] = tree.query(cloud[idx[near]], k=2, workers=-1)[0][:, 1]
    return ~near | (d > np.minimum(np.maximum(distance, spacing_factor * spacing), cap * distance))


def voxel_centres(points: np.ndarray, voxel: float) -> np.ndarray:
    """Centres [M,3] of the voxels of side ``voxel`` (a grid through the origin) that hold at least one
    of points [P,3]: a thinned cloud whose every point is within ``voxel * sqrt(3) / 2`` of a centre.

    >>> voxel_centres(np.array([[0.1, 0.1, 0.1], [0.2, 0.3, 0.1], [1.5, 0.1, 0.1]]), 1.0).tolist()
    [[0.5, 0.5, 0.5], [1.5, 0.5, 0.5]]
    """
    if voxel <= 0:
        raise ValueError(f"voxel must be > 0, got {voxel}")
    cells = np.floor(np.asarray(points, np.float64).reshape(-1, 3) / voxel).astype(np.int64)
    if len(cells) == 0:
        return np.zeros((0, 3))
    lo = cells.min(0)
    span = cells.max(0) - lo + 1
    key = ((cells[:, 0] - lo[0]) * span[1] + (cells[:, 1] - lo[1])) * span[2] + (cells[:, 2] - lo[2])
    key = np.unique(key)
    c = np.stack([key // (span[1] * span[2]), (key // span[2]) % span[1], key % span[2]], 1) + lo
    return (c + 0.5) * voxel


def free_space_votes(points: np.ndarray, depth: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
                     margin: float) -> tuple[np.ndarray, np.ndarray]:
    """Which points [N,3] one depth map [H,W] (0 or non-finite = nothing seen) sees through, and which
    it sees: ``free`` [N] where the point projects onto a valid pixel and lies more than ``margin``
    in front of the depth seen there (the camera saw past it), ``seen`` [N] where it lies within
    ``margin`` of it. K [3,3] at the map's size, cam_from_world [4,4]; nearest pixel, centres at
    integers.

    >>> d = np.full((3, 3), 4.0)
    >>> free, seen = free_space_votes(np.array([[0.0, 0, 2], [0, 0, 4.05], [0, 0, 6]]), d,
    ...                               np.array([[1.0, 0, 1], [0, 1, 1], [0, 0, 1]]), np.eye(4), 0.1)
    >>> free.tolist(), seen.tolist()
    ([True, False, False], [False, True, False])
    """
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if depth.ndim != 2 or K.shape != (3, 3) or cam_from_world.shape != (4, 4):
        raise ValueError(f"depth [H,W], K [3,3], cam_from_world [4,4] expected, got {depth.shape}, "
                         f"{K.shape}, {cam_from_world.shape}")
    h, w = depth.shape
    inside, x, y, z = nearest_pixels(points, K, cam_from_world, w, h)
    d = np.zeros(len(points))
    d[inside] = depth[y[inside], x[inside]]
    valid = inside & np.isfinite(d) & (d > 0)
    free = valid & (z < d - margin)
    seen = valid & (np.abs(z - d) <= margin)
    return free, seen
