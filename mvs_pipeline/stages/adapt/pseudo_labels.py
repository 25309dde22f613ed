"""Pseudo ground truth from depth maps that need no training: keep a pixel's depth only where enough
other views agree with it (KD-MVS, ECCV 2022; Yang et al., CVPR 2021), and write the result as a
training scene in the MVSNet layout that ``mvs-recon train`` reads.

Used twice: ``mvs-recon pseudo-labels OUT DEST`` turns a finished workspace into training data, and
the adapt stage labels the user's own photos with the plane sweep before fine-tuning on them.

A pixel of a reference depth map is labelled when, for at least ``min_views`` of its listed sources,
the forward-backward reprojection lands within ``max_reproj_px`` and the relative depth difference is
below ``max_rel_depth`` (the fuse stage's static test, so labels and fused points agree), and its
confidence is above ``min_confidence``. The label is the reference's own depth (not the mean of the
agreeing views), so it stays a depth this view actually measured.

Scene layout written (``scene.json`` last marks it complete)::

    images/<id:08d>.jpg   cams/<id:08d>_cam.txt (K at the map size, depth range of the views stage)
    depths/<id:08d>.npy   float32 label (0 = unlabelled)      masks/<id:08d>.png (255 = labelled)
    pair.txt              sources from the views stage        scene.json (names, coverage, settings)
"""

from __future__ import annotations

import json
from collections.abc import Callable, Collection, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ...errors import InputError
from ...geometry.intrinsics import PinholeCamera
from ...io.atomic import atomic_path, save_npy_atomic, write_text_atomic
from ...io.mvsnet import MVSNetCam, write_cam_txt, write_pair_txt
from ...io.views import ViewInfo
from ...log import logger, progress

DEPTH_NUM = 192


@dataclass
class LabelConfig:
    """What makes a depth pixel a pseudo label."""

    min_views: int = 3
    """Sources that must agree with a pixel (the reference is not counted)."""
    max_reproj_px: float = 1.0
    """Forward-backward reprojection limit in pixels (of the depth map)."""
    max_rel_depth: float = 0.01
    """Relative depth difference limit."""
    min_confidence: float = 0.0
    """The depth method's confidence must be above this too (0 = consistency alone decides)."""

    def __post_init__(self) -> None:
        if self.min_views < 1:
            raise ValueError(f"min_views must be >= 1, got {self.min_views}")
        if self.max_reproj_px <= 0 or self.max_rel_depth <= 0:
            raise ValueError("max_reproj_px and max_rel_depth must be positive")


MapLoader = Callable[[str], "tuple[np.ndarray, np.ndarray] | None"]
"""name -> (depth [h,w], confidence [h,w]) float32, or None when the image has no map."""


def label_maps(names: list[str], views: dict[str, ViewInfo], cameras: dict[str, PinholeCamera],
               load: MapLoader, cfg: LabelConfig, max_sources: int = 10
               ) -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
    """For each name with a map: (name, label [h,w] float32 with 0 = unlabelled, mask [h,w] bool).

    A reference with fewer than ``min_views`` sources that have maps gets an empty mask.
    """
    from ...runtime.lru import LRUCache
    from ..fuse import DepthView, FuseConfig, filter_reference, view_of

    # no silhouette band: it was chosen for the fused cloud's precision, and the labels' own test (pixels
    # that >= min_views agree on) was measured without it (a label map full of depth jumps lost a third)
    fuse_cfg = FuseConfig(min_confidence=cfg.min_confidence, min_views=cfg.min_views,
                          max_reproj_px=cfg.max_reproj_px, max_rel_depth=cfg.max_rel_depth,
                          max_sources=max_sources, write_masks=False, edge_px=0)

    def view(name: str) -> tuple[DepthView, np.ndarray] | None:
        maps = load(name)
        if maps is None or name not in cameras:
            return None
        depth, conf = maps
        return view_of(cameras[name], depth, conf), np.nan_to_num(conf, nan=0.0).astype(np.float32)

    cache = LRUCache(view, 24)
    for name in names:
        ref = cache.get(name)
        if ref is None:
            continue
        ref_view, conf = ref
        sources = [v[0] for v in (cache.get(s) for s in views[name].sources[:max_sources]) if v is not None]
        if len(sources) < cfg.min_views:
            mask = np.zeros(tuple(ref_view.depth.shape), bool)
        else:
            mask = filter_reference(ref_view, conf, sources, fuse_cfg).mask
        label = np.where(mask, ref_view.depth.numpy(), 0).astype(np.float32)
        yield name, label, mask


