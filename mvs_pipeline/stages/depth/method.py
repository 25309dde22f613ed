"""The depth-method protocol: what the depth stage needs from a depth estimator, and what every
method shares (working size, input checks, images resized to the working size with K scaled).

A new method (a network, a classical matcher) is one class with the four members of
:class:`DepthMethod` plus an entry in ``mvs_pipeline.stages.depth.config.METHODS``.

Shape key: V views (reference first), H, W photo size, h, w working size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from ...errors import InputError, MVSError
from ...geometry.intrinsics import scale_intrinsics

if TYPE_CHECKING:
    import torch

SIZE_MULTIPLE = 64
"""MVSTER's four-level feature pyramid needs both input sides to be multiples of this; it pads to them."""
MIN_SIDE = 32
"""Shortest working-size side accepted (smaller depth maps are useless)."""


@dataclass
class DepthPrediction:
    """Depth of the reference view at the working resolution.

    depth [h,w] float32 (0 or non-finite = no depth), confidence [h,w] float32 in [0,1], K [3,3]
    float64 (reference intrinsics at (h, w)), size (h, w), photo_size (H, W) of the reference photo.
    """

    depth: np.ndarray
    confidence: np.ndarray
    K: np.ndarray
    size: tuple[int, int]
    photo_size: tuple[int, int]


class DepthMethod(Protocol):
    """A depth estimator for one reference view and its sources."""

    device: torch.device
    max_image_size: int
    info: dict[str, Any]
    """What the method is (name, weights, options), recorded in the depth summary."""

    def working_size(self, height: int, width: int) -> tuple[int, int]:
        """(h, w) at which a photo of (height, width) is worked."""

    def estimate_memory(self, height: int, width: int, num_views: int) -> int:
        """Estimated peak resident bytes of :meth:`predict` for that photo size and view count."""

    def predict(self, images: Any, K: np.ndarray, cam_from_world: np.ndarray, depth_min: float,
                depth_max: float, region: np.ndarray | None = None) -> DepthPrediction:
        """Depth and confidence of view 0. images [V,H,W,3] uint8 (or float in [0,1]; a list of
        differently sized images works), K [V,3,3] at each photo's resolution, cam_from_world [V,4,4];
        region [h,w] bool at the working size: depth only there (0 elsewhere), skipping the rest where
        the method can (None: everywhere)."""


def resolve_device(device: Any) -> torch.device:
    """"auto" -> cuda when available, else cpu; "cuda" without a GPU is a clear error."""
    import torch

    if isinstance(device, torch.device):
        return device
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise MVSError("device 'cuda' requested but no CUDA GPU is available; use --device cpu or auto")
    if device != "cpu" and not device.startswith("cuda"):
        raise MVSError(f"unknown device {device!r}; use auto, cpu or cuda")
    return torch.device(device)


def working_size(height: int, width: int, max_image_size: int) -> tuple[int, int]:
    """(h, w) of a photo of (height, width) scaled uniformly (never up) so that its longest side is at
    most ``max_image_size``, each side rounded to the nearest pixel.

    No size multiple is imposed here: a method that needs one (MVSTER: 64) pads its input up to it and
    crops the maps back (:func:`padded_size`, :func:`pad_views`), so no resolution is thrown away and
    K is only ever scaled by the exact factors (w / width, h / height).

    >>> working_size(1200, 1600, 1600)
    (1200, 1600)
    >>> working_size(473, 630, 1152)
    (473, 630)
    >>> working_size(1200, 1600, 1152)
    (864, 1152)
    """
    if max_image_size < SIZE_MULTIPLE:
        raise MVSError(f"max_image_size must be at least {SIZE_MULTIPLE}, got {max_image_size}")
    scale = min(1.0, max_image_size / max(height, width))
    h, w = max(1, round(height * scale)), max(1, round(width * scale))
    if h < MIN_SIDE or w < MIN_SIDE:
        raise InputError(f"photo {width}x{height} is too small at max size {max_image_size} "
                         f"(each side must reach {MIN_SIDE} px); use larger photos or a larger max size")
    return h, w


