"""Depth only where a region (a dilated object mask) says: the NCC kernel skips the pixels outside it
and gives the same scores inside, the refinement and the methods leave 0 outside."""

from __future__ import annotations

import torch

from mvs_pipeline.photometric.ncc import NCCConfig, ncc_scores, ncc_scores_torch
from mvs_pipeline.photometric.refinement import Refinement, grow_region


def _views(H=48, W=64, V=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(V, 3, H, W, generator=g)
    K = torch.tensor([[60.0, 0, W / 2], [0, 60.0, H / 2], [0, 0, 1]]).repeat(V, 1, 1)
    T = torch.eye(4).repeat(V, 1, 1)
    for v in range(1, V):
        T[v, 0, 3] = 0.05 * v
    return images, K, T


def test_scores_inside_the_region_are_unchanged_and_outside_skipped():
    images, K, T = _views()
    cfg = NCCConfig(window=5)
    hyp = torch.full((4, 48, 64), 2.0) + torch.arange(4.0)[:, None, None] * 0.1
    region = torch.zeros(48, 64, dtype=torch.bool)
    region[10:30, 20:44] = True
    worked = grow_region(region, cfg.window // 2)
    masked = torch.where(worked[None], hyp, torch.zeros(()))
    full = ncc_scores(images, K, T, hyp, cfg)
    part = ncc_scores(images, K, T, masked, cfg)
    assert torch.allclose(part[:, region], full[:, region], atol=1e-5)
    assert (part[:, ~worked] == -1).all()
    # the tensor version (CUDA's) agrees: same scores inside, nothing seen outside
    ref = ncc_scores_torch(images, K, T, masked, cfg)
    assert torch.allclose(ref[:, region], full[:, region], atol=2e-3)
    assert (ref[:, ~worked] == -1).all()


def test_refinement_leaves_depth_only_inside_the_region():
    images, K, T = _views()
    depth = torch.full((48, 64), 2.0)
    region = torch.zeros(48, 64, dtype=torch.bool)
    region[8:40, 16:48] = True
    d, s = Refinement(0.05, steps=5, rounds=1, sweep=8)(images, K, T, depth, depth_range=(1.0, 4.0), region=region)
    assert (d[~region] == 0).all() and (s[~region] == -1).all() and (d[region] > 0).all()
