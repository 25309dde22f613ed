"""Trimming the Poisson surface where nothing was seen (part of the mesh stage).

Screened Poisson closes the surface everywhere: a skirt past the edge of the ground, bubbles over
texture-less ground, webs across gaps no photo saw. Two tests remove that invented surface, vertex by
vertex (a removed vertex takes its triangles), leaving holes where nothing was seen:

1. **Far from the cloud**: vertices farther than ``max_distance`` from every fused point (measured to
   the centres of the occupied voxels a quarter of that distance wide, so the search stays cheap on
   millions of points), or where the cloud is sparse (surface far from the cameras) than 3x its
   spacing there, up to 4x ``max_distance``: sparsely seen surface keeps the surface between its points.
   The spacing counts only as far as the depth maps' pixel footprint there explains it (a far surface
   is sparse because each pixel covers more of it): a few stray points in front of the cameras, where
   a pixel is small, are not a sparse surface, and Poisson's sheet between them goes.
   Thin parts are kept: their points are there.
2. **Seen through**: vertices that at least ``carve_views`` depth maps see through (the vertex lies
   more than ``max_distance`` in front of the depth the photo saw at its pixel) and more of them see
   through than see it. Only the depth the fusion kept (its masks, ``fused/masks``) counts, each map
   min-filtered over 3x3 pixels so a vertex on a silhouette is compared with its own surface rather
   than the background behind it.

Shape key: N vertices, P cloud points.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from ...geometry.free_space import far_from_cloud, free_space_votes, votes_at_pixels, voxel_centres
from ...geometry.intrinsics import nearest_pixels
from ...io.colmap import read_sparse_model
from ...io.depthmap import load_map
from ...log import logger
from ...workspace import Workspace

SPACING_CAP = 4.0
"""Where the cloud is sparse, the surface is kept up to this many ``trim_distance`` from it."""
FOOTPRINT_FACTOR = 1.0
"""The cloud's spacing counts as sparse sampling (not as stray points) up to this many pixel footprints.
Chosen on the suite's tuning scenes (mesh F at 1 %, Poisson depth 8; off / 1 / 2 / 3): block-0 0.924 /
0.983 / 0.959 / 0.937, object-0 0.939 / 0.994 / 0.974 / 0.947, thin-0 0.796 / 0.979 / 0.917 / 0.867
(recall 0.9824 / 0.9821), room-0 0.950 / 0.965 / 0.963 / 0.960, facades-0 0.796 / 0.898 / 0.898 / 0.874;
a cap of 8 instead of 4 changed nothing at 1, one carving view more lost thin-0's recall."""


def kept_depth(ws: Workspace, name: str) -> np.ndarray | None:
    """The depth map [H,W] of photo ``name`` where fusion kept it (its filter mask; without one, every
    valid pixel), 3x3 min-filtered with unseen pixels as 0; None when the photo has no depth map."""
    path = ws.depth_path(name)
    if not path.is_file():
        return None
    depth = load_map(path).copy()
    depth[~np.isfinite(depth)] = 0
    mask_path = ws.filter_mask_path(name)
    if mask_path.is_file():
        mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
        if mask is not None and mask.shape == depth.shape:
            depth[mask == 0] = 0
    return cv2.erode(depth, np.ones((3, 3), np.uint8))


