import numpy as np
import pytest

from mvs_pipeline.errors import InputError
from mvs_pipeline.io.atomic import atomic_path, save_npy_atomic
from mvs_pipeline.io.depthmap import load_map, save_map
from mvs_pipeline.io.idr import read_idr_cameras
from mvs_pipeline.io.mvsnet import (
    MVSNetCam,
    read_cam_txt,
    read_pair_txt,
    read_pfm,
    write_cam_txt,
    write_pair_txt,
    write_pfm,
)
from mvs_pipeline.io.ply import read_point_ply, write_point_ply
from mvs_pipeline.io.views import ViewInfo, read_views, write_views


def test_cam_txt_roundtrip(tmp_path):
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    K = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])
    write_cam_txt(tmp_path / "00000000_cam.txt", MVSNetCam(K, T, 425.0, 2.5, 192, 900.0))
    cam = read_cam_txt(tmp_path / "00000000_cam.txt")
    assert np.allclose(cam.K, K) and np.allclose(cam.cam_from_world, T)
    assert cam.depth_range() == (425.0, 900.0)
    assert MVSNetCam(K, T, 425.0, 2.5).depth_range(192) == (425.0, 425.0 + 2.5 * 191)


def test_cam_txt_bad(tmp_path):
    (tmp_path / "bad.txt").write_text("extrinsic\n1 2 3\n")
    with pytest.raises(InputError):
        read_cam_txt(tmp_path / "bad.txt")


def test_pair_txt_roundtrip(tmp_path):
    pairs = {0: [(1, 10.5), (2, 3.0)], 1: [(0, 10.5)], 2: [(0, 3.0)]}
    write_pair_txt(tmp_path / "pair.txt", pairs)
    assert read_pair_txt(tmp_path / "pair.txt") == pairs


def test_pfm_roundtrip(tmp_path):
    img = np.random.default_rng(0).random((5, 7)).astype(np.float32)
    write_pfm(tmp_path / "d.pfm", img)
    assert np.array_equal(read_pfm(tmp_path / "d.pfm"), img)


def test_maps_and_atomic(tmp_path):
    save_map(tmp_path / "a.depth.npy", np.ones((3, 4)))
    assert load_map(tmp_path / "a.depth.npy").dtype == np.float32
    with pytest.raises(RuntimeError), atomic_path(tmp_path / "never.npy") as tmp:
        tmp.write_text("partial")
        raise RuntimeError("killed")
    assert not (tmp_path / "never.npy").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["a.depth.npy"]
    save_npy_atomic(tmp_path / "b.npy", np.zeros(2))
    assert np.load(tmp_path / "b.npy").shape == (2,)


def test_ply_roundtrip(tmp_path):
    xyz = np.random.default_rng(1).random((10, 3))
    col = np.full((10, 3), 200, np.uint8)
    write_point_ply(tmp_path / "p.ply", xyz, col, normals=xyz, confidence=np.ones(10),
                    views=np.arange(10, dtype=np.uint8))
    d = read_point_ply(tmp_path / "p.ply")
    assert np.allclose(d["x"], xyz[:, 0]) and (d["red"] == 200).all() and d["views"][3] == 3


def test_views_roundtrip(tmp_path):
    views = {"a.jpg": ViewInfo(["b.jpg"], [2.0], 1.0, 5.0, "sparse", 120)}
    write_views(tmp_path / "pairs.json", views)
    assert read_views(tmp_path / "pairs.json") == views
    with pytest.raises(InputError):
        read_views(tmp_path / "missing.json")


def _rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.array([rx, ry, rz], np.float64))[0]


def test_idr_cameras_recover_k_and_pose(tmp_path):
    K = np.array([[2892.3, 0.0, 823.2], [0.0, 2883.2, 619.1], [0.0, 0.0, 1.0]])
    poses = []
    mats = {}
    for i, (r, t) in enumerate([((0.1, -0.3, 0.05), (10.0, -5.0, 600.0)), ((-0.2, 0.4, 0.0), (-30.0, 2.0, 650.0))]):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = _rotation(*r), t
        poses.append(T)
        P = np.eye(4)
        P[:3, :4] = 3.0 * K @ T[:3]  # a projection is defined up to scale
        mats[f"world_mat_{i}"] = P
        mats[f"scale_mat_{i}"] = np.eye(4)
    np.savez(tmp_path / "cameras_sphere.npz", **mats)
    Ks, Ts = read_idr_cameras(tmp_path / "cameras_sphere.npz")
    assert Ks.shape == (2, 3, 3) and Ts.shape == (2, 4, 4)
    np.testing.assert_allclose(Ks, np.stack([K, K]), atol=1e-6)
    np.testing.assert_allclose(Ts, np.stack(poses), atol=1e-6)


def test_idr_cameras_refuse_a_file_without_projections(tmp_path):
    np.savez(tmp_path / "c.npz", scale_mat_0=np.eye(4))
    with pytest.raises(InputError, match="no world_mat"):
        read_idr_cameras(tmp_path / "c.npz")
    (tmp_path / "bad.npz").write_text("not numpy")
    with pytest.raises(InputError, match="cannot read IDR cameras"):
        read_idr_cameras(tmp_path / "bad.npz")


def test_ply_header_comments(tmp_path):
    """The frame's unit travels in PLY header comments, written by us or added to another writer's
    file; readers skip them."""
    from mvs_pipeline.io.ply import add_header_comments, read_header_comments, read_point_ply, write_point_ply

    xyz = np.arange(12, dtype=np.float32).reshape(4, 3)
    write_point_ply(tmp_path / "a.ply", xyz, comments=["unit metre", "up +z"])
    assert read_header_comments(tmp_path / "a.ply") == ["written by mvs_pipeline", "unit metre", "up +z"]
    assert np.array_equal(read_point_ply(tmp_path / "a.ply")["z"], xyz[:, 2])
    add_header_comments(tmp_path / "a.ply", ["scale_source gps"])
    assert read_header_comments(tmp_path / "a.ply")[0] == "scale_source gps"
    assert np.array_equal(read_point_ply(tmp_path / "a.ply")["x"], xyz[:, 0])
    with pytest.raises(ValueError):
        write_point_ply(tmp_path / "b.ply", xyz, comments=["two\nlines"])
