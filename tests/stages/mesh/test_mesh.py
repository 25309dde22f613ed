"""Mesh stage: Poisson mesh of a fused rendered object lies on the true surface."""

from __future__ import annotations

from functools import partial

import numpy as np
import open3d as o3d
import pytest
import trimesh
from scenes import render_scene, write_workspace

from mvs_pipeline.errors import InputError
from mvs_pipeline.pipeline import run_stage
from mvs_pipeline.stages.fuse import FuseConfig
from mvs_pipeline.stages.mesh.stage import MeshConfig

run = partial(run_stage, "mesh")
fuse = partial(run_stage, "fuse")



@pytest.fixture(scope="module")
def obj():
    return render_scene("object", num_cams=16, width=240, height=180)


def test_mesh_of_closed_object_is_on_the_surface(obj, tmp_path):
    ws = write_workspace(obj, tmp_path / "ws")
    # Two rings of 8 cameras around a torus: each surface point is seen by only a few views, so the
    # test asks for 2 agreeing sources (the mesh, not the filter, is under test here).
    fuse(ws, FuseConfig(min_views=2))
    summary = run(ws, MeshConfig(depth=8, exports=["obj", "glb"], texture=False))  # texture: test_texture.py
    mesh = o3d.io.read_triangle_mesh(str(ws.mesh_ply_path))
    assert len(mesh.triangles) == summary["triangles"] > 1000
    assert mesh.has_vertex_colors()
    truth = o3d.t.geometry.RaycastingScene()
    truth.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(obj.mesh))
    samples = np.asarray(mesh.sample_points_uniformly(number_of_points=30000).points, np.float32)
    dist = truth.compute_distance(o3d.core.Tensor(samples)).numpy()
    assert np.median(dist) < 0.01 * obj.scene_size, np.median(dist) / obj.scene_size
    assert np.quantile(dist, 0.9) < 0.03 * obj.scene_size
    for fmt in ("obj", "glb"):
        tm = trimesh.load(summary["exports"][fmt], force="mesh")
        assert len(tm.faces) > 1000


def test_trimming_removes_low_density_surface(obj, tmp_path):
    ws = write_workspace(obj, tmp_path / "ws")
    fuse(ws, FuseConfig(min_views=2))
    untrimmed = run(ws, MeshConfig(depth=7, trim_quantile=0.0, min_component_fraction=0.0, texture=False))
    trimmed = run(ws, MeshConfig(depth=7, trim_quantile=0.2, texture=False), overwrite=True)
    assert trimmed["vertices"] < 0.9 * untrimmed["vertices"]


def test_mesh_without_fused_cloud_is_a_clear_error(obj, tmp_path):
    ws = write_workspace(obj, tmp_path / "ws")
    with pytest.raises(InputError, match="no fused cloud"):
        run(ws, MeshConfig())


def test_bad_mesh_config_is_rejected():
    from mvs_pipeline.config import from_dict
    from mvs_pipeline.errors import ConfigError

    with pytest.raises(ConfigError):
        from_dict(MeshConfig, {"exports": ["stl"]})
    with pytest.raises(ConfigError):
        from_dict(MeshConfig, {"depth": 30})


def test_cli_fuse_then_mesh(obj, tmp_path, capsys):
    from mvs_pipeline.cli import main

    ws = write_workspace(obj, tmp_path / "ws")
    assert main(["fuse", str(ws.root), "--min-views", "2", "--config", "fast"]) == 0
    assert main(["mesh", str(ws.root), "--depth", "7", "--format", "obj", "--no-texture"]) == 0
    assert ws.mesh_ply_path.is_file() and ws.mesh_ply_path.with_suffix(".obj").is_file()
    assert "triangles" in capsys.readouterr().out
    assert main(["mesh", str(ws.root), "--depth", "8", "--no-texture"]) != 0  # changed config, no --overwrite
    assert "different config" in capsys.readouterr().err


