import numpy as np
import pytest
import torch
from mvster_helpers import randomise_batchnorm

from mvs_pipeline.errors import InputError, MVSError
from mvs_pipeline.geometry.plane_scene import render_plane_scene
from mvs_pipeline.models import DEFAULT_WEIGHTS, MVSTER, load_checkpoint, save_checkpoint
from mvs_pipeline.photometric.ncc import NCCConfig, ncc_scores
from mvs_pipeline.photometric.refinement import Refinement
from mvs_pipeline.stages.depth.mvster import DepthPredictor, working_size


def _photos(H, W, V=3):
    s = render_plane_scene(H, W, V, seed=4)
    imgs = (s.images.permute(0, 2, 3, 1).numpy() * 255).astype(np.uint8)
    return imgs, s.K.numpy().astype(np.float64), s.cam_from_world.numpy().astype(np.float64), s


def test_working_size():
    # the resolution is kept (no flooring to multiples of 64): only the max-size downscale applies
    assert working_size(1200, 1600, 1600) == (1200, 1600)
    assert working_size(1200, 1600, 1152) == (864, 1152)
    assert working_size(473, 630, 1152) == (473, 630)  # was 448x576: 10% of each side lost
    assert working_size(100, 150, 640) == (100, 150)
    assert working_size(1080, 1920, 1000) == (562, 1000)  # rounded, not floored
    with pytest.raises(InputError):
        working_size(20, 300, 640)


def test_padded_size_and_pad_views():
    from mvs_pipeline.stages.depth.method import pad_views, padded_size

    assert padded_size(473, 630) == (512, 640) and padded_size(512, 640) == (512, 640)
    x = torch.rand(1, 2, 3, 100, 150)
    p = pad_views(x)
    assert p.shape == (1, 2, 3, 128, 192)
    assert torch.equal(p[..., :100, :150], x) and p[..., 100:, :].abs().sum() == 0 and p[..., 150:].abs().sum() == 0


def test_predictor_keeps_odd_sizes_and_K():
    imgs, K, T, s = _photos(100, 150)
    pred = DepthPredictor(MVSTER(), device="cpu", max_image_size=640)
    res = pred.predict(imgs, K, T, s.depth_min, s.depth_max)
    assert res.size == (100, 150) and res.photo_size == (100, 150)
    assert res.depth.shape == (100, 150) and res.depth.dtype == np.float32
    assert res.confidence.shape == (100, 150)
    assert np.array_equal(res.K, K[0])  # padding leaves K as it is
    assert np.isfinite(res.depth).all() and (res.depth > 0).all()
    small = DepthPredictor(MVSTER(), device="cpu", max_image_size=120).predict(imgs, K, T, s.depth_min,
                                                                                s.depth_max)
    assert small.size == (80, 120)
    assert small.K[0, 0] == pytest.approx(K[0, 0, 0] * 120 / 150)
    assert small.K[1, 2] == pytest.approx(K[0, 1, 2] * 80 / 100)


def test_predictor_pads_at_the_bottom_right_and_crops_back():
    """100x150 photos: the network sees them zero-padded to 128x192 at the bottom and right (K as
    given) and the maps are its output's top-left 100x150."""
    imgs, K, T, s = _photos(100, 150)
    model = MVSTER()
    randomise_batchnorm(model)
    res = DepthPredictor(model, device="cpu", max_image_size=640).predict(imgs, K, T, s.depth_min, s.depth_max)
    x = torch.zeros(1, len(imgs), 3, 128, 192)
    x[..., :100, :150] = torch.from_numpy(imgs).permute(0, 3, 1, 2).float()[None] / 255
    with torch.inference_mode():
        out = model.eval()(x, torch.from_numpy(K).float()[None], torch.from_numpy(T).float()[None],
                           torch.tensor([s.depth_min]), torch.tensor([s.depth_max]))
    assert np.allclose(res.depth, out["depth"][0, :100, :150].numpy())
    assert np.allclose(res.confidence, out["confidence"][0, :100, :150].numpy())


def test_predictor_matches_model_at_native_size():
    imgs, K, T, s = _photos(64, 128)
    model = MVSTER()
    randomise_batchnorm(model)
    pred = DepthPredictor(model, device="cpu", max_image_size=640)
    res = pred.predict(imgs, K, T, s.depth_min, s.depth_max)
    x = torch.from_numpy(imgs).permute(0, 3, 1, 2).float()[None] / 255
    with torch.inference_mode():
        out = model.eval()(x, torch.from_numpy(K).float()[None], torch.from_numpy(T).float()[None],
                           torch.tensor([s.depth_min]), torch.tensor([s.depth_max]))
    assert np.allclose(res.depth, out["depth"][0].numpy())


def test_predictor_bad_input():
    imgs, K, T, s = _photos(64, 64, 2)
    pred = DepthPredictor(MVSTER(), device="cpu")
    with pytest.raises(InputError):
        pred.predict(imgs[:1], K[:1], T[:1], 1.0, 2.0)
    with pytest.raises(InputError):
        pred.predict(imgs, K, T, 2.0, 1.0)
    with pytest.raises(MVSError):
        DepthPredictor(MVSTER(), device="tpu")


def test_estimate_memory_grows_with_size_and_views():
    pred = DepthPredictor(MVSTER(), device="cpu", max_image_size=1600)
    a = pred.estimate_memory(512, 640, 5)
    assert pred.estimate_memory(1152, 1600, 5) > a > pred.estimate_memory(512, 640, 3) > 0


