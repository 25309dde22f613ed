"""Run report: built from a tiny fake but format-correct workspace (a sphere on a checkered floor
seen by a few pinhole cameras), full and partial, plus the headless preview renderers."""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import trimesh
import yaml

from mvs_pipeline.geometry.intrinsics import PinholeCamera
from mvs_pipeline.geometry.lookat import look_at
from mvs_pipeline.io.ply import write_point_ply
from mvs_pipeline.io.views import ViewInfo, write_views
from mvs_pipeline.report import build_report, render
from mvs_pipeline.workspace import Workspace

SPHERE_C = np.array([0.0, 0.0, 0.6])
SPHERE_R = 0.6
FLOOR = 1.4  # the floor is the square |x|, |y| < FLOOR at z = 0


def _trace(K, cam_from_world, width, height):
    """Analytic ray cast of the scene: rgb [H,W,3] uint8, z-depth [H,W] (0 = sky), normals [H,W,3]."""
    v, u = np.meshgrid(np.arange(height, dtype=float), np.arange(width, dtype=float), indexing="ij")
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ cam_from_world[:3, :3]
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    o = -cam_from_world[:3, :3].T @ cam_from_world[:3, 3]
    oc = o - SPHERE_C
    b = d @ oc
    disc = b**2 - (oc @ oc - SPHERE_R**2)
    t_s = np.where(disc > 0, -b - np.sqrt(np.maximum(disc, 0)), np.inf)
    t_s = np.where(t_s > 0, t_s, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_p = np.where(d[..., 2] < 0, -o[2] / d[..., 2], np.inf)
    hit_p = o + t_p[..., None] * np.nan_to_num(d)
    t_p = np.where((np.abs(hit_p[..., 0]) < FLOOR) & (np.abs(hit_p[..., 1]) < FLOOR), t_p, np.inf)
    t = np.minimum(t_s, t_p)
    x = o + np.where(np.isfinite(t), t, 0)[..., None] * d
    on_sphere = t_s <= t_p
    normal = np.where(on_sphere[..., None], (x - SPHERE_C) / SPHERE_R, np.array([0, 0, 1.0]))
    checker = ((np.floor(x[..., 0] / 0.35) + np.floor(x[..., 1] / 0.35)) % 2)[..., None]
    floor_col = np.where(checker > 0, [215, 205, 180], [95, 110, 125])
    lon = np.arctan2(x[..., 1] - SPHERE_C[1], x[..., 0] - SPHERE_C[0])
    sphere_col = np.where((np.floor(lon / 0.5) % 2)[..., None] > 0, [200, 70, 50], [235, 170, 60])
    light = np.array([0.4, -0.3, 0.87]) / np.linalg.norm([0.4, -0.3, 0.87])
    shade = 0.35 + 0.65 * np.clip(normal @ light, 0, 1)
    rgb = np.where(on_sphere[..., None], sphere_col, floor_col) * shade[..., None]
    hit = np.isfinite(t)
    rgb = np.where(hit[..., None], rgb, [150, 185, 225])
    depth = np.where(hit, t * (d @ cam_from_world[2, :3]), 0.0)
    return rgb.clip(0, 255).astype(np.uint8), depth.astype(np.float32), normal


def write_fake_workspace(root: Path, width: int = 96, height: int = 72, num_cams: int = 4,
                         stages: tuple[str, ...] = ("sfm", "views", "depth", "fuse", "mesh")) -> Workspace:
    """A small run in ``root``: registered images, sparse model, pairs.json, depth/conf maps, masks,
    fused.ply, mesh.ply, summaries and configs, for the stages named in ``stages``."""
    rng = np.random.default_rng(0)
    ws = Workspace(root)
    names = [f"img_{i:02d}.png" for i in range(num_cams)]
    missing = ["img_blurry.png"]
    f = 0.9 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    poses = {}
    for i, name in enumerate(names):
        az = np.deg2rad(-70 + 140 * i / max(num_cams - 1, 1))
        eye = 3.4 * np.array([np.sin(az) * np.cos(0.45), -np.cos(az) * np.cos(0.45), np.sin(0.45)])
        poses[name] = look_at(eye, SPHERE_C * 0.7)
    traced = {n: _trace(K, poses[n], width, height) for n in names}
    ws.images_dir.mkdir(parents=True, exist_ok=True)
    for n in names:
        cv2.imwrite(str(ws.images_dir / n), cv2.cvtColor(traced[n][0], cv2.COLOR_RGB2BGR))

    def timing(s):
        return {"wall_s": s, "peak_rss_mb": 300.0 + 10 * s}

    def claim(stage, cfg):
        ws.stage_dir(stage).mkdir(parents=True, exist_ok=True)
        ws.stage_config_path(stage).write_text(yaml.safe_dump(cfg))

    if "sfm" in stages:
        claim("sfm", {"matcher": "exhaustive", "max_image_size": 1600})
        staged = getattr(ws, "sfm_input_dir", ws.sfm_dir / "input")  # the sfm stage's copies of the photos
        staged.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(staged / missing[0]), cv2.GaussianBlur(traced[names[0]][0], (0, 0), 4)[..., ::-1])
        # sparse points: surface samples seen by every camera, with pixel noise
        lon, z = rng.uniform(-np.pi, 0, 200), rng.uniform(-0.9, 0.9, 200)
        sph = SPHERE_C + SPHERE_R * np.stack([np.sqrt(1 - z**2) * np.cos(lon), np.sqrt(1 - z**2) * np.sin(lon), z], 1)
        flr = np.concatenate([rng.uniform(-FLOOR, FLOOR, (150, 2)), np.zeros((150, 1))], 1)
        pts = np.concatenate([sph, flr])
        cam = pycolmap.Camera(model="PINHOLE", width=width, height=height,
                              params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], camera_id=1)
        rec = pycolmap.Reconstruction()
        rec.add_camera_with_trivial_rig(cam)
        for i, n in enumerate(names):
            pc = pts @ poses[n][:3, :3].T + poses[n][:3, 3]
            uv = pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2] + rng.normal(0, 0.4, (len(pts), 2))
            rec.add_image_with_trivial_frame(pycolmap.Image(name=n, keypoints=uv, camera_id=1, image_id=i + 1),
                                             pycolmap.Rigid3d(poses[n][:3, :]))
        for j, p in enumerate(pts):
            track = pycolmap.Track()
            for i in range(num_cams):
                track.add_element(i + 1, j)
            rec.add_point3D(p, track, np.array([180, 120, 80], np.uint8))
        rec.update_point_3d_errors()
        ws.sparse_dir.mkdir(parents=True, exist_ok=True)
        rec.write(str(ws.sparse_dir))
        ws.write_summary("sfm", {"method": "sfm", "num_images": num_cams + 1, "num_registered": num_cams,
                                 "registered": names, "left_out": missing, "unreadable": [],
                                 "matcher": "exhaustive", "num_points": len(pts),
                                 "mean_reprojection_error": round(rec.compute_mean_reprojection_error(), 4),
                                 "timing": timing(12.5)})
    if "views" in stages:
        claim("views", {"num_views": 3})
        views = {}
        for i, n in enumerate(names):
            src = [m for m in sorted(names, key=lambda m: abs(names.index(m) - i)) if m != n][:3]
            fallback = i == num_cams - 1
            views[n] = ViewInfo(src, [round(1.0 / (1 + k), 3) for k in range(len(src))], 2.0, 5.0,
                                "fallback" if fallback else "sparse", 0 if fallback else 350,
                                ["fewer than 20 sparse points"] if fallback else [])
        write_views(ws.pairs_json_path, views)
        ws.write_summary("views", {"images": len(names), "fallback": 1, "timing": timing(0.2)})
    fused_xyz, fused_rgb, fused_n, fused_conf, per_image = [], [], [], [], {}
    if "depth" in stages:
        claim("depth", {"num_views": 3, "max_image_size": 640, "weights": "mvster_dtu_v1.pt"})
        for n in names:
            rgb, depth, normal = traced[n]
            v, u = np.mgrid[0:height, 0:width]
            conf = np.where(depth > 0, 0.75 + 0.25 * np.cos(u / width * 6) * np.cos(v / height * 4), 0)
            conf = conf.astype(np.float32)
            np.save(ws.depth_path(n), depth)
            np.save(ws.conf_path(n), conf)
            kept = (depth > 0) & (conf > 0.6)
            if "fuse" in stages:
                mask_path = ws.filter_mask_path(n)
                mask_path.parent.mkdir(parents=True, exist_ok=True)
                cv2.imwrite(str(mask_path), (kept * 255).astype(np.uint8))
            pix = width * height
            per_image[n] = {"pixels": pix, "after_photometric": int((conf > 0.6).sum()),
                            "after_geometric": int(kept.sum()), "after_mask_bbox": int(kept.sum() * 0.97),
                            "sources": 3, "min_views": 2}
            z = depth[kept]
            cam_pts = np.stack([(u[kept] - K[0, 2]) / K[0, 0] * z, (v[kept] - K[1, 2]) / K[1, 1] * z, z], 1)
            R, t = poses[n][:3, :3], poses[n][:3, 3]
            fused_xyz.append((cam_pts - t) @ R)
            fused_rgb.append(rgb[kept])
            fused_n.append(normal[kept])
            fused_conf.append(conf[kept])
        ws.write_summary("depth", {"images": len(names), "device": "cpu", "timing": timing(95.0)})
    if "fuse" in stages:
        claim("fuse", {"conf_threshold": 0.6, "geo_pixel_thres": 1.0})
        xyz = np.concatenate(fused_xyz)
        write_point_ply(ws.fused_ply_path, xyz, np.concatenate(fused_rgb), np.concatenate(fused_n),
                        confidence=np.concatenate(fused_conf).astype(np.float32),
                        views=rng.integers(2, num_cams + 1, len(xyz)).astype(np.uint8))
        steps = ("pixels", "after_photometric", "after_geometric", "after_mask_bbox")
        ws.write_summary("fuse", {"points": len(xyz), "images": per_image,
                                  "totals": {k: sum(p[k] for p in per_image.values()) for k in steps},
                                  "notes": [f"{names[-1]}: only 2 source(s); min_views lowered to 2"],
                                  "geometric": "dynamic", "timing": timing(8.0)})
    if "mesh" in stages:
        claim("mesh", {"depth": 8})
        sphere = trimesh.creation.icosphere(subdivisions=3, radius=SPHERE_R)
        sphere.apply_translation(SPHERE_C)
        floor = trimesh.creation.box(extents=(2 * FLOOR, 2 * FLOOR, 0.02))
        floor.apply_translation((0, 0, -0.01))
        m = trimesh.util.concatenate([sphere, floor])
        col = np.where(m.vertices[:, 2:3] > 0.05, [220, 120, 60, 255], [140, 150, 160, 255]).astype(np.uint8)
        m.visual.vertex_colors = col
        ws.mesh_dir.mkdir(parents=True, exist_ok=True)
        m.export(str(ws.mesh_ply_path))
        ws.write_summary("mesh", {"vertices": len(m.vertices), "triangles": len(m.faces), "timing": timing(20.0)})
    return ws


