"""The mesh people hold: mesh.ply survives a failed or killed texturing, and texturing copes with the
non-manifold, multi-piece and tiny meshes Poisson and decimation produce."""

from __future__ import annotations

import json
import shutil
from functools import partial

import numpy as np
import open3d as o3d
import pytest
import trimesh
from scenes import render_scene, write_workspace

from mvs_pipeline.geometry.manifold import is_manifold, overshared_faces, split_non_manifold
from mvs_pipeline.io.ply import write_point_ply
from mvs_pipeline.pipeline import run_stage
from mvs_pipeline.stages.mesh import stage as mesh_stage
from mvs_pipeline.stages.mesh import texture
from mvs_pipeline.stages.mesh.stage import MeshConfig
from mvs_pipeline.workspace import Workspace

mesh_run = partial(run_stage, "mesh")
QUICK = dict(depth=6, texture_size=256, texture_photos=4, texture_max_triangles=4000)


def _box(size: float, origin) -> tuple[np.ndarray, np.ndarray]:
    b = o3d.geometry.TriangleMesh.create_box(size, size, size).translate(origin)
    return np.asarray(b.vertices), np.asarray(b.triangles)


def _merged(*parts: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenated meshes with coincident vertices merged (so touching pieces share vertices)."""
    verts, faces, base = [], [], 0
    for v, f in parts:
        verts.append(v)
        faces.append(f + base)
        base += len(v)
    v, f = np.concatenate(verts), np.concatenate(faces)
    _, first, inverse = np.unique(np.round(v, 9), axis=0, return_index=True, return_inverse=True)
    return v[first], inverse.reshape(-1)[f]


def _legacy(v: np.ndarray, f: np.ndarray) -> o3d.geometry.TriangleMesh:
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(v, np.float64)),
                                  o3d.utility.Vector3iVector(np.asarray(f, np.int32)))
    m.compute_vertex_normals()
    return m


def non_manifold_mesh(scale: float = 0.3, at=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Two boxes sharing an edge, three more triangles on that edge (seven in all), and a triangle
    touching the second box at one corner only (a bow tie)."""
    v, f = _merged(_box(scale, (0, 0, 0)), _box(scale, (scale, scale, 0)))
    top = int(np.nonzero(np.all(np.isclose(v, [scale, scale, scale]), axis=1))[0][0])
    bottom = int(np.nonzero(np.all(np.isclose(v, [scale, scale, 0]), axis=1))[0][0])
    fan = np.array([[-0.3, 1.4, 0.5], [1.4, -0.3, 0.5], [1.2, 1.2, 0.5]]) * scale
    tip = np.array([[2.4, 2.0, 1.0], [2.0, 2.4, 1.2]]) * scale
    corner = int(np.nonzero(np.all(np.isclose(v, [2 * scale, 2 * scale, scale]), axis=1))[0][0])
    n = len(v)
    v = np.concatenate([v, fan, tip])
    f = np.concatenate([f, [[top, bottom, n], [bottom, top, n + 1], [top, bottom, n + 2]],
                        [[corner, n + 3, n + 4]]])
    return v + np.asarray(at), f


# --- the manifold split -----------------------------------------------------------------------------
def test_split_keeps_every_face_of_a_non_manifold_mesh():
    v, f = non_manifold_mesh(1.0)
    legacy = _legacy(v, f)
    assert not legacy.is_edge_manifold() and not legacy.is_vertex_manifold()
    assert not is_manifold(f, len(v)) and overshared_faces(f, len(v)).sum() == 7  # 4 box faces + 3 fan
    s = split_non_manifold(v, f)
    out = _legacy(s.vertices, s.faces)
    assert out.is_edge_manifold() and out.is_vertex_manifold() and is_manifold(s.faces, len(s.vertices))
    assert len(s.faces) == len(f) and s.overshared == s.degenerate == s.duplicated == 0
    np.testing.assert_array_equal(s.vertices, v[s.source])
    # the cut is in the connectivity only: every face keeps its corner positions
    np.testing.assert_allclose(s.vertices[s.faces], v[f[s.kept_faces]])
    # the two boxes come apart at the shared edge, the fan faces from the box and each other
    ids, counts, _ = out.cluster_connected_triangles()
    assert sorted(np.asarray(counts).tolist()) == [1, 1, 1, 1, 12, 12]


def test_split_drops_degenerate_and_duplicated_faces():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [2, 0, 0]], float)
    f = np.array([[0, 1, 2], [2, 1, 3], [1, 2, 0], [0, 0, 1], [0, 1, 4]])  # dup (reordered), repeated, collinear
    s = split_non_manifold(v, f, min_area=1e-12)
    assert (s.duplicated, s.degenerate) == (1, 2)
    assert s.kept_faces.tolist() == [0, 1]
    with pytest.raises(ValueError, match="faces index vertices"):
        split_non_manifold(v, np.array([[0, 1, 9]]))


def test_split_leaves_a_manifold_mesh_as_it_is():
    sphere = o3d.geometry.TriangleMesh.create_sphere(1.0, 12)
    v, f = np.asarray(sphere.vertices), np.asarray(sphere.triangles)
    s = split_non_manifold(v, f)
    assert len(s.vertices) == len(v) and s.split_vertices == 0 and len(s.faces) == len(f)


