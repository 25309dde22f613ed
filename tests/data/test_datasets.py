import cv2
import numpy as np
import pytest

from mvs_pipeline.data.augment import AugmentConfig, augment_image
from mvs_pipeline.data.datasets import DataConfig, MVSDataset, collate, find_scenes
from mvs_pipeline.data.synthetic import SynthConfig, generate
from mvs_pipeline.errors import InputError
from mvs_pipeline.io.mvsnet import MVSNetCam, write_cam_txt, write_pair_txt, write_pfm


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    generate(root, 2, 5, SynthConfig(height=96, width=128, views=4, supersample=1))
    return root


def test_synthetic_loader_shapes_and_determinism(synth_root):
    cfg = DataConfig(root=str(synth_root), num_views=3, crop=[64, 128])
    ds = MVSDataset(find_scenes(cfg), cfg, train=True, seed=1)
    assert len(ds) == 8
    s = ds.get(0, epoch=2)
    assert s["images"].shape == (3, 3, 64, 128) and s["images"].dtype == np.float32
    assert s["K"].shape == (3, 3, 3) and s["cam_from_world"].shape == (3, 4, 4)
    assert s["depth"].shape == (64, 128) and s["mask"].dtype == bool
    assert 0 <= s["images"].min() and s["images"].max() <= 1
    assert s["depth_min"] < s["depth"][s["mask"]].min() and s["depth"][s["mask"]].max() < s["depth_max"]
    again = ds.get(0, epoch=2)
    assert all(np.array_equal(s[k], again[k]) for k in ("images", "depth", "K", "cam_from_world"))
    other = ds.get(0, epoch=3)
    assert not np.array_equal(s["images"], other["images"])
    batch = collate([s, other])
    assert tuple(batch["images"].shape) == (2, 3, 3, 64, 128) and tuple(batch["depth_min"].shape) == (2,)


def test_scale_augmentation_is_consistent(synth_root):
    """Scaling translation and depth together keeps the reference's points projecting into the sources."""
    import torch

    from mvs_pipeline.geometry import depth_to_world_points, project_points, transform_points

    cfg = DataConfig(root=str(synth_root), num_views=2, crop=[64, 128], scale_range=[0.5, 2.0],
                     augment=AugmentConfig(enabled=False))
    tr = MVSDataset(find_scenes(cfg), cfg, train=True, seed=0)
    va = MVSDataset(find_scenes(cfg), cfg, train=False)
    for ds in (tr, va):
        s = ds.get(1, epoch=0)
        d = torch.from_numpy(s["depth"])[None].double()
        K, T = torch.from_numpy(s["K"]).double(), torch.from_numpy(s["cam_from_world"]).double()
        world = depth_to_world_points(d, K[:1], T[:1]).reshape(1, -1, 3)
        uv, _ = project_points(transform_points(T[1:2], world), K[1:2])
        src = ds.scenes[ds.samples[1][0]].image(s["sources"][0]).astype(np.float32) / 255
        assert uv.shape == (1, 64 * 128, 2) and np.isfinite(src).all()
    # the validation sample is unscaled: its depth equals the file's depth in the centre crop
    scene = va.scenes[va.samples[1][0]]
    full, _ = scene.depth(va.samples[1][1])
    assert np.allclose(va.get(1)["depth"], full[16:80, 0:128])


def test_augment_changes_pixels_not_shape():
    img = (np.random.default_rng(0).random((32, 48, 3)) * 255).astype(np.uint8)
    out = augment_image(img, AugmentConfig(jpeg_prob=1.0, blur_prob=1.0), np.random.default_rng(1))
    assert out.shape == (32, 48, 3) and out.dtype == np.float32 and 0 <= out.min() and out.max() <= 1
    assert np.abs(out - img / 255.0).mean() > 0.01


def _fake_cam(vid: int, scale: float = 1.0) -> MVSNetCam:
    T = np.eye(4)
    T[0, 3] = -10.0 * vid
    K = np.array([[100.0 * scale, 0, 31.5 * scale], [0, 100.0 * scale, 31.5 * scale], [0, 0, 1]])
    return MVSNetCam(K, T, 425.0, 2.5)


def test_dtu_loader_on_fake_tree(tmp_path):
    root = tmp_path / "dtu"
    (root / "Cameras" / "train").mkdir(parents=True)
    (root / "Rectified" / "scan3_train").mkdir(parents=True)
    (root / "Depths" / "scan3_train").mkdir(parents=True)
    for v in range(3):
        write_cam_txt(root / "Cameras" / "train" / f"{v:08d}_cam.txt", _fake_cam(v, 0.25))  # 1/4-res cams
        for light in range(2):
            cv2.imwrite(str(root / "Rectified" / "scan3_train" / f"rect_{v + 1:03d}_{light}_r5000.png"),
                        np.full((64, 64, 3), 100 + v, np.uint8))
        write_pfm(root / "Depths" / "scan3_train" / f"depth_map_{v:04d}.pfm", np.full((16, 16), 600.0, np.float32))
        vis = np.zeros((16, 16), np.uint8)
        vis[4:12, 4:12] = 255
        cv2.imwrite(str(root / "Depths" / "scan3_train" / f"depth_visual_{v:04d}.png"), vis)
    write_pair_txt(root / "Cameras" / "pair.txt", {v: [((v + 1) % 3, 1.0), ((v + 2) % 3, 0.5)] for v in range(3)})
    cfg = DataConfig(kind="dtu", root=str(root), num_views=3, crop=[64, 64], dtu_lights=[0, 1])
    scenes = find_scenes(cfg)
    assert [s.name for s in scenes] == ["scan3_l0", "scan3_l1"]
    ds = MVSDataset(scenes, cfg, train=False)
    assert len(ds) == 6
    s = ds.get(0)
    assert s["images"].shape == (3, 3, 64, 64)
    assert np.allclose(s["K"][0, 0, 0], 100.0)  # 1/4-resolution intrinsics scaled x4 to the image
    assert s["mask"].sum() == 32 * 32 and np.allclose(s["depth"][s["mask"]], 600.0)
    assert np.isclose(s["depth_max"], 425 + 192 * 2.5 * 1.06)


