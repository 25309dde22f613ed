"""Statistics that compare a training set with real captures: texture contrast, source angles and
depth-range ratios (used by ``bench/synth_stats.py`` and the generator's tests).

Shape key: V views, S sources, H, W image size, N points.
"""

from __future__ import annotations

import cv2
import numpy as np

MEASURE_WIDTH = 320
"""Images are resized to this width before the local statistics (issue #10 measures at 320 px)."""
WINDOW = 7
"""Side of the square window of the local standard deviation."""


def grey_at_width(image: np.ndarray, width: int = MEASURE_WIDTH) -> np.ndarray:
    """uint8 RGB/BGR [H,W,3] or grey [H,W] -> grey float64 [h,width] in [0,1] (area resampling)."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    h = max(1, int(round(image.shape[0] * width / image.shape[1])))
    interp = cv2.INTER_AREA if width <= image.shape[1] else cv2.INTER_LINEAR
    return cv2.resize(image, (width, h), interpolation=interp).astype(np.float64) / 255.0


def local_std(grey: np.ndarray, window: int = WINDOW) -> np.ndarray:
    """Standard deviation [H,W] of ``grey`` [H,W] over ``window`` x ``window`` neighbourhoods."""
    mean = cv2.blur(grey, (window, window), borderType=cv2.BORDER_REFLECT)
    sq = cv2.blur(grey * grey, (window, window), borderType=cv2.BORDER_REFLECT)
    return np.sqrt(np.maximum(sq - mean * mean, 0.0))


def texture_level(image: np.ndarray, mask: np.ndarray | None = None, width: int = MEASURE_WIDTH,
                  window: int = WINDOW) -> float:
    """Median local standard deviation of grey (in [0,1]) at ``width`` px over ``mask`` [H,W] (the
    image's own resolution; None = every pixel). The issue's measure: DTU objects 0.042."""
    s = local_std(grey_at_width(image, width), window)
    if mask is not None:
        m = cv2.resize(mask.astype(np.uint8), s.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
        if not m.any():
            return float("nan")
        s = s[m]
    return float(np.median(s))


def camera_centres(cam_from_world: np.ndarray) -> np.ndarray:
    """World camera centres [V,3] of poses [V,4,4]."""
    R, t = cam_from_world[:, :3, :3], cam_from_world[:, :3, 3]
    return -np.einsum("vji,vj->vi", R, t)


def backproject(K: np.ndarray, cam_from_world: np.ndarray, depth: np.ndarray, u: np.ndarray,
                v: np.ndarray) -> np.ndarray:
    """World points [N,3] of pixels (u, v) [N] with z-depth ``depth`` [N] in a camera (K [3,3], [4,4])."""
    cam = (np.stack([u, v, np.ones_like(u)], 1) @ np.linalg.inv(K).T) * depth[:, None]
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    return (cam - t) @ R


def triangulation_angles(points: np.ndarray, centre_a: np.ndarray, centre_b: np.ndarray) -> np.ndarray:
    """Angle in degrees [N] at each point [N,3] between the rays to two camera centres [3]."""
    a = centre_a[None] - points
    b = centre_b[None] - points
    cos = np.sum(a * b, 1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def source_angles(K: np.ndarray, cam_from_world: np.ndarray, depths: np.ndarray,
                  pairs: dict[int, list[tuple[int, float]]], ranks: int = 4, samples: int = 500,
                  seed: int = 0) -> np.ndarray:
    """Median triangulation angle (degrees) between each reference and its rank-1..``ranks``
    sources of ``pairs``, over sampled pixels with GT depth: [V,ranks], NaN where a rank is missing.
    K [V,3,3], cam_from_world [V,4,4], depths [V,H,W] (0 = no surface)."""
    rng = np.random.default_rng(seed)
    centres = camera_centres(cam_from_world)
    out = np.full((len(depths), ranks), np.nan)
    for ref in range(len(depths)):
        vv, uu = np.nonzero(depths[ref] > 0)
        if len(vv) == 0:
            continue
        pick = rng.choice(len(vv), size=min(samples, len(vv)), replace=False)
        world = backproject(K[ref], cam_from_world[ref], depths[ref][vv[pick], uu[pick]].astype(np.float64),
                            uu[pick].astype(np.float64), vv[pick].astype(np.float64))
        for r, (src, _) in enumerate(pairs.get(ref, [])[:ranks]):
            out[ref, r] = np.median(triangulation_angles(world, centres[ref], centres[src]))
    return out


def axis_neighbours(cam_from_world: np.ndarray, ref: int, k: int) -> list[tuple[int, float]]:
    """The ``k`` cameras whose optical axes are closest to camera ``ref``'s (itself excluded), nearest
    first, each with the cosine of the angle between the axes; cam_from_world [V,4,4]."""
    axes = cam_from_world[:, 2, :3]
    cos = axes @ axes[ref]
    return [(int(i), float(cos[i])) for i in np.argsort(-cos) if i != ref][:k]


def axis_neighbour_angles(cam_from_world: np.ndarray, ranks: int = 4) -> np.ndarray:
    """Angles (degrees) [V,ranks] between each camera's optical axis and those of its ``ranks``
    nearest cameras by axis angle (how bench/eval_weights.py picks DTU sources)."""
    axes = cam_from_world[:, 2, :3]
    ang = np.degrees(np.arccos(np.clip(axes @ axes.T, -1.0, 1.0)))
    np.fill_diagonal(ang, np.inf)
    return np.sort(ang, axis=1)[:, :ranks]
