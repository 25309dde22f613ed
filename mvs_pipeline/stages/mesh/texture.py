"""Textured mesh (part of the mesh stage): a texture atlas cut from the registered photos.

From the Poisson mesh, the undistorted photos in ``OUT/images`` and their cameras in ``OUT/sfm/sparse``:

1. Every registered photo must be in ``OUT/images`` (one error names the missing ones); a model
   with no registered photo is refused.
2. **Visibility** of a subsample of the mesh vertices in every photo: in front of the camera, inside
   the frame, and not hidden by the mesh itself (the ray from the camera centre reaches the vertex
   before anything else; Open3D ``RaycastingScene``). A visible vertex gets the quality
   ``f^2 |cos| / d^2``: how many pixels of the photo cover a unit of its surface.
3. **Photo selection**: greedily the photos that most raise the summed best quality over the
   vertices, ``texture_photos`` of them (more photos cost time and blur the texture a little).
4. **Exposure**: one gain per photo and colour channel so that the photos agree where they overlap
   (Brown and Lowe's gain compensation on the mean colours of vertices two photos share, with a
   prior towards gain 1), applied to every photo before baking.
5. **Vertex colours** of ``mesh.ply`` from the gain-corrected photos, weighted towards the best view.
6. **Atlas** (:mod:`mvs_pipeline.stages.mesh.atlas`): on the mesh (a copy decimated to
   ``texture_max_triangles`` when it is larger), every triangle takes the photo that sees all its
   corners largest, smoothed so neighbours share a photo; each chart's texture is the crop of its
   photo, at the photo's resolution when the crops fit in ``texture_size``; triangles no photo sees
   take their vertex colours. No unwrapper: any mesh, manifold or not, in pieces or not, textures.
7. ``OUT/mesh/textured.obj`` + ``textured.mtl`` + ``textured.png`` and ``OUT/mesh/textured.glb``
   (one file, glTF 2.0 binary, :func:`~mvs_pipeline.io.gltf.textured_glb_bytes`), the PNG encoded once.

Shape key: V photos, N points or vertices, F faces, M unshared (position, uv) vertices, S texture
side, H, W image height and width.
"""

from __future__ import annotations

import time
from typing import Any

import cv2
import numpy as np

from ...errors import InputError, StageError
from ...geometry.intrinsics import PinholeCamera
from ...io.atomic import write_bytes_atomic, write_text_atomic
from ...io.colmap import read_sparse_model
from ...io.frame import read_frame
from ...io.gltf import textured_glb_bytes
from ...io.masks import load_mask, resize_mask
from ...io.obj import mtl_text, textured_obj_text
from ...log import logger, progress
from ...workspace import Workspace
from .atlas import Atlas, build_atlas, face_adjacency, projected_area, select_labels

SAMPLE_VERTICES = 20_000
"""Vertices sampled for photo selection and exposure gains (all vertices get colours)."""
MIN_SHARED = 30
"""Vertices two photos must share before their colours enter the exposure gains."""


# --- pure geometry and colour helpers -------------------------------------------------------------
def project(points: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates uv [N,2] (x right, y down, pixel centres at integers) and depth z [N] of
    world points [N,3] in a pinhole camera K [3,3], cam_from_world [4,4].

    >>> uv, z = project(np.array([[0.0, 0.0, 2.0]]), np.diag([100.0, 100.0, 1.0]), np.eye(4))
    >>> uv.tolist(), z.tolist()
    ([[0.0, 0.0]], [2.0])
    """
    pc = points @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (pc @ K.T)[:, :2] / z[:, None]
    return uv, z


def view_quality(points: np.ndarray, normals: np.ndarray, K: np.ndarray, cam_from_world: np.ndarray,
                 width: int, height: int, unoccluded: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Quality weight [N] (0 = not seen) and pixel coordinates uv [N,2] of points [N,3] with unit
    normals [N,3] in one photo.

    The weight is ``fx fy |cos| / d^2``, the photo's pixels per unit of surface around the point
    (|cos| so that open surfaces seen from behind count too); points behind the camera, outside the
    frame or flagged False in ``unoccluded`` [N] get 0.
    """
    uv, z = project(points, K, cam_from_world)
    center = -cam_from_world[:3, :3].T @ cam_from_world[:3, 3]
    ray = points - center
    dist = np.linalg.norm(ray, axis=1)
    cos = np.abs(np.sum(ray * normals, axis=1)) / np.maximum(dist, 1e-12)
    inside = (z > 0) & np.isfinite(uv).all(1) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) \
        & (uv[:, 0] <= width - 1) & (uv[:, 1] <= height - 1)
    if unoccluded is not None:
        inside &= unoccluded
    weight = np.where(inside, K[0, 0] * K[1, 1] * cos / np.maximum(dist, 1e-12) ** 2, 0.0)
    return weight, uv


