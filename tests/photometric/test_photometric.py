"""The windowed NCC (fused CPU kernel against the tensor version), the local search's median filter,
and the doctests of the photometric modules."""

import doctest
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mvs_pipeline.geometry.plane_scene import render_plane_scene
from mvs_pipeline.photometric import ncc, refinement, search
from mvs_pipeline.photometric.ncc import NCCConfig, box_mean, gray, ncc_scores, ncc_scores_torch


def _scene(H=60, W=80, V=4):
    s = render_plane_scene(H, W, V, seed=4)
    return s.images.float(), s.K.float(), s.cam_from_world.float(), s.depth[0].float()


def _hypotheses(depth, n=5, rel=0.04):
    return (depth[None] * torch.linspace(1 - rel, 1 + rel, n)[:, None, None]).contiguous()


@pytest.mark.parametrize("window,top_k", [(7, 2), (5, 1), (3, 3)])
def test_cpu_kernel_matches_the_tensor_version(window, top_k):
    images, K, T, depth = _scene()
    hyp = _hypotheses(depth)
    cfg = NCCConfig(window=window, top_k=top_k, chunk=2)  # chunks of the tensor version must not matter
    fast = ncc_scores(images, K, T, hyp, cfg)
    ref = ncc_scores_torch(images, K, T, hyp, cfg)
    assert fast.shape == ref.shape == hyp.shape and fast.dtype == torch.float32
    g = gray(images)[:1]
    textured = ((box_mean(g * g, window) - box_mean(g, window) ** 2)[0, 0] > 1e-3).expand_as(hyp)
    seen = (ref > -1) & (fast > -1)
    assert ((fast == -1) != (ref == -1)).float().mean() < 0.002  # a window at the edge of a source
    diff = (fast - ref).abs()[textured & seen]
    assert diff.numel() > 0.3 * hyp.numel() and diff.max() < 5e-3, float(diff.max())
    assert fast.max() <= 1.0 + 1e-4 and fast.min() >= -1.0


def test_ncc_peaks_at_the_true_depth_and_is_minus_one_where_nothing_is_seen():
    images, K, T, depth = _scene()
    hyp = _hypotheses(depth, 9, 0.2)
    scores = ncc_scores(images, K, T, hyp, NCCConfig())
    seen = scores[4] > -1
    assert seen.float().mean() > 0.5
    assert (scores.argmax(0)[seen] == 4).float().mean() > 0.6  # the middle hypothesis is the true depth
    behind = torch.full_like(depth, -1.0)[None]  # every point behind the reference camera: seen by none
    assert (ncc_scores(images, K, T, behind, NCCConfig()) == -1).all()


@pytest.mark.parametrize("impl", ["kernel", "tensor"])
def test_a_source_that_sees_nothing_takes_no_part_in_the_mean(impl):
    images, K, T, depth = _scene(V=3)
    turned = T.clone()
    turned[2, :3] = torch.diag(torch.tensor([-1.0, 1.0, -1.0])) @ T[2, :3]  # the scene behind source 2
    hyp = _hypotheses(depth, 3)
    score = ncc_scores if impl == "kernel" else ncc_scores_torch
    both = score(images, K, turned, hyp, NCCConfig(top_k=2))
    alone = score(images[:2], K[:2], turned[:2], hyp, NCCConfig(top_k=2))  # source 1 alone
    assert (score(images[[0, 2]], K[[0, 2]], turned[[0, 2]], hyp, NCCConfig()) == -1).all()
    seen = alone > -1
    assert seen.float().mean() > 0.5 and (alone[1][seen[1]] > 0.5).float().mean() > 0.5
    assert torch.equal(both, alone)  # not (score + -1) / 2


def test_ncc_does_not_depend_on_the_thread_count():
    images, K, T, depth = _scene(240, 160)  # tall enough for several bands of rows per hypothesis
    hyp = _hypotheses(depth, 3)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = ncc_scores(images, K, T, hyp, NCCConfig())
        torch.set_num_threads(2)
        two = ncc_scores(images, K, T, hyp, NCCConfig())
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(one, two)


_SCORES_IN_A_NEW_PROCESS = """
import hashlib, sys, torch
sys.path.insert(0, {tests!r})
from test_photometric import _hypotheses, _scene
from mvs_pipeline.photometric.ncc import NCCConfig, ncc_scores
torch.set_num_threads(1)
images, K, T, depth = _scene(240, 160)
print(hashlib.sha256(ncc_scores(images, K, T, _hypotheses(depth, 3), NCCConfig()).numpy().tobytes()).hexdigest())
"""


def test_ncc_is_the_same_freshly_compiled_and_from_the_cache(tmp_path):
    """numba compiles the kernels on first use and caches them; both must give the same bits (a Ray
    worker loading the cache must match the run that compiled it: no fastmath)."""
    code = _SCORES_IN_A_NEW_PROCESS.format(tests=str(Path(__file__).parent))
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    runs = [subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
            for _ in range(2)]  # the first compiles into the empty cache, the second loads it
    assert all(r.returncode == 0 for r in runs), runs[0].stderr[-2000:] + runs[1].stderr[-2000:]
    assert any((tmp_path / "numba").rglob("*.nbc"))
    assert runs[0].stdout == runs[1].stdout


def test_ncc_refuses_mismatched_inputs():
    images, K, T, depth = _scene()
    with pytest.raises(ValueError, match="hypotheses of the image size"):
        ncc_scores(images, K, T, depth[None, :10], NCCConfig())
    with pytest.raises(ValueError, match="a reference and >= 1 source"):
        ncc_scores(images[:1], K[:1], T[:1], depth[None], NCCConfig())


def test_median_filter_removes_an_outlier_and_keeps_a_step():
    d = torch.ones(7, 8)
    d[:, 4:] = 2.0
    d[2, 1] = 50.0
    out = search.median_filter(d, 3)
    assert out[2, 1] == 1.0 and torch.equal(out[:, 5:], d[:, 5:]) and out.shape == d.shape


def test_doctests_of_the_photometric_modules():
    for module in (ncc, search, refinement):
        result = doctest.testmod(module)
        assert result.attempted > 0 and result.failed == 0, module.__name__


def test_two_views_work():  # a stereo pair: one source, top_k capped at 1
    images, K, T, depth = _scene(V=2)
    scores = ncc_scores(images, K, T, _hypotheses(depth, 3), NCCConfig(top_k=2))
    assert np.isfinite(scores.numpy()).all() and (scores[1] > 0.5).float().mean() > 0.4


@pytest.mark.parametrize("size", [3, 5])
def test_median_filter_opencv_path_equals_the_unfold_median(size):
    rng = np.random.default_rng(1)
    d = torch.from_numpy(rng.random((23, 31)).astype(np.float32))
    d[rng.random((23, 31)) < 0.2] = 0.0  # invalid pixels take part as zeros, as before
    padded = torch.nn.functional.pad(d[None, None], [size // 2] * 4, mode="replicate")
    patches = torch.nn.functional.unfold(padded, size)
    ref = patches[0].median(dim=0).values.reshape(23, 31)
    assert torch.equal(search.median_filter(d, size), ref)
