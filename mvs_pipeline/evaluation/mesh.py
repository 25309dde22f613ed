"""Mesh metrics against the truth, scored the way point clouds are (:mod:`.pointcloud`).

The mesh's surface is sampled uniformly by area at a fixed density (one sample per ``spacing^2`` of
surface, seeded), so a mesh is scored for the surface it shows, not for how its triangles are
spread; the samples are then scored like a cloud: precision (share of samples within the threshold
of the ground truth), recall (share of ground-truth points within the threshold of the samples) and
their F-score. Besides:

* **normal consistency**: the mean ``|cos|`` between a sample's face normal and the normal of its
  nearest ground-truth point, over the samples within the threshold, averaged with the same from
  the ground truth's side (1 = the same orientation everywhere; needs ground-truth normals);
* **coverage**: the share of the true surface's *area* within the threshold of the mesh (needs a
  ground-truth mesh; the ground truth may also be a cloud of the seen surface, e.g. from depth maps,
  which recall then uses, while coverage still counts the whole true surface).

Shape key: N vertices, F faces, S surface samples, M ground-truth points.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..errors import InputError

MAX_SAMPLES = 3_000_000
"""Above this many samples the spacing is widened (and the summary says so) to bound time and memory."""


def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area [F] of each face of vertices [N,3], faces [F,3].

    >>> face_areas(np.array([[0, 0, 0], [2, 0, 0], [0, 1, 0]], float), np.array([[0, 1, 2]])).tolist()
    [1.0]
    """
    p = np.asarray(vertices, np.float64)[np.asarray(faces, np.int64)]
    return 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)


def sample_surface(vertices: np.ndarray, faces: np.ndarray, spacing: float, seed: int = 0,
                   max_samples: int = MAX_SAMPLES) -> tuple[np.ndarray, np.ndarray, float]:
    """Uniform samples of a mesh's surface at one sample per ``spacing^2`` of area: points [S,3],
    their unit face normals [S,3] and the spacing used (wider than asked when the area would need
    more than ``max_samples``). Faces are drawn with probability proportional to their area, points
    uniformly inside them; the same seed gives the same samples.

    >>> v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    >>> p, n, s = sample_surface(v, np.array([[0, 1, 2], [0, 2, 3]]), 0.01)
    >>> len(p), bool(np.all(n == [0, 0, 1])), s
    (10000, True, 0.01)
    """
    if spacing <= 0:
        raise ValueError(f"spacing must be > 0, got {spacing}")
    vertices = np.asarray(vertices, np.float64).reshape(-1, 3)
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    areas = face_areas(vertices, faces) if len(faces) else np.zeros(0)
    total = float(areas.sum())
    if total <= 0:
        return np.zeros((0, 3)), np.zeros((0, 3)), spacing
    count = int(round(total / spacing ** 2))
    if count > max_samples:
        spacing = float(np.sqrt(total / max_samples))
        count = max_samples
    count = max(count, 1)
    rng = np.random.default_rng(seed)
    face = rng.choice(len(faces), size=count, p=areas / total)
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)  # uniform in the triangle: barycentrics (1 - s, s (1 - r2), s r2)
    p = vertices[faces[face]]
    points = (1 - s)[:, None] * p[:, 0] + (s * (1 - r2))[:, None] * p[:, 1] + (s * r2)[:, None] * p[:, 2]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    return points, normals, spacing


@dataclass
class MeshMetrics:
    threshold: float
    precision: float
    recall: float
    fscore: float
    accuracy_mean: float
    accuracy_median: float
    completeness_mean: float
    completeness_median: float
    normal_consistency: float | None
    coverage: float | None
    spacing: float
    area: float
    num_samples: int
    num_gt: int

    def as_dict(self) -> dict:
        return asdict(self)


def _matched_cos(src_normals: np.ndarray, dst_normals: np.ndarray, idx: np.ndarray, close: np.ndarray) -> float:
    if not close.any():
        return float("nan")
    cos = np.abs(np.sum(src_normals[close] * dst_normals[idx[close]], axis=1))
    return float(np.mean(np.clip(cos, 0, 1)))


