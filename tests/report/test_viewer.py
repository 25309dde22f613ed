"""The report's 3D viewer: the page loads in headless Chromium (software WebGL) with no console
output, every layer (textured mesh, cloud, cameras) draws pixels, a drag and a wheel change the
picture, and broken data is reported; plus the data packing helpers (no browser needed)."""

from __future__ import annotations

import base64
import doctest
import json
import re
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
from test_report import write_fake_workspace

from mvs_pipeline.report import build_report
from mvs_pipeline.report import viewer as v
from mvs_pipeline.report.render import scene_frame
from mvs_pipeline.stages.mesh.stage import MeshConfig
from mvs_pipeline.stages.mesh.texture import texture_mesh

CHROMIUM = next((shutil.which(n) for n in ("chromium", "chromium-browser") if shutil.which(n)), None)
needs_chromium = pytest.mark.skipif(
    CHROMIUM is None, reason="chromium not installed: run scripts/install_test_deps.sh (apt-get install chromium)")


def _chromium(tmp: Path, url: str, *args: str) -> subprocess.CompletedProcess:
    # software WebGL (SwiftShader): no GPU needed; the flag opts in to it explicitly (newer Chromium)
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
           "--hide-scrollbars", "--enable-logging=stderr", "--v=0", f"--user-data-dir={tmp / 'profile'}", *args, url]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def _console(stderr: str) -> list[str]:
    """Console messages of the page (Chromium logs them as INFO:CONSOLE lines with --enable-logging)."""
    return [line for line in stderr.splitlines() if ":CONSOLE" in line]


def _viewer_attrs(tmp: Path, page: Path) -> tuple[dict[str, str], list[str]]:
    res = _chromium(tmp, page.resolve().as_uri() + "#viewer-check", "--dump-dom")
    tag = re.search(r'<div id="mvs-viewer"[^>]*>', res.stdout)
    assert tag, f"no viewer in chromium's DOM dump: {res.stdout[:300]!r} {res.stderr[-1000:]}"
    return dict(re.findall(r'(data-viewer-[a-z]+)="([^"]*)"', tag.group(0))), _console(res.stderr)


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """The fake run (sphere on a floor, 6 cameras) with a textured mesh baked by the mesh stage's own code."""
    ws = write_fake_workspace(tmp_path_factory.mktemp("run"), width=160, height=120, num_cams=6)
    mesh = o3d.io.read_triangle_mesh(str(ws.mesh_ply_path))
    mesh.compute_vertex_normals()
    options = MeshConfig(texture_size=256, texture_photos=6, texture_max_triangles=4000).texture_options()
    texture_mesh(ws, mesh, **options)
    return ws, build_report(ws)


@needs_chromium
def test_viewer_loads_without_console_errors_and_draws(report, tmp_path):
    ws, page = report
    attrs, console = _viewer_attrs(tmp_path, page)
    assert console == [], console
    assert attrs["data-viewer-status"] == "ok", attrs
    atlas = cv2.imread(str(ws.texture_png_path))  # texture_size wide, as tall as the charts need
    # the atlas decoded and went to the GPU
    assert attrs.get("data-viewer-texture") == f"{atlas.shape[1]}x{atlas.shape[0]}", attrs
    drawn, total = int(attrs["data-viewer-drawn"]), int(attrs["data-viewer-pixels"])
    assert drawn > 0.1 * total, (drawn, total)
    layers = dict(item.split(":") for item in attrs["data-viewer-layers"].split(","))
    assert set(layers) == {"mesh", "cloud", "cameras"}
    assert int(layers["mesh"]) > 0.05 * total and int(layers["cloud"]) > 0.02 * total, layers
    assert int(layers["cameras"]) > 300, layers
    assert attrs["data-viewer-interaction"] == "rotate:1,zoom:1"


@needs_chromium
def test_viewer_screenshot_is_not_blank(report, tmp_path):
    """The canvas in a real screenshot holds a picture: many colours, most of it not background."""
    ws, page = report
    attrs, _ = _viewer_attrs(tmp_path, page)
    x, y, w, h = (int(c) for c in attrs["data-viewer-rect"].split(","))
    shot = tmp_path / "viewer.png"
    res = _chromium(tmp_path, page.resolve().as_uri(), f"--screenshot={shot}", "--window-size=1280,1400")
    assert shot.is_file(), res.stderr[-2000:]
    img = cv2.imread(str(shot))
    assert y + h <= img.shape[0], "the viewer is expected near the top of the page"
    crop = img[y + 2:y + h - 2, x + 2:x + w - 2].astype(np.int32)
    packed = crop.reshape(-1, 3) @ np.array([1 << 16, 1 << 8, 1])
    assert len(np.unique(packed)) > 500
    background = np.abs(crop - np.array([249, 247, 245])).sum(-1) <= 12  # BGR of the clear colour
    assert 0.1 < 1 - background.mean() < 0.98


