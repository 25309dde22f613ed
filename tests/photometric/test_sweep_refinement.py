import numpy as np
import pytest
import torch

from mvs_pipeline.photometric.ncc import NCCConfig
from mvs_pipeline.photometric.sweep import PlaneSweepConfig, inverse_depth_planes, plane_sweep


def _fronto_parallel_views(depth: float, H: int = 48, W: int = 64):
    """A textured plane at z = depth seen by 3 cameras translated along x: image j is the texture
    shifted by the disparity f * b_j / depth."""
    rng = np.random.default_rng(0)
    f, baselines = 200.0, [0.0, 50.0, -50.0]
    tex = torch.from_numpy(rng.random((1, 1, H, W + 64))).float()
    tex = torch.nn.functional.avg_pool2d(tex, 3, 1, 1)
    images, poses = [], []
    for b in baselines:
        shift = f * b / depth
        xs = torch.arange(W).float() + 32 + shift
        grid = torch.stack(torch.meshgrid(torch.arange(H).float(), xs, indexing="ij")[::-1], -1)
        grid = torch.stack([2 * grid[..., 0] / (W + 63) - 1, 2 * grid[..., 1] / (H - 1) - 1], -1)[None]
        img = torch.nn.functional.grid_sample(tex, grid, align_corners=True)[0].expand(3, -1, -1)
        images.append(img)
        T = torch.eye(4)
        T[0, 3] = -b
        poses.append(T)
    K = torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]]).expand(3, 3, 3).clone()
    return torch.stack(images), K, torch.stack(poses)


@pytest.mark.parametrize("schedule", ["flat", "cascade"])
def test_plane_sweep_recovers_a_fronto_parallel_plane(schedule):
    images, K, poses = _fronto_parallel_views(500.0)
    res = plane_sweep(images, K, poses, 300.0, 900.0, PlaneSweepConfig(schedule=schedule, num_planes=64,
                                                                ncc=NCCConfig(window=5)))
    d = res["depth"][4:-4, 23:-23]  # columns seen by both sources (disparity 20 px)
    assert (torch.abs(d - 500.0) < 0.02 * 500).float().mean() > 0.9
    assert res["confidence"].shape == (48, 64)


def test_inverse_depth_planes_far_to_near():
    p = inverse_depth_planes(100.0, 400.0, 4)
    inv = 1 / 400 + (1 / 100 - 1 / 400) * np.arange(4) / 3
    assert np.allclose(p.numpy(), 1 / inv, rtol=1e-5) and p[0] == 400.0


def test_subplane_refinement_beats_the_plane_spacing():
    # 20 planes over [300, 900] (spacing ~4% of the depth here); the plane lies halfway between two
    inv = 1.0 / inverse_depth_planes(300.0, 900.0, 20).double()
    true = float(2.0 / (inv[8] + inv[9]))
    images, K, poses = _fronto_parallel_views(true)
    errs = {}
    for sub in (False, True):
        res = plane_sweep(images, K, poses, 300.0, 900.0, PlaneSweepConfig(num_planes=20, subplane=sub,
                                                                             ncc=NCCConfig(window=5)))
        d = res["depth"][4:-4, 23:-23]
        errs[sub] = float(torch.median(torch.abs(d - true) / true))
    assert errs[False] > 0.01 and errs[True] < 0.5 * errs[False], errs


def test_subplane_offset_is_zero_at_the_ends_and_without_a_peak():
    from mvs_pipeline.photometric.ncc import subplane_offset

    s = torch.tensor([[1.0, 0.0, 0.2], [0.5, 0.5, 0.5], [0.0, 0.4, 1.0]]).T[:, None, :]  # [D=3,1,3]
    idx = s.argmax(0)
    off = subplane_offset(s, idx)
    assert off.tolist() == [[0.0, 0.0, 0.0]]  # winners at an end, and a flat profile


def test_refine_depth_pulls_a_noisy_depth_onto_the_plane():
    from mvs_pipeline.photometric.ncc import ncc_scores
    from mvs_pipeline.photometric.search import refine_depth

    images, K, poses = _fronto_parallel_views(500.0)
    # errors like a coarse stage's: piecewise constant over 12x16-pixel blocks, 1.2-2.5 % of the depth
    rng = np.random.default_rng(1)
    field = rng.choice([-1.0, 1.0], (4, 4)) * rng.uniform(0.012, 0.025, (4, 4))
    noisy = torch.from_numpy(500.0 * (1 + np.kron(field, np.ones((12, 16))))).float()
    noisy[:2] = 0.0  # invalid pixels stay invalid
    cfg = NCCConfig(window=5)
    depth, score = refine_depth(images, K, poses, noisy, 0.03, 13, cfg)
    inner = (slice(4, -4), slice(23, -23))
    before = torch.abs(noisy[inner] - 500.0) / 500.0
    after = torch.abs(depth[inner] - 500.0) / 500.0
    assert float(before.median()) > 0.01 and float(after.median()) < 0.2 * float(before.median())
    assert (after < 0.005).float().mean() > 0.7  # the block edges (2-5 % jumps) are the rest
    assert (depth[:2] == 0).all() and (score[:2] == -1).all()
    # the score is the NCC at the refined depth: better than at the noisy one
    at_noisy = ncc_scores(images, K, poses, noisy[None], cfg)[0]
    assert float(score[inner].mean()) > float(at_noisy[inner].mean())
    with pytest.raises(ValueError, match="steps >= 3"):
        refine_depth(images, K, poses, noisy, 0.03, 2, cfg)
    with pytest.raises(ValueError, match="odd smooth"):
        refine_depth(images, K, poses, noisy, 0.03, 13, cfg, smooth=4)


