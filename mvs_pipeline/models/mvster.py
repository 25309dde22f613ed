"""MVSTER (ECCV 2022): FPN features, epipolar-transformer aggregation, 4-stage inverse-depth cascade.

Shape key: B batch, V views (reference first), C channels, G groups, D hypotheses, H, W input size,
h, w stage size (H/8, H/4, H/2, H for stages 1-4).

Parameter names and shapes are those of the official implementation (``feature.*``, ``reg.0-3.*``,
``mono_depth_decoder.*``), so its released checkpoint loads with ``strict=True``.

Two execution paths share the parameters (``impl``):
* ``"reference"``: the straight port (nn.Conv3d on [B,C,D,H,W], BN layers, per-view loops);
* ``"fast"`` (default): depth folded into the batch so (1,3,3) convolutions run as 2D convolutions
  and 3x3x3 ones as a 2D convolution over stacked neighbouring depth slices. In training this keeps
  BN and autograd; in eval mode without gradients BN is folded into the convolutions (cached, rebuilt
  when parameters change) and buffers are reused in place. Both give the same function.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..geometry.hypotheses import MIN_INVERSE_DEPTH, inverse_depth_hypotheses, propagate_inverse_range, range_hypotheses
from ..geometry.warping import relative_projection
from .aggregation import aggregate
from .feature import FPN4
from .layers import to_channels_last
from .mono import MonoDepthDecoder
from .regularization import Reg2D

NUM_STAGES = 4
STAGE_SCALES = (0.125, 0.25, 0.5, 1.0)
SIZE_MULTIPLE = 64


class MVSTER(nn.Module):
    """The MVSTER network; ``MVSTER()`` has the paper's defaults (983,804 parameters).

    Args:
        ndepths: hypotheses per stage (paper: 8, 8, 4, 4). Does not change the parameter count.
        depth_interval_ratios: half-width of the next stage's range in units of this stage's
            inverse-depth step (official 0.5, 0.5, 0.5, 1; the last is unused).
        group_channels: correlation groups per stage (paper: 8, 8, 4, 4); sets reg input channels.
        attn_temp: attention temperature t_e (paper: 2).
        mono: build the monocular depth decoder (training only; +25,315 parameters).
        impl: "fast" (default) or "reference" (straight port, for comparisons).
    """

    def __init__(self, ndepths: Sequence[int] = (8, 8, 4, 4),
                 depth_interval_ratios: Sequence[float] = (0.5, 0.5, 0.5, 1.0),
                 group_channels: Sequence[int] = (8, 8, 4, 4), attn_temp: float = 2.0, mono: bool = False,
                 impl: str = "fast"):
        super().__init__()
        if len(ndepths) != NUM_STAGES or len(group_channels) != NUM_STAGES or len(depth_interval_ratios) < 3:
            raise ValueError("ndepths and group_channels need 4 entries, depth_interval_ratios at least 3")
        if min(ndepths) < 2:
            raise ValueError(f"every stage needs at least 2 hypotheses, got {tuple(ndepths)}")
        if impl not in ("fast", "reference"):
            raise ValueError(f"impl must be 'fast' or 'reference', got {impl!r}")
        self.ndepths = tuple(int(d) for d in ndepths)
        self.depth_interval_ratios = tuple(float(r) for r in depth_interval_ratios)
        self.group_channels = tuple(int(g) for g in group_channels)
        self.attn_temp = float(attn_temp)
        self.mono = bool(mono)
        self.impl = impl
        self.feature = FPN4(base=8)
        self.stage_channels = (64, 32, 16, 8)
        for c, g in zip(self.stage_channels, self.group_channels, strict=True):
            if c % g:
                raise ValueError(f"{c} feature channels cannot be split into {g} groups")
        self.reg = nn.ModuleList(Reg2D(g, base=8) for g in self.group_channels)
        if self.mono:
            self.mono_depth_decoder = MonoDepthDecoder(self.stage_channels)
        self._fused: dict | None = None
        self._fused_key: tuple | None = None

    @property
    def config(self) -> dict:
        """Constructor arguments (stored in checkpoints as ``model_config``)."""
        return {"ndepths": list(self.ndepths), "depth_interval_ratios": list(self.depth_interval_ratios),
                "group_channels": list(self.group_channels), "attn_temp": self.attn_temp, "mono": self.mono}

    # ---- inference-time weight folding -------------------------------------------------------
    def _param_key(self) -> tuple:
        return tuple((t.data_ptr(), t._version) for t in (*self.parameters(), *self.buffers()))

    def fuse_for_inference(self) -> dict:
        """Fold BN into convolutions (cached; rebuilt automatically after parameters change)."""
        key = self._param_key()
        if self._fused is None or self._fused_key != key:
            with torch.no_grad():
                self._fused = {"feature": self.feature.fuse(), "reg": [r.fuse() for r in self.reg]}
            self._fused_key = key
        return self._fused

    def train(self, mode: bool = True) -> MVSTER:
        self._fused, self._fused_key = None, None
        return super().train(mode)

    # ---- forward ----------------------------------------------------------------------------------
    @staticmethod
    def check_inputs(images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor,
                     depth_min: torch.Tensor, depth_max: torch.Tensor) -> None:
        """Cheap shape checks; raises ValueError with what is wrong."""
        if images.dim() != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be [B,V,3,H,W], got {tuple(images.shape)}")
        B, V, _, H, W = images.shape
        if V < 2:
            raise ValueError(f"MVSTER needs a reference and at least one source view, got V={V}")
        if H % SIZE_MULTIPLE or W % SIZE_MULTIPLE:
            raise ValueError(f"image height and width must be multiples of {SIZE_MULTIPLE}, got {H}x{W}; "
                             "resize first (DepthPredictor does this and rescales K)")
        if tuple(K.shape) != (B, V, 3, 3):
            raise ValueError(f"K must be [B,V,3,3] = {(B, V, 3, 3)}, got {tuple(K.shape)}")
        if tuple(cam_from_world.shape) != (B, V, 4, 4):
            raise ValueError(f"cam_from_world must be [B,V,4,4] = {(B, V, 4, 4)}, got {tuple(cam_from_world.shape)}")
        if depth_min.shape != (B,) or depth_max.shape != (B,):
            raise ValueError(f"depth_min and depth_max must be [B] = [{B}], got {tuple(depth_min.shape)} "
                             f"and {tuple(depth_max.shape)}")

    def forward(self, images: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor,
                depth_min: torch.Tensor, depth_max: torch.Tensor, range_guide: torch.Tensor | None = None,
                num_stages: int = NUM_STAGES) -> dict:
        """Depth of the reference view.

        Inputs: images [B,V,3,H,W] RGB in [0,1] (reference first, H and W multiples of 64),
        K [B,V,3,3] at input resolution, cam_from_world [B,V,4,4], depth_min / depth_max [B] (> 0).
        ``range_guide`` [B,H,W] (training only, optional): a ground-truth depth (0 = unknown). Where it
        is known, the ranges of stages 2-4 are moved onto it, as if the previous stage had been right
        (see :func:`guided_hypotheses`). ``num_stages`` < 4 (training only, a curriculum) stops the
        cascade early and skips the finer feature levels; ``depth`` and ``confidence`` are then the
        last stage's, upsampled by nearest neighbour.

        Returns a dict: ``depth`` [B,H,W] (winner-take-all stage-4 depth), ``confidence`` [B,H,W]
        (stage-4 max probability), ``stages``: 4 dicts with ``depth`` [B,h,w], ``hypotheses``
        [B,D,h,w] (far to near), ``probabilities`` [B,D,h,w], ``log_probabilities`` [B,D,h,w],
        ``confidence`` [B,h,w] and, in training with ``mono``, ``mono_depth`` [B,h,w] (stages 2-4).
        """
        self.check_inputs(images, K, cam_from_world, depth_min, depth_max)
        if not 1 <= num_stages <= NUM_STAGES:
            raise ValueError(f"num_stages must be 1..{NUM_STAGES}, got {num_stages}")
        if num_stages < NUM_STAGES and not self.training:
            raise ValueError("num_stages < 4 is a training curriculum; inference runs the whole cascade")
        B, V, _, H, W = images.shape
        dtype = images.dtype
        depth_min = depth_min.to(dtype)
        depth_max = depth_max.to(dtype)
        fused = self.fuse_for_inference() if (self.impl == "fast" and not self.training
                                              and not torch.is_grad_enabled()) else None

        per_view = []  # V lists of 4 maps
        for v in range(V):
            img = images[:, v]
            if self.impl == "reference":
                per_view.append(self.feature(img.contiguous()))
            elif fused:
                per_view.append(self.feature.forward_fused(to_channels_last(img), fused["feature"]))
            else:
                per_view.append(self.feature.forward_cl(to_channels_last(img), levels=num_stages))

        stages = []
        depth = hypotheses = None
        for s in range(num_stages):
            feats = [per_view[v][s] for v in range(V)]
            for v in range(V):
                per_view[v][s] = None  # free stage features once consumed
            h, w = feats[0].shape[-2:]
            Ks = K.to(dtype).clone()
            Ks[..., :2, :] *= STAGE_SCALES[s]
            relative = [relative_projection(Ks[:, v], cam_from_world[:, v], Ks[:, 0], cam_from_world[:, 0])
                        for v in range(1, V)]
            D = self.ndepths[s]
            if s == 0:
                hypotheses = inverse_depth_hypotheses(depth_min, depth_max, D, h, w)
            else:
                inv_near, inv_far = propagate_inverse_range(depth, hypotheses, self.depth_interval_ratios[s - 1])
                hypotheses = range_hypotheses(inv_near, inv_far, D, h, w)
                if range_guide is not None:
                    hypotheses = guided_hypotheses(hypotheses, range_guide)
            cost = aggregate(feats[0], feats[1:], relative, hypotheses, self.group_channels[s], self.attn_temp,
                             straight=self.impl == "reference")
            ref_feat = feats[0]
            del feats
            if self.impl == "reference":
                logits = self.reg[s](cost)
            else:
                G = cost.shape[1]
                # [B,G,D,h,w] -> [B*D,G,h,w] in channels-last memory ([B,D,h,w,G] contiguous)
                # (with B = 1 the reshape is a view with G strided by D*h*w: force the copy)
                folded = cost.permute(0, 2, 3, 4, 1).reshape(B * D, h, w, G).permute(0, 3, 1, 2)
                folded = folded.contiguous(memory_format=torch.channels_last)
                del cost
                if fused:
                    logits = self.reg[s].forward_fused(folded, D, fused["reg"][s])
                else:
                    logits = self.reg[s].forward_folded(folded, D)
            log_prob = torch.log_softmax(logits, dim=1)
            prob = log_prob.exp()
            conf, idx = prob.max(dim=1)
            depth = torch.gather(hypotheses, 1, idx.unsqueeze(1)).squeeze(1)
            stages.append({"depth": depth, "hypotheses": hypotheses, "probabilities": prob,
                           "log_probabilities": log_prob, "confidence": conf, "ref_feature": ref_feat})

        if self.mono and self.training and num_stages == NUM_STAGES:
            mono = self.mono_depth_decoder([st["ref_feature"] for st in stages], depth_min, depth_max)
            for s, md in zip(range(1, NUM_STAGES), mono, strict=True):
                stages[s]["mono_depth"] = md
        for st in stages:
            del st["ref_feature"]

        confidence, depth = stages[-1]["confidence"], stages[-1]["depth"]
        if confidence.shape[-2:] != (H, W):
            confidence = F.interpolate(confidence[:, None], size=(H, W), mode="bilinear",
                                       align_corners=True)[:, 0]
        if depth.shape[-2:] != (H, W):  # a truncated training cascade
            depth = F.interpolate(depth[:, None], size=(H, W), mode="nearest")[:, 0]
        return {"depth": depth, "confidence": confidence, "stages": stages}


def guided_hypotheses(hypotheses: torch.Tensor, guide: torch.Tensor) -> torch.Tensor:
    """Hypotheses [B,D,h,w] shifted in inverse depth so that, where ``guide`` [B,H,W] (> 0 = known) is
    known, the range holds the guide at a random position (a smooth uniform field over the middle 90 %).

    The range keeps its width, so this is what a correct previous stage would have produced. A training
    aid (``model.guided_ranges`` in the training config): while stage 1 is still mostly wrong, the later
    stages would otherwise only see ranges that miss the surface and learn nothing. The guide is resized
    to h, w by nearest neighbour; the offsets come from the global torch RNG.
    """
    with torch.no_grad():
        B, _, h, w = hypotheses.shape
        g = guide.to(hypotheses.dtype)
        if g.shape[-2:] != (h, w):
            g = F.interpolate(g[:, None], size=(h, w), mode="nearest")[:, 0]
        inv = 1.0 / hypotheses
        width = inv[:, -1] - inv[:, 0]
        centre = 0.5 * (inv[:, -1] + inv[:, 0])
        coarse = torch.rand(B, 1, max(2, h // 8), max(2, w // 8), device=g.device, dtype=g.dtype) - 0.5
        u = 0.9 * F.interpolate(coarse, size=(h, w), mode="bilinear", align_corners=True)[:, 0]
        target = 1.0 / g.clamp_min(1e-12) + u * width
        shift = torch.where(g > 0, target - centre, torch.zeros_like(centre))
        shifted = (inv + shift[:, None]).clamp_min(MIN_INVERSE_DEPTH)
        return 1.0 / shifted
