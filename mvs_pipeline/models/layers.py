"""Building blocks of MVSTER with the official parameter names (``conv``/``bn`` submodules).

Shape key: B batch, C channels, D depth hypotheses, H, W.

Each block can run two ways with the same parameters:
* ``forward`` on the official tensor layout (2D: [B,C,H,W]; 3D: [B,C,D,H,W]) with nn.Conv3d: the
  straight port, used as the reference and the benchmark baseline;
* ``forward_folded`` on depth folded into the batch ([B*D,C,H,W]): (1,3,3) kernels become 2D
  convolutions and 3x3x3 kernels become one 2D convolution over the three neighbouring depth
  slices stacked on channels. Autograd works; BatchNorm uses the module's own statistics.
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


def stack_depth_neighbours(x: torch.Tensor, depth: int) -> torch.Tensor:
    """[B*D,C,H,W] -> [B*D,3C,H,W]: slices d-1, d, d+1 (zeros beyond the ends) stacked on channels."""
    BD, C, H, W = x.shape
    x5 = x.view(BD // depth, depth, C, H, W)
    padded = F.pad(x5, (0, 0, 0, 0, 0, 0, 1, 1))
    out = torch.cat([padded[:, 0:depth], padded[:, 1:depth + 1], padded[:, 2:depth + 2]], dim=2)
    return out.view(BD, 3 * C, H, W)


def conv333_as_2d_weight(weight: torch.Tensor) -> torch.Tensor:
    """Conv3d weight [Co,Ci,3,3,3] -> conv2d weight [Co,3*Ci,3,3] matching :func:`stack_depth_neighbours`."""
    Co, Ci = weight.shape[:2]
    return weight.permute(0, 2, 1, 3, 4).reshape(Co, 3 * Ci, 3, 3)


def conv3d_folded(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, depth: int,
                  stride: tuple[int, int, int], padding: tuple[int, int, int]) -> torch.Tensor:
    """A Conv3d with kernel (1,k,k) or (3,3,3) (depth stride 1) on folded input [B*D,C,H,W]."""
    kd = weight.shape[2]
    if stride[0] != 1 or padding[0] != (kd - 1) // 2:
        raise ValueError("folded conv3d supports depth stride 1 and 'same' depth padding only")
    if kd == 1:
        return F.conv2d(x, weight[:, :, 0], bias, stride[1:], padding[1:])
    if kd == 3:
        return F.conv2d(stack_depth_neighbours(x, depth), conv333_as_2d_weight(weight), bias, stride[1:],
                        padding[1:])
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
