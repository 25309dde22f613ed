"""FPN feature extractor of MVSTER (paper Table: 4 scales, 64/32/16/8 channels).

Shape key: N images, C channels, H, W input size. Outputs, coarse to fine:
[N,64,H/8,W/8], [N,32,H/4,W/4], [N,16,H/2,W/2], [N,8,H,W].
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .layers import ConvBnReLU


def _up2(x: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=True)


class FPN4(nn.Module):
    """Four-scale FPN: 3x3 / 5x5-stride-2 Conv-BN-ReLU encoder, bilinear top-down path with 1x1 laterals."""

    def __init__(self, base: int = 8):
        super().__init__()
        b = base
        self.conv0 = nn.Sequential(ConvBnReLU(3, b, 3, 1, 1), ConvBnReLU(b, b, 3, 1, 1))
        self.conv1 = nn.Sequential(ConvBnReLU(b, 2 * b, 5, 2, 2), ConvBnReLU(2 * b, 2 * b, 3, 1, 1),
                                   ConvBnReLU(2 * b, 2 * b, 3, 1, 1))
        self.conv2 = nn.Sequential(ConvBnReLU(2 * b, 4 * b, 5, 2, 2), ConvBnReLU(4 * b, 4 * b, 3, 1, 1),
                                   ConvBnReLU(4 * b, 4 * b, 3, 1, 1))
        self.conv3 = nn.Sequential(ConvBnReLU(4 * b, 8 * b, 5, 2, 2), ConvBnReLU(8 * b, 8 * b, 3, 1, 1),
                                   ConvBnReLU(8 * b, 8 * b, 3, 1, 1))
        self.out1 = nn.Conv2d(8 * b, 8 * b, 1, bias=False)
        self.inner1 = nn.Conv2d(4 * b, 8 * b, 1, bias=True)
        self.inner2 = nn.Conv2d(2 * b, 8 * b, 1, bias=True)
        self.inner3 = nn.Conv2d(b, 8 * b, 1, bias=True)
        self.out2 = nn.Conv2d(8 * b, 4 * b, 3, padding=1, bias=False)
        self.out3 = nn.Conv2d(8 * b, 2 * b, 3, padding=1, bias=False)
        self.out4 = nn.Conv2d(8 * b, b, 3, padding=1, bias=False)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Images [N,3,H,W] -> four feature maps, coarse to fine (see module docstring)."""
        c0 = self.conv0(x)
        c1 = self.conv1(c0)
        c2 = self.conv2(c1)
        c3 = self.conv3(c2)
        out1 = self.out1(c3)
        intra = _up2(c3) + self.inner1(c2)
        out2 = self.out2(intra)
        intra = _up2(intra) + self.inner2(c1)
        out3 = self.out3(intra)
        intra = _up2(intra) + self.inner3(c0)
        out4 = self.out4(intra)
        return [out1, out2, out3, out4]

    def fuse(self) -> dict[str, tuple[torch.Tensor, torch.Tensor | None]]:
        """BN-folded (weight, bias) of every convolution, for :meth:`forward_fused`."""
        fz: dict[str, tuple[torch.Tensor, torch.Tensor | None]] = {}
        for name in ("conv0", "conv1", "conv2", "conv3"):
            for i, block in enumerate(getattr(self, name)):
                fz[f"{name}.{i}"] = block.fused_params()
        for name in ("out1", "inner1", "inner2", "inner3", "out2", "out3", "out4"):
            conv = getattr(self, name)
            fz[name] = (conv.weight, conv.bias)
        return {k: (w.detach().contiguous(), None if b is None else b.detach().contiguous())
                for k, (w, b) in fz.items()}

    def forward_fused(self, x: torch.Tensor, fz: dict) -> list[torch.Tensor]:
        """Same result as :meth:`forward` in eval mode, with BN folded and in-place activations."""

        def block(name: str, n: int, y: torch.Tensor) -> torch.Tensor:
            seq = getattr(self, name)
            for i in range(n):
                w, b = fz[f"{name}.{i}"]
                conv = seq[i].conv
                y = F.conv2d(y, w, b, conv.stride, conv.padding).relu_()
            return y

        c0 = block("conv0", 2, x)
        c1 = block("conv1", 3, c0)
        c2 = block("conv2", 3, c1)
        c3 = block("conv3", 3, c2)
        out1 = F.conv2d(c3, *fz["out1"])
        intra = F.conv2d(c2, *fz["inner1"]).add_(_up2(c3))
        del c3, c2
        out2 = F.conv2d(intra, *fz["out2"], padding=1)
        intra = F.conv2d(c1, *fz["inner2"]).add_(_up2(intra))
        del c1
        out3 = F.conv2d(intra, *fz["out3"], padding=1)
        intra = F.conv2d(c0, *fz["inner3"]).add_(_up2(intra))
        del c0
        out4 = F.conv2d(intra, *fz["out4"], padding=1)
        return [out1, out2, out3, out4]