def write_label_scene(dest: Path, images_dir: Path, names: list[str], views: dict[str, ViewInfo],
                      cameras: dict[str, PinholeCamera], load: MapLoader, cfg: LabelConfig,
                      info: dict[str, Any] | None = None, withhold: Collection[str] = ()) -> dict[str, Any]:
    """Label every image of ``names`` (each must have a map and a camera) and write one training scene
    at ``dest`` (see module docstring). Images in ``withhold`` are written without labels: they serve
    as sources only, so a check on them later is not a check on training data. Returns the scene
    summary (also in ``dest/scene.json``): per image its coverage (share of labelled pixels).
    """
    dest = Path(dest)
    kept = [n for n in names if n in cameras]
    if not kept:
        raise InputError("no image has a depth map and a camera to label")
    index = {n: i for i, n in enumerate(kept)}
    for sub in ("images", "cams", "depths", "masks"):
        (dest / sub).mkdir(parents=True, exist_ok=True)
    coverage: dict[str, float] = {}
    for name, label, mask in progress(label_maps(kept, views, cameras, load, cfg), total=len(kept),
                                      desc="pseudo-labels"):
        i, (h, w), cam = index[name], label.shape, cameras[name]
        if name in withhold:
            label, mask = np.zeros_like(label), np.zeros_like(mask)
        img = cv2.imread(str(images_dir / name), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(f"cannot read image {images_dir / name}")
        if img.shape[:2] != (h, w):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        with atomic_path(dest / "images" / f"{i:08d}.jpg", suffix=".jpg") as tmp:
            cv2.imwrite(str(tmp), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
        with atomic_path(dest / "masks" / f"{i:08d}.png", suffix=".png") as tmp:
            cv2.imwrite(str(tmp), mask.astype(np.uint8) * 255)
        save_npy_atomic(dest / "depths" / f"{i:08d}.npy", label)
        v = views[name]
        write_cam_txt(dest / "cams" / f"{i:08d}_cam.txt",
                      MVSNetCam(cam.K_at(h, w), cam.cam_from_world, v.depth_min,
                                (v.depth_max - v.depth_min) / (DEPTH_NUM - 1), DEPTH_NUM, v.depth_max))
        coverage[name] = float(mask.mean())
        logger.info("pseudo-labels: %s: %.1f%% of pixels labelled%s", name, 100 * coverage[name],
                    " (withheld for the self-check)" if name in withhold else "")
    pairs = {index[n]: [(index[s], float(sc)) for s, sc in zip(views[n].sources, views[n].scores, strict=False)
                        if s in index] for n in kept}
    write_pair_txt(dest / "pair.txt", pairs)
    summary = {**(info or {}), "labels": asdict(cfg), "image_names": kept, "withheld": sorted(set(withhold)),
               "valid_fraction": [coverage[n] for n in kept],
               "mean_coverage": float(np.mean([c for n, c in coverage.items() if n not in withhold] or [0.0]))}
    write_text_atomic(dest / "scene.json", json.dumps(summary, indent=1))
    logger.info("pseudo-labels: %d images, mean coverage %.1f%% -> %s", len(kept), 100 * summary["mean_coverage"],
                dest)
    return summary