def test_an_object_apart_from_a_large_ground_is_kept():
    # a wide ground and a ball above it (not joined in the mesh): the ball is a few % of the ground's
    # triangles, which the old 5 % floor removed from the bundled example
    from mvs_pipeline.stages.mesh.stage import poisson_mesh

    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(-4, 4, (60000, 2)), np.zeros(60000)]
    d = rng.normal(size=(8000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    centre = np.array([0.0, 0.0, 0.6])
    ball = centre + 0.35 * d
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.r_[ground, ball]))
    pcd.normals = o3d.utility.Vector3dVector(np.r_[np.tile([0.0, 0.0, 1.0], (60000, 1)), d])
    mesh, info = poisson_mesh(pcd, MeshConfig(depth=7, texture=False))
    v = np.asarray(mesh.vertices)
    on_ball = np.abs(np.linalg.norm(v - centre, axis=1) - 0.35) < 0.05
    ids, counts, _ = mesh.cluster_connected_triangles()
    assert len(counts) >= 2 and on_ball.sum() > 100, (info, np.asarray(counts))  # ground and ball, apart
    assert np.asarray(counts).min() < 0.05 * np.asarray(counts).max()  # the ball: under the old floor


def test_small_components_match_open3d_pieces():
    """The pieces below a fraction of the largest, edge-connected as Open3D's cluster_connected_triangles."""
    from mvs_pipeline.stages.mesh.stage import small_components

    mesh = o3d.geometry.TriangleMesh.create_sphere(1.0, 20)
    mesh += o3d.geometry.TriangleMesh.create_box(0.2, 0.2, 0.2).translate((3, 0, 0))
    mesh += o3d.geometry.TriangleMesh.create_tetrahedron(0.1).translate((0, 3, 0))
    # two triangles sharing one vertex only: two pieces for an edge rule
    base = len(mesh.vertices)
    bowtie = np.array([[5.0, 5, 5], [5.1, 5, 5], [5, 5.1, 5], [4.9, 5, 5], [5, 4.9, 5]])
    mesh.vertices.extend(o3d.utility.Vector3dVector(bowtie))
    mesh.triangles.extend(o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 3, 4]]) + base))
    faces = np.asarray(mesh.triangles)
    ids, counts, _ = mesh.cluster_connected_triangles()
    ids, counts = np.asarray(ids), np.asarray(counts)
    for fraction in (0.01, 0.05, 0.2):
        want = (counts < fraction * counts.max())[ids]
        small, n = small_components(faces, fraction)
        np.testing.assert_array_equal(small, want)
        assert n == int((counts < fraction * counts.max()).sum())
    assert small_components(np.zeros((0, 3), int), 0.1)[0].shape == (0,)


def test_read_cloud_equals_open3d(tmp_path):
    """The fused PLY read as one block: the same points, normals and colours as Open3D reads; another
    layout goes through Open3D."""
    from mvs_pipeline.io.ply import read_point_ply, write_point_ply
    from mvs_pipeline.stages.mesh.stage import read_cloud

    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(1000, 3)).astype(np.float32)
    nrm = rng.normal(size=(1000, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (1000, 3), dtype=np.uint8)
    path = tmp_path / "fused.ply"
    write_point_ply(path, xyz, rgb, normals=nrm, confidence=rng.uniform(size=1000).astype(np.float32))
    got, want = read_cloud(path), o3d.io.read_point_cloud(str(path))
    for key in ("points", "normals", "colors"):
        np.testing.assert_allclose(np.asarray(getattr(got, key)), np.asarray(getattr(want, key)), atol=1e-12)
    assert set(read_point_ply(path, ["x", "red"])) == {"x", "red"}
    with pytest.raises(ValueError):
        read_point_ply(path, ["x", "nope"])
    ascii_ply = tmp_path / "ascii.ply"
    o3d.io.write_point_cloud(str(ascii_ply), want, write_ascii=True)
    np.testing.assert_allclose(np.asarray(read_cloud(ascii_ply).points), np.asarray(want.points), atol=1e-5)
