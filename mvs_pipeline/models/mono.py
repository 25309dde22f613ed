"""Detachable monocular depth decoder (training only; not run at inference).

Shape key: B batch, C channels, H, W. Inputs are the reference view's four FPN maps (64, 32, 16, 8
channels, coarse to fine); outputs depth maps for stages 2-4 ([B,H/4,W/4], [B,H/2,W/2], [B,H,W]).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .layers import ConvBnReLU


class MonoDepthDecoder(nn.Module):
    """Conv-BN-ReLU on stage i, nearest x2, concat with stage i+1, 3x3 conv + sigmoid -> disparity."""

    def __init__(self, channels: tuple[int, ...] = (64, 32, 16, 8)):
        super().__init__()
        self.convblocks = nn.ModuleList(ConvBnReLU(channels[i], channels[i + 1], 3, 1, 1)
                                        for i in range(len(channels) - 1))
        self.conv3x3 = nn.ModuleList(nn.Conv2d(2 * channels[i + 1], 1, 3, padding=1, bias=True)
                                     for i in range(len(channels) - 1))

    def forward(self, features: list[torch.Tensor], depth_min: torch.Tensor, depth_max: torch.Tensor
                ) -> list[torch.Tensor]:
        """features: four [B,C,h,w] maps; depth_min, depth_max [B] -> three depth maps (stages 2-4)."""
        inv_far = (1.0 / depth_max).reshape(-1, 1, 1)
        inv_near = (1.0 / depth_min).reshape(-1, 1, 1)
        depths = []
        for i, (block, head) in enumerate(zip(self.convblocks, self.conv3x3, strict=True)):
            y = F.interpolate(block(features[i]), scale_factor=2.0, mode="nearest")
            disp = torch.sigmoid(head(torch.cat([y, features[i + 1]], dim=1))).squeeze(1)
            depths.append(1.0 / (inv_far + (inv_near - inv_far) * disp))
        return depths