def test_from_weights_none_without_shipped_weights(tmp_path, monkeypatch):
    import mvs_pipeline.models.checkpoint as checkpoint

    monkeypatch.setattr(checkpoint, "DEFAULT_WEIGHTS", tmp_path / "missing.pt")
    with pytest.raises(MVSError, match="no default MVSTER weights"):
        DepthPredictor.from_weights(None)


def test_from_weights_none_loads_the_shipped_weights():
    if not DEFAULT_WEIGHTS.is_file():
        pytest.skip(f"no weights shipped at {DEFAULT_WEIGHTS}")
    pred = DepthPredictor.from_weights(None, device="cpu")
    assert sum(p.numel() for p in pred.model.parameters()) == 983_804


def test_checkpoint_roundtrip_official_and_ours(tmp_path):
    model = MVSTER(mono=True)
    randomise_batchnorm(model)
    sd = model.state_dict()
    official = tmp_path / "official.ckpt"
    torch.save({"epoch": 9, "model": sd, "optimizer": {}}, official)
    loaded, info = load_checkpoint(official)
    assert info["format"] == "official" and info["epoch"] == 9 and loaded.mono and not loaded.training
    assert all(torch.equal(loaded.state_dict()[k], v) for k, v in sd.items())
    released = tmp_path / "released.ckpt"  # no mono keys, as the published DTU file
    torch.save({"epoch": 9, "model": {k: v for k, v in sd.items() if not k.startswith("mono")}}, released)
    loaded, info = load_checkpoint(released)
    assert not loaded.mono
    ours = tmp_path / "ours.pt"
    small = MVSTER(ndepths=(4, 4, 2, 2))
    save_checkpoint(ours, small, meta={"trained_on": "test"}, step=5)
    loaded, info = load_checkpoint(ours)
    assert info["format"] == "mvs_pipeline" and info["meta"]["trained_on"] == "test" and info["step"] == 5
    assert loaded.ndepths == (4, 4, 2, 2)
    loaded, _ = load_checkpoint(ours, ndepths=(8, 8, 4, 4))
    assert loaded.ndepths == (8, 8, 4, 4)
    assert not list(tmp_path.glob(".*tmp"))  # atomic write leaves no temp file
    pred = DepthPredictor.from_weights(ours, device="cpu", max_image_size=128)
    assert pred.info["format"] == "mvs_pipeline"


def test_load_checkpoint_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="cannot read"):
        load_checkpoint(bad)
    wrong = tmp_path / "wrong.pt"
    torch.save({"model": {"feature.conv0.0.conv.weight": torch.zeros(1)}}, wrong)
    with pytest.raises(InputError, match="does not match"):
        load_checkpoint(wrong)


class _OffNetwork(torch.nn.Module):
    """Stands in for MVSTER: the true depth of view 0, off by 1.2-2.5 % in 32x32-pixel blocks (as a
    coarse stage's bins), zero-padded like the network's output."""

    def __init__(self, depth: torch.Tensor):
        super().__init__()
        rng = np.random.default_rng(3)
        h, w = depth.shape
        field = rng.choice([-1.0, 1.0], (h // 32, w // 32)) * rng.uniform(0.012, 0.025, (h // 32, w // 32))
        self.depth = depth * (1 + torch.from_numpy(np.kron(field, np.ones((32, 32))))).float()

    def forward(self, images, K, cam_from_world, depth_min, depth_max):
        out = torch.zeros(1, *images.shape[-2:])
        out[0, :self.depth.shape[0], :self.depth.shape[1]] = self.depth
        return {"depth": out, "confidence": torch.full_like(out, 0.99)}


def test_refine_pulls_the_network_depth_onto_the_surface_with_an_ncc_confidence():
    imgs, K, T, s = _photos(128, 160, V=4)
    gt = s.depth[0]
    net = _OffNetwork(gt)
    raw = DepthPredictor(net, device="cpu").predict(imgs, K, T, s.depth_min, s.depth_max)
    pred = DepthPredictor(net, device="cpu", refinement=Refinement(0.03, steps=13))
    res = pred.predict(imgs, K, T, s.depth_min, s.depth_max)
    ok = gt.numpy() > 0
    err_raw = np.abs(raw.depth - gt.numpy())[ok] / gt.numpy()[ok]
    err = np.abs(res.depth - gt.numpy())[ok] / gt.numpy()[ok]
    assert np.median(err_raw) > 0.01 and np.median(err) < 0.3 * np.median(err_raw), (np.median(err), np.median(err_raw))
    assert np.allclose(raw.confidence, 0.99)  # refine 0: the network's own maps
    # the confidence is the NCC at (about) the refined depth, clamped to [0, 1]
    x = torch.from_numpy(imgs).permute(0, 3, 1, 2).float() / 255
    ncc = ncc_scores(x, torch.from_numpy(K).float(), torch.from_numpy(T).float(),
                     torch.from_numpy(res.depth)[None], NCCConfig())[0].clamp(0, 1).numpy()
    assert np.median(np.abs(res.confidence - ncc)) < 0.02
    assert res.confidence.min() >= 0 and res.confidence.max() <= 1
    with pytest.raises(ValueError, match="rel_range"):
        DepthPredictor(net, device="cpu", refinement=Refinement(1.5))