@needs_chromium
def test_broken_viewer_data_is_reported(report, tmp_path):
    """The checks above can fail: truncated data gives an error on the console and in the page."""
    ws, page = report
    html = page.read_text(encoding="utf-8")
    start = html.index('id="mvs-viewer-data">') + len('id="mvs-viewer-data">')
    broken = tmp_path / "broken.html"
    broken.write_text(html[:start] + html[start:start + 4000] + html[html.index("</script>", start):], encoding="utf-8")
    attrs, console = _viewer_attrs(tmp_path, broken)
    assert attrs["data-viewer-status"].startswith("error: viewer data truncated"), attrs
    assert any("mvs-recon viewer" in line for line in console), console


@needs_chromium
def test_viewer_of_a_run_before_fusion_shows_sparse_points(tmp_path):
    ws = write_fake_workspace(tmp_path / "run", stages=("sfm", "views"))
    page = build_report(ws)
    attrs, console = _viewer_attrs(tmp_path, page)
    assert console == [] and attrs["data-viewer-status"] == "ok"
    layers = dict(item.split(":") for item in attrs["data-viewer-layers"].split(","))
    assert set(layers) == {"cloud", "cameras"} and int(layers["cloud"]) > 0


def test_viewer_is_self_contained(report):
    ws, page = report
    html = page.read_text(encoding="utf-8")
    assert not re.search(r'<script[^>]+src=|<link[^>]+href=|(src|href)="(https?:)?//', html)
    assert "fetch(" not in html and "XMLHttpRequest" not in html
    meta = json.loads(re.search(r'id="mvs-viewer-meta">(.*?)</script>', html, re.S).group(1))
    blob = base64.b64decode(re.search(r'id="mvs-viewer-data">(.*?)</script>', html, re.S).group(1))
    for name, a in meta["arrays"].items():
        size = {"u8": 1, "u16": 2, "u32": 4, "f32": 4}[a["dtype"]]
        assert a["offset"] % 4 == 0 and a["offset"] + a["length"] * size <= len(blob), name
    assert meta["texture"].startswith("data:image/jpeg;base64,")
    assert meta["mesh"]["source"] == "textured.glb" and meta["cameras"]["count"] == 6
    # the static previews stay, for printing
    assert "textured_front.png" in html and "mesh_front.png" in html and "cloud_front.png" in html


def test_viewer_data_limits_and_layout():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(v.MAX_POINTS + 5000, 3))
    frame = scene_frame(pts[:1000])
    K = np.array([[100.0, 0, 50], [0, 100, 40], [0, 0, 1]])
    T = np.eye(4)
    T[2, 3] = 5
    big = v.ViewerMesh(rng.normal(size=(70_000, 3)), rng.integers(0, 70_000, (1000, 3)))
    meta, blob = v.viewer_data(frame, pts, None, big, [(K, T, 100, 80)])
    assert meta["cloud"] == {**meta["cloud"], "count": v.MAX_POINTS, "total": len(pts)}
    assert meta["arrays"]["mesh_idx"]["dtype"] == "u32"  # more than 65535 vertices
    assert meta["arrays"]["cam_lines"]["length"] == 16 * 3
    small = v.ViewerMesh(big.vertices[:100], big.faces[:10] % 100)
    meta2, _ = v.viewer_data(frame, None, None, small, [])
    assert meta2["arrays"]["mesh_idx"]["dtype"] == "u16" and "cloud" not in meta2 and "cameras" not in meta2
    q, lo, ext = v.quantize(pts)
    back = lo + q / 65535.0 * ext
    assert np.abs(back - pts).max() <= np.max(ext) / 65535
    with pytest.raises(ValueError):
        v.pack({"x": np.zeros(3, np.float64)})


def test_plain_mesh_is_decimated_for_the_viewer(monkeypatch):
    monkeypatch.setattr(v, "MAX_TRIANGLES", 1000)
    mesh = o3d.geometry.TriangleMesh.create_sphere(1.0, 40)  # 3120 triangles
    faces = np.asarray(mesh.triangles)
    vm = v.plain_viewer_mesh(np.asarray(mesh.vertices), faces, np.full((len(mesh.vertices), 3), 90, np.uint8))
    assert len(vm.faces) <= 1000 and vm.colors is not None and "decimated" in vm.source


def test_doctests():
    assert doctest.testmod(v).failed == 0
