"""Lightweight 3D U-Net cost regulariser of MVSTER ("reg2d" in the official code).

Shape key: B batch, G input channels (correlation groups), D hypotheses, H, W.
Down/up convolutions use (1,3,3) kernels with stride (1,2,2) (depth is never downsampled), the
middle convolutions are full 3x3x3, channels G -> 8 -> 16 -> 32 -> 64 and back with additive skips,
then a 1x1x1 convolution to one logit per hypothesis. H and W must be divisible by 8.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .layers import ConvBnReLU3D, DeconvBnReLU3D, combine_depth_taps, conv1x1, conv333_taps_weight

_DOWN = dict(kernel=(1, 3, 3), stride=(1, 2, 2), pad=(0, 1, 1))
_FLAT = dict(kernel=(1, 3, 3), stride=(1, 1, 1), pad=(0, 1, 1))


class Reg2D(nn.Module):
    """Cost volume [B,G,D,H,W] -> logits [B,D,H,W] (names conv0..conv11, prob as in the official code)."""

    def __init__(self, in_channels: int, base: int = 8):
        super().__init__()
        b = base
        self.conv0 = ConvBnReLU3D(in_channels, b, **_FLAT)
        self.conv1 = ConvBnReLU3D(b, 2 * b, **_DOWN)
        self.conv2 = ConvBnReLU3D(2 * b, 2 * b)
        self.conv3 = ConvBnReLU3D(2 * b, 4 * b, **_DOWN)
        self.conv4 = ConvBnReLU3D(4 * b, 4 * b)
        self.conv5 = ConvBnReLU3D(4 * b, 8 * b, **_DOWN)
        self.conv6 = ConvBnReLU3D(8 * b, 8 * b)
        self.conv7 = DeconvBnReLU3D(8 * b, 4 * b)
        self.conv9 = DeconvBnReLU3D(4 * b, 2 * b)
        self.conv11 = DeconvBnReLU3D(2 * b, b)
        self.prob = nn.Conv3d(b, 1, 1, stride=1, padding=0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Straight port on [B,G,D,H,W] -> logits [B,D,H,W]."""
        c0 = self.conv0(x)
        c2 = self.conv2(self.conv1(c0))
        c4 = self.conv4(self.conv3(c2))
        y = self.conv6(self.conv5(c4))
        y = c4 + self.conv7(y)
        y = c2 + self.conv9(y)
        y = c0 + self.conv11(y)
        return self.prob(y).squeeze(1)

    def forward_folded(self, x: torch.Tensor, depth: int) -> torch.Tensor:
        """Same function on depth folded into the batch: [B*D,G,H,W] -> logits [B,D,H,W] (trains too)."""
        c0 = self.conv0.forward_folded(x, depth)
        c2 = self.conv2.forward_folded(self.conv1.forward_folded(c0, depth), depth)
        c4 = self.conv4.forward_folded(self.conv3.forward_folded(c2, depth), depth)
        y = self.conv6.forward_folded(self.conv5.forward_folded(c4, depth), depth)
        y = c4 + self.conv7.forward_folded(y, depth)
        y = c2 + self.conv9.forward_folded(y, depth)
        y = c0 + self.conv11.forward_folded(y, depth)
        y = conv1x1(y, self.prob.weight[:, :, 0], self.prob.bias)
        return y.reshape(-1, depth, *y.shape[-2:])

    def fuse(self) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        """BN-folded 2D weights for :meth:`forward_fused` (3x3x3 kernels reshaped for stacked slices)."""
        fz = {}
        for name in ("conv0", "conv1", "conv2", "conv3", "conv4", "conv5", "conv6"):
            w, b = getattr(self, name).fused_params()
            if w.shape[2] == 3:  # bias only on the middle tap's outputs
                w, b = conv333_taps_weight(w), torch.cat([torch.zeros_like(b), b, torch.zeros_like(b)])
            else:
                w = w[:, :, 0]
            fz[name] = (w, b)
        for name in ("conv7", "conv9", "conv11"):
            w, b = getattr(self, name).fused_params()
            fz[name] = (w[:, :, 0], b)
        fz["prob"] = (self.prob.weight[:, :, 0], self.prob.bias)
        return {k: (w.detach().contiguous(), b.detach().contiguous()) for k, (w, b) in fz.items()}

    def forward_fused(self, x: torch.Tensor, depth: int, fz: dict) -> torch.Tensor:
        """Inference with BN folded: [B*D,G,H,W] -> logits [B,D,H,W]; equal to :meth:`forward` in eval."""

        def flat(name, y, stride=1):
            return F.conv2d(y, *fz[name], stride=stride, padding=1).relu_()

        def cube(name, y):
            return combine_depth_taps(F.conv2d(y, *fz[name], padding=1), depth).relu_()

        def up(name, y, skip):
            return F.conv_transpose2d(y, *fz[name], stride=2, padding=1, output_padding=1).relu_().add_(skip)

        c0 = flat("conv0", x)
        c2 = cube("conv2", flat("conv1", c0, 2))
        c4 = cube("conv4", flat("conv3", c2, 2))
        y = cube("conv6", flat("conv5", c4, 2))
        y = up("conv7", y, c4)
        del c4
        y = up("conv9", y, c2)
        del c2
        y = up("conv11", y, c0)
        del c0
        y = conv1x1(y, *fz["prob"])
        return y.reshape(-1, depth, *y.shape[-2:])
