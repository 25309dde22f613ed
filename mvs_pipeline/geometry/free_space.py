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
                   cap: float = 4.0, footprint: np.ndarray | None = None, footprint_factor: float = 1.0
                   ) -> np.ndarray:
    """[N] bool: points [N,3] farther from the cloud [P,3] than ``distance`` and than ``spacing_factor``
    times the cloud's spacing where it is nearest (the distance from the nearest cloud point to its own
    nearest neighbour), at most ``cap * distance``: a sparsely sampled surface (far from the cameras)
    keeps the surface between its points, a dense one is held to ``distance``.

    With ``footprint`` [N] (the photos' pixel footprint at each point: :func:`pixel_footprint`) the
    spacing counts only up to ``footprint_factor`` footprints: a surface far from the cameras is sparse
    because each pixel covers more of it, but a few stray points near the cameras are sparse because
    little was seen there, and the surface Poisson spans between them is held to ``distance``.

    >>> cloud = np.array([[0.0, 0, 0], [0.1, 0, 0], [5, 0, 0], [6, 0, 0]])  # dense left, sparse right
    >>> far_from_cloud(np.array([[0.0, 0.5, 0], [5.5, 0.5, 0], [5.5, 9, 0]]), cloud, 0.2).tolist()
    [True, False, True]
    >>> far_from_cloud(np.array([[5.5, 0.5, 0]]), cloud, 0.2, footprint=np.array([0.01])).tolist()
    [True]
    """
    from scipy.spatial import cKDTree

    points = np.asarray(points, np.float64).reshape(-1, 3)
    cloud = np.asarray(cloud, np.float64).reshape(-1, 3)
    if distance <= 0:
        raise ValueError(f"distance must be > 0, got {distance}")
    if footprint is not None and np.shape(footprint) != (len(points),):
        raise ValueError(f"footprint [N] expected for {len(points)} points, got {np.shape(footprint)}")
    if len(cloud) < 2:
        return ~np.isfinite(distance_to_cloud(points, cloud, distance))
    # unbalanced, uncompacted: built in a third of the time, the same exact nearest neighbours
    tree = cKDTree(cloud, balanced_tree=False, compact_nodes=False)
    d, idx = tree.query(points, k=1, distance_upper_bound=cap * distance, workers=-1)
    near = np.isfinite(d)
    spacing = np.zeros(len(points))
    if near.any():
        spacing[near] = tree.query(cloud[idx[near]], k=2, workers=-1)[0][:, 1]
    if footprint is not None:
        spacing = np.minimum(spacing, footprint_factor * np.asarray(footprint, np.float64))
    return ~near | (d > np.minimum(np.maximum(distance, spacing_factor * spacing), cap * distance))


def pixel_footprint(points: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray, sizes: np.ndarray
                    ) -> np.ndarray:
    """The finest pixel footprint [N] at points [N,3] over V views (K [V,3,3], cam_from_world [V,4,4],
    sizes [V,2] as width, height): depth / focal length in the view that frames the point nearest,
    ``inf`` where no view frames it. How far apart a depth map's points fall on a surface facing it.

    >>> K = np.array([[[100.0, 0, 50], [0, 100, 50], [0, 0, 1]]])
    >>> pixel_footprint(np.array([[0.0, 0, 2], [0, 0, -2]]), K, np.eye(4)[None], np.array([[100, 100]])).tolist()
    [0.02, inf]
    """
    points = np.asarray(points, np.float64).reshape(-1, 3)
    K, cam_from_world, sizes = np.asarray(K), np.asarray(cam_from_world), np.asarray(sizes)
    if K.shape[1:] != (3, 3) or cam_from_world.shape[1:] != (4, 4) or sizes.shape[1:] != (2,) or not (
            len(K) == len(cam_from_world) == len(sizes)):
        raise ValueError(f"K [V,3,3], cam_from_world [V,4,4], sizes [V,2] expected, got {K.shape}, "
                         f"{cam_from_world.shape}, {sizes.shape}")
    out = np.full(len(points), np.inf)
    for k, t, (w, h) in zip(K, cam_from_world, sizes, strict=True):
        inside, _, _, z = nearest_pixels(points, k, t, int(w), int(h))
        f = 0.5 * (k[0, 0] + k[1, 1])
        out[inside] = np.minimum(out[inside], z[inside] / f)
    return out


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
    key = np.sort(key)  # sorted, then distinct: numpy 2's hash-based np.unique took 1 s on 2.8 M keys, this 0.1 s
    key = key[np.concatenate([[True], key[1:] != key[:-1]])]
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
    return votes_at_pixels(*nearest_pixels(points, K, cam_from_world, w, h), depth, margin)


def votes_at_pixels(inside: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray, depth: np.ndarray,
                    margin: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`free_space_votes` of points already projected (:func:`~mvs_pipeline.geometry.intrinsics.nearest_pixels`:
    inside [N], x [N], y [N], depth z [N]) into a depth map [H,W]: ``free`` [N], ``seen`` [N].

    >>> votes_at_pixels(np.array([True, False]), np.array([0, 0]), np.array([0, 0]), np.array([1.0, 1.0]),
    ...                 np.full((1, 1), 3.0), 0.5)[0].tolist()
    [True, False]
    """
    d = np.zeros(len(z))
    d[inside] = depth[y[inside], x[inside]]
    valid = inside & np.isfinite(d) & (d > 0)
    free = valid & (z < d - margin)
    seen = valid & (np.abs(z - d) <= margin)
    return free, seen