def _img_srcs(html: str) -> list[str]:
    return re.findall(r'<img src="([^"]+)"', html)


def _section(html: str, anchor: str) -> str:
    m = re.search(rf'<section id="{anchor}">(.*?)</section>', html, re.S)
    assert m, f"section {anchor} missing"
    return m.group(1)


@pytest.fixture(scope="module")
def full_report(tmp_path_factory):
    ws = write_fake_workspace(tmp_path_factory.mktemp("run"))
    path = build_report(ws)
    return ws, path, path.read_text(encoding="utf-8")


def test_full_report_sections_and_images(full_report):
    ws, path, html = full_report
    assert path == ws.report_path and path.is_file()
    for anchor in ("overview", "sfm", "views", "depth", "fusion", "mesh", "versions", "config"):
        _section(html, anchor)
    # no external resources: every src is a relative file inside OUT/report
    assert not re.search(r'(src|href)="(https?:)?//', html)
    srcs = _img_srcs(html)
    # sfm plots (+ the unregistered photo), 4 thumbnails x 4 images, 3 cloud + 3 mesh renders
    assert len(srcs) == 2 + hasattr(Workspace, "sfm_input_dir") + 4 * 4 + 3 + 3
    for src in srcs:
        assert src.startswith("report/")
        file = ws.root / src
        assert file.is_file() and file.stat().st_size > 100, src
        assert cv2.imread(str(file)) is not None, src
    assert sorted(p.name for p in ws.report_dir.iterdir()) == sorted(Path(s).name for s in srcs)


