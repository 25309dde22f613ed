"""Stage ``views``: for every registered image, its source views and its depth range.

View score (MVSNet, Yao et al. 2018, as in its ``colmap2mvsnet``): for reference i and source j,

    s(i, j) = sum over sparse points p seen by both of G(theta_ij(p)),
    G(theta) = exp(-(theta - theta0)^2 / (2 sigma^2)),  sigma = sigma1 if theta <= theta0 else sigma2,

with theta_ij(p) the triangulation angle at p between the two camera centres, theta0 = 5 degrees,
sigma1 = 1, sigma2 = 10. Pairs seeing the same points from almost the same place (tiny baseline)
score low; wide-angle pairs decay slowly.

``OUT/views/pairs.json`` keeps per image up to ``max_sources`` (10) ranked sources; fusion checks all
of them, depth inference uses the first ``depth.num_views - 1``. ``pair.txt`` (MVSNet format, ids =
index in sorted name order) holds the same lists.

Depth range: percentiles (``percentile_low``..``percentile_high``) of the depths of the image's
visible sparse points, widened by ``margin`` of the span on each side. It is rejected (too few points,
min <= 0, max/min above ``max_depth_ratio``) and replaced by the union of the ranges of its best
``fallback_neighbours`` sources
(``range_source="fallback"``, with a warning). Ranges given with known cameras (MVSNet cams) are
kept (``range_source="cams"``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from ..config import Bounds, check_bounds
from ..errors import StageError
from ..io.colmap import SparseModel, read_sparse_model
from ..io.views import ViewInfo, read_views, write_views, write_views_pair_txt
from ..log import logger, progress
from ..workspace import Workspace
from .base import Stage


@dataclass
class ViewsConfig:
    max_sources: int = 10
    """Ranked sources stored per image (fusion checks consistency against all of them)."""
    theta0: float = 5.0
    """MVSNet score: preferred triangulation angle in degrees."""
    sigma1: float = 1.0
    """MVSNet score: spread (degrees) for angles below theta0."""
    sigma2: float = 10.0
    """MVSNet score: spread (degrees) for angles above theta0."""
    min_score: float = 0.0
    """Sources scoring at most this are not listed."""
    percentile_low: float = 1.0
    """Depth range: lower percentile of sparse point depths."""
    percentile_high: float = 99.0
    """Depth range: upper percentile of sparse point depths."""
    margin: float = 0.1
    """Depth range widened by this fraction of its span on each side."""
    min_points: int = 20
    """An image needs this many visible sparse points for its own depth range (else fallback)."""
    max_depth_ratio: float = 100.0
    """A range with depth_max / depth_min above this is rejected (fallback)."""
    fallback_neighbours: int = 4
    """A rejected range is replaced by the union of the ranges of this many best sources."""
    object: bool = False
    """Object mode (``--object``): keep only the region most cameras look at (inside a box, framed by
    ``object_fraction`` of the cameras; OUT/views/object.json): every depth range is narrowed to it,
    and fusion and the mesh drop what lies outside (for an orbit of an object in a cluttered place)."""
    object_fraction: float = 0.6
    """Object mode: the share of the cameras that must frame a point of the object region. Higher cuts
    more clutter and more of an object that fills the frames: on DTU scan24 (25 views, the fused cloud
    without masks), 0.8 gave mask precision 0.990 at coverage 0.838, 0.7 0.989 / 0.897, 0.6 0.982 / 0.940,
    0.5 0.977 / 0.960, against 0.973 / 0.976 uncut (bench/bench_masks.py)."""

    BOUNDS: ClassVar[dict[str, Bounds]] = {
        "max_sources": Bounds(1), "theta0": Bounds(0, 90, lo_open=True), "sigma1": Bounds(0, lo_open=True),
        "sigma2": Bounds(0, lo_open=True), "min_score": Bounds(0), "percentile_low": Bounds(0, 100, hi_open=True),
        "percentile_high": Bounds(0, 100, lo_open=True), "margin": Bounds(0, 10), "min_points": Bounds(1),
        "max_depth_ratio": Bounds(1, lo_open=True), "fallback_neighbours": Bounds(1),
        "object_fraction": Bounds(0, 1, lo_open=True),
    }

    def __post_init__(self) -> None:
        check_bounds(self)
        if not self.percentile_low < self.percentile_high:
            raise ValueError("need 0 <= percentile_low < percentile_high <= 100")


# --- pure computations ------------------------------------------------------------------------------

def score_matrix(model: SparseModel, names: list[str], theta0: float = 5.0, sigma1: float = 1.0,
                 sigma2: float = 10.0) -> np.ndarray:
    """MVSNet view scores [N,N] (symmetric, zero diagonal) for images ``names`` of ``model``."""
    index = {n: i for i, n in enumerate(names)}
    centers = np.stack([model.cameras[n].center for n in names]) if names else np.zeros((0, 3))
    scores = np.zeros((len(names), len(names)))
    for p, observers in enumerate(model.observers):
        ids = np.array([index[o] for o in observers if o in index], dtype=np.int64)
        if len(ids) < 2:
            continue
        rays = model.points[p][None] - centers[ids]  # [k,3]
        norms = np.linalg.norm(rays, axis=1, keepdims=True)
        rays = rays / np.maximum(norms, 1e-12)
        cos = np.clip(rays @ rays.T, -1.0, 1.0)
        theta = np.degrees(np.arccos(cos))
        sigma = np.where(theta <= theta0, sigma1, sigma2)
        g = np.exp(-((theta - theta0) ** 2) / (2.0 * sigma ** 2))
        np.fill_diagonal(g, 0.0)
        scores[np.ix_(ids, ids)] += g
    return scores


def points_by_image(model: SparseModel) -> dict[str, np.ndarray]:
    """Indices into ``model.points`` of the points each image observes."""
    seen: dict[str, list[int]] = {n: [] for n in model.cameras}
    for p, observers in enumerate(model.observers):
        for name in observers:
            if name in seen:
                seen[name].append(p)
    return {n: np.asarray(v, dtype=np.int64) for n, v in seen.items()}


def visible_depths(model: SparseModel, name: str, point_ids: np.ndarray | None = None) -> np.ndarray:
    """Depths (camera z) [k] of the sparse points observed by image ``name``; points behind it dropped.
    ``point_ids``: that image's entry of :func:`points_by_image` (computed when omitted)."""
    if point_ids is None:
        point_ids = points_by_image(model).get(name, np.zeros(0, np.int64))
    if len(point_ids) == 0:
        return np.zeros(0)
    cam = model.cameras[name]
    R, t = cam.cam_from_world[:3, :3], cam.cam_from_world[:3, 3]
    z = model.points[point_ids] @ R[2] + t[2]
    return z[z > 0]


