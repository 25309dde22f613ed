"""Photometric augmentation applied per view at load time (geometry untouched).

Works on one uint8 image [H,W,3] with an explicit numpy Generator so that a training sample is
reproducible from its seed (needed for exact ``--resume``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class AugmentConfig:
    """Per-view photometric jitter (each view draws its own values)."""

    enabled: bool = True
    """Apply the augmentation to training samples (validation never augments)."""
    brightness: float = 0.4
    """Multiply by a factor in [1 - b, 1 + b]."""
    contrast: float = 0.4
    """Scale deviations from the mean by a factor in [1 - c, 1 + c]."""
    gamma: float = 0.3
    """Gamma in [1 - g, 1 + g]."""
    noise_std: float = 0.02
    """Gaussian noise with sigma uniform in [0, noise_std] (images in [0, 1])."""
    blur_prob: float = 0.25
    """Chance of a Gaussian blur with sigma in [0.3, 1.2] px."""
    jpeg_prob: float = 0.3
    """Chance of re-encoding as JPEG with quality in [40, 95]."""


def augment_image(image: np.ndarray, cfg: AugmentConfig, rng: np.random.Generator) -> np.ndarray:
    """uint8 [H,W,3] -> float32 [H,W,3] in [0,1] with random photometric changes."""
    img = image
    if rng.random() < cfg.jpeg_prob:
        quality = int(rng.integers(40, 96))
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if ok:
            img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    x = img.astype(np.float32) / 255.0
    if rng.random() < cfg.blur_prob:
        x = cv2.GaussianBlur(x, (0, 0), float(rng.uniform(0.3, 1.2)))
    x = x * float(rng.uniform(1 - cfg.brightness, 1 + cfg.brightness))
    mean = x.mean()
    x = (x - mean) * float(rng.uniform(1 - cfg.contrast, 1 + cfg.contrast)) + mean
    x = np.clip(x, 0, 1) ** float(rng.uniform(1 - cfg.gamma, 1 + cfg.gamma))
    if cfg.noise_std > 0:
        x = x + rng.normal(0, rng.uniform(0, cfg.noise_std), size=x.shape).astype(np.float32)
    return np.clip(x, 0, 1).astype(np.float32)