def test_full_report_contents(full_report):
    ws, _, html = full_report
    sfm = _section(html, "sfm")
    assert "4 / 5" in sfm and "img_blurry.png" in sfm
    err = float(re.search(r"mean reprojection error \[px\]</td><td>([0-9.]+)", sfm).group(1))
    assert 0.2 < err < 1.0  # keypoints carry 0.4 px noise per axis
    assert re.search(r"mean track length \[images\]</td><td>4<", sfm)
    if hasattr(Workspace, "sfm_input_dir"):  # declared by the sfm stage's branch
        assert 'src="report/unregistered_img_blurry.jpg"' in sfm
    views = _section(html, "views")
    assert views.count("fallback range") == 1 and "img_03.png" in views
    assert "2 – 5" in views
    depth = _section(html, "depth")
    for name in ("img_00.png", "img_03.png"):
        assert f"<h3>{name}</h3>" in depth
    assert "after geometric" in depth and "linear-gradient" in depth
    assert "final filter mask" in depth
    fusion = _section(html, "fusion")
    n_points = int(re.search(r"points in fused.ply</td><td>([0-9,]+)", fusion).group(1).replace(",", ""))
    assert n_points == json.loads(ws.stage_summary_path("fuse").read_text())["points"]
    assert "confidence: mean" in fusion
    overview = _section(html, "overview")
    assert overview.count("badge ok") == 5 and "95" in overview  # depth wall time
    versions = _section(html, "versions")
    assert pycolmap.__version__ in versions and "torch" in versions
    assert "mvster_dtu_v1.pt" in _section(html, "config")


