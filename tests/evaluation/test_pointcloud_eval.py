"""Point-cloud metrics: accuracy/completeness, precision/recall/F, camera alignment, DTU protocol, CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.io import savemat

from mvs_pipeline.errors import InputError
from mvs_pipeline.evaluation.pointcloud import (
    align_to_cameras,
    cloud_metrics,
    evaluate_dtu,
    load_dtu_gt,
    precision_recall,
    reduce_points,
)
from mvs_pipeline.geometry.similarity import apply_similarity
from mvs_pipeline.io.ply import write_point_ply


def _plane(n: int = 150, spacing: float = 0.01) -> np.ndarray:
    g = np.arange(n) * spacing
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)


def test_metrics_of_a_shifted_and_cropped_cloud():
    gt = _plane()
    pred = gt[gt[:, 0] < 0.745] + np.array([0, 0, 0.002])  # left half, 2 mm above
    m = cloud_metrics(pred, gt, [0.001, 0.005])
    assert m.accuracy_mean == pytest.approx(0.002, abs=1e-9)
    assert m.accuracy_median == pytest.approx(0.002, abs=1e-9)
    assert m.precision[0.005] == 1.0 and m.precision[0.001] == 0.0
    assert m.recall[0.005] == pytest.approx(0.5, abs=0.01)
    assert m.fscore[0.005] == pytest.approx(2 * 0.5 / 1.5, abs=0.01)
    assert m.overall == pytest.approx((m.accuracy_mean + m.completeness_mean) / 2)
    assert m.completeness_mean > 0.1 and 0.002 <= m.completeness_median < 0.02
    p, r, f = precision_recall(pred, gt, 0.005)
    assert (p, round(r, 2)) == (1.0, 0.5)
    with pytest.raises(InputError):
        cloud_metrics(np.zeros((0, 3)), gt, [0.1])


def test_alignment_from_camera_centres():
    rng = np.random.default_rng(0)
    gt = _plane(60)
    centres_gt = rng.normal(size=(8, 3)) * 3
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("xyz", [0.3, -0.2, 1.0]).as_matrix()
    s, t = 0.37, np.array([1.0, -2.0, 0.5])
    # the reconstruction's frame: x_sfm = s R x_gt + t
    pred = apply_similarity(s, R, t, gt)
    centres_pred = apply_similarity(s, R, t, centres_gt)
    aligned, (s_est, _, _) = align_to_cameras(pred, centres_pred, centres_gt)
    assert s_est == pytest.approx(1 / s, rel=1e-9)
    assert np.abs(aligned - gt).max() < 1e-9


def test_alignment_of_cameras_on_a_line_needs_their_rotations():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(1)
    gt = _plane(60)
    n = 10  # a walk: centres on a line (up to 1e-4 of its length) looking sideways, each turned a little
    centres_gt = np.stack([np.linspace(0, 10, n), 1e-3 * rng.normal(size=n), 1e-3 * rng.normal(size=n)], 1)
    rot_gt = np.stack([Rotation.from_euler("xyz", [0.1 * rng.normal(), 1.5 + 0.1 * rng.normal(), 0]).as_matrix()
                       for _ in range(n)])  # cam_from_world
    R = Rotation.from_euler("xyz", [0.3, -0.2, 1.0]).as_matrix()
    s, t = 0.37, np.array([1.0, -2.0, 0.5])
    pred, centres_pred = apply_similarity(s, R, t, gt), apply_similarity(s, R, t, centres_gt)
    rot_pred = rot_gt @ R.T  # x_cam = R_gt x_gt + ... = R_gt R^T x_sfm / s + ...
    noise = 1e-3 * rng.normal(size=centres_pred.shape)  # SfM's centres are never exact
    loose, _ = align_to_cameras(pred, centres_pred + noise, centres_gt)
    fixed, (s_est, _, _) = align_to_cameras(pred, centres_pred + noise, centres_gt, rot_pred, rot_gt)
    assert np.abs(loose - gt).max() > 0.05  # the roll about the line is a guess from the noise
    assert np.abs(fixed - gt).max() < 0.02 and s_est == pytest.approx(1 / s, rel=1e-2)


def test_reduce_points_spacing():
    pts = np.random.default_rng(0).uniform(0, 1, (20000, 3))
    red = reduce_points(pts, 0.2)
    assert len(red) <= 125 and len(red) > 100


def _dtu_folder(tmp_path, gt: np.ndarray):
    root = tmp_path / "dtu"
    (root / "Points" / "stl").mkdir(parents=True)
    (root / "ObsMask").mkdir()
    write_point_ply(root / "Points" / "stl" / "stl024_total.ply", gt)
    res = 10.0
    bb = np.array([[-10.0, -10.0, -10.0], [160.0, 160.0, 10.0]])
    shape = tuple(np.round((bb[1] - bb[0]) / res).astype(int) + 1)
    mask = np.zeros(shape, bool)
    mask[:, : shape[1] // 2 + 1, :] = True  # only y < ~75 mm is observed
    savemat(root / "ObsMask" / "ObsMask24_10.mat", {"ObsMask": mask, "BB": bb, "Res": np.array([[res]])})
    savemat(root / "ObsMask" / "Plane24.mat", {"P": np.array([[0.0], [0.0], [1.0], [1.0]])})  # z > -1 kept
    return root


def test_dtu_protocol_mask_plane_and_cap(tmp_path):
    gt = _plane(150, 1.0)  # 150 x 150 mm plate at z = 0 (mm)
    root = _dtu_folder(tmp_path, gt)
    dtu = load_dtu_gt(root, 24)
    pred = gt + np.array([0, 0, 0.5])
    far = np.array([[20.0, 100.0, 30.0]])       # outside the observation mask: not in accuracy
    wild = np.array([[50.0, 20.0, 8.0]])        # in the mask, 8 mm off
    m = evaluate_dtu(np.concatenate([pred, far, wild]), dtu)
    assert m.accuracy_mean == pytest.approx((0.5 * (m.num_pred - 1) + 8.0) / m.num_pred, rel=0.05)
    assert m.completeness_mean == pytest.approx(0.5, abs=0.05)
    assert m.num_pred < len(pred)  # masked to y < ~75 mm
    assert m.fscore[1.0] > 0.95
    with pytest.raises(InputError, match="observation mask"):
        evaluate_dtu(gt + 1000.0, dtu)
    with pytest.raises(InputError, match="DTU evaluation file"):
        load_dtu_gt(root, 25)


def test_eval_cloud_cli(tmp_path, capsys):
    from mvs_pipeline.cli import main

    gt = _plane(80)
    write_point_ply(tmp_path / "gt.ply", gt)
    write_point_ply(tmp_path / "pred.ply", gt[: len(gt) // 2] + 0.001)
    out = tmp_path / "m.json"
    assert main(["eval", "cloud", str(tmp_path / "pred.ply"), str(tmp_path / "gt.ply"), "-t", "0.005",
                 "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["thresholds"]["0.005"]["precision"] == 1.0
    assert 0.45 < data["thresholds"]["0.005"]["recall"] < 0.55
    assert "F" in capsys.readouterr().out
    root = _dtu_folder(tmp_path, _plane(150, 1.0))
    write_point_ply(tmp_path / "dtu_pred.ply", _plane(150, 1.0) + 0.3)
    assert main(["eval", "cloud", str(tmp_path / "dtu_pred.ply"), str(root), "--dtu", "--scan", "24"]) == 0
    assert "overall" in capsys.readouterr().out
    assert main(["eval", "cloud", str(tmp_path / "missing.ply"), str(tmp_path / "gt.ply")]) != 0


def test_eval_cloud_cli_aligns_by_camera_centres(tmp_path):
    from mvs_pipeline.cli import main

    gt = _plane(60)
    rng = np.random.default_rng(1)
    centres = rng.normal(size=(5, 3))
    R = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    write_point_ply(tmp_path / "gt.ply", gt)
    write_point_ply(tmp_path / "pred.ply", apply_similarity(2.0, R, np.ones(3), gt))
    for name, pts in (("gt_cams.txt", centres), ("pred_cams.txt", apply_similarity(2.0, R, np.ones(3), centres))):
        (tmp_path / name).write_text("".join(f"img{i}.png {x} {y} {z}\n" for i, (x, y, z) in enumerate(pts)))
    out = tmp_path / "m.json"
    assert main(["eval", "cloud", str(tmp_path / "pred.ply"), str(tmp_path / "gt.ply"), "-t", "0.001",
                 "--pred-cameras", str(tmp_path / "pred_cams.txt"), "--gt-cameras", str(tmp_path / "gt_cams.txt"),
                 "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["alignment"]["scale"] == pytest.approx(0.5, rel=1e-6)
    assert data["accuracy_mean"] < 1e-5 and data["thresholds"]["0.001"]["fscore"] == 1.0