def depth_range(depths: np.ndarray, cfg: ViewsConfig) -> tuple[float, float, str | None]:
    """(depth_min, depth_max, problem) from point depths [P]; problem is None when the range is usable."""
    if len(depths) < cfg.min_points:
        return 0.0, 0.0, f"only {len(depths)} visible sparse points (need {cfg.min_points})"
    lo, hi = np.percentile(depths, [cfg.percentile_low, cfg.percentile_high])
    span = hi - lo
    dmin, dmax = float(lo - cfg.margin * span), float(hi + cfg.margin * span)
    if dmin <= 0:
        # the margin may push a valid range below zero; keep half the nearest depth instead
        dmin = float(lo) * 0.5
    if not (math.isfinite(dmin) and math.isfinite(dmax)) or dmin <= 0 or dmax <= dmin:
        return dmin, dmax, f"invalid range [{dmin:.4g}, {dmax:.4g}]"
    if dmax / dmin > cfg.max_depth_ratio:
        return dmin, dmax, f"max/min ratio {dmax / dmin:.0f} above {cfg.max_depth_ratio:g}"
    return dmin, dmax, None


def select_views(model: SparseModel, cfg: ViewsConfig, known: dict[str, ViewInfo] | None = None
                 ) -> dict[str, ViewInfo]:
    """Sources, scores and validated depth range for every camera of ``model`` (keyed by name).

    ``known`` (from known cameras) supplies depth ranges (kept as given) and/or source lists.
    """
    known = known or {}
    names = sorted(model.cameras)
    if len(model.points):
        scores = score_matrix(model, names, cfg.theta0, cfg.sigma1, cfg.sigma2)
    else:
        scores = _geometric_scores(model, names, cfg)
    seen = points_by_image(model)
    views: dict[str, ViewInfo] = {}
    problems: dict[str, str] = {}
    for i, name in enumerate(progress(names, desc="views", total=len(names))):
        order = [j for j in np.argsort(-scores[i], kind="stable") if j != i and scores[i, j] > cfg.min_score]
        order = order[:cfg.max_sources]
        info = ViewInfo(sources=[names[j] for j in order], scores=[round(float(scores[i, j]), 4) for j in order],
                        depth_min=0.0, depth_max=0.0)
        given = known.get(name)
        if given is not None and given.sources:
            info.sources, info.scores = list(given.sources[:cfg.max_sources]), list(given.scores[:cfg.max_sources])
            info.notes.append("sources from pair.txt")
        depths = visible_depths(model, name, seen[name])
        info.num_points = int(len(depths))
        if given is not None and given.depth_max > given.depth_min > 0:
            info.depth_min, info.depth_max, info.range_source = given.depth_min, given.depth_max, "cams"
        else:
            dmin, dmax, problem = depth_range(depths, cfg)
            info.depth_min, info.depth_max = dmin, dmax
            if problem:
                problems[name] = problem
        views[name] = info
    _fallback_ranges(views, problems, cfg)
    return views


