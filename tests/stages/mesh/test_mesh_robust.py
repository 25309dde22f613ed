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

from mvs_pipeline.geometry.intrinsics import PinholeCamera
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


# --- the atlas cut from the photos ------------------------------------------------------------------
def _top_camera(at=(0.0, 0.0, 0.0), height: float = 6.0) -> PinholeCamera:
    """A 200x200 photo looking straight down at ``at`` from ``height`` above it."""
    K = np.array([[150.0, 0, 99.5], [0, 150.0, 99.5], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = -T[:3, :3] @ (np.asarray(at, float) + [0, 0, height])
    return PinholeCamera("top.png", K, T, 200, 200)


def _bilinear(img: np.ndarray, xy: np.ndarray) -> np.ndarray:
    return texture.sample_colors(img.astype(np.float32), xy)


@pytest.mark.parametrize("kind", ["non-manifold", "two pieces", "one triangle", "tetrahedron"])
def test_projection_atlas_textures_any_mesh(kind):
    """Every face gets UVs inside the atlas; a face the photo sees shows the photo's colour there; a
    face it does not see (the boxes' bottoms) shows its vertex colour."""
    if kind == "non-manifold":
        v, f = non_manifold_mesh(1.0)
    elif kind == "two pieces":
        v, f = _merged(_box(1.0, (0, 0, 0)), _box(1.0, (2, 0, 0)))
    elif kind == "one triangle":
        v, f = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float), np.array([[0, 1, 2]])
    else:
        t = o3d.geometry.TriangleMesh.create_tetrahedron()
        v, f = np.asarray(t.vertices), np.asarray(t.triangles)
    m = _legacy(v, f)
    v, f, n = np.asarray(m.vertices), np.asarray(m.triangles), np.asarray(m.vertex_normals)
    cam = _top_camera(at=v.mean(0))
    yy, xx = np.mgrid[0:200, 0:200]
    photo = np.stack([xx / 199, yy / 199, np.full(xx.shape, 0.5)], -1).astype(np.float32)
    scale = float(np.linalg.norm(v.max(0) - v.min(0)))
    weights = texture.Visibility(v, f, scale).quality(v, n, cam.K, cam, 200, 200)[0][None]
    vertex_colors = np.tile([[0.9, 0.1, 0.2]], (len(v), 1))
    atlas = texture.projection_atlas(v, f, weights, [cam], [photo], [cam.K], vertex_colors, 256)
    h, w = atlas.texture.shape[:2]
    uv = atlas.corner_uvs
    assert uv.shape == (len(f), 3, 2) and 0 <= uv.min() and uv.max() <= 1 and w <= 256 and h <= 256
    texel = np.stack([uv[..., 0].mean(1) * w - 0.5, (1 - uv[..., 1].mean(1)) * h - 0.5], 1)
    got = _bilinear(atlas.texture / 255.0, texel)
    seen = atlas.labels >= 0
    assert seen.any() and (atlas.photo_area_fraction > 0)
    px, _ = texture.project(v[f].mean(1), cam.K, cam.cam_from_world)
    np.testing.assert_allclose(got[seen], _bilinear(photo, px[seen]), atol=2.5 / 255)
    np.testing.assert_allclose(got[~seen], np.tile([0.9, 0.1, 0.2], ((~seen).sum(), 1)), atol=1 / 255)
    if kind in ("non-manifold", "two pieces"):
        assert (~seen).any() and atlas.charts >= (2 if kind == "two pieces" else 1)


def test_select_labels_prefers_the_best_view_and_smooths():
    from mvs_pipeline.stages.mesh.atlas import select_labels

    # a strip of 6 faces: photo 0 best everywhere but face 3 (slightly); face 5 seen by photo 1 only
    q = np.array([[1.0, 0.5], [1.0, 0.5], [1.0, 0.5], [0.9, 1.0], [1.0, 0.5], [0.0, 1.0]])
    pairs = np.array([[0, 1], [1, 2], [2, 3], [3, 4], [4, 5]])
    assert select_labels(q, pairs, smoothness=0.0).tolist() == [0, 0, 0, 1, 0, 1]
    assert select_labels(q, pairs, smoothness=0.5).tolist() == [0, 0, 0, 0, 0, 1]
    assert select_labels(np.zeros((2, 3)), np.array([[0, 1]])).tolist() == [-1, -1]


def test_pack_shelves_fits_or_refuses():
    from mvs_pipeline.stages.mesh.atlas import pack_shelves

    rng = np.random.default_rng(0)
    sizes = rng.integers(1, 40, (100, 2))
    pos = pack_shelves(sizes, 256, 256)
    assert pos is not None
    boxes = np.concatenate([pos, pos + sizes], 1)
    assert (boxes[:, 2] <= 256).all() and (boxes[:, 3] <= 256).all()
    for i in range(len(boxes)):  # no two rectangles overlap
        a = boxes[i]
        o = (np.minimum(a[2], boxes[:, 2]) > np.maximum(a[0], boxes[:, 0])) & \
            (np.minimum(a[3], boxes[:, 3]) > np.maximum(a[1], boxes[:, 1]))
        assert o.sum() == 1
    assert pack_shelves(sizes, 64, 64) is None and pack_shelves(np.array([[300, 1]]), 256, 256) is None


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
    keeping every face (the atlas needs no unwrapping, so no cleaning either)."""
    ws = _copy(base_ws, tmp_path / "ws")
    v, f = non_manifold_mesh(0.3, at=(-0.3, -0.3, 0.0))
    monkeypatch.setattr(mesh_stage, "poisson_mesh",
                        lambda pcd, cfg, *a, **k: (_legacy(v, f), {"points": len(pcd.points), "vertices": len(v),
                                                          "triangles": len(f)}))
    summary = mesh_run(ws, MeshConfig(**QUICK))
    tex = summary["texture"]
    assert "failed" not in tex, tex
    assert tex["triangles"] == len(f) and tex["photo_area_fraction"] > 0.5, tex
    tm = trimesh.load(str(ws.textured_glb_path), force="mesh")
    assert len(tm.faces) == len(f) and tm.visual.uv.shape == (len(tm.vertices), 2)
    assert len(_geometry(ws.mesh_ply_path)[1]) == len(f)  # mesh.ply itself is not cut


def _fail_atlas(monkeypatch):
    def fail(*args, **kwargs):
        raise MemoryError("\x1b[1;31mcannot allocate the atlas\nmore detail")

    monkeypatch.setattr(texture, "build_atlas", fail)


def test_failed_atlas_keeps_the_mesh_and_says_why(base_ws, tmp_path, monkeypatch, capsys):
    from mvs_pipeline.cli import main
    from mvs_pipeline.report import build_report

    ws = _copy(base_ws, tmp_path / "ws")
    _fail_atlas(monkeypatch)
    assert main(["mesh", str(ws.root), "--depth", "6"]) == 0
    out = capsys.readouterr()
    assert "texturing failed" in out.out and "cannot allocate the atlas" in out.out
    assert "Traceback" not in out.err
    summary = ws.read_summary("mesh")
    reason = summary["texture"]["failed"]
    assert reason == "MemoryError: cannot allocate the atlas"
    assert any("texturing failed" in n for n in summary["notes"])
    v, f = _geometry(ws.mesh_ply_path)
    assert len(f) == summary["triangles"] > 1000
    for path in (ws.textured_glb_path, ws.textured_obj_path, ws.texture_png_path):
        assert not path.exists()
    # the vertex colours come from the photos (the cloud is a flat 160 grey): computed before the atlas
    cols = np.asarray(o3d.io.read_triangle_mesh(str(ws.mesh_ply_path)).vertex_colors)
    assert np.std(cols) > 0.05 and not np.allclose(cols, 160 / 255, atol=0.02)
    html = build_report(ws).read_text()
    assert "Texturing failed: MemoryError: cannot allocate the atlas" in html and "texture failed" in html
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
    width, height = tm.visual.material.baseColorTexture.size
    assert len(tm.faces) == 1 and width == 256 and 8 <= height <= 256


_HANG_IN_TEXTURE = """
import pathlib, sys, time
from mvs_pipeline.stages.mesh import texture

def hang(*args, **kwargs):
    pathlib.Path(sys.argv[2]).write_text("texturing")
    time.sleep(600)

texture.texture_mesh = hang
from mvs_pipeline.cli import main
sys.exit(main(["mesh", sys.argv[1], *sys.argv[3:]]))
"""


def test_sigkill_while_texturing_keeps_mesh_ply_and_redoes_only_the_texture(base_ws, tmp_path, monkeypatch):
    """A real kill (SIGKILL of the process, no clean-up runs) while texturing: mesh.ply and mesh.json are
    complete on disk, and the rerun reuses them (Poisson does not run) and writes the textured mesh."""
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    from mvs_pipeline.cli import main

    ws = _copy(base_ws, tmp_path / "ws")
    args = ["--depth", "6", "--set", "mesh.texture_size=256", "--set", "mesh.texture_photos=4",
            "--set", "mesh.texture_max_triangles=4000"]
    marker = tmp_path / "texturing"
    repo = Path(__file__).resolve().parents[3]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(repo), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-c", _HANG_IN_TEXTURE, str(ws.root), str(marker), *args], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 240
        while not marker.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        assert marker.exists(), f"the run never reached texturing (exit {proc.poll()})"
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    assert not ws.is_done("mesh") and not ws.textured_glb_path.exists()
    v0, f0 = _geometry(ws.mesh_ply_path)
    assert json.loads(ws.mesh_info_path.read_text())["info"]["triangles"] == len(f0) > 1000

    def no_poisson(*a, **k):
        raise AssertionError("Poisson ran again on resume")

    monkeypatch.setattr(mesh_stage, "poisson_mesh", no_poisson)
    assert main(["mesh", str(ws.root), *args]) == 0
    summary = ws.read_summary("mesh")
    assert summary["reused_mesh"] and "failed" not in summary["texture"], summary.get("texture")
    assert ws.textured_glb_path.is_file() and ws.is_done("mesh")
    v1, f1 = _geometry(ws.mesh_ply_path)
    np.testing.assert_array_equal(f1, f0)
    np.testing.assert_allclose(v1, v0)