def test_propagation_fixes_what_the_local_search_cannot_reach():
    from mvs_pipeline.photometric.refinement import photometric_refine, refine_hypotheses, shifted_depths

    images, K, poses = _fronto_parallel_views(500.0)
    # a 12x16 block 8 % off: outside the +-3 % window of the local search, inside its neighbours' reach
    start = torch.full((48, 64), 500.0)
    start[18:30, 24:40] = 540.0
    start[:2] = 0.0
    cfg = NCCConfig(window=5)
    block = (slice(20, 28), slice(26, 38))
    local, _ = photometric_refine(images, K, poses, start, 0.03, 13, rounds=0, cfg=cfg)
    assert float((torch.abs(local[block] - 500.0) / 500.0).median()) > 0.04
    depth, score = photometric_refine(images, K, poses, start, 0.03, 13, rounds=2, cfg=cfg)
    assert (torch.abs(depth[block] - 500.0) / 500.0 < 0.005).float().mean() > 0.9
    assert (depth[:2] == 0).all() and (score[:2] == -1).all()  # invalid stays invalid
    assert refine_hypotheses(13, 2) == 13 + 2 * (16 + 7)
    d = torch.arange(6.0).reshape(2, 3)
    assert shifted_depths(d, [(1, 0)])[0].tolist() == [[0.0, 1.0, 2.0], [0.0, 1.0, 2.0]]
    with pytest.raises(ValueError, match="rounds must be >= 0"):
        photometric_refine(images, K, poses, start, 0.03, 13, rounds=-1, cfg=cfg)


def test_a_coarse_sweep_start_finds_what_a_wrong_start_everywhere_hides():
    from mvs_pipeline.photometric.refinement import Refinement
    from mvs_pipeline.photometric.sweep import coarse_plane_sweep

    images, K, poses = _fronto_parallel_views(500.0)
    ncc = NCCConfig(window=5)
    start = torch.full((48, 64), 700.0)  # 40 % off everywhere: no neighbour has a better depth to offer
    start[:2] = 0.0
    inner = (slice(8, 40), slice(12, 40))  # seen by all three views
    coarse = coarse_plane_sweep(images, K, poses, 300.0, 900.0, 32, 2, ncc)
    assert coarse.shape == (48, 64)
    assert float((torch.abs(coarse[inner] - 500.0) / 500.0).median()) < 0.03
    plain, _ = Refinement(0.03, ncc=ncc)(images, K, poses, start)
    assert float((torch.abs(plain[inner] - 500.0) / 500.0).median()) > 0.2
    depth, score = Refinement(0.03, sweep=32, ncc=ncc)(images, K, poses, start, depth_range=(300.0, 900.0))
    assert (torch.abs(depth[inner] - 500.0) / 500.0 < 0.005).float().mean() > 0.9
    assert (depth[:2] == 0).all() and (score[:2] == -1).all()  # invalid stays invalid
    with pytest.raises(ValueError, match="needs the depth range"):
        Refinement(0.03, sweep=32, ncc=ncc)(images, K, poses, start)
    with pytest.raises(ValueError, match=r"sweep must be in \[0, 1024\]"):
        Refinement(0.03, sweep=-1)
    with pytest.raises(ValueError, match=r"rel_range must be in \[0, 0.5\]"):  # the config's range, the only one
        Refinement(0.6)


def test_doctests_of_the_plane_sweep_and_the_refinement():
    import doctest

    from mvs_pipeline.photometric import refinement
    from mvs_pipeline.photometric import sweep as ps_module

    for module in (ps_module, refinement):
        result = doctest.testmod(module)
        assert result.attempted > 0 and result.failed == 0, module.__name__


def test_plane_sweep_predictor_refines_its_depth_when_asked():
    from mvs_pipeline.photometric.refinement import Refinement
    from mvs_pipeline.stages.depth.planesweep import PlaneSweepPredictor

    images, K, poses = _fronto_parallel_views(500.0)
    photos = images.permute(0, 2, 3, 1).numpy()  # [V,H,W,3] in [0,1]
    errs, infos = {}, {}
    for refine in (0.0, 0.03):
        pred = PlaneSweepPredictor(PlaneSweepConfig(num_planes=12, ncc=NCCConfig(window=5)), device="cpu",
                                   max_image_size=64, refinement=Refinement(refine))
        r = pred.predict(photos, K.numpy(), poses.numpy(), 300.0, 900.0)
        errs[refine] = float(np.median(np.abs(r.depth[4:-4, 23:-23] - 500.0) / 500.0))
        infos[refine] = pred.info
        assert r.confidence.min() >= 0 and r.confidence.max() <= 1
    assert errs[0.03] < 0.5 * errs[0.0], errs
    assert infos[0.0]["refine"] == 0.0 and "refine_rounds" not in infos[0.0]
    assert infos[0.03]["refine_rounds"] == 2
    assert pred.refinement.ncc == NCCConfig(window=5)  # the refinement scores as the sweep does
    with pytest.raises(ValueError, match="rounds must be"):
        PlaneSweepPredictor(refinement=Refinement(0.03, rounds=-1))