def mesh_metrics(vertices: np.ndarray, faces: np.ndarray, gt_points: np.ndarray, threshold: float,
                 gt_normals: np.ndarray | None = None, gt_mesh: tuple[np.ndarray, np.ndarray] | None = None,
                 spacing: float | None = None, seed: int = 0, workers: int = -1) -> MeshMetrics:
    """Scores of the mesh vertices [N,3], faces [F,3] against ground-truth points gt_points [M,3]
    (with unit normals gt_normals [M,3] when known) at distance ``threshold``; see the module
    docstring. ``gt_mesh`` (vertices, faces) adds coverage (and, without gt_normals, the normals of
    gt_points are not guessed: give them or leave normal consistency out). ``spacing`` of the
    samples defaults to a quarter of the threshold, so sampling moves a distance by ~1/8 of it.
    """
    if threshold <= 0:
        raise InputError(f"the threshold must be > 0, got {threshold}")
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    if len(faces) == 0:
        raise InputError("the mesh has no triangles")
    gt_points = np.asarray(gt_points, np.float64).reshape(-1, 3)
    if len(gt_points) == 0:
        raise InputError("the ground truth has no points")
    if gt_normals is not None and np.shape(gt_normals) != gt_points.shape:
        raise ValueError(f"gt_normals must be [M,3] like gt_points {gt_points.shape}, got {np.shape(gt_normals)}")
    spacing = spacing or threshold / 4
    points, normals, used = sample_surface(vertices, faces, spacing, seed)
    area = float(face_areas(vertices, faces).sum())
    if len(points) == 0:
        raise InputError("the mesh has no area (every triangle is degenerate)")
    d_acc, i_acc = cKDTree(gt_points).query(points, k=1, workers=workers)
    tree = cKDTree(points)
    d_comp, i_comp = tree.query(gt_points, k=1, workers=workers)
    precision = float((d_acc < threshold).mean())
    recall = float((d_comp < threshold).mean())
    f = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    nc = None
    if gt_normals is not None:
        gn = np.asarray(gt_normals, np.float64)
        gn = gn / np.maximum(np.linalg.norm(gn, axis=1, keepdims=True), 1e-300)
        both = [_matched_cos(normals, gn, i_acc, d_acc < threshold),
                _matched_cos(gn, normals, i_comp, d_comp < threshold)]
        both = [c for c in both if np.isfinite(c)]
        nc = float(np.mean(both)) if both else 0.0
    coverage = None
    if gt_mesh is not None:
        gt_samples, _, _ = sample_surface(gt_mesh[0], gt_mesh[1], used, seed + 1)
        if len(gt_samples):
            # bounded: the unseen parts of the true surface lie far from every sample, and an unbounded
            # nearest-neighbour search for them visits much of the tree (minutes on a room)
            near = tree.query(gt_samples, k=1, distance_upper_bound=threshold, workers=workers)[0]
            coverage = float((near < threshold).mean())
    return MeshMetrics(threshold, precision, recall, f, float(d_acc.mean()), float(np.median(d_acc)),
                       float(d_comp.mean()), float(np.median(d_comp)), nc, coverage, used, area,
                       len(points), len(gt_points))


def load_mesh(path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices [N,3] and faces [F,3] of a mesh file Open3D reads (PLY, OBJ, GLB, ...); one clear
    error when it is missing or holds no triangles."""
    from pathlib import Path

    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise InputError(f"mesh not found: {path}")
    m = o3d.io.read_triangle_mesh(str(path))
    if len(m.triangles) == 0:
        raise InputError(f"{path} holds no triangles (or is not a mesh Open3D can read)")
    return np.asarray(m.vertices, np.float64), np.asarray(m.triangles, np.int64)


def format_metrics(m: MeshMetrics) -> str:
    lines = [f"@{m.threshold:g}: precision {m.precision:.4f}  recall {m.recall:.4f}  F {m.fscore:.4f}",
             f"accuracy     mean {m.accuracy_mean:.4g}  median {m.accuracy_median:.4g}  ({m.num_samples} samples, "
             f"spacing {m.spacing:.4g}, area {m.area:.4g})",
             f"completeness mean {m.completeness_mean:.4g}  median {m.completeness_median:.4g}  ({m.num_gt} GT points)"]
    if m.normal_consistency is not None:
        lines.append(f"normal consistency {m.normal_consistency:.4f}")
    if m.coverage is not None:
        lines.append(f"coverage of the true surface {m.coverage:.4f}")
    return "\n".join(lines)
