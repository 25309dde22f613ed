"""Point-cloud metrics against a ground-truth cloud or mesh (numpy + scipy cKDTree).

* accuracy / completeness: distances prediction -> GT and GT -> prediction, mean and median
  ("overall" = mean of the two means, DTU style);
* precision / recall / F-score at a distance threshold (Tanks and Temples, ETH3D style);
* a similarity alignment from camera centres when the reconstruction's frame is arbitrary (SfM);
* :func:`evaluate_dtu`: DTU's protocol with the official GT (``Points/stl/stl{scan:03d}_total.ply``,
  ``ObsMask/ObsMask{scan}_10.mat``, ``ObsMask/Plane{scan}.mat``): prediction reduced to 0.2 mm
  spacing, accuracy over predicted points inside the observation mask, completeness over GT points
  above the ground plane, distances of 20 mm or more left out of the means.

Shape key: N predicted points, M ground-truth points.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..errors import InputError
from ..geometry.similarity import apply_similarity, umeyama


def nn_distances(src: np.ndarray, dst: np.ndarray, workers: int = 1) -> np.ndarray:
    """Distance [N] from each point of src [N,3] to its nearest neighbour in dst [M,3] (inf if dst is empty)."""
    src = np.asarray(src, np.float64).reshape(-1, 3)
    dst = np.asarray(dst, np.float64).reshape(-1, 3)
    if len(dst) == 0:
        return np.full(len(src), np.inf)
    if len(src) == 0:
        return np.zeros(0)
    return cKDTree(dst).query(src, k=1, workers=workers)[0]


def precision_recall(pred: np.ndarray, gt: np.ndarray, threshold: float) -> tuple[float, float, float]:
    """(precision, recall, F-score) of pred [N,3] against gt [M,3] at a distance threshold.

    >>> p = np.array([[0.0, 0, 0], [1, 0, 0]]); g = np.array([[0.0, 0, 0.01], [5, 0, 0]])
    >>> precision_recall(p, g, 0.1)
    (0.5, 0.5, 0.5)
    """
    if len(pred) == 0 or len(gt) == 0:
        return 0.0, 0.0, 0.0
    precision = float((nn_distances(pred, gt) < threshold).mean())
    recall = float((nn_distances(gt, pred) < threshold).mean())
    f = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return precision, recall, f


@dataclass
class CloudMetrics:
    accuracy_mean: float
    accuracy_median: float
    completeness_mean: float
    completeness_median: float
    overall: float
    precision: dict[float, float]
    recall: dict[float, float]
    fscore: dict[float, float]
    num_pred: int
    num_gt: int

    def as_dict(self) -> dict:
        return {"accuracy_mean": self.accuracy_mean, "accuracy_median": self.accuracy_median,
                "completeness_mean": self.completeness_mean, "completeness_median": self.completeness_median,
                "overall": self.overall, "num_pred": self.num_pred, "num_gt": self.num_gt,
                "thresholds": {str(t): {"precision": self.precision[t], "recall": self.recall[t],
                                        "fscore": self.fscore[t]} for t in self.precision}}


def _stats(d: np.ndarray, max_dist: float | None) -> tuple[float, float]:
    if max_dist is not None:
        d = d[d < max_dist]
    if len(d) == 0:
        return float("nan"), float("nan")
    return float(d.mean()), float(np.median(d))


def cloud_metrics(pred: np.ndarray, gt: np.ndarray, thresholds: list[float],
                  max_dist: float | None = None, acc_pred: np.ndarray | None = None,
                  comp_gt: np.ndarray | None = None) -> CloudMetrics:
    """All metrics of pred [N,3] against gt [M,3].

    ``max_dist`` leaves larger distances out of the means and medians (DTU: 20 mm). ``acc_pred`` /
    ``comp_gt`` restrict which predicted / GT points are scored for accuracy / completeness (DTU's
    observation mask and ground plane); distances are still measured against the full other set.
    """
    pred = np.asarray(pred, np.float64).reshape(-1, 3)
    gt = np.asarray(gt, np.float64).reshape(-1, 3)
    if len(pred) == 0:
        raise InputError("the predicted point cloud is empty")
    if len(gt) == 0:
        raise InputError("the ground-truth point cloud is empty")
    d_acc = nn_distances(pred if acc_pred is None else acc_pred, gt)
    d_comp = nn_distances(gt if comp_gt is None else comp_gt, pred)
    am, amed = _stats(d_acc, max_dist)
    cm, cmed = _stats(d_comp, max_dist)
    precision, recall, fscore = {}, {}, {}
    for t in thresholds:
        p = float((d_acc < t).mean()) if len(d_acc) else 0.0
        r = float((d_comp < t).mean()) if len(d_comp) else 0.0
        precision[t], recall[t] = p, r
        fscore[t] = 2 * p * r / (p + r) if p + r > 0 else 0.0
    return CloudMetrics(am, amed, cm, cmed, (am + cm) / 2, precision, recall, fscore, len(d_acc), len(d_comp))


def load_points(path: Path | str, mesh_samples: int = 1_000_000, seed: int = 0) -> np.ndarray:
    """Points [N,3] of a PLY/OBJ/... file: the vertices of a cloud, or uniform samples of a mesh's surface."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise InputError(f"point cloud or mesh not found: {path}")
    mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) > 0:
        try:
            pcd = mesh.sample_points_uniformly(number_of_points=mesh_samples, seed=seed)
        except TypeError:
            pcd = mesh.sample_points_uniformly(number_of_points=mesh_samples)
        return np.asarray(pcd.points)
    pcd = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(pcd.points)
    if len(pts) == 0:
        raise InputError(f"{path} has no points (or is not a point cloud / mesh Open3D can read)")
    return pts


