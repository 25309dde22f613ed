"""Mesh metrics: known values on planes and spheres, and ``mvs-recon eval mesh``."""

from __future__ import annotations

import doctest
import json

import numpy as np
import open3d as o3d
import pytest

from mvs_pipeline.errors import InputError
from mvs_pipeline.evaluation import mesh as em


def _grid(n: int = 20, size: float = 1.0, z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A flat square [0,size]^2 at height z, n x n quads, two triangles each."""
    x, y = np.meshgrid(np.linspace(0, size, n + 1), np.linspace(0, size, n + 1))
    v = np.c_[x.ravel(), y.ravel(), np.full(x.size, z)]
    i = np.arange(n * (n + 1)).reshape(n, n + 1)[:, :n].ravel()
    f = np.r_[np.c_[i, i + 1, i + n + 2], np.c_[i, i + n + 2, i + n + 1]]
    return v, f


def _sphere(radius: float = 1.0, resolution: int = 40) -> tuple[np.ndarray, np.ndarray]:
    s = o3d.geometry.TriangleMesh.create_sphere(radius, resolution)
    return np.asarray(s.vertices), np.asarray(s.triangles)


def test_doctests():
    assert doctest.testmod(em).failed == 0


def test_samples_are_uniform_by_area_and_seeded():
    # two squares, one with 1 big quad and one with 400 small ones: samples follow area, not triangles
    v1, f1 = _grid(1)
    v2, f2 = _grid(20)
    v = np.r_[v1, v2 + [2, 0, 0]]
    f = np.r_[f1, f2 + len(v1)]
    p, n, s = em.sample_surface(v, f, 0.01, seed=3)
    assert len(p) == 20000 and s == 0.01
    assert abs((p[:, 0] < 1.5).mean() - 0.5) < 0.02
    np.testing.assert_array_equal(p, em.sample_surface(v, f, 0.01, seed=3)[0])
    assert not np.array_equal(p, em.sample_surface(v, f, 0.01, seed=4)[0])
    # capped: the spacing widens instead of sampling without bound
    p, _, s = em.sample_surface(v, f, 1e-4, max_samples=5000)
    assert len(p) == 5000 and s == pytest.approx(np.sqrt(2 / 5000))
    with pytest.raises(ValueError):
        em.sample_surface(v, f, 0.0)


def test_mesh_against_itself_scores_one():
    v, f = _sphere()
    gt, gn, _ = em.sample_surface(v, f, 0.02, seed=1)
    m = em.mesh_metrics(v, f, gt, threshold=0.05, gt_normals=gn, gt_mesh=(v, f))
    assert m.precision == 1.0 and m.recall == 1.0 and m.fscore == 1.0 and m.coverage == 1.0
    assert m.normal_consistency > 0.999
    assert m.accuracy_median < 0.02


def test_shifted_by_twice_the_threshold_scores_zero():
    v, f = _grid(10)
    gt, gn, _ = em.sample_surface(v, f, 0.002, seed=1)
    t = 0.01
    far = em.mesh_metrics(v + [0, 0, 2 * t], f, gt, t, gt_normals=gn, gt_mesh=(v, f))
    assert far.precision == 0.0 and far.recall == 0.0 and far.fscore == 0.0 and far.coverage == 0.0
    assert far.accuracy_median == pytest.approx(2 * t, rel=0.03)  # plus the gaps between GT samples
    near = em.mesh_metrics(v + [0, 0, 0.5 * t], f, gt, t, gt_normals=gn, gt_mesh=(v, f))
    assert near.precision == 1.0 and near.recall > 0.99


def test_half_the_surface_is_half_the_recall_and_coverage():
    v, f = _grid(20)
    gt, gn, _ = em.sample_surface(v, f, 0.002, seed=1)
    keep = v[f].mean(1)[:, 0] < 0.5
    m = em.mesh_metrics(v, f[keep], gt, 0.01, gt_normals=gn, gt_mesh=(v, f))
    assert m.precision == 1.0
    assert m.recall == pytest.approx(0.51, abs=0.02) and m.coverage == pytest.approx(0.51, abs=0.02)
    assert m.area == pytest.approx(0.5)
    # a web over empty space (a vertical wall nobody saw) costs precision, not recall
    wall = np.array([[0, 0, 0.1], [1, 0, 0.1], [1, 0, 1.1], [0, 0, 1.1]], float)
    vv = np.r_[v, wall]
    ff = np.r_[f, [[len(v), len(v) + 1, len(v) + 2], [len(v), len(v) + 2, len(v) + 3]]]
    w = em.mesh_metrics(vv, ff, gt, 0.01, gt_normals=gn)
    assert w.precision == pytest.approx(0.5, abs=0.02) and w.recall == 1.0 and w.coverage is None


def test_normal_consistency_sees_a_bumpy_surface():
    v, f = _grid(40)
    gt, gn, _ = em.sample_surface(v, f, 0.002, seed=1)
    bumpy = v.copy()
    bumpy[:, 2] = 0.004 * np.sin(60 * v[:, 0])  # within the threshold, but tilted by up to ~13 degrees
    m = em.mesh_metrics(bumpy, f, gt, 0.01, gt_normals=gn)
    assert m.fscore > 0.999 and 0.95 < m.normal_consistency < 0.995, m
    assert em.mesh_metrics(bumpy, f, gt, 0.01).normal_consistency is None


def test_bad_inputs_are_clear_errors(tmp_path):
    v, f = _grid(2)
    with pytest.raises(InputError, match="no triangles"):
        em.mesh_metrics(v, f[:0], v, 0.1)
    with pytest.raises(InputError, match="threshold"):
        em.mesh_metrics(v, f, v, 0.0)
    with pytest.raises(InputError, match="no points"):
        em.mesh_metrics(v, f, np.zeros((0, 3)), 0.1)
    with pytest.raises(InputError, match="not found"):
        em.load_mesh(tmp_path / "none.ply")


def test_eval_mesh_cli(tmp_path, capsys):
    from mvs_pipeline.cli import main

    v, f = _sphere()
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f))
    o3d.io.write_triangle_mesh(str(tmp_path / "gt.ply"), m)
    o3d.io.write_triangle_mesh(str(tmp_path / "pred.ply"), m.translate((0.1, 0, 0)))
    assert main(["eval", "mesh", str(tmp_path / "pred.ply"), str(tmp_path / "gt.ply"),
                 "--json", str(tmp_path / "m.json")]) == 0
    res = json.loads((tmp_path / "m.json").read_text())
    # 1% of the diagonal (2 sqrt 3) is 0.0346: a 0.1 shift puts most of the sphere outside it
    assert res["threshold"] == pytest.approx(0.02 * np.sqrt(3), abs=1e-5)
    assert res["fscore"] < 0.5 and res["coverage"] is not None
    assert "precision" in capsys.readouterr().out
    # a cloud as ground truth: recall against its points, no coverage without --gt-mesh
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(v))
    o3d.io.write_point_cloud(str(tmp_path / "gt_cloud.ply"), pcd)
    assert main(["eval", "mesh", str(tmp_path / "gt.ply"), str(tmp_path / "gt_cloud.ply"),
                 "--json", str(tmp_path / "c.json")]) == 0
    res = json.loads((tmp_path / "c.json").read_text())
    assert res["recall"] == 1.0 and res["coverage"] is None and res["normal_consistency"] is None
    assert main(["eval", "mesh", str(tmp_path / "missing.ply"), str(tmp_path / "gt.ply")]) != 0
    err = capsys.readouterr().err
    assert "mesh not found" in err and "Traceback" not in err