def test_renders_are_not_empty(full_report):
    ws, _, _ = full_report
    for prefix in ("cloud", "mesh"):
        imgs = [cv2.imread(str(ws.report_dir / f"{prefix}_{v}.png")) for v in ("front", "side", "top")]
        cover = [render.coverage(cv2.cvtColor(im, cv2.COLOR_BGR2RGB)) for im in imgs]
        assert all(0.05 < c < 0.98 for c in cover), (prefix, cover)
        assert not np.array_equal(imgs[0], imgs[1])  # different viewpoints


def test_partial_workspace_names_missing_stages(tmp_path):
    ws = write_fake_workspace(tmp_path, stages=("sfm", "views"))
    # a depth stage that was interrupted: one map, no summary
    ws.depth_dir.mkdir()
    np.save(ws.depth_path("img_00.png"), np.full((72, 96), 3.0, np.float32))
    np.save(ws.depth_path("img_01.png"), np.zeros((2, 3, 4), np.float32))  # not a [H,W] map
    html = build_report(ws).read_text(encoding="utf-8")
    overview = _section(html, "overview")
    assert "badge warn" in overview and overview.count("not run") == 2
    assert "Partial run" in overview
    depth = _section(html, "depth")
    assert "has not finished" in depth and "2 of 4 images have no depth map" in depth
    assert "could not show img_01.png" in depth and "<h3>img_02.png</h3>" in depth
    for anchor in ("fusion", "mesh"):
        assert "has not produced" in _section(html, anchor)
    assert "4 / 5" in _section(html, "sfm")


def test_empty_workspace_and_unknown_keys(tmp_path):
    ws = Workspace(tmp_path)
    html = build_report(ws).read_text(encoding="utf-8")
    assert html.count("has not produced") == 5
    assert _img_srcs(html) == []
    # summaries with unexpected shapes are shown, never a crash
    ws.sfm_dir.mkdir()
    ws.write_summary("sfm", {"registered": "many", "extra": {"nested": [1, 2]}, "timing": "n/a"})
    ws.fused_dir.mkdir()
    ws.write_summary("fuse", {"images": {"a.png": {"pixels": 10, "after_x": 4, "note": "odd"}}})
    html = build_report(ws).read_text(encoding="utf-8")
    assert "extra.nested" in _section(html, "sfm") and "after x" in _section(html, "depth")
    assert "could not be built" not in html


def test_sfm_summary_key_variants(tmp_path):
    """Counts given as ints with total/missing (or nothing at all) work as well as name lists."""
    ws = write_fake_workspace(tmp_path, stages=("sfm",))
    ws.write_summary("sfm", {"registered": 4, "total": 6, "missing": ["a.jpg", "b.jpg"]})
    sfm = _section(build_report(ws).read_text(encoding="utf-8"), "sfm")
    assert "4 / 6" in sfm and "a.jpg, b.jpg" in sfm
    ws.write_summary("sfm", {})
    sfm = _section(build_report(ws).read_text(encoding="utf-8"), "sfm")
    assert "4 (total unknown" in sfm and "mean track length" in sfm


