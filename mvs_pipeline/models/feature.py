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


def up2_conv3x3_weights(weight: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Weights for :func:`up2_conv3x3` from a 3x3 kernel [Co,C,3,3]: the kernel rows as (1,3) kernels
    [3*Co,C,1,3] (channel ky*Co + o) and the fixed 0/1 (3,1) kernel [Co,3*Co,3,1] that sums them."""
    Co = weight.shape[0]
    rows = weight.permute(2, 0, 1, 3).reshape(3 * Co, -1, 1, 3)
    sum_rows = weight.new_zeros(Co, 3 * Co, 3, 1)
    o = torch.arange(Co, device=weight.device)
    for ky in range(3):
        sum_rows[o, ky * Co + o, ky, 0] = 1.0
    return rows.contiguous(), sum_rows


def up2_conv3x3(x: torch.Tensor, rows: torch.Tensor, sum_rows: torch.Tensor) -> torch.Tensor:
    """conv3x3(upsample2x(x)) (bilinear, align_corners=True; zero padding) without forming the 4x larger
    upsampled input. The bilinear upsample is separable and channel mixing commutes with it, so:
    upsample along x only, apply the kernel's three rows as (1,3) convolutions (C -> 3*Co channels),
    upsample those along y, and sum the rows with their vertical offsets (a fixed (3,1) convolution).
    Exact up to float rounding; on a 2-core CPU about 40 % faster than the direct form at 832x1152.

    x [N,C,h,w]; rows, sum_rows from :func:`up2_conv3x3_weights`; returns [N,Co,2h,2w].
    """
    h, w = x.shape[-2:]
    x = F.interpolate(x, size=(h, 2 * w), mode="bilinear", align_corners=True)
    y = F.conv2d(x, rows, padding=(0, 1))
    del x
    y = F.interpolate(y, size=(2 * h, 2 * w), mode="bilinear", align_corners=True)
    return F.conv2d(y, sum_rows, padding=(1, 0))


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

    def forward_cl(self, x: torch.Tensor, levels: int = 4) -> list[torch.Tensor]:
        """:meth:`forward` for channels-last input with the 1x1 convolutions as GEMMs (trains too).
        ``levels`` < 4 returns only the coarsest maps (a truncated training cascade)."""
        c0 = self.conv0(x)
        c1 = self.conv1(c0)
        c2 = self.conv2(c1)
        c3 = self.conv3(c2)
        out1 = conv1x1(c3, self.out1.weight)
        if levels == 1:
            return [out1]
        intra = _up2(c3) + conv1x1(c2, self.inner1.weight, self.inner1.bias)
        out2 = self.out2(intra)
        if levels == 2:
            return [out1, out2]
        intra = _up2(intra) + conv1x1(c1, self.inner2.weight, self.inner2.bias)
        out3 = self.out3(intra)
        if levels == 3:
            return [out1, out2, out3]
        # finest level by linearity (see _finest_level_weights), differentiable: the composed weights
        # are rebuilt every call
        rows, sum_rows, w_c0, w_bias = self._finest_level_weights()
        out4 = up2_conv3x3(intra, rows, sum_rows) + F.conv2d(c0, w_c0, padding=1) + bias_field(w_bias, c0)
        return [out1, out2, out3, out4]

    def _finest_level_weights(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """out4(up(intra) + inner3(c0)) = out4(up(intra)) + out4(inner3(c0)) by linearity (zero padding
        included): the first term is :func:`up2_conv3x3`, the second one small 3x3 convolution on c0
        plus a bias field. Returns (rows, sum_rows, out4*inner3 [Co,C0,3,3], out4*bias [Co,1,3,3])."""
        w4, w3, b3 = self.out4.weight, self.inner3.weight[:, :, 0, 0], self.inner3.bias
        rows, sum_rows = up2_conv3x3_weights(w4)
        return (rows, sum_rows, torch.einsum("ocyx,ci->oiyx", w4, w3),
                torch.einsum("ocyx,c->oyx", w4, b3)[:, None])

    def fuse(self) -> dict[str, tuple[torch.Tensor, torch.Tensor | None]]:
        """BN-folded (weight, bias) of every convolution, for :meth:`forward_fused`."""
        fz: dict[str, tuple[torch.Tensor, torch.Tensor | None]] = {}
        for name in ("conv0", "conv1", "conv2", "conv3"):
            for i, block in enumerate(getattr(self, name)):
                fz[f"{name}.{i}"] = block.fused_params()
        for name in ("out1", "inner1", "inner2", "out2", "out3"):
            conv = getattr(self, name)
            fz[name] = (conv.weight, conv.bias)
        for name, w in zip(("out4_rows", "out4_sum_rows", "out4_inner3", "out4_bias"), self._finest_level_weights(),
                           strict=True):
            fz[name] = (w, None)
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
        out4 = up2_conv3x3(intra, fz["out4_rows"][0], fz["out4_sum_rows"][0])
        del intra
        out4.add_(F.conv2d(c0, fz["out4_inner3"][0], padding=1))
        out4.add_(_bias_field(fz, c0))
        return [out1, out2, out3, out4]


def bias_field(weight: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """A 3x3 convolution ``weight`` [Co,1,3,3] of a constant 1 map the size of ``like``: [1,Co,H,W],
    constant inside, different on the border (zero padding)."""
    ones = like.new_ones(1, 1, *like.shape[-2:])
    return F.conv2d(ones, weight, padding=1)


def _bias_field(fz: dict, like: torch.Tensor) -> torch.Tensor:
    """:func:`bias_field` of out4*bias, the same for every view of a size: kept in ``fz`` for the last size."""
    key = (tuple(like.shape[-2:]), like.dtype, like.device)
    cached = fz.get("_bias_field")
    if cached is None or cached[0] != key:
        field = bias_field(fz["out4_bias"][0], like).contiguous(memory_format=torch.channels_last)
        fz["_bias_field"] = cached = (key, field)
    return cached[1]
