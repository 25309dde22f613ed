"""A simple digital camera for rendered views: auto-exposure (partly per view), white balance,
vignetting, lens blur, sensor noise and the sRGB tone curve; JPEG quality is chosen per view and
applied when writing.

The same capture (scene) keeps one camera character (lens vignetting, ISO noise level, blur, white
balance) and each view varies it a little, as consecutive photos of a real capture do, so
colours stay consistent enough for matching. Everything is drawn from an explicit Generator, so a
scene's images stay a pure function of (seed, index).

Shape key: H, W image size.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class CaptureLook:
    """One capture's camera character (drawn once per scene by :func:`sample_capture`)."""

    grey_target: float = 0.18
    """Auto-exposure target: the capture's median linear luminance is mapped here."""
    adaptation: float = 0.5
    """How far auto-exposure follows each view's own median (0 = one exposure for the capture, 1 =
    every view exposed for itself)."""
    exposure_jitter: float = 0.0
    """Per-view log-exposure standard deviation around the auto-exposure value."""
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Per-channel gains of the capture."""
    wb_jitter: float = 0.0
    """Per-view per-channel gain standard deviation (auto white balance wobble)."""
    vignetting: float = 0.0
    """Brightness loss in the image corners (0 = none, 0.3 = 30 %)."""
    blur_sigma: float = 0.0
    """Gaussian lens/focus blur, pixels (per view up to +50 %)."""
    shot_noise: float = 0.0
    """Signal-dependent noise variance per unit linear signal."""
    read_noise: float = 0.0
    """Signal-independent noise standard deviation (linear)."""
    jpeg_quality: int = 95
    """Base JPEG quality (per view up to 6 lower)."""


@dataclass
class ViewLook:
    """The camera settings of one photo (drawn by :func:`sample_view`)."""

    exposure_scale: float
    """Multiplier of the auto-exposure value."""
    white_balance: np.ndarray
    """Per-channel gains [3]."""
    blur_sigma: float
    """Gaussian blur, pixels."""
    jpeg_quality: int
    """JPEG quality when written as JPEG."""


def sample_capture(rng: np.random.Generator, strength: float = 1.0, jpeg_quality: int = 95) -> CaptureLook:
    """Random camera character scaled by ``strength`` (0 = an ideal camera: no vignetting, noise,
    blur or colour cast; auto-exposure only); JPEG quality around ``jpeg_quality``."""
    s = float(max(strength, 0.0))
    wb = np.exp(rng.normal(0.0, 0.06 * s, 3))
    wb /= np.exp(np.log(wb).mean())
    return CaptureLook(
        grey_target=float(0.18 * np.exp(rng.normal(0.0, 0.25 * s))),
        adaptation=float(rng.uniform(0.3, 0.7)) if s > 0 else 0.5,
        exposure_jitter=0.12 * s * float(rng.uniform(0.3, 1.0)),
        white_balance=tuple(float(x) for x in wb),
        wb_jitter=0.02 * s * float(rng.uniform(0.2, 1.0)),
        vignetting=float(rng.uniform(0.0, 0.35) * min(s, 1.5)),
        blur_sigma=float(rng.uniform(0.0, 0.5) * s),
        shot_noise=float(np.exp(rng.uniform(np.log(2e-5), np.log(8e-4))) * s),
        read_noise=float(np.exp(rng.uniform(np.log(5e-4), np.log(4e-3))) * s),
        jpeg_quality=int(np.clip(jpeg_quality - round(rng.uniform(0, 12) * min(s, 1.0)), 30, 100)),
    )


def sample_view(rng: np.random.Generator, look: CaptureLook) -> ViewLook:
    """The settings of one photo of the capture ``look``."""
    wb = np.asarray(look.white_balance) * np.exp(rng.normal(0.0, look.wb_jitter, 3))
    return ViewLook(
        exposure_scale=float(np.exp(rng.normal(0.0, look.exposure_jitter))),
        white_balance=wb,
        blur_sigma=float(look.blur_sigma * rng.uniform(0.5, 1.5)),
        jpeg_quality=int(np.clip(look.jpeg_quality - rng.integers(0, 7), 30, 100)),
    )


def vignette(height: int, width: int, K: np.ndarray, strength: float) -> np.ndarray:
    """Radial brightness factor [H,W] in (0,1]: 1 - strength at the farthest corner from the
    principal point, quadratic in the radius."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    r2 = (u - K[0, 2]) ** 2 + (v - K[1, 2]) ** 2
    corner = max((c[0] - K[0, 2]) ** 2 + (c[1] - K[1, 2]) ** 2
                 for c in ((0, 0), (width - 1, 0), (0, height - 1), (width - 1, height - 1)))
    return 1.0 - strength * r2 / max(float(corner), 1e-9)


def median_luminance(linear: np.ndarray) -> float:
    """Median Rec. 709 luminance of a linear RGB image [H,W,3]."""
    return float(np.median(np.asarray(linear, np.float32) @ np.array([0.2126, 0.7152, 0.0722], np.float32)))


def auto_exposures(medians: list[float], look: CaptureLook) -> np.ndarray:
    """Exposure multipliers [V] of a capture's views from their median luminances [V]: the target
    over a blend (in log space, ``look.adaptation``) of each view's median and the capture's."""
    m = np.log(np.maximum(np.asarray(medians, np.float64), 1e-4))
    blend = look.adaptation * m + (1 - look.adaptation) * m.mean()
    return np.clip(look.grey_target / np.exp(blend), 0.25, 4.0)


def develop(linear: np.ndarray, K: np.ndarray, look: CaptureLook, view: ViewLook, rng: np.random.Generator,
            exposure: float | None = None) -> np.ndarray:
    """Scene-referred linear RGB [H,W,3] -> the camera's uint8 sRGB photo [H,W,3] (before JPEG).
    ``exposure``: from :func:`auto_exposures` for a whole capture; None = this view's own auto-exposure."""
    x = np.asarray(linear, dtype=np.float32)
    if exposure is None:
        exposure = float(auto_exposures([median_luminance(x)], look)[0])
    exposure = exposure * view.exposure_scale
    x = x * (exposure * view.white_balance.astype(np.float32))[None, None]
    if look.vignetting > 0:
        x = x * vignette(x.shape[0], x.shape[1], K, look.vignetting)[..., None]
    if view.blur_sigma > 0.05:
        x = cv2.GaussianBlur(x, (0, 0), view.blur_sigma)
    if look.shot_noise > 0 or look.read_noise > 0:
        sigma = np.sqrt(look.shot_noise * np.clip(x, 0.0, None) + look.read_noise ** 2)
        x = x + sigma * rng.standard_normal(x.shape, dtype=np.float32)
    x = np.clip(x, 0.0, 1.0)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return (srgb * 255 + 0.5).astype(np.uint8)