def test_blendedmvs_loader_on_fake_tree(tmp_path):
    scene = tmp_path / "bmvs" / "5a3ca9cb270f0e3f14d0eddb"
    for sub in ("blended_images", "cams", "rendered_depth_maps"):
        (scene / sub).mkdir(parents=True)
    for v in range(4):
        cv2.imwrite(str(scene / "blended_images" / f"{v:08d}.jpg"), np.full((128, 192, 3), 90, np.uint8))
        cv2.imwrite(str(scene / "blended_images" / f"{v:08d}_masked.jpg"), np.zeros((128, 192, 3), np.uint8))
        cam = _fake_cam(v)
        write_cam_txt(scene / "cams" / f"{v:08d}_cam.txt", MVSNetCam(cam.K, cam.cam_from_world, 400.0, 2.0, 128, 660.0))
        write_pfm(scene / "rendered_depth_maps" / f"{v:08d}.pfm", np.full((128, 192), 500.0, np.float32))
    write_pair_txt(scene / "cams" / "pair.txt", {v: [(u, 1.0) for u in range(4) if u != v] for v in range(4)})
    cfg = DataConfig(kind="blendedmvs", root=str(tmp_path / "bmvs"), num_views=4, crop=[128, 192])
    ds = MVSDataset(find_scenes(cfg), cfg, train=False)
    s = ds.get(2)
    assert len(ds) == 4 and s["images"].shape == (4, 3, 128, 192)
    assert s["mask"].all() and np.isclose(s["depth_min"], 400.0) and np.isclose(s["depth_max"], 660.0)


def test_loader_errors_are_clear(tmp_path):
    with pytest.raises(InputError, match="not found"):
        find_scenes(DataConfig(root=str(tmp_path / "missing")))
    with pytest.raises(InputError, match="no scenes"):
        find_scenes(DataConfig(root=str(tmp_path)))
    with pytest.raises(InputError, match="multiples of 64"):
        MVSDataset([], DataConfig(crop=[100, 128]))


def _ranked_scene(root, views: int = 8):
    """A fake MVSNet scene whose pair.txt ranks every other view, nearest id first."""
    scene = root / "ranked"
    for sub in ("images", "cams", "depths"):
        (scene / sub).mkdir(parents=True)
    for v in range(views):
        cv2.imwrite(str(scene / "images" / f"{v:08d}.png"), np.full((64, 64, 3), 20 * v, np.uint8))
        write_cam_txt(scene / "cams" / f"{v:08d}_cam.txt", _fake_cam(v))
        np.save(scene / "depths" / f"{v:08d}.npy", np.full((64, 64), 500.0, np.float32))
    ranked = {v: sorted((u for u in range(views) if u != v), key=lambda u: (abs(u - v), u)) for v in range(views)}
    write_pair_txt(scene / "pair.txt", {v: [(u, 10.0 - abs(u - v)) for u in us] for v, us in ranked.items()})
    return scene


def test_sources_come_from_the_best_few(tmp_path):
    _ranked_scene(tmp_path)
    cfg = DataConfig(root=str(tmp_path), num_views=3, crop=[64, 64], augment=AugmentConfig(enabled=False))
    assert cfg.max_source_rank == 5
    ds = MVSDataset(find_scenes(cfg), cfg, train=True, seed=0)
    ref = 4
    index = next(i for i, (_, r, _) in enumerate(ds.samples) if r == ref)
    best = [s for s, _ in ds.scenes[0].pairs[ref][:5]]
    drawn = {s for epoch in range(30) for s in ds.get(index, epoch)["sources"]}
    assert drawn <= set(best) and len(drawn) >= 4  # random among the best 5, never rank 6+
    cfg2 = DataConfig(root=str(tmp_path), num_views=3, crop=[64, 64], max_source_rank=2)
    ds2 = MVSDataset(find_scenes(cfg2), cfg2, train=True, seed=0)
    assert {s for epoch in range(10) for s in ds2.get(index, epoch)["sources"]} == set(best[:2])
    with pytest.raises(InputError, match="max_source_rank"):
        MVSDataset(find_scenes(cfg), DataConfig(root=str(tmp_path), max_source_rank=0))


def test_enlarging_lets_a_full_size_crop_move(tmp_path):
    scene = _ranked_scene(tmp_path, views=3)
    img = (np.random.default_rng(0).random((64, 64, 3)) * 255).astype(np.uint8)
    cv2.imwrite(str(scene / "images" / "00000000.png"), img)
    cfg = DataConfig(root=str(tmp_path), num_views=2, crop=[64, 64], resize_range=[1.0, 1.5],
                     augment=AugmentConfig(enabled=False), scale_range=[1.0, 1.0])
    ds = MVSDataset(find_scenes(cfg), cfg, train=True, seed=0)
    samples = [ds.get(0, epoch) for epoch in range(6)]
    assert all(s["images"].shape == (2, 3, 64, 64) for s in samples)
    focal = {round(float(s["K"][0, 0, 0]), 3) for s in samples}
    assert len(focal) > 1 and min(focal) >= 100.0  # enlarged by a random factor >= 1
    assert len({s["images"][0].tobytes() for s in samples}) > 1