def select_views(weights: np.ndarray, count: int) -> list[int]:
    """Indices of ``count`` photos (rows of weights [V,N], 0 = unseen) chosen greedily to maximise
    the summed best weight over the N points, best first; photos that add nothing are left out.

    >>> select_views(np.array([[1.0, 1.0, 0.0], [1.0, 1.0, 0.1], [0.0, 0.0, 2.0]]), 2)
    [1, 2]
    """
    if weights.ndim != 2:
        raise ValueError(f"weights must be [V,N], got shape {weights.shape}")
    best = np.zeros(weights.shape[1])
    chosen: list[int] = []
    left = np.ones(len(weights), bool)
    for _ in range(min(count, len(weights))):
        gain = np.where(left, np.maximum(weights - best, 0).sum(1), -1.0)
        i = int(np.argmax(gain))
        if gain[i] <= 0:
            break
        chosen.append(i)
        left[i] = False
        best = np.maximum(best, weights[i])
    return chosen


def exposure_gains(colors: np.ndarray, seen: np.ndarray, sigma_noise: float = 10 / 255,
                   sigma_gain: float = 0.5, min_shared: int = MIN_SHARED,
                   clip: tuple[float, float] = (0.5, 2.0)) -> np.ndarray:
    """Per-photo, per-channel gains [V,3] that make photos agree on the points they share.

    colors [V,N,3] in [0,1] (the colour of point n in photo v), seen [V,N] bool. Minimises Brown and
    Lowe's (IJCV 2007) gain-compensation error
    ``sum_ij N_ij ((g_i I_ij - g_j I_ji)^2 / sigma_noise^2 + (1 - g_i)^2 / sigma_gain^2)``, where
    ``I_ij`` is photo i's mean colour over the N_ij points it shares with photo j (pairs sharing
    fewer than ``min_shared`` points, and clipped or black samples, are left out). Linear in g.
    The gains are then divided by their median, so the photo of typical exposure keeps its colours
    (a photo that shares too little with the others keeps gain 1);
    as that fixes the overall level, the prior is weaker than Brown and Lowe's sigma_gain = 0.1, which
    would leave a photo 40% too dark still 25% too dark.

    >>> c = np.full((2, 100, 3), 0.5); c[1] *= 0.8
    >>> g = exposure_gains(c, np.ones((2, 100), bool), sigma_gain=10.0)
    >>> bool(np.allclose(g[0] * 0.5, g[1] * 0.4, atol=1e-3))
    True
    """
    V = colors.shape[0]
    if colors.shape[:2] != seen.shape or colors.shape[2] != 3:
        raise ValueError(f"colors [V,N,3] and seen [V,N] do not match: {colors.shape}, {seen.shape}")
    usable = seen & np.all((colors > 0.02) & (colors < 0.98), axis=2)
    u = usable.astype(np.float64)
    shared = u @ u.T  # [V,V] points seen (unclipped) by both
    sums = np.einsum("in,jn,inc->ijc", u, u, colors)  # [V,V,3] sum of photo i's colour over shared points
    gains = np.ones((V, 3))
    pair = (shared >= min_shared) & ~np.eye(V, dtype=bool)
    mean = np.where(pair[..., None], sums / np.maximum(shared, 1)[..., None], 0.0)  # I_ij
    n = np.where(pair, shared, 0.0)
    for c in range(3):
        A = np.zeros((V, V))
        b = np.zeros(V)
        Iij, Iji = mean[..., c], mean[..., c].T
        A[np.diag_indices(V)] = (n * (Iij ** 2 / sigma_noise ** 2 + 1 / sigma_gain ** 2)).sum(1)
        A -= n * Iij * Iji / sigma_noise ** 2
        b += n.sum(1) / sigma_gain ** 2
        alone = n.sum(1) == 0
        A[alone, :] = 0
        A[alone, alone] = 1
        b[alone] = 1
        gains[:, c] = np.linalg.solve(A, b)
    # the prior only fixes the overall level loosely: keep the typical photo's exposure as it is
    linked = n.sum(1) > 0
    if linked.any():
        gains[linked] /= np.median(gains[linked], axis=0, keepdims=True)
    return np.clip(gains, *clip)