def _geometric_scores(model: SparseModel, names: list[str], cfg: ViewsConfig) -> np.ndarray:
    """Without sparse points (known cameras, no pair.txt): the MVSNet kernel on the angle between
    viewing directions, so nearby views with some parallax rank first."""
    dirs = np.stack([model.cameras[n].cam_from_world[2, :3] for n in names])
    theta = np.degrees(np.arccos(np.clip(dirs @ dirs.T, -1, 1)))
    theta0 = max(cfg.theta0, 10.0)
    sigma = np.where(theta <= theta0, cfg.sigma1 * 3, cfg.sigma2 * 2)
    g = np.exp(-((theta - theta0) ** 2) / (2 * sigma ** 2))
    np.fill_diagonal(g, 0.0)
    return g


def _fallback_ranges(views: dict[str, ViewInfo], problems: dict[str, str], cfg: ViewsConfig) -> None:
    """Replace rejected ranges by the union of the best valid neighbours' ranges (or the median)."""
    valid = {n for n in views if n not in problems}
    if problems and not valid:
        first = next(iter(problems.items()))
        raise StageError(
            f"no image has a usable depth range (e.g. {first[0]}: {first[1]}); the sparse model is too "
            "thin: rerun sfm with more features (--config high) or more photos"
        )
    for name, problem in problems.items():
        info = views[name]
        neighbours = [s for s in info.sources if s in valid][:cfg.fallback_neighbours]
        if neighbours:
            info.depth_min = min(views[s].depth_min for s in neighbours)
            info.depth_max = max(views[s].depth_max for s in neighbours)
            how = f"neighbours {', '.join(neighbours)}"
        else:
            info.depth_min = float(np.median([views[s].depth_min for s in valid]))
            info.depth_max = float(np.median([views[s].depth_max for s in valid]))
            how = "median of all images"
        info.range_source = "fallback"
        info.notes.append(f"own range rejected: {problem}; used {how}")
        logger.warning("views: %s: %s; depth range from %s: [%.4g, %.4g]", name, problem, how,
                       info.depth_min, info.depth_max)


# --- the stage --------------------------------------------------------------------------------------