def test_split_of_a_random_triangle_soup_is_manifold():
    rng = np.random.default_rng(3)
    v = rng.normal(size=(40, 3))
    f = rng.integers(0, 40, (300, 3))
    assert not is_manifold(f, 40)
    s = split_non_manifold(v, f)
    out = _legacy(s.vertices, s.faces)
    assert is_manifold(s.faces, len(s.vertices)) and out.is_edge_manifold() and out.is_vertex_manifold()
    assert len(s.faces) > 0.5 * len(f)


@pytest.mark.parametrize("kind", ["non-manifold", "two pieces", "one triangle", "tetrahedron"])
def test_texture_copy_unwraps(kind):
    if kind == "non-manifold":
        v, f = non_manifold_mesh(1.0)
    elif kind == "two pieces":
        v, f = _merged(_box(1.0, (0, 0, 0)), _box(1.0, (3, 0, 0)))
    elif kind == "one triangle":
        v, f = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float), np.array([[0, 1, 2]])
    else:
        t = o3d.geometry.TriangleMesh.create_tetrahedron()
        v, f = np.asarray(t.vertices), np.asarray(t.triangles)
    copy, _ = texture._texture_mesh_copy(_legacy(v, f), 0)
    tmesh = o3d.t.geometry.TriangleMesh.from_legacy(copy)
    _, charts, _ = tmesh.compute_uvatlas(size=256, parallel_partitions=texture.atlas_partitions(len(f)))
    uv = tmesh.triangle.texture_uvs.numpy()
    assert len(copy.triangles) == len(f) and uv.shape == (len(f), 3, 2)
    assert 0 <= uv.min() and uv.max() <= 1 and charts >= (2 if kind == "two pieces" else 1)


# --- the stage ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def table():
    return render_scene("table", num_cams=8, width=160, height=120)


@pytest.fixture(scope="module")
def base_ws(table, tmp_path_factory):
    """A workspace of the rendered table with a fused cloud sampled from the true surface (no depth
    or fuse stage: the mesh stage is under test)."""
    ws = write_workspace(table, tmp_path_factory.mktemp("robust") / "ws", with_depth=False)
    pts = table.visible_surface_points(n=60_000, min_views=2)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.estimate_normals()
    pcd.orient_normals_towards_camera_location(np.array([0.0, 0.0, 3.0]))
    write_point_ply(ws.fused_ply_path, pts.astype(np.float32), np.full((len(pts), 3), 160, np.uint8),
              np.asarray(pcd.normals, np.float32))
    return ws


def _copy(ws: Workspace, dest) -> Workspace:
    shutil.copytree(ws.root, dest)
    return Workspace(dest)


def _geometry(path) -> tuple[np.ndarray, np.ndarray]:
    m = o3d.io.read_triangle_mesh(str(path))
    return np.asarray(m.vertices), np.asarray(m.triangles)


def test_non_manifold_poisson_output_textures(base_ws, tmp_path, monkeypatch):
    """A Poisson mesh with edges of 3+ faces and a bow tie (standing on the table, in view) textures,
    keeping every face, where the old cleaning deleted faces around them."""
    ws = _copy(base_ws, tmp_path / "ws")
    v, f = non_manifold_mesh(0.3, at=(-0.3, -0.3, 0.0))
    monkeypatch.setattr(mesh_stage, "poisson_mesh",
                        lambda pcd, cfg, keep=None: (_legacy(v, f), {"points": len(pcd.points), "vertices": len(v),
                                                          "triangles": len(f)}))
    summary = mesh_run(ws, MeshConfig(**QUICK))
    tex = summary["texture"]
    assert "failed" not in tex, tex
    assert tex["triangles"] == len(f) and tex["manifold_cleaning"]["split_vertices"] >= 3, tex
    tm = trimesh.load(str(ws.textured_glb_path), force="mesh")
    assert len(tm.faces) == len(f) and tm.visual.uv.shape == (len(tm.vertices), 2)
    assert len(_geometry(ws.mesh_ply_path)[1]) == len(f)  # mesh.ply itself is not cut


def _fail_atlas(monkeypatch):
    def fail(self, *args, **kwargs):
        raise RuntimeError("\x1b[1;31m[Open3D Error] (UVUnwrapping.cpp:124): UVAtlasPartition: Non-manifold mesh\n"
                           "more detail")

    monkeypatch.setattr(o3d.t.geometry.TriangleMesh, "compute_uvatlas", fail)