def padded_size(height: int, width: int, multiple: int = SIZE_MULTIPLE) -> tuple[int, int]:
    """(h, w) rounded up to multiples of ``multiple``: the size a method needing one works at.

    >>> padded_size(473, 630)
    (512, 640)
    """
    return -(-height // multiple) * multiple, -(-width // multiple) * multiple


def pad_views(images: torch.Tensor, multiple: int = SIZE_MULTIPLE) -> torch.Tensor:
    """Images [B,V,3,h,w] zero-padded at the bottom and right to multiples of ``multiple``
    -> [B,V,3,h',w']. The origin stays at the top-left pixel, so K is unchanged; crop the maps computed
    from them with ``[..., :h, :w]``."""
    import torch.nn.functional as F

    h, w = images.shape[-2:]
    ph, pw = padded_size(h, w, multiple)
    if (ph, pw) == (h, w):
        return images
    return F.pad(images, (0, pw - w, 0, ph - h))


def check_views(images: Any, K: Any, cam_from_world: Any, depth_min: float, depth_max: float
                ) -> tuple[np.ndarray, np.ndarray]:
    """The checks every method makes on its inputs; returns (K [V,3,3], cam_from_world [V,4,4]) as float64."""
    K = np.asarray(K, dtype=np.float64)
    cam_from_world = np.asarray(cam_from_world, dtype=np.float64)
    V = len(images)
    if V < 2:
        raise InputError("depth prediction needs a reference view and at least one source view")
    if K.shape != (V, 3, 3) or cam_from_world.shape != (V, 4, 4):
        raise InputError(f"need K [V,3,3] and cam_from_world [V,4,4] for V={V} views, got "
                         f"{K.shape} and {cam_from_world.shape}")
    if not (0 < depth_min < depth_max) or not math.isfinite(depth_max):
        raise InputError(f"invalid depth range [{depth_min}, {depth_max}]; need 0 < min < max")
    return K, cam_from_world


def region_tensor(region: np.ndarray | None, size: tuple[int, int], device: torch.device) -> torch.Tensor | None:
    """region [h,w] bool (at the working ``size``) as a bool tensor on ``device``; None stays None."""
    import torch

    if region is None:
        return None
    region = np.asarray(region, bool)
    if region.shape != tuple(size):
        raise InputError(f"depth region is {region.shape[1]}x{region.shape[0]} but the working size is "
                         f"{size[1]}x{size[0]}")
    return torch.from_numpy(np.ascontiguousarray(region)).to(device)


def prepare_views(images: Any, K: np.ndarray, size: tuple[int, int], device: torch.device
                  ) -> tuple[torch.Tensor, np.ndarray]:
    """Images as one float tensor [1,V,3,h,w] in [0,1] on ``device`` (antialiased when shrinking)
    and their intrinsics at (h, w) [V,3,3]."""
    import torch
    import torch.nn.functional as F

    h, w = size
    tensors, Ks = [], []
    for v, img in enumerate(images):
        img = np.asarray(img)
        if img.ndim != 3 or img.shape[2] != 3:
            raise InputError(f"view {v}: expected an [H,W,3] RGB image, got shape {img.shape}")
        H, W = img.shape[:2]
        t = torch.from_numpy(np.ascontiguousarray(img)).to(device)
        t = t.permute(2, 0, 1)[None].float()
        if img.dtype == np.uint8:
            t = t / 255.0
        if (H, W) != (h, w):
            t = F.interpolate(t, size=(h, w), mode="bilinear", align_corners=False, antialias=(h < H or w < W))
        tensors.append(t.clamp_(0.0, 1.0))
        Ks.append(scale_intrinsics(K[v], w / W, h / H))
    return torch.cat(tensors, 0)[None], np.stack(Ks)
