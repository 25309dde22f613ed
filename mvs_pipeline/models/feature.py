"""FPN feature extractor of MVSTER (paper Table: 4 scales, 64/32/16/8 channels).

Shape key: N images, C channels, H, W input size. Outputs, coarse to fine:
[N,64,H/8,W/8], [N,32,H/4,W/4], [N,16,H/2,W/2], [N,8,H,W].
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .layers import ConvBnReLU, conv1x1


def _up2(x: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=True)


def _shift_sum(x: torch.Tensor, dim: int, tap_dim: int) -> torch.Tensor:
    """Sum over a tap axis of size 3 (``tap_dim`` > ``dim``) with the tap's offset applied along
    ``dim`` and zero fill: out[i] = x[i-1, tap 0] + x[i, tap 1] + x[i+1, tap 2]."""
    n = x.shape[dim]
    out = x.select(tap_dim, 1).clone(memory_format=torch.contiguous_format)
    out.narrow(dim, 1, n - 1).add_(x.select(tap_dim, 0).narrow(dim, 0, n - 1))
    out.narrow(dim, 0, n - 1).add_(x.select(tap_dim, 2).narrow(dim, 1, n - 1))
    return out


def up2_conv3x3(x: torch.Tensor, taps_weight: torch.Tensor, out_channels: int) -> torch.Tensor:
    """conv3x3(upsample2x(x)) (bilinear, align_corners=True; zero padding) without forming the
    upsampled input: channel mixing commutes with resampling and shifts, and the bilinear upsample
    is separable, so mix to 9*Co tap channels at low resolution, upsample along x, sum the x taps,
    upsample along y, sum the y taps. Exact up to float rounding.

    x [N,C,h,w]; taps_weight [9*Co,C,1,1] (channel (ky*3+kx)*Co + o); returns [N,Co,2h,2w] channels-last.
    """
    N, _, h, w = x.shape
    Co = out_channels
    zp = conv1x1(x, taps_weight).permute(0, 2, 3, 1)  # [N,h,w,9Co]: one GEMM for all taps
    rows = []
    for ky in range(3):  # one kernel row at a time keeps the upsampled tap tensors small
        zk = zp[..., ky * 3 * Co:(ky + 1) * 3 * Co].contiguous().permute(0, 3, 1, 2)  # [N,3Co,h,w], taps kx
        zx = F.interpolate(zk, size=(h, 2 * w), mode="bilinear", align_corners=True)  # along x only
        zx = zx.permute(0, 2, 3, 1).reshape(N, h, 2 * w, 3, Co)
        rows.append(_shift_sum(zx, 2, 3))  # [N,h,2w,Co]
    ry = torch.stack(rows, dim=3).view(N, h, 2 * w, 3 * Co).permute(0, 3, 1, 2)
    ry = F.interpolate(ry, size=(2 * h, 2 * w), mode="bilinear", align_corners=True)  # along y
    ry = ry.permute(0, 2, 3, 1).reshape(N, 2 * h, 2 * w, 3, Co)
    out = _shift_sum(ry, 1, 3)  # [N,2h,2w,Co]
    return out.permute(0, 3, 1, 2)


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

    def forward_cl(self, x: torch.Tensor) -> list[torch.Tensor]:
        """:meth:`forward` for channels-last input with the 1x1 convolutions as GEMMs (trains too)."""
        c0 = self.conv0(x)
        c1 = self.conv1(c0)
        c2 = self.conv2(c1)
        c3 = self.conv3(c2)
        out1 = conv1x1(c3, self.out1.weight)
        intra = _up2(c3) + conv1x1(c2, self.inner1.weight, self.inner1.bias)
        out2 = self.out2(intra)
        intra = _up2(intra) + conv1x1(c1, self.inner2.weight, self.inner2.bias)
        out3 = self.out3(intra)
        intra = _up2(intra) + conv1x1(c0, self.inner3.weight, self.inner3.bias)
        out4 = self.out4(intra)
        return [out1, out2, out3, out4]

    def fuse(self) -> dict[str, tuple[torch.Tensor, torch.Tensor | None]]:
        """BN-folded (weight, bias) of every convolution, for :meth:`forward_fused`."""
        fz: dict[str, tuple[torch.Tensor, torch.Tensor | None]] = {}
        for name in ("conv0", "conv1", "conv2", "conv3"):
            for i, block in enumerate(getattr(self, name)):
                fz[f"{name}.{i}"] = block.fused_params()
        for name in ("out1", "inner1", "inner2", "out2", "out3"):
            conv = getattr(self, name)
            fz[name] = (conv.weight, conv.bias)
        # finest level: out4(up(intra) + inner3(c0)) = out4(up(intra)) + out4(inner3(c0)) by linearity
        # (zero padding included); the second term is one small 3x3 conv on c0 plus a bias field.
        w4, w3, b3 = self.out4.weight, self.inner3.weight[:, :, 0, 0], self.inner3.bias
        Co = w4.shape[0]
        fz["out4_taps"] = (w4.permute(2, 3, 0, 1).reshape(9 * Co, -1, 1, 1), None)
        fz["out4_inner3"] = (torch.einsum("ocyx,ci->oiyx", w4, w3), None)
        fz["out4_bias"] = (torch.einsum("ocyx,c->oyx", w4, b3)[:, None], None)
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
        out1 = conv1x1(c3, *fz["out1"])
        intra = conv1x1(c2, *fz["inner1"]).add_(_up2(c3))
        del c3, c2
        out2 = F.conv2d(intra, *fz["out2"], padding=1)
        intra = conv1x1(c1, *fz["inner2"]).add_(_up2(intra))
        del c1
        out3 = F.conv2d(intra, *fz["out3"], padding=1)
        out4 = up2_conv3x3(intra, fz["out4_taps"][0], self.out4.out_channels)
        del intra
        out4.add_(F.conv2d(c0, fz["out4_inner3"][0], padding=1))
        ones = c0.new_ones(1, 1, *c0.shape[-2:])
        out4.add_(F.conv2d(ones, fz["out4_bias"][0], padding=1))
        return [out1, out2, out3, out4]