def test_failed_atlas_keeps_the_mesh_and_says_why(base_ws, tmp_path, monkeypatch, capsys):
    from mvs_pipeline.cli import main
    from mvs_pipeline.report import build_report

    ws = _copy(base_ws, tmp_path / "ws")
    _fail_atlas(monkeypatch)
    assert main(["mesh", str(ws.root), "--depth", "6"]) == 0
    out = capsys.readouterr()
    assert "texturing failed" in out.out and "UVAtlasPartition: Non-manifold mesh" in out.out
    assert "Traceback" not in out.err
    summary = ws.read_summary("mesh")
    reason = summary["texture"]["failed"]
    assert reason == "the UV atlas of the mesh failed ([Open3D Error] (UVUnwrapping.cpp:124): UVAtlasPartition: " \
        "Non-manifold mesh)"
    assert any("texturing failed" in n for n in summary["notes"])
    v, f = _geometry(ws.mesh_ply_path)
    assert len(f) == summary["triangles"] > 1000
    for path in (ws.textured_glb_path, ws.textured_obj_path, ws.texture_png_path):
        assert not path.exists()
    # the vertex colours come from the photos (the cloud is a flat 160 grey): computed before the atlas
    cols = np.asarray(o3d.io.read_triangle_mesh(str(ws.mesh_ply_path)).vertex_colors)
    assert np.std(cols) > 0.05 and not np.allclose(cols, 160 / 255, atol=0.02)
    html = build_report(ws).read_text()
    assert "Texturing failed: the UV atlas of the mesh failed" in html and "texture failed" in html
    # a rerun with the same config is done: a deterministic failure is not retried every run
    assert main(["mesh", str(ws.root), "--depth", "6"]) == 0
    assert "already done" in capsys.readouterr().err


def test_killed_while_texturing_resumes_with_the_same_mesh(base_ws, tmp_path, monkeypatch):
    ws = _copy(base_ws, tmp_path / "ws")
    cfg = MeshConfig(**QUICK)

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(texture, "texture_mesh", killed)
    with pytest.raises(KeyboardInterrupt):
        mesh_run(ws, cfg)
    assert not ws.is_done("mesh") and not ws.textured_glb_path.exists()
    v0, f0 = _geometry(ws.mesh_ply_path)
    stored = json.loads(ws.mesh_info_path.read_text())
    assert stored["info"]["triangles"] == len(f0) > 1000
    monkeypatch.undo()

    def no_poisson(*args, **kwargs):
        raise AssertionError("Poisson ran again on resume")

    monkeypatch.setattr(mesh_stage, "poisson_mesh", no_poisson)
    summary = mesh_run(ws, cfg)
    assert summary["reused_mesh"] and "failed" not in summary["texture"]
    assert ws.textured_glb_path.is_file() and ws.is_done("mesh")
    v1, f1 = _geometry(ws.mesh_ply_path)
    np.testing.assert_array_equal(f1, f0)
    np.testing.assert_allclose(v1, v0)


def test_a_new_cloud_is_meshed_again(base_ws, tmp_path, monkeypatch):
    """mesh.ply of an interrupted run is reused only for the same cloud and config."""
    ws = _copy(base_ws, tmp_path / "ws")
    cfg = MeshConfig(**{**QUICK, "texture": True})

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(texture, "texture_mesh", killed)
    with pytest.raises(KeyboardInterrupt):
        mesh_run(ws, cfg)
    monkeypatch.undo()
    data = ws.fused_ply_path.read_bytes()
    ws.fused_ply_path.unlink()
    ws.fused_ply_path.write_bytes(data)  # the same bytes, but written again: another cloud for all we know
    import os

    os.utime(ws.fused_ply_path, ns=(1, 1))
    summary = mesh_run(ws, cfg)
    assert "reused_mesh" not in summary and "poisson_s" in summary


def test_changed_config_with_overwrite_clears_the_old_texture(base_ws, tmp_path):
    ws = _copy(base_ws, tmp_path / "ws")
    mesh_run(ws, MeshConfig(**QUICK))
    assert ws.textured_glb_path.is_file()
    summary = mesh_run(ws, MeshConfig(**{**QUICK, "texture": False}), overwrite=True)
    assert "texture" not in summary and "reused_mesh" not in summary
    assert not ws.textured_glb_path.exists() and not ws.texture_png_path.exists()


def test_multi_piece_and_tiny_meshes_texture(base_ws, tmp_path):
    ws = _copy(base_ws, tmp_path / "ws")
    cfg = MeshConfig(**QUICK)
    a = o3d.geometry.TriangleMesh.create_sphere(0.15, 10).translate((0.45, -0.1, 0.3))
    b = o3d.geometry.TriangleMesh.create_box(0.3, 0.3, 0.3).translate((-0.8, 0.0, 0.0))
    two = a + b
    two.compute_vertex_normals()
    info = texture.texture_mesh(ws, two, **cfg.texture_options())
    assert info["triangles"] == len(two.triangles) and info["charts"] >= 2
    tiny = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector([[-0.3, -0.3, 0.01], [0.3, -0.3, 0.01],
                                                                 [0.0, 0.3, 0.01]]),
                                     o3d.utility.Vector3iVector([[0, 1, 2]]))
    tiny.compute_vertex_normals()
    info = texture.texture_mesh(ws, tiny, **cfg.texture_options())
    assert info["triangles"] == 1 and info["charts"] == 1
    tm = trimesh.load(str(ws.textured_glb_path), force="mesh")
    assert len(tm.faces) == 1 and tm.visual.material.baseColorTexture.size == (256, 256)
