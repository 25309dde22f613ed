"""Building blocks of MVSTER with the official parameter names (``conv``/``bn`` submodules).

Shape key: B batch, C channels, D depth hypotheses, H, W.

Each block can run two ways with the same parameters:
* ``forward`` on the official tensor layout (2D: [B,C,H,W]; 3D: [B,C,D,H,W]) with nn.Conv3d: the
  straight port, used as the reference and the benchmark baseline;
* ``forward_folded`` on depth folded into the batch ([B*D,C,H,W], channels-last memory, which
  oneDNN runs 2-3x faster for these few-channel convolutions): (1,3,3) kernels become 2D
  convolutions and 3x3x3 kernels one 2D convolution over the three neighbouring depth slices
  stacked on channels (10x faster than CPU conv3d). Autograd works; BN uses the module's statistics.
``fused_params`` gives the BN-folded (weight, bias) for inference.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


def batch_norm(bn: nn.modules.batchnorm._BatchNorm, x: torch.Tensor) -> torch.Tensor:
    """Apply ``bn`` to x [N,C,...] of any rank (nn.BatchNorm3d insists on 5D input)."""
    if bn.training and bn.track_running_stats:
        bn.num_batches_tracked.add_(1)
    use_batch_stats = bn.training or not bn.track_running_stats
    return F.batch_norm(x, bn.running_mean, bn.running_var, bn.weight, bn.bias, use_batch_stats,
                        bn.momentum if bn.momentum is not None else 0.0, bn.eps)


def fold_bn(weight: torch.Tensor, bn: nn.modules.batchnorm._BatchNorm, out_dim: int = 0
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """Conv weight (no bias) followed by eval-mode BN -> equivalent (weight, bias).

    ``out_dim`` is the weight's output-channel axis (1 for transposed convolutions).
    """
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    shape = [1] * weight.dim()
    shape[out_dim] = -1
    return weight * scale.reshape(shape), bn.bias - bn.running_mean * scale


def conv333_taps_weight(weight: torch.Tensor) -> torch.Tensor:
    """Conv3d weight [Co,Ci,3,3,3] -> conv2d weight [3*Co,Ci,3,3], output channel kd*Co + o."""
    Co, Ci = weight.shape[:2]
    return weight.permute(2, 0, 1, 3, 4).reshape(3 * Co, Ci, 3, 3)


def combine_depth_taps(y: torch.Tensor, depth: int) -> torch.Tensor:
    """Finish a 3x3x3 convolution from per-slice 2D results y [B*D,3*Co,H,W] (taps kd = 0, 1, 2):
    out[d] = y_0[d-1] + y_1[d] + y_2[d+1] (zero depth padding) -> [B*D,Co,H,W], channels-last memory.

    Works under autograd; cheaper than stacking neighbouring slices on the input side.
    """
    BD, C3, H, W = y.shape
    Co = C3 // 3
    y6 = y.permute(0, 2, 3, 1).reshape(BD // depth, depth, H, W, 3, Co)
    out = y6[:, :, :, :, 1].clone(memory_format=torch.contiguous_format)
    out[:, 1:] += y6[:, :-1, :, :, 0]
    out[:, :-1] += y6[:, 1:, :, :, 2]
    return out.view(BD, H, W, Co).permute(0, 3, 1, 2)


def conv1x1(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
    """1x1 convolution as one GEMM on channels-last memory: [N,C,H,W] -> [N,Co,H,W] channels-last.

    (CPU conv2d drops to a slow non-oneDNN kernel for some of these 1x1 shapes.)"""
    N, C, H, W = x.shape
    xm = x.permute(0, 2, 3, 1).reshape(-1, C)
    wm = weight.reshape(weight.shape[0], C).t()
    y = xm @ wm if bias is None else torch.addmm(bias, xm, wm)
    return y.view(N, H, W, -1).permute(0, 3, 1, 2)


def to_channels_last(x: torch.Tensor) -> torch.Tensor:
    return x.contiguous(memory_format=torch.channels_last)


def conv3d_folded(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, depth: int,
                  stride: tuple[int, int, int], padding: tuple[int, int, int]) -> torch.Tensor:
    """A Conv3d with kernel (1,k,k) or (3,3,3) (depth stride 1) on folded input [B*D,C,H,W]."""
    kd = weight.shape[2]
    if stride[0] != 1 or padding[0] != (kd - 1) // 2:
        raise ValueError("folded conv3d supports depth stride 1 and 'same' depth padding only")
    if kd == 1:
        return F.conv2d(x, weight[:, :, 0], bias, stride[1:], padding[1:])
    if kd == 3:
        y = combine_depth_taps(F.conv2d(x, conv333_taps_weight(weight), None, stride[1:], padding[1:]), depth)
        return y if bias is None else y + bias.reshape(1, -1, 1, 1)
    raise ValueError(f"folded conv3d supports depth kernels 1 and 3, got {kd}")


class ConvBnReLU(nn.Module):
    """Conv2d (no bias) + BatchNorm2d + ReLU on [B,C,H,W]."""

    def __init__(self, cin: int, cout: int, kernel: int = 3, stride: int = 1, pad: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, kernel, stride=stride, padding=pad, bias=False)
        self.bn = nn.BatchNorm2d(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.bn(self.conv(x)), inplace=True)

    def fused_params(self) -> tuple[torch.Tensor, torch.Tensor]:
        return fold_bn(self.conv.weight, self.bn)


class ConvBnReLU3D(nn.Module):
    """Conv3d (no bias) + BatchNorm3d + ReLU on [B,C,D,H,W]."""

    def __init__(self, cin: int, cout: int, kernel=(3, 3, 3), stride=(1, 1, 1), pad=(1, 1, 1)):
        super().__init__()
        self.conv = nn.Conv3d(cin, cout, kernel, stride=stride, padding=pad, bias=False)
        self.bn = nn.BatchNorm3d(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.bn(self.conv(x)), inplace=True)

    def forward_folded(self, x: torch.Tensor, depth: int) -> torch.Tensor:
        y = conv3d_folded(x, self.conv.weight, None, depth, self.conv.stride, self.conv.padding)
        return F.relu(batch_norm(self.bn, y), inplace=True)

    def fused_params(self) -> tuple[torch.Tensor, torch.Tensor]:
        return fold_bn(self.conv.weight, self.bn)


class DeconvBnReLU3D(nn.Sequential):
    """ConvTranspose3d (1,3,3), stride (1,2,2) + BatchNorm3d + ReLU: keys ``0.weight``, ``1.*``."""

    def __init__(self, cin: int, cout: int):
        super().__init__(
            nn.ConvTranspose3d(cin, cout, (1, 3, 3), stride=(1, 2, 2), padding=(0, 1, 1),
                               output_padding=(0, 1, 1), bias=False),
            nn.BatchNorm3d(cout),
            nn.ReLU(inplace=True),
        )

    def forward_folded(self, x: torch.Tensor, depth: int) -> torch.Tensor:
        y = F.conv_transpose2d(x, self[0].weight[:, :, 0], None, stride=2, padding=1, output_padding=1)
        return F.relu(batch_norm(self[1], y), inplace=True)

    def fused_params(self) -> tuple[torch.Tensor, torch.Tensor]:
        return fold_bn(self[0].weight, self[1], out_dim=1)