def align_to_cameras(points: np.ndarray, centers_pred: np.ndarray, centers_gt: np.ndarray,
                     rotations_pred: np.ndarray | None = None, rotations_gt: np.ndarray | None = None
                     ) -> tuple[np.ndarray, tuple[float, np.ndarray, np.ndarray]]:
    """Map points [N,3] of a reconstruction into the GT frame with the similarity (Umeyama) that best
    maps its camera centres [C,3] onto the GT centres [C,3] (same order). Returns (points, (s, R, t)).

    Centres alone leave the rotation about their line free when the cameras stand nearly on a line (a walk
    along a street: on a rendered one the fit was 6 degrees off). With the cameras' rotations
    (cam_from_world [C,3,3], both or neither), each camera also contributes the three points one centre
    spread (RMS distance from the centres' mean, in each frame) along its own axes, which fixes it.
    """
    if len(centers_pred) < 3:
        raise InputError(f"alignment needs at least 3 common cameras, got {len(centers_pred)}")
    src, dst = np.asarray(centers_pred, np.float64), np.asarray(centers_gt, np.float64)
    if rotations_pred is not None and rotations_gt is not None:
        def with_axes(centers: np.ndarray, rotations: np.ndarray) -> np.ndarray:
            spread = float(np.sqrt(((centers - centers.mean(0)) ** 2).sum(1).mean()))
            axes = centers[:, None, :] + spread * np.asarray(rotations, np.float64)  # rows: axes in world
            return np.concatenate([centers, axes.reshape(-1, 3)])

        src, dst = with_axes(src, rotations_pred), with_axes(dst, rotations_gt)
    s, R, t = umeyama(src, dst)
    return apply_similarity(s, R, t, points), (s, R, t)


def reduce_points(points: np.ndarray, spacing: float, seed: int = 0) -> np.ndarray:
    """Thin points [N,3] to about one per ``spacing`` cube: after a random shuffle, the first point of each
    voxel is kept (a vectorised stand-in for DTU's greedy 'no two points closer than spacing')."""
    if spacing <= 0 or len(points) == 0:
        return points
    rng = np.random.default_rng(seed)
    pts = points[rng.permutation(len(points))]
    g = np.floor((pts - pts.min(0)) / spacing).astype(np.int64)
    _, keep = np.unique(g, axis=0, return_index=True)
    return pts[np.sort(keep)]


@dataclass
class DTUGroundTruth:
    points: np.ndarray    # [M,3] STL points (mm)
    obs_mask: np.ndarray  # 3-D bool grid
    bbox: np.ndarray      # [2,3] min, max corner of the grid
    res: float            # grid resolution (mm)
    plane: np.ndarray     # [4] ground plane; GT points with plane . [x,1] > 0 are scored


def load_dtu_gt(dtu_dir: Path | str, scan: int) -> DTUGroundTruth:
    """Read DTU's official evaluation files for one scan from the user's download."""
    from scipy.io import loadmat

    root = Path(dtu_dir)
    stl = root / "Points" / "stl" / f"stl{scan:03d}_total.ply"
    obs = root / "ObsMask" / f"ObsMask{scan}_10.mat"
    plane = root / "ObsMask" / f"Plane{scan}.mat"
    for p in (stl, obs, plane):
        if not p.is_file():
            raise InputError(f"DTU evaluation file {p} not found; --dtu expects the folder holding Points/stl/ and "
                             "ObsMask/ from DTU's 'SampleSet' and 'Points' downloads")
    m = loadmat(str(obs))
    return DTUGroundTruth(load_points(stl), np.asarray(m["ObsMask"]).astype(bool),
                          np.asarray(m["BB"], np.float64).reshape(2, 3), float(np.asarray(m["Res"]).squeeze()),
                          np.asarray(loadmat(str(plane))["P"], np.float64).reshape(4))


def evaluate_dtu(pred: np.ndarray, gt: DTUGroundTruth, spacing: float = 0.2, max_dist: float = 20.0,
                 patch: float = 60.0, thresholds: tuple[float, ...] = (1.0, 2.0)) -> CloudMetrics:
    """DTU table entries (mm) of pred [N,3] (in DTU's frame) against the official GT."""
    down = reduce_points(np.asarray(pred, np.float64), spacing)
    lo, hi = gt.bbox[0], gt.bbox[1]
    inbound = ((down >= lo - patch) & (down < hi + 2 * patch)).all(1)
    data_in = down[inbound]
    grid = np.round((data_in - lo) / gt.res).astype(np.int64)
    in_grid = ((grid >= 0) & (grid < np.asarray(gt.obs_mask.shape))).all(1)
    in_obs = np.zeros(len(data_in), bool)
    g = grid[in_grid]
    in_obs[np.nonzero(in_grid)[0]] = gt.obs_mask[g[:, 0], g[:, 1], g[:, 2]]
    above = np.c_[gt.points, np.ones(len(gt.points))] @ gt.plane > 0
    if not in_obs.any():
        raise InputError("no predicted point lies inside DTU's observation mask; is the cloud in DTU's frame (mm)?")
    return cloud_metrics(data_in, gt.points, list(thresholds), max_dist=max_dist,
                         acc_pred=data_in[in_obs], comp_gt=gt.points[above])