def blend_colors(colors: np.ndarray, weights: np.ndarray, sharpness: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """Colours [N,3] blended over photos from colors [V,N,3] with quality weights [V,N] (0 = unseen),
    each photo weighted by ``(w / w_best)^sharpness`` so the best view dominates; and seen [N].

    >>> c, s = blend_colors(np.array([[[1.0, 0, 0]], [[0, 0, 1.0]]]), np.array([[2.0], [1.0]]))
    >>> c.round(3).tolist(), s.tolist()
    ([[0.941, 0.0, 0.059]], [True])
    """
    best = weights.max(0)
    seen = best > 0
    rel = np.where(seen[None], weights / np.where(seen, best, 1)[None], 0.0) ** sharpness
    total = rel.sum(0)
    out = np.einsum("vn,vnc->nc", rel, colors) / np.where(seen, total, 1)[:, None]
    return out, seen


def unshare_uv_seams(faces: np.ndarray, corner_uvs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-vertex UVs for formats that store one UV per vertex (OBJ, glTF).

    faces [F,3] int, corner_uvs [F,3,2] (the UV of each face corner, as the atlas gives
    them). A vertex whose corners carry different UVs (it lies on a chart seam) is split. Returns
    source [M] (the original vertex of each new vertex), uvs [M,2] and new faces [F,3].

    >>> src, uv, f = unshare_uv_seams(np.array([[0, 1, 2], [2, 1, 3]]),
    ...     np.array([[[0, 0], [1, 0], [0, 1]], [[0, 1], [1, 0.5], [1, 1]]], float))
    >>> src.tolist(), f.tolist()
    ([0, 1, 1, 2, 3], [[0, 1, 3], [3, 2, 4]])
    """
    if faces.ndim != 2 or faces.shape[1] != 3 or corner_uvs.shape != (*faces.shape, 2):
        raise ValueError(f"faces [F,3] and corner_uvs [F,3,2] expected, got {faces.shape}, {corner_uvs.shape}")
    q = np.round(corner_uvs.reshape(-1, 2).astype(np.float64) * (1 << 20)).astype(np.int64)
    vertex = faces.reshape(-1).astype(np.int64)
    # distinct (vertex, u, v) rows in sorted order, as np.unique(axis=0) gives them at a fifth of its time
    order = np.lexsort((q[:, 1], q[:, 0], vertex))
    sv, su, sw = vertex[order], q[order, 0], q[order, 1]
    new = np.ones(len(order), bool)
    new[1:] = (sv[1:] != sv[:-1]) | (su[1:] != su[:-1]) | (sw[1:] != sw[:-1])
    inverse = np.empty(len(order), np.int64)
    inverse[order] = np.cumsum(new) - 1
    first = order[new]
    return vertex[first], corner_uvs.reshape(-1, 2)[first].astype(np.float64), inverse.reshape(-1, 3)


# --- workspace steps --------------------------------------------------------------------------------
def registered_photos(ws: Workspace) -> list[PinholeCamera]:
    """Every registered photo of ``OUT/sfm/sparse``, refusing a model with none or photos missing
    from ``OUT/images`` (one error naming them)."""
    model = read_sparse_model(ws.sparse_dir, with_points=False)
    if not model.cameras:
        raise StageError(f"cannot texture the mesh: the SfM model in {ws.sparse_dir} has no registered photo "
                         "(set mesh.texture: false to keep the untextured mesh)")
    missing = sorted(n for n in model.cameras if not (ws.images_dir / n).is_file())
    if missing:
        shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
        raise InputError(f"cannot texture the mesh: {len(missing)} registered photo(s) missing from "
                         f"{ws.images_dir}: {shown}; rerun the sfm stage (mvs-recon sfm PHOTOS OUT --overwrite) "
                         "or set mesh.texture: false")
    return [c for _, c in sorted(model.cameras.items())]


def load_photo(ws: Workspace, photo: PinholeCamera) -> tuple[np.ndarray, np.ndarray]:
    """RGB float32 [H,W,3] in [0,1] of a photo and its K [3,3] for the size as stored."""
    path = ws.images_dir / photo.name
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"cannot texture the mesh: {path} is not a readable image")
    h, w = img.shape[:2]
    sx, sy = w / photo.width, h / photo.height
    if max(sx, sy) / min(sx, sy) > 1.02:
        raise InputError(f"cannot texture the mesh: {path} is {w}x{h} but its camera is "
                         f"{photo.width}x{photo.height}; rerun the sfm stage with --overwrite")
    K = photo.K.copy()
    K[0] *= sx
    K[1] *= sy
    return np.ascontiguousarray(img[..., ::-1], np.float32) / 255.0, K


def photo_masks(ws: Workspace, photos: list[PinholeCamera]) -> dict[str, np.ndarray | None]:
    """Each photo's object mask [H,W] bool at its camera's size (``--masks``), None without one."""
    if not ws.has_masks:
        return {p.name: None for p in photos}
    return {p.name: load_mask(ws.mask_path(p.name), (p.height, p.width)) if ws.mask_path(p.name).is_file() else None
            for p in photos}


class Visibility:
    """Which mesh points each photo sees, through one Open3D ray-casting scene of the mesh."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, scale: float) -> None:
        import open3d as o3d

        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, np.float32)),
                                 o3d.core.Tensor(np.ascontiguousarray(faces, np.uint32)))
        self.tol = 1e-3 * scale

    def unoccluded(self, points: np.ndarray, center: np.ndarray) -> np.ndarray:
        """[N] bool: the segment from the camera centre [3] to each point [N,3] hits nothing
        more than ``tol`` before the point."""
        d = (points - center).astype(np.float32)
        length = np.linalg.norm(d, axis=1)
        # the segment is shortened by tol and any hit on it occludes (an any-hit test: half the time of
        # the first hit); the direction's length makes tfar = 1 its end
        shrink = np.maximum(1 - self.tol / np.maximum(length, 1e-30), 0)
        rays = np.empty((len(d), 6), np.float32)
        rays[:, :3] = center
        rays[:, 3:] = d * shrink[:, None]
        return ~self.scene.test_occlusions(self._o3d.core.Tensor(rays), tfar=1.0).numpy().astype(bool)

    def quality(self, points: np.ndarray, normals: np.ndarray, K: np.ndarray, photo: PinholeCamera,
                width: int, height: int, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """:func:`view_quality` with the occlusion test (and, with the photo's object ``mask`` [H,W] bool,
        0 where a point lands outside it): weight [N], uv [N,2]."""
        weight, uv = view_quality(points, normals, K, photo.cam_from_world, width, height)
        if mask is not None:
            weight = weight * inside_mask(mask, uv, width, height)
        idx = np.nonzero(weight > 0)[0]
        if len(idx):
            center = -photo.cam_from_world[:3, :3].T @ photo.cam_from_world[:3, 3]
            weight[idx[~self.unoccluded(points[idx], center)]] = 0
        return weight, uv


def inside_mask(mask: np.ndarray, uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """[N] bool: pixel coordinates uv [N,2] of an image of ``width`` x ``height`` fall inside ``mask``
    [H,W] bool (any size: scaled); False outside the frame.

    >>> inside_mask(np.array([[True, False]]), np.array([[0.2, 0.0], [1.4, 0.0]]), 2, 1).tolist()
    [True, False]
    """
    h, w = mask.shape
    uv = np.nan_to_num(uv, nan=-1.0)
    u = np.floor((uv[:, 0] + 0.5) * w / width).astype(np.int64)
    v = np.floor((uv[:, 1] + 0.5) * h / height).astype(np.int64)
    ok = (u >= 0) & (v >= 0) & (u < w) & (v < h)
    out = np.zeros(len(uv), bool)
    out[ok] = mask[v[ok], u[ok]]
    return out


def sample_colors(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear colours [N,3] of an image [H,W,3] (float32) at pixel coordinates uv [N,2], clamped to
    the frame (non-finite coordinates read pixel 0, 0). Through OpenCV's remap (within 1e-4 of the
    weights computed in float64), a tenth of the time of indexing four neighbours in numpy.

    >>> img = np.zeros((2, 2, 3), np.float32); img[:, 1] = 1.0
    >>> sample_colors(img, np.array([[0.5, 0.0], [5.0, 1.0], [np.nan, 0.0]]))[:, 0].tolist()
    [0.5, 1.0, 0.0]
    """
    h, w = image.shape[:2]
    x = np.clip(np.nan_to_num(uv[:, 0], nan=0.0), 0, w - 1).astype(np.float32)
    y = np.clip(np.nan_to_num(uv[:, 1], nan=0.0), 0, h - 1).astype(np.float32)
    n = len(x)
    if n == 0:
        return np.zeros((0, 3), np.float32)
    cols = 4096  # remap's maps are images: at most 32767 a side
    pad = (-n) % cols
    mx = np.pad(x, (0, pad)).reshape(-1, cols)
    my = np.pad(y, (0, pad)).reshape(-1, cols)
    out = cv2.remap(np.ascontiguousarray(image, np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, image.shape[2])[:n].astype(np.float32)


def photo_vertex_colors(vis: Visibility, vertices: np.ndarray, normals: np.ndarray, photos: list[PinholeCamera],
                        images: list[np.ndarray], Ks: list[np.ndarray], sharpness: float = 4.0,
                        masks: list[np.ndarray | None] | None = None, weights: np.ndarray | None = None
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`blend_colors` of vertices [N,3] (unit normals [N,3]) over photos (images [H,W,3],
    Ks [3,3], optional object masks [H,W] bool) in two passes, so that only the weights [V,N] (float32)
    are held, not V colour arrays. Returns colours [N,3], seen [N] and the weights [V,N]
    (:meth:`Visibility.quality`, 0 = unseen or outside the photo's mask; computed unless given)."""
    masks = masks or [None] * len(photos)
    if weights is None:
        weights = np.stack([vis.quality(vertices, normals, K, p, img.shape[1], img.shape[0], m)[0]
                            .astype(np.float32) for p, img, K, m in zip(photos, images, Ks, masks, strict=True)])
    elif weights.shape != (len(photos), len(vertices)):
        raise ValueError(f"weights [V,N] = {(len(photos), len(vertices))} expected, got {weights.shape}")
    best = weights.max(0)
    seen = best > 0
    total = np.zeros(len(vertices))
    acc = np.zeros((len(vertices), 3))
    for w, p, img, K in zip(weights, photos, images, Ks, strict=True):
        idx = np.nonzero(w > 0)[0]
        uv, _ = project(vertices[idx], K, p.cam_from_world)
        rel = (w[idx] / best[idx]).astype(np.float64) ** sharpness
        acc[idx] += rel[:, None] * sample_colors(img, uv)
        total[idx] += rel
    return acc / np.where(seen, total, 1)[:, None], seen, weights


def _texture_mesh_copy(mesh, max_triangles: int):
    """Legacy Open3D copy of ``mesh`` decimated to ``max_triangles`` (0 or more than the mesh has:
    the mesh itself), with vertex normals (no colours).

    Open3D's tensor quadric decimation (VTK's) takes half the legacy one's time but may stop short of
    the target; what it leaves above ``max_triangles`` the legacy one removes."""
    import open3d as o3d

    if max_triangles <= 0 or len(mesh.triangles) <= max_triangles:
        return mesh
    tmesh = o3d.t.geometry.TriangleMesh()
    tmesh.vertex.positions = o3d.core.Tensor(np.asarray(mesh.vertices, np.float64))
    tmesh.triangle.indices = o3d.core.Tensor(np.asarray(mesh.triangles, np.int64))
    out = tmesh.simplify_quadric_decimation(1 - max_triangles / len(mesh.triangles)).to_legacy()
    if len(out.triangles) > max_triangles:
        out = out.simplify_quadric_decimation(max_triangles)
    out.remove_degenerate_triangles()
    out.remove_unreferenced_vertices()
    out.compute_vertex_normals()
    return out


def nearest_alike(vertices: np.ndarray, normals: np.ndarray, queries: np.ndarray, query_normals: np.ndarray,
                  k: int = 4, min_cos: float = 0.5) -> np.ndarray:
    """Index [M] of the nearest of vertices [N,3] to each of queries [M,3] whose unit normal [N,3] agrees
    with the query's [M,3] (cosine above ``min_cos``), among its ``k`` nearest; -1 where none does (the
    other side of a thin wall is near but faces away).

    >>> v = np.array([[0.0, 0, 0], [0, 0, 0.01], [1, 0, 0]]); n = np.array([[0, 0, -1.0], [0, 0, 1], [0, 0, 1]])
    >>> nearest_alike(v, n, np.array([[0.0, 0, 0.001], [5, 5, 5]]), np.array([[0, 0, 1.0], [1, 0, 0]]), k=2).tolist()
    [1, -1]
    """
    from scipy.spatial import cKDTree

    k = min(k, len(vertices))
    _, idx = cKDTree(vertices).query(queries, k=k, workers=-1)
    idx = idx.reshape(len(queries), k)
    agree = np.einsum("mkc,mc->mk", normals[idx], query_normals) > min_cos
    first = np.argmax(agree, axis=1)
    return np.where(agree.any(1), idx[np.arange(len(queries)), first], -1)


def projection_atlas(vertices: np.ndarray, faces: np.ndarray, weights: np.ndarray, photos: list[PinholeCamera],
                     images: list[np.ndarray], Ks: list[np.ndarray], vertex_colors: np.ndarray,
                     size: int) -> Atlas:
    """:func:`~mvs_pipeline.stages.mesh.atlas.build_atlas` of faces [F,3] (vertices [N,3]) from the
    photos (images [H,W,3] float in [0,1], Ks [3,3]) that see all three corners of a face (weights
    [V,N] > 0, :meth:`Visibility.quality`), each face's quality its projected area in pixels.
    Faces no photo sees take the mean colour of their vertices (vertex_colors [N,3] in [0,1])."""
    quality = np.zeros((len(faces), len(photos)))
    uvs = []
    for v, (p, K) in enumerate(zip(photos, Ks, strict=True)):
        uvs.append(project(vertices, K, p.cam_from_world)[0])
        visible = np.nonzero((weights[v][faces] > 0).all(1))[0]
        quality[visible, v] = projected_area(uvs[v][faces[visible]])
    pairs = face_adjacency(faces)
    labels = select_labels(quality, pairs)
    corners = []  # build_atlas reads each photo's rows of the faces it labels only: the others stay unwritten
    for v, uv in enumerate(uvs):
        c = np.zeros((len(faces), 3, 2))
        idx = np.nonzero(labels == v)[0]
        c[idx] = np.nan_to_num(uv[faces[idx]])
        corners.append(c)
    face_colors = np.clip(vertex_colors[faces].mean(1) * 255 + 0.5, 0, 255).astype(np.uint8)
    photos8 = [np.clip(im * 255 + 0.5, 0, 255).astype(np.uint8) for im in images]
    return build_atlas(vertices, faces, corners, labels, pairs, photos8, face_colors, size)


def write_textured(ws: Workspace, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray,
                   corner_uvs: np.ndarray, texture: np.ndarray) -> tuple[dict[str, str], int]:
    """``textured.obj`` + ``textured.mtl`` + ``textured.png`` and ``textured.glb`` in OUT/mesh (each
    written atomically) of faces [F,3] of vertices [N,3] with normals [N,3], the UVs of their corners
    [F,3,2] (as the atlas gives them; seams split, :func:`unshare_uv_seams`) and texture [S,S,3] uint8
    (row 0 = top). The PNG is encoded once, for the file and the GLB. Returns {kind: path} and the
    count of written (split) vertices."""
    src, uvs, new_faces = unshare_uv_seams(faces, corner_uvs)
    ok, png = cv2.imencode(".png", np.ascontiguousarray(texture[..., ::-1]))
    if not ok:
        raise StageError("could not encode the texture as PNG")
    png = png.tobytes()
    v, n = vertices[src], normals[src]
    write_bytes_atomic(ws.texture_png_path, png)
    write_text_atomic(ws.textured_mtl_path, mtl_text(ws.texture_png_path.name))
    write_text_atomic(ws.textured_obj_path, textured_obj_text(v, uvs, n, new_faces, ws.textured_mtl_path.name))
    frame = read_frame(ws.frame_json_path)
    write_bytes_atomic(ws.textured_glb_path, textured_glb_bytes(v, new_faces, n, uvs, png, frame))
    return ({"obj": str(ws.textured_obj_path), "mtl": str(ws.textured_mtl_path),
             "png": str(ws.texture_png_path), "glb": str(ws.textured_glb_path)}, len(src))


def texture_mesh(ws: Workspace, mesh, *, texture_size: int, texture_photos: int, texture_max_triangles: int,
                 texture_exposure: bool, num_threads: int) -> dict[str, Any]:
    """Bake the textured mesh of the Open3D legacy ``mesh`` (with vertex normals) into OUT/mesh and
    replace its vertex colours by colours from the photos; returns what was done (for the summary).

    The options are the mesh stage's keys of the same names (``MeshConfig.texture_options()``)."""
    import open3d as o3d

    t_start = time.perf_counter()
    photos = registered_photos(ws)
    vertices = np.asarray(mesh.vertices, np.float64)
    faces = np.asarray(mesh.triangles, np.int64)
    if not mesh.has_vertex_normals():
        mesh.compute_vertex_normals()
    normals = np.asarray(mesh.vertex_normals, np.float64)
    scale = float(np.linalg.norm(vertices.max(0) - vertices.min(0))) or 1.0
    vis = Visibility(vertices, faces, scale)

    # 2-3: which photos see the surface best
    rng = np.random.default_rng(0)
    sample = np.sort(rng.choice(len(vertices), min(SAMPLE_VERTICES, len(vertices)), replace=False))
    masks = photo_masks(ws, photos)
    count = texture_photos if texture_photos > 0 else len(photos)
    full = None
    if len(photos) <= count:  # every photo may be chosen: weigh all vertices once, select on the sample
        full = np.stack([vis.quality(vertices, normals, p.K, p, p.width, p.height, masks[p.name])[0]
                         .astype(np.float32) for p in photos])
        qualities = full[:, sample]
    else:
        qualities = np.stack([vis.quality(vertices[sample], normals[sample], p.K, p, p.width, p.height,
                                          masks[p.name])[0] for p in photos])
    if not (qualities > 0).any():
        raise StageError("cannot texture the mesh: none of the registered photos sees it "
                         "(the mesh and OUT/sfm/sparse do not belong together?)")
    chosen = select_views(qualities, count)
    photos = [photos[i] for i in chosen]
    logger.info("mesh: texturing from %d of %d registered photos (%s)", len(photos), len(qualities),
                ", ".join(p.name for p in photos[:8]) + (" ..." if len(photos) > 8 else ""))

    # 4: exposure gains from the sampled vertices the chosen photos share
    images, Ks = [], []
    for p in progress(photos, desc="texture: photos"):
        img, K = load_photo(ws, p)
        images.append(img)
        Ks.append(K)
    chosen_masks = [None if masks[p.name] is None else resize_mask(masks[p.name], img.shape[:2])
                    for p, img in zip(photos, images, strict=True)]
    sample_w, sample_c = [], []
    for i, p, img, K, m in zip(chosen, photos, images, Ks, chosen_masks, strict=True):
        if img.shape[:2] == (p.height, p.width):  # the photo as its camera: the weights of step 3 hold
            w, uv = qualities[i], project(vertices[sample], K, p.cam_from_world)[0]
        else:
            w, uv = vis.quality(vertices[sample], normals[sample], K, p, img.shape[1], img.shape[0], m)
        sample_w.append(w)
        sample_c.append(sample_colors(img, uv))
    gains = np.ones((len(photos), 3))
    if texture_exposure and len(photos) > 1:
        gains = exposure_gains(np.stack(sample_c), np.stack(sample_w) > 0)
        images = [np.clip(img * g.astype(np.float32)[None, None, :], 0, 1)
                  for img, g in zip(images, gains, strict=True)]

    # 5: vertex colours of the full mesh
    as_camera = all(img.shape[:2] == (p.height, p.width) for p, img in zip(photos, images, strict=True))
    colors, seen, weights = photo_vertex_colors(vis, vertices, normals, photos, images, Ks, masks=chosen_masks,
                                                weights=full[chosen] if full is not None and as_camera else None)
    old = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else np.full((len(vertices), 3), 0.7)
    mesh.vertex_colors = o3d.utility.Vector3dVector(np.where(seen[:, None], colors, old))
    t_colors = time.perf_counter()

    # 6: the atlas cut from the photos, on a decimated copy when the mesh is larger than allowed
    tex_legacy = _texture_mesh_copy(mesh, texture_max_triangles)
    if tex_legacy is not mesh:
        # each copy vertex sees what its nearest mesh.ply vertex facing the same way sees (decimation moves
        # vertices by a fraction of an edge), at a tenth of the time of casting its rays again
        near = nearest_alike(vertices, normals, np.asarray(tex_legacy.vertices, np.float64),
                             np.asarray(tex_legacy.vertex_normals, np.float64))
        weights = np.where(near >= 0, weights[:, np.maximum(near, 0)], 0)
        tex_colors = np.asarray(mesh.vertex_colors)[np.maximum(near, 0)]
    else:
        tex_colors = np.asarray(mesh.vertex_colors)
    t_copy = time.perf_counter()
    atlas = projection_atlas(np.asarray(tex_legacy.vertices, np.float64), np.asarray(tex_legacy.triangles, np.int64),
                             weights, photos, images, Ks, tex_colors, texture_size)
    t_atlas = time.perf_counter()

    # 7: files
    files, written_vertices = write_textured(ws, np.asarray(tex_legacy.vertices), np.asarray(tex_legacy.triangles),
                                             np.asarray(tex_legacy.vertex_normals), atlas.corner_uvs, atlas.texture)
    t_end = time.perf_counter()
    height, width = atlas.texture.shape[:2]
    info = {
        "photos": [p.name for p in photos], "registered_photos": len(qualities),
        "texture_size": [width, height], "triangles": len(tex_legacy.triangles),
        "vertices": written_vertices, "charts": atlas.charts, "texels_per_photo_pixel": round(atlas.scale, 4),
        "photo_area_fraction": round(atlas.photo_area_fraction, 4),
        "faces_per_photo": {p.name: int((atlas.labels == i).sum()) for i, p in enumerate(photos)},
        "vertex_colour_fraction": round(float(seen.mean()), 4),
        "gains": {p.name: [round(float(v), 3) for v in g] for p, g in zip(photos, gains, strict=True)},
        "files": files,
        "seconds": {"views_and_colours": round(t_colors - t_start, 2), "decimate": round(t_copy - t_colors, 2),
                    "atlas": round(t_atlas - t_copy, 2), "write": round(t_end - t_atlas, 2),
                    "total": round(t_end - t_start, 2)},
    }
    logger.info("mesh: textured mesh %d triangles, %d charts, %dx%d atlas (%.2f texels per photo pixel, %.1f%% "
                "of the surface from the photos), %.1f s -> %s", info["triangles"], atlas.charts, width, height,
                atlas.scale, 100 * atlas.photo_area_fraction, info["seconds"]["total"], ws.textured_glb_path)
    return info
