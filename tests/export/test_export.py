"""Exports: COLMAP dense workspace (round trip through pycolmap, COLMAP's own fusion) and MVSNet layout."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
from scenes import render_scene, write_workspace

from mvs_pipeline.errors import InputError
from mvs_pipeline.evaluation.pointcloud import precision_recall
from mvs_pipeline.export.layouts import export
from mvs_pipeline.io.colmap_dense import read_colmap_array, write_colmap_array
from mvs_pipeline.io.depthmap import load_map
from mvs_pipeline.io.mvsnet import read_cam_txt, read_pair_txt, read_pfm


@pytest.fixture(scope="module")
def scene():
    return render_scene("table", num_cams=12, width=160, height=120)


def test_colmap_array_format_matches_pycolmap(tmp_path):
    d = np.random.default_rng(0).uniform(1, 2, (5, 7)).astype(np.float32)
    write_colmap_array(tmp_path / "d.bin", d)
    m = pycolmap.DepthMap()
    m.read(str(tmp_path / "d.bin"))
    assert m.width == 7 and m.height == 5
    np.testing.assert_array_equal(m.to_array(), d)
    np.testing.assert_array_equal(read_colmap_array(tmp_path / "d.bin"), d)
    # pycolmap writes depth maps in the same layout
    pycolmap.DepthMap.from_array(d, 1.0, 2.0).write(str(tmp_path / "p.bin"))
    np.testing.assert_array_equal(read_colmap_array(tmp_path / "p.bin"), d)


def test_colmap_export_round_trip_and_stereo_fusion(scene, tmp_path):
    ws = write_workspace(scene, tmp_path / "ws")
    res = export(ws, "colmap")
    root = tmp_path / "ws" / "export" / "colmap"
    assert res["images"] == len(scene.names)
    name = scene.names[0]
    dm = pycolmap.DepthMap()
    dm.read(str(root / "stereo" / "depth_maps" / f"{name}.geometric.bin"))
    np.testing.assert_array_equal(dm.to_array(), load_map(ws.depth_path(name)))
    nm = pycolmap.NormalMap()
    nm.read(str(root / "stereo" / "normal_maps" / f"{name}.geometric.bin"))
    normals = read_colmap_array(root / "stereo" / "normal_maps" / f"{name}.geometric.bin")
    assert (nm.width, nm.height) == (scene.width, scene.height) and normals.shape == (scene.height, scene.width, 3)
    # pycolmap's NormalMap.to_array returns COLMAP's planar buffer reshaped as [H,W,3]
    np.testing.assert_array_equal(nm.to_array().reshape(-1), normals.transpose(2, 0, 1).reshape(-1))
    valid = scene.depths[name] > 0
    assert np.allclose(np.linalg.norm(normals[valid], axis=1), 1, atol=1e-4)
    assert (root / "stereo" / "fusion.cfg").read_text().split() == scene.names
    assert (root / "sparse" / "cameras.bin").is_file() and (root / "images" / name).is_file()

    opts = pycolmap.StereoFusionOptions()
    opts.min_num_pixels = 3  # each of our pixels must be confirmed by >= 2 other views
    out = tmp_path / "colmap_fused"
    out.mkdir()
    rec = pycolmap.stereo_fusion(str(out), str(root), options=opts)
    pts = np.array([p.xyz for p in rec.points3D.values()])
    # COLMAP checks normals within 10 degrees: scrambled normal maps would leave almost nothing
    assert len(pts) > 2000
    p, _, _ = precision_recall(pts, scene.visible_surface_points(min_views=3), 0.01 * scene.scene_size)
    assert p > 0.99


def test_mvsnet_export(scene, tmp_path):
    ws = write_workspace(scene, tmp_path / "ws", depth_scale=0.5)
    export(ws, "mvsnet")
    root = tmp_path / "ws" / "export" / "mvsnet"
    names = [line.split()[1] for line in (root / "image_names.txt").read_text().splitlines()]
    assert names == scene.names
    cam = read_cam_txt(root / "cams" / "00000003_cam.txt")
    K = scene.K[names[3]]
    np.testing.assert_allclose(cam.K[0, 0], K[0, 0] * 0.5, rtol=1e-6)
    np.testing.assert_allclose(cam.cam_from_world, scene.cam_from_world[names[3]], atol=1e-6)
    assert cam.depth_num == 192 and cam.depth_max > cam.depth_min > 0
    depth = read_pfm(root / "depth_est" / "00000003.pfm")
    np.testing.assert_array_equal(depth, load_map(ws.depth_path(names[3])))
    assert read_pfm(root / "confidence" / "00000003.pfm").shape == depth.shape
    pairs = read_pair_txt(root / "pair.txt")
    assert len(pairs) == len(names) and len(pairs[0]) >= 5
    import cv2

    assert cv2.imread(str(root / "images" / "00000003.jpg")).shape[:2] == depth.shape


def test_export_refuses_non_empty_destination_and_unknown_format(scene, tmp_path):
    ws = write_workspace(scene, tmp_path / "ws")
    export(ws, "mvsnet")
    with pytest.raises(InputError, match="not empty"):
        export(ws, "mvsnet")
    export(ws, "mvsnet", overwrite=True)
    with pytest.raises(InputError, match="unknown export format"):
        export(ws, "stl")  # ply, obj, glb: tests/export/test_export_models.py


def test_export_cli_without_depth_maps(scene, tmp_path, capsys):
    from mvs_pipeline.cli import main

    ws = write_workspace(scene, tmp_path / "ws", with_depth=False)
    assert main(["export", str(ws.root), "--format", "colmap"]) != 0
    assert "no depth maps" in capsys.readouterr().err