def carve_votes(ws: Workspace, vertices: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Per vertex [N]: how many depth maps see through it and how many see it (see the module
    docstring), and how many depth maps were used."""
    free = np.zeros(len(vertices), np.int32)
    seen = np.zeros(len(vertices), np.int32)
    used = 0
    cameras = read_sparse_model(ws.sparse_dir, with_points=False).cameras
    for name, cam in sorted(cameras.items()):
        depth = kept_depth(ws, name)
        if depth is None:
            continue
        cam.check_map_size(depth.shape)
        f, s = free_space_votes(vertices, depth, cam.K_at(*depth.shape), cam.cam_from_world, margin)
        free += f
        seen += s
        used += 1
    return free, seen, used


def depth_views(ws: Workspace) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """K [V,3,3] at the depth maps' size, cam_from_world [V,4,4] and sizes [V,2] (width, height) of the
    V photos with a depth map (read as a memory map: only the header is touched)."""
    K, T, sizes = [], [], []
    cameras = read_sparse_model(ws.sparse_dir, with_points=False).cameras
    for name, cam in sorted(cameras.items()):
        path = ws.depth_path(name)
        if not path.is_file():
            continue
        h, w = np.load(path, mmap_mode="r").shape[:2] if path.suffix == ".npy" else load_map(path).shape[:2]
        K.append(cam.K_at(h, w))
        T.append(cam.cam_from_world)
        sizes.append((w, h))
    if not K:
        return np.zeros((0, 3, 3)), np.zeros((0, 4, 4)), np.zeros((0, 2), np.int64)
    return np.stack(K), np.stack(T), np.array(sizes, np.int64)


def view_evidence(ws: Workspace, vertices: np.ndarray, margin: float, carve: bool = True
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Per vertex [N,3], from one projection into each depth map: the finest pixel footprint [N]
    (:func:`~mvs_pipeline.geometry.free_space.pixel_footprint`, ``inf`` where no map frames it), and with
    ``carve`` how many maps see through it and see it ([N] each, :func:`carve_votes`; zeros without);
    and how many depth maps there were."""
    footprint = np.full(len(vertices), np.inf)
    free = np.zeros(len(vertices), np.int32)
    seen = np.zeros(len(vertices), np.int32)
    used = 0
    cameras = read_sparse_model(ws.sparse_dir, with_points=False).cameras
    for name, cam in sorted(cameras.items()):
        path = ws.depth_path(name)
        if not path.is_file():
            continue
        depth = kept_depth(ws, name) if carve else None
        if depth is not None:
            cam.check_map_size(depth.shape)
            h, w = depth.shape
        else:
            h, w = np.load(path, mmap_mode="r").shape[:2] if path.suffix == ".npy" else load_map(path).shape[:2]
        K = cam.K_at(h, w)
        inside, x, y, z = nearest_pixels(vertices, K, cam.cam_from_world, w, h)
        footprint[inside] = np.minimum(footprint[inside], z[inside] / (0.5 * (K[0, 0] + K[1, 1])))
        if depth is not None:
            f, s = votes_at_pixels(inside, x, y, z, depth, margin)
            free += f
            seen += s
        used += 1
    return footprint, free, seen, used


def unseen_vertices(ws: Workspace, vertices: np.ndarray, cloud: np.ndarray, max_distance: float,
                    carve_views: int, spacing_cap: float = SPACING_CAP,
                    footprint_factor: float = FOOTPRINT_FACTOR) -> tuple[np.ndarray, dict[str, Any]]:
    """[N] bool: vertices [N,3] of invented surface, farther than ``max_distance`` from the cloud
    [P,3] (up to ``spacing_cap`` times it where the cloud is sparse, as far as ``footprint_factor``
    pixel footprints of the depth maps explain the sparsity; 0 = footprint not used) or seen through
    by >= ``carve_views`` depth maps (0 = that test off); and what was found."""
    voxel = max_distance / 4
    centres = voxel_centres(cloud, voxel)  # every point within 0.43 voxel of a centre
    footprint = free = seen = None
    used = 0
    if footprint_factor > 0 or carve_views > 0:
        fp, free, seen, used = view_evidence(ws, vertices, max_distance, carve=carve_views > 0)
        footprint = fp if footprint_factor > 0 and used else None
    far = far_from_cloud(vertices, centres, max_distance, cap=spacing_cap, footprint=footprint,
                         footprint_factor=footprint_factor)
    info: dict[str, Any] = {"trim_distance": round(float(max_distance), 6), "far_vertices": int(far.sum()),
                            "spacing_cap": spacing_cap,
                            "footprint_factor": footprint_factor if footprint is not None else None}
    remove = far.copy()
    if carve_views > 0:
        carved = (free >= carve_views) & (free > seen) & ~far
        remove |= carved
        info.update(carved_vertices=int(carved.sum()), carve_depth_maps=used)
        if used == 0:
            logger.info("mesh: no depth maps in %s: the surface is trimmed by its distance to the cloud only",
                        ws.depth_dir)
    logger.info("mesh: trimmed %d of %d vertices where nothing was seen (%d farther than %.4g from the cloud, "
                "%d seen through by >= %d depth maps)", int(remove.sum()), len(vertices), info["far_vertices"],
                max_distance, info.get("carved_vertices", 0), carve_views)
    return remove, info