def run(ws: Workspace, cfg: ViewsConfig) -> dict:
    """Select views and depth ranges from OUT/sfm/sparse; write OUT/views/pairs.json and pair.txt."""
    model = read_sparse_model(ws.sparse_dir)
    if len(model.cameras) < 2:
        raise StageError(f"the model in {ws.sparse_dir} has {len(model.cameras)} camera(s); need at least 2")
    known_path = ws.known_views_path
    known = read_views(known_path) if known_path.is_file() else None
    views = select_views(model, cfg, known)
    region = _object_region(ws, model, views, cfg) if cfg.object else None
    if region is None:
        ws.object_region_path.unlink(missing_ok=True)
    for name, v in views.items():
        logger.info("views: %s range [%.4g, %.4g] (%s, %d pts), sources %s", name, v.depth_min, v.depth_max,
                    v.range_source, v.num_points, ", ".join(v.sources) or "none")
    write_views(ws.pairs_json_path, views)
    write_views_pair_txt(ws.pair_txt_path, views, sorted(views))
    no_sources = sorted(n for n, v in views.items() if not v.sources)
    if no_sources:
        logger.warning("views: %d image(s) have no source view (no shared points): %s", len(no_sources),
                       ", ".join(no_sources[:10]))
    fallback = sorted(n for n, v in views.items() if v.range_source == "fallback")
    return {
        "num_images": len(views),
        "max_sources": cfg.max_sources,
        "score": f"MVSNet (theta0={cfg.theta0:g} deg, sigma1={cfg.sigma1:g}, sigma2={cfg.sigma2:g})",
        "mean_sources": round(float(np.mean([len(v.sources) for v in views.values()])), 2),
        "no_sources": no_sources,
        "fallback_ranges": fallback,
        "range_sources": {k: sum(1 for v in views.values() if v.range_source == k)
                          for k in ("sparse", "fallback", "cams")},
        "depth_min": round(min(v.depth_min for v in views.values()), 6),
        "depth_max": round(max(v.depth_max for v in views.values()), 6),
        "pairs_json": str(Path(ws.pairs_json_path).relative_to(ws.root)),
        **({"object": region} if region else {}),
    }


def _object_region(ws: Workspace, model: SparseModel, views: dict[str, ViewInfo], cfg: ViewsConfig) -> dict:
    """Fit the object region (:mod:`~mvs_pipeline.geometry.object_region`), narrow every depth range to
    it, write OUT/views/object.json; returns what was decided (logged: what it cuts)."""
    from ..geometry.object_region import depth_span, fit_object_region
    from ..io.region import write_object_region

    names = sorted(views)
    cams = [model.cameras[n] for n in names]
    K = np.stack([c.K for c in cams])
    T = np.stack([c.cam_from_world for c in cams])
    sizes = np.array([[c.width, c.height] for c in cams])
    ranges = np.array([[views[n].depth_min, views[n].depth_max] for n in names])
    try:
        region, info = fit_object_region(K, T, sizes, ranges, cfg.object_fraction,
                                         model.points if len(model.points) else None)
    except ValueError as exc:
        raise StageError(f"--object: {exc}; the photos do not look at one object (lower views.object_fraction "
                         f"{cfg.object_fraction:g} or run without --object)") from None
    narrowed = 0
    for n, c in zip(names, cams, strict=True):
        span = depth_span(region, c.K, c.cam_from_world, (c.width, c.height))
        v = views[n]
        if span is None:
            continue
        lo, hi = max(v.depth_min, span[0]), min(v.depth_max, span[1])
        if lo < hi and (lo, hi) != (v.depth_min, v.depth_max):
            v.notes.append(f"depth range [{v.depth_min:.4g}, {v.depth_max:.4g}] narrowed to the object region")
            v.depth_min, v.depth_max = float(lo), float(hi)
            narrowed += 1
    if len(model.points):
        inside = region.contains(model.points, K, T, sizes)
        info["sparse_points_inside"] = int(inside.sum())
    info["ranges_narrowed"] = narrowed
    extent = region.box_max - region.box_min
    logger.info("views: object region (%s): box %s .. %s (size %s), framed by >= %d of %d cameras; %d depth "
                "ranges narrowed to it%s; fusion and the mesh keep only what lies inside", info["from"],
                np.round(region.box_min, 4).tolist(), np.round(region.box_max, 4).tolist(),
                np.round(extent, 4).tolist(), region.need, region.cameras, narrowed,
                f"; {len(model.points) - info['sparse_points_inside']} of {len(model.points)} sparse points "
                "lie outside" if len(model.points) else "")
    write_object_region(ws.object_region_path, region, info)
    return {**region.to_dict(), **info}


STAGE = Stage("views", ViewsConfig, run, summary="ranked sources and depth range per image",
              outputs=lambda ws: [ws.pairs_json_path, ws.pair_txt_path])
