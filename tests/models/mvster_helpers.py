"""Shared helpers for the model tests (imported by file name; tests/models is on sys.path)."""

from __future__ import annotations

import torch

from mvs_pipeline.geometry.plane_scene import render_plane_scene
from mvs_pipeline.models.mvster import MVSTER


def randomise_batchnorm(model: torch.nn.Module, seed: int = 0) -> None:
    """Non-trivial BN statistics and affine parameters so BN folding is really exercised."""
    g = torch.Generator().manual_seed(seed)
    for mod in model.modules():
        if isinstance(mod, torch.nn.modules.batchnorm._BatchNorm):
            n = mod.num_features
            mod.running_mean.copy_(torch.rand(n, generator=g) - 0.5)
            mod.running_var.copy_(torch.rand(n, generator=g) * 1.5 + 0.5)
            mod.weight.data.copy_(torch.rand(n, generator=g) + 0.5)
            mod.bias.data.copy_((torch.rand(n, generator=g) - 0.5) * 0.4)


def scene_batch(height: int = 128, width: int = 192, views: int = 3, seed: int = 0):
    """(images [1,V,3,H,W], K, cam_from_world, depth_min [1], depth_max [1], depth_gt [1,H,W])."""
    s = render_plane_scene(height, width, views, seed=seed)
    return (s.images[None], s.K[None], s.cam_from_world[None], torch.tensor([s.depth_min]),
            torch.tensor([s.depth_max]), s.depth[:1])


def model_pair(seed: int = 0, **kwargs) -> tuple[MVSTER, MVSTER]:
    """(fast model, reference model) with identical random weights, both in eval mode."""
    torch.manual_seed(seed)
    fast = MVSTER(**kwargs)
    randomise_batchnorm(fast, seed)
    ref = MVSTER(impl="reference", **kwargs)
    ref.load_state_dict(fast.state_dict())
    return fast.eval(), ref.eval()