def test_inline_report_is_one_file(tmp_path):
    ws = write_fake_workspace(tmp_path, stages=("sfm", "views", "depth"))
    html = build_report(ws, inline=True).read_text(encoding="utf-8")
    srcs = _img_srcs(html)
    assert srcs and all(s.startswith("data:image/") for s in srcs)


def test_corrupt_model_is_reported_not_raised(tmp_path):
    ws = write_fake_workspace(tmp_path, stages=("sfm",))
    (ws.sparse_dir / "images.bin").write_bytes(b"garbage")
    html = build_report(ws).read_text(encoding="utf-8")
    assert "could not read the SfM model" in _section(html, "sfm")


def test_cli_report(tmp_path):
    from mvs_pipeline.cli import main

    assert main(["report", str(tmp_path / "nope")]) != 0
    write_fake_workspace(tmp_path, stages=("sfm",))
    assert main(["report", str(tmp_path)]) == 0
    assert (tmp_path / "report.html").is_file()


def test_splat_depth_order():
    cam = PinholeCamera("t", np.array([[50.0, 0, 31.5], [0, 50, 23.5], [0, 0, 1]]), np.eye(4), 64, 48)
    near = np.array([[0.0, 0.0, 2.0]])
    far = np.array([[0.0, 0.0, 5.0]])
    img = render.splat_points(cam, np.concatenate([far, near]), np.array([[255, 0, 0], [0, 0, 255]], np.uint8),
                              radius_px=1)
    assert tuple(img[24, 32]) == (0, 0, 255)  # the nearer (blue) point wins whichever comes first
    img = render.splat_points(cam, np.concatenate([near, far]), np.array([[0, 0, 255], [255, 0, 0]], np.uint8),
                              radius_px=1)
    assert tuple(img[24, 32]) == (0, 0, 255)
    assert render.coverage(img) == pytest.approx(9 / (64 * 48))
    behind = render.splat_points(cam, np.array([[0.0, 0.0, -1.0]]))
    assert render.coverage(behind) == 0


def test_look_at_conventions():
    T = render.look_at(np.array([0.0, -3.0, 0.0]), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))
    assert np.allclose(T[:3, :3] @ np.zeros(3) + T[:3, 3], [0, 0, 3])  # target straight ahead
    assert (T[:3, :3] @ np.array([0, 0, 1.0]))[1] < 0  # world up is image up (negative y)


def _ring(n: int, roll_deg: float, elevation: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """Centres [n,3] on a ring around the origin (world up = z) and rotations [n,3,3] looking in,
    each photo rolled by roll_deg about its optical axis."""
    centers, rots = [], []
    c, s = np.cos(np.deg2rad(roll_deg)), np.sin(np.deg2rad(roll_deg))
    roll = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    for a in np.linspace(0, 2 * np.pi, n, endpoint=False):
        eye = 3 * np.array([np.cos(a), np.sin(a), elevation])
        centers.append(eye)
        rots.append(roll @ look_at(eye, np.zeros(3))[:3, :3])
    return np.array(centers), np.array(rots)


@pytest.mark.parametrize("roll", [0.0, 90.0, -90.0])
def test_scene_up_from_cameras(roll):
    """Up is world z for upright photos and for a ring whose photos are all rotated (Middlebury)."""
    centers, rots = _ring(12, roll)
    pts = np.random.default_rng(1).normal(size=(500, 3)) * [0.3, 0.3, 0.5]
    frame = render.scene_frame(pts, centers, rots)
    assert frame.up @ np.array([0, 0, 1.0]) > 0.95
    assert abs(frame.front @ frame.up) < 1e-6


def test_scene_up_forward_facing_grid():
    """Cameras on a plane all looking along its normal: the plane normal is not up."""
    xs, zs = np.meshgrid(np.linspace(-1, 1, 4), np.linspace(0, 1, 3))
    centers = np.stack([xs.ravel(), np.full(xs.size, -4.0), zs.ravel() + 1], 1)
    rots = np.array([look_at(c, c + [0, 1, 0])[:3, :3] for c in centers])
    frame = render.scene_frame(np.random.default_rng(2).normal(size=(200, 3)), centers, rots)
    assert frame.up @ np.array([0, 0, 1.0]) > 0.95
