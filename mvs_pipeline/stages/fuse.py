"""Stage ``fuse``: filter the depth maps (photometric, geometric, masks, bounding box) and fuse
them into one coloured point cloud ``OUT/fused/fused.ply``.

Per reference image (MVSTER's test-time procedure, see docs/dense.md):

1. photometric: keep pixels with confidence > ``min_confidence`` (and depth > 0);
2. geometric, against every listed source view (up to ``max_sources``): a pixel agrees with a source
   when its forward-backward reprojection lands within ``max_reproj_px`` and the relative depth
   difference is below ``max_rel_depth``; it is kept when at least ``min_views`` sources agree
   (capped at the number of sources the image has). ``geometric: dynamic`` instead keeps a pixel
   when, for some level n in 2..``dynamic_max_level``, at least n sources agree within
   n * ``dynamic_px_per_level`` px and n * ``dynamic_rel_per_level`` (the Tanks and Temples mode);
3. the object masks of the images (``--masks``: ``OUT/masks``, staged by the sfm stage), the object
   region (``--object``: ``OUT/views/object.json``) and an optional world bounding box.

The fused depth is the mean of the reference depth and its agreeing reprojected source depths.
Each point carries the reference colour, a normal from the depth map, the confidence, the
number of views that saw it (1 + agreeing sources) and its calibrated confidence ``point_confidence``
(:mod:`.point_confidence`); ``min_point_confidence`` then filters the cloud (:mod:`.fuse_filter`). All work
is vectorised over pixels in torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Literal

import cv2
import numpy as np

from ..config import Bounds, check_bounds
from ..errors import InputError, StageError
from ..geometry.intrinsics import PinholeCamera
from ..geometry.object_region import region_test
from ..io.atomic import write_bytes_atomic
from ..io.colmap import read_sparse_model
from ..io.depthmap import load_map
from ..io.frame import ply_comments, read_frame
from ..io.masks import load_mask
from ..io.ply import PointPlyWriter
from ..io.region import read_object_region
from ..io.views import read_views
from ..log import logger, progress
from ..runtime.lru import LRUCache
from ..workspace import Workspace
from .base import Stage

if TYPE_CHECKING:
    import torch

# torch is imported where the maps are filtered, so that reading the stage registry (every command
# does) stays quick

STEPS = ("pixels", "after_photometric", "after_geometric", "after_mask_bbox")


@dataclass
class FuseConfig:
    min_confidence: float = 0.5
    """Photometric filter: keep pixels whose confidence is above this (paper, DTU: 0.5)."""
    photometric: Literal["fixed", "mean"] = "fixed"
    """'fixed': confidence > min_confidence; 'mean': also > the image's mean confidence (as the public
    Tanks-and-Temples dynamic fusion scripts do)."""
    geometric: Literal["static", "dynamic"] = "static"
    """'static': fixed thresholds + min_views; 'dynamic': thresholds that loosen with the number of
    agreeing views (the paper's Tanks and Temples mode)."""
    max_reproj_px: float = 1.0
    """Static mode: forward-backward reprojection error limit in pixels (of the depth map)."""
    max_rel_depth: float = 0.01
    """Static mode: relative depth difference limit."""
    min_views: int = 4
    """Static mode: agreeing source views needed; capped at the number of sources an image has."""
    tight_views: int = 2
    """Static mode: a pixel is also kept when at least this many sources agree within ``tight_factor``
    times both thresholds (0 = off): a surface seen well by only 2-3 views is kept where the agreement is
    tight, as a wrong depth rarely agrees that closely with two other views."""
    tight_factor: float = 0.5
    """Static mode: the share of max_reproj_px and max_rel_depth within which ``tight_views`` agree."""
    pair_factor: float = 0.25
    """Static mode: a pixel is also kept when one source agrees within this share of both thresholds
    (0 = off): a surface only two photos see (the ground at the edge of the frames) is kept where the
    two agree very closely."""
    free_space_views: int = 0
    """Visibility: drop a point when at least this many of its sources see a confident surface (their
    confidence > min_confidence) behind it by more than ``free_space_margin``: they see through where the
    point would be, so it floats in free space (0 = off)."""
    free_space_margin: float = 0.01
    """Visibility: the relative depth by which a source's surface must lie behind a point to see through it."""
    edge_px: int = 1
    """Silhouettes: static mode: the width in pixels of the band dropped along every edge of the
    reference's confident depth (a pixel with an invalid or unconfident neighbour, or a neighbour deeper or
    nearer by > ``edge_jump``), edge pixels included: 1 = the edge pixels, 2 = them and their neighbours
    (0 = off). There the NCC window straddles two surfaces and fattens the nearer across the silhouette
    (the suite, docs/dense.md: 1 raised precision on all 9 scenes and F on 6 of them)."""
    edge_rule: Literal["pair", "all"] = "all"
    """Silhouettes: 'all' drops every pixel of the band, 'pair' only those that the one-source rule
    (``pair_factor``) alone would keep."""
    edge_jump: float = 0.03
    """Silhouettes: the relative depth difference between neighbours that makes an edge (0 = none does:
    only the border of the confident depth is an edge)."""
    edge_holes_in_mask: bool = False
    """Silhouettes with object masks (``--masks``): whether an unconfident pixel inside the image's mask
    borders an edge as it does without masks. Without masks an unconfident neighbour may be background
    seen past a silhouette; inside a mask it is the object itself (a low-NCC patch: a shiny or slanted
    roof), so no band is dropped around it. The silhouette is then the mask's border, where the
    visual-hull test cuts what the NCC window fattens, and depth jumps still make edges (DTU scan24, 9 of
    25 views: 89 % of the band's pixels inside the masks bordered such a patch, 0.8 % lay within 3 px of
    the mask's border; docs/dense.md, "Masks")."""
    dynamic_px_per_level: float = 0.25
    """Dynamic mode: level n accepts reprojection error < n * this (px)."""
    dynamic_rel_per_level: float = 1.0 / 1300.0
    """Dynamic mode: level n accepts relative depth difference < n * this."""
    dynamic_max_level: int = 10
    """Dynamic mode: highest level n tried (levels run 2..min(this, number of sources))."""
    max_sources: int = 0
    """Source views checked per image, best first; 0 = all listed by the views stage (as the official code)."""
    min_point_confidence: float = 0.0
    """Keep in fused.ply only the points whose calibrated confidence (``point_confidence``: the probability of
    lying within 1 % of the scene's diagonal of the true surface) is at least this; 0 keeps every point (the
    best F on the suite). Every fused point stays in fused_unfiltered.ply, and a change of this option alone
    filters again without fusing (docs/dense.md)."""
    bbox: list[float] | None = None
    """World bounding box [xmin, ymin, zmin, xmax, ymax, zmax]; points outside are dropped."""
    cache_maps: int = 24
    """Depth maps kept in memory at once (LRU) while checking sources."""
    write_masks: bool = True
    """Write the final per-image filter masks to OUT/fused/masks/<stem>.png."""
    num_threads: int = 0
    """torch threads (0 = leave torch's setting)."""

    BOUNDS: ClassVar[dict[str, Bounds]] = {
        "min_confidence": Bounds(0, 1, hi_open=True), "max_reproj_px": Bounds(0, lo_open=True),
        "max_rel_depth": Bounds(0, 1, lo_open=True), "min_views": Bounds(1), "tight_views": Bounds(0),
        "tight_factor": Bounds(0, 1, lo_open=True), "pair_factor": Bounds(0, 1),
        "free_space_views": Bounds(0), "free_space_margin": Bounds(0, 1), "edge_px": Bounds(0, 64),
        "edge_jump": Bounds(0, 1), "min_point_confidence": Bounds(0, 1, hi_open=True),
        "dynamic_px_per_level": Bounds(0, lo_open=True), "dynamic_rel_per_level": Bounds(0, 1, lo_open=True),
        "dynamic_max_level": Bounds(2), "max_sources": Bounds(0),
        "cache_maps": Bounds(2), "num_threads": Bounds(0, 1024),
    }

    def __post_init__(self) -> None:
        check_bounds(self)
        if self.bbox is not None and (len(self.bbox) != 6 or any(
                self.bbox[i] >= self.bbox[i + 3] for i in range(3))):
            raise ValueError(f"bbox must be [xmin, ymin, zmin, xmax, ymax, zmax] with min < max, got {self.bbox}")


@dataclass
class DepthView:
    """A depth map with its camera scaled to the map's resolution, as the consistency filter takes it
    (fusion and the pseudo-labels of the adapt stage)."""

    depth: torch.Tensor          # [h,w]
    K: torch.Tensor              # [3,3] at (h,w)
    cam_from_world: torch.Tensor  # [4,4]
    prepared: torch.Tensor | None = None  # [1,2,h,w] depth + validity for sampling
    confidence: torch.Tensor | None = None  # [h,w], for the free-space test (None: every depth trusted)

    def __post_init__(self) -> None:
        if self.prepared is None:
            from ..geometry.consistency import prepare_depth

            self.prepared = prepare_depth(self.depth)

    def trusted(self, min_confidence: float) -> torch.Tensor:
        """[1,2,h,w] the depth where the confidence is above ``min_confidence`` (0 elsewhere) + validity."""
        if self.confidence is None:
            return self.prepared
        import torch

        from ..geometry.consistency import prepare_depth

        return prepare_depth(torch.where(self.confidence > min_confidence, self.depth, 0.0))


def view_of(cam: PinholeCamera, depth: np.ndarray, confidence: np.ndarray | None = None) -> DepthView:
    """A depth map [h,w] (non-finite or <= 0 = none) with ``cam`` scaled to the map's size and its
    confidence [h,w] if given; a map whose aspect cannot belong to the camera's image is refused."""
    import torch

    cam.check_map_size(depth.shape)
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
    conf = None
    if confidence is not None:
        if confidence.shape != depth.shape:
            raise InputError(f"confidence map is {confidence.shape[1]}x{confidence.shape[0]} but depth map is "
                             f"{depth.shape[1]}x{depth.shape[0]}")
        conf = torch.from_numpy(np.nan_to_num(confidence, nan=0.0).astype(np.float32))
    return DepthView(torch.from_numpy(depth), torch.from_numpy(cam.K_at(*depth.shape)),
                     torch.from_numpy(cam.cam_from_world), confidence=conf)


def load_view(ws: Workspace, cameras: dict[str, PinholeCamera], name: str,
              with_confidence: bool = False) -> DepthView | None:
    """The depth map of ``name`` with its camera at the map's size (and its confidence map); None without
    map or camera."""
    path = ws.depth_path(name)
    if not path.is_file() or name not in cameras:
        return None
    depth = load_map(path)
    conf = _load_confidence(ws, name, depth.shape) if with_confidence else None
    return view_of(cameras[name], depth, conf)


def workspace_mask(ws: Workspace, name: str, shape: tuple[int, int]) -> np.ndarray | None:
    """The object mask [h,w] bool of image ``name`` at a map's size; None without masks (``--masks``)."""
    if not ws.has_masks:
        return None
    path = ws.mask_path(name)
    if not path.is_file():
        raise InputError(f"no mask {path} for image {name} although the sfm stage staged masks; rerun sfm "
                         "with --overwrite")
    return load_mask(path, shape)


def load_colors(path: Path, shape: tuple[int, int]) -> np.ndarray:
    """Image [h,w,3] uint8 RGB resized to a map's size (area interpolation)."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"cannot read image {path}; fusion colours points from OUT/images")
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if img.shape[:2] != shape:
        img = cv2.resize(img, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
    return img


@dataclass
class FusedView:
    """Result of filtering one reference: kept points plus per-step counts and the final mask."""

    xyz: np.ndarray       # [N,3] float32 world
    colors: np.ndarray    # [N,3] uint8
    normals: np.ndarray   # [N,3] float32 world
    confidence: np.ndarray  # [N] float32
    views: np.ndarray     # [N] uint8, 1 + agreeing sources
    counts: dict[str, int]
    mask: np.ndarray      # [h,w] bool, final kept pixels
    min_views: int        # views required after capping (static) or lowest level (dynamic)
    spread: np.ndarray    # [N] float32, relative std of the fused depths (reference + agreeing sources)
    depth: np.ndarray     # [N] float32, fused depth in the reference camera
    footprint: float      # one depth-map pixel's footprint at depth 1 (1 / focal length in map pixels)


def filter_reference(ref: DepthView, conf: np.ndarray, sources: list[DepthView], cfg: FuseConfig,
                      colors: np.ndarray | None = None, mask: np.ndarray | None = None) -> FusedView:
    """Filter and fuse one reference depth map against its source maps (see module docstring)."""
    import torch

    from ..geometry.camera import backproject_pixels, transform_points
    from ..geometry.consistency import dynamic_keep, dynamic_levels, forward_backward, static_agreement
    from ..geometry.normals import normals_from_depth
    from ..geometry.visibility import near_edges, sees_past

    depth = ref.depth
    h, w = depth.shape
    if conf.shape != (h, w):
        raise InputError(f"confidence map is {conf.shape[1]}x{conf.shape[0]} but depth map is {w}x{h}")
    if mask is not None and mask.shape != (h, w):
        raise InputError(f"mask is {mask.shape[1]}x{mask.shape[0]} but depth map is {w}x{h}")
    mask_t = torch.from_numpy(np.ascontiguousarray(mask)) if mask is not None else None
    counts = {"pixels": int((depth > 0).sum())}
    conf_t = torch.from_numpy(np.nan_to_num(conf, nan=0.0))
    threshold = cfg.min_confidence
    if cfg.photometric == "mean" and counts["pixels"] > 0:
        threshold = max(threshold, float(conf_t[depth > 0].mean()))
    alive = (depth > 0) & (conf_t > threshold)
    counts["after_photometric"] = int(alive.sum())
    idx = torch.nonzero(alive.reshape(-1)).squeeze(1)
    d_ref = depth.reshape(-1)[idx]
    uv = torch.stack([(idx % w).to(depth.dtype), (idx // w).to(depth.dtype)], 1)
    world_from_ref = torch.linalg.inv(ref.cam_from_world.double())
    n_src = len(sources)
    depth_sum = d_ref.clone()
    agree = torch.zeros(len(idx), dtype=torch.int16)
    tight = torch.zeros(len(idx), dtype=torch.int16)
    pair = torch.zeros(len(idx), dtype=torch.bool)
    # for the point confidence: the relative depth differences of the agreeing sources (sum and sum of
    # squares; the reference counts as 0)
    rel_sum = torch.zeros_like(d_ref)
    rel_sq = torch.zeros_like(d_ref)
    seen_through = torch.zeros(len(idx), dtype=torch.int16)
    if cfg.geometric == "dynamic":
        levels = torch.arange(2, max(2, min(cfg.dynamic_max_level, n_src)) + 1)
        level_counts = torch.zeros((len(levels), len(idx)), dtype=torch.int16)
        loosest = float(cfg.dynamic_max_level)
    for src in sources:
        if len(idx) == 0:
            break
        src_from_ref = (src.cam_from_world.double() @ world_from_ref).float()
        rep = forward_backward(uv, d_ref, ref.K.float(), src.K.float(), src_from_ref, src.prepared)
        if cfg.geometric == "dynamic":
            level_counts += dynamic_levels(rep, levels, cfg.dynamic_px_per_level, cfg.dynamic_rel_per_level)
            ok = static_agreement(rep, loosest * cfg.dynamic_px_per_level, loosest * cfg.dynamic_rel_per_level)
        else:
            ok = static_agreement(rep, cfg.max_reproj_px, cfg.max_rel_depth)
            if cfg.tight_views:
                f = cfg.tight_factor
                tight += static_agreement(rep, f * cfg.max_reproj_px, f * cfg.max_rel_depth)
            if cfg.pair_factor:
                f = cfg.pair_factor
                pair |= static_agreement(rep, f * cfg.max_reproj_px, f * cfg.max_rel_depth)
        agree += ok
        depth_sum += torch.where(ok, rep.depth_back, torch.zeros_like(d_ref))
        rel = torch.where(ok, (rep.depth_back - d_ref) / d_ref, torch.zeros_like(d_ref))
        rel_sum += rel
        rel_sq += rel * rel
        if cfg.free_space_views:
            seen_through += sees_past(rep, src.trusted(cfg.min_confidence), cfg.free_space_margin)
    if cfg.geometric == "dynamic":
        need = int(levels[0]) if n_src >= 2 else 1
        keep = dynamic_keep(level_counts, levels) if n_src >= 2 else agree >= 1
    else:
        need = min(cfg.min_views, n_src) if n_src > 0 else 1
        keep = agree >= need
        if cfg.tight_views and cfg.tight_views < need:
            keep |= tight >= cfg.tight_views
        strict = keep.clone()
        keep |= pair
        if cfg.edge_px:
            confident = torch.where(alive, depth, torch.zeros_like(depth))
            jump = cfg.edge_jump or float("inf")
            quiet = mask_t if mask_t is not None and not cfg.edge_holes_in_mask else None
            at_edge = near_edges(confident, cfg.edge_px - 1, jump, quiet).reshape(-1)[idx]
            dropped = keep & at_edge & (~strict if cfg.edge_rule == "pair" else torch.ones_like(keep))
            counts["removed_at_edges"] = int(dropped.sum())
            keep &= ~dropped
    if cfg.free_space_views:
        dropped = keep & (seen_through >= cfg.free_space_views)
        counts["removed_free_space"] = int(dropped.sum())
        keep &= ~dropped
    if n_src == 0:
        keep = torch.zeros_like(keep)
    counts["after_geometric"] = int(keep.sum())
    n_fused = agree.to(depth_sum.dtype) + 1
    fused = depth_sum / n_fused
    spread = (rel_sq / n_fused - (rel_sum / n_fused) ** 2).clamp(min=0).sqrt()
    idx, fused, agree, uv = idx[keep], fused[keep], agree[keep], uv[keep]
    spread = spread[keep]

    world_from_ref = world_from_ref.float()
    xyz = transform_points(world_from_ref[None], backproject_pixels(uv, fused, ref.K)[None])[0]
    R = world_from_ref[:3, :3]
    final = torch.ones(len(idx), dtype=torch.bool)
    if mask_t is not None:
        final &= mask_t.reshape(-1)[idx]
    if cfg.bbox is not None:
        lo = torch.tensor(cfg.bbox[:3], dtype=xyz.dtype)
        hi = torch.tensor(cfg.bbox[3:], dtype=xyz.dtype)
        final &= ((xyz >= lo) & (xyz <= hi)).all(1)
    counts["after_mask_bbox"] = int(final.sum())
    idx, xyz, agree = idx[final], xyz[final], agree[final]
    spread, fused = spread[final], fused[final]

    normals_cam, _ = normals_from_depth(depth, ref.K.float())
    normals = normals_cam.reshape(-1, 3)[idx] @ R.T
    out_mask = np.zeros(h * w, bool)
    out_mask[idx.numpy()] = True
    idx_np = idx.numpy()
    col = colors.reshape(-1, 3)[idx_np] if colors is not None else np.full((len(idx_np), 3), 128, np.uint8)
    return FusedView(xyz.numpy().astype(np.float32), col, normals.numpy().astype(np.float32),
                     conf.reshape(-1)[idx_np].astype(np.float32),
                     np.minimum(agree.numpy() + 1, 255).astype(np.uint8), counts, out_mask.reshape(h, w), need,
                     spread.numpy().astype(np.float32), fused.numpy().astype(np.float32),
                     float(2.0 / (ref.K[0, 0] + ref.K[1, 1])))


def _describe_empty(totals: dict[str, int], cfg: FuseConfig) -> str:
    if totals["pixels"] == 0:
        return "every depth map is empty (no pixel with depth > 0); check the depth stage output"
    if totals["after_photometric"] == 0:
        return (f"the photometric filter (fuse.min_confidence = {cfg.min_confidence}) removed every pixel; "
                "lower fuse.min_confidence")
    if totals["after_geometric"] == 0:
        what = (f"dynamic, levels up to {cfg.dynamic_max_level}" if cfg.geometric == "dynamic" else
                f"max_reproj_px = {cfg.max_reproj_px}, max_rel_depth = {cfg.max_rel_depth}, "
                f"min_views = {cfg.min_views}")
        return (f"the geometric filter ({what}) removed every pixel; the depth maps disagree between views: "
                "relax fuse.max_reproj_px / fuse.max_rel_depth or lower fuse.min_views")
    return ("the masks / object region / bounding box (--masks, --object, fuse.bbox) removed every point; "
            "check them")


def _encode_png(mask: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", mask.astype(np.uint8) * 255)
    if not ok:
        raise StageError("could not encode a filter mask as PNG")
    return buf.tobytes()


def run(ws: Workspace, cfg: FuseConfig) -> dict[str, Any]:
    """Filter and fuse every depth map of ``ws`` into ``ws.fused_ply_path``; returns the summary."""
    if cfg.num_threads > 0:
        import torch

        torch.set_num_threads(cfg.num_threads)
    from . import point_confidence as pconf
    from .fuse_filter import apply_min_point_confidence

    model = read_sparse_model(ws.sparse_dir, with_points=True)
    calibration = pconf.load_model()
    region = read_object_region(ws.object_region_path)
    in_region = region_test(region, model.cameras) if region is not None else None
    in_masks = silhouette_test(ws, model.cameras) if ws.has_masks else None
    if in_masks is not None and cfg.edge_px and cfg.geometric == "static":
        logger.info("fuse: object masks: %s", "unconfident pixels inside a mask border edges as without masks "
                    "(fuse.edge_holes_in_mask)" if cfg.edge_holes_in_mask else "the silhouette band follows the "
                    "masks' borders and depth jumps, not the unconfident patches inside a mask "
                    "(fuse.edge_holes_in_mask false)")
    views = read_views(ws.pairs_json_path)
    scale, scale_from = pconf.scene_scale(model.points), "the SfM points' 5-95 percentile box"
    if not np.isfinite(scale):
        scale, scale_from = float(np.median([v.depth_max for v in views.values()])), "the views' far depth"
    logger.info("fuse: point confidence: scene diagonal %.4g from %s (tau = %.4g)", scale, scale_from,
                pconf.TAU_SHARE * scale)
    tally = pconf.CurveTally()
    names = [n for n in views if ws.depth_path(n).is_file()]
    if not names:
        raise InputError(f"no depth maps in {ws.depth_dir}; run the depth stage first (mvs-recon depth OUT)")
    missing = [n for n in names if n not in model.cameras]
    if missing:
        raise InputError(f"depth map(s) for {missing[0]} (and {len(missing) - 1} more) have no camera in "
                         f"{ws.sparse_dir}; the sparse model and depth maps do not match")
    # each source map is read from disk about once
    cache = LRUCache(lambda n: load_view(ws, model.cameras, n, with_confidence=cfg.free_space_views > 0),
                     cfg.cache_maps)
    totals = dict.fromkeys(STEPS, 0)
    if in_masks is not None:
        totals["outside_masks"] = 0
    if in_region is not None:
        totals["outside_object"] = 0
    per_image: dict[str, dict[str, Any]] = {}
    notes: list[str] = []
    lowered: dict[str, int] = {}
    without = len(views) - len(names)
    if without:
        notes.append(f"{without} image(s) of the view selection have no depth map; they are skipped")
    with PointPlyWriter(ws.fused_ply_path, scalars={"confidence": "float32", "views": "uint8",
                                                    "point_confidence": "float32"},
                        comments=ply_comments(read_frame(ws.frame_json_path))) as writer:
        for name in progress(names, desc="fuse"):
            ref = cache.get(name)
            conf = _load_confidence(ws, name, tuple(ref.depth.shape))
            listed = views[name].sources[: cfg.max_sources or None]
            sources = [(s, cache.get(s)) for s in listed]
            absent = [s for s, v in sources if v is None]
            sources = [v for _, v in sources if v is not None]
            if absent:
                notes.append(f"{name}: {len(absent)} source(s) without depth map skipped")
            if cfg.geometric == "static" and 0 < len(sources) < cfg.min_views:
                notes.append(f"{name}: only {len(sources)} source(s); min_views lowered to {len(sources)}")
                lowered[name] = len(sources)
            if not sources:
                notes.append(f"{name}: no source view with a depth map; image contributes no points")
            shape = tuple(ref.depth.shape)
            colors = load_colors(ws.images_dir / name, shape)
            mask = workspace_mask(ws, name, shape)
            res = filter_reference(ref, conf, sources, cfg, colors, mask)
            if in_masks is not None:
                res = _crop(res, in_masks(res.xyz), "outside_masks")
            if in_region is not None:
                res = _crop(res, in_region(res.xyz), "outside_object")
            calibrated = calibration.predict(res.confidence, res.views, res.spread, res.depth, res.footprint, scale)
            tally.add(calibrated)
            writer.append(res.xyz, res.colors, res.normals, confidence=res.confidence, views=res.views,
                          point_confidence=calibrated)
            if cfg.write_masks:
                write_bytes_atomic(ws.filter_mask_path(name), _encode_png(res.mask))
            for k, n in res.counts.items():
                totals[k] = totals.get(k, 0) + n
            per_image[name] = {**res.counts, "sources": len(sources), "min_views": res.min_views}
            logger.info("fuse: %s: %d px -> photometric %d -> geometric %d -> mask/bbox %d (%d sources)",
                        name, *(res.counts[k] for k in STEPS), len(sources))
        if totals["after_mask_bbox"] == 0:
            raise StageError(f"fusion kept no point: {_describe_empty(totals, cfg)}")
    # an earlier fusion's cloud, now stale
    ws.fused_unfiltered_ply_path.unlink(missing_ok=True)
    curve = tally.rows()
    logger.info("fuse: point confidence: mean %.5f (the expected share within tau); %s", curve[0]["expected_precision"],
                ", ".join(f">= {r['threshold']:g} keeps {100 * r['kept']:.1f}% (expected precision "
                          f"{r['expected_precision']:.4f})" for r in curve if r["threshold"] in (0.99, 0.999)))
    point_filter = apply_min_point_confidence(ws, cfg.min_point_confidence)
    for note in notes:
        logger.info("fuse: note: %s", note)
    if lowered:
        logger.warning("fuse: %d of %d image(s) have fewer source depth maps than min_views = %d (as few as %d); "
                       "their min_views is lowered to the sources they have, so their points are checked against "
                       "fewer views (expect more noise)", len(lowered), len(names), cfg.min_views,
                       min(lowered.values()))
    logger.info("fuse: total %d px -> photometric %d -> geometric %d -> mask/bbox %d points in %s",
                *(totals[k] for k in STEPS), ws.fused_ply_path)
    if in_masks is not None:
        logger.info("fuse: object masks: %d points that a framing view sees outside its mask were cut (%.1f%% of "
                    "those the filters kept in their own image's mask)", totals["outside_masks"],
                    100 * totals["outside_masks"] / max(1, totals["outside_masks"] + totals["after_mask_bbox"]
                                                        + totals.get("outside_object", 0)))
    if in_region is not None:
        logger.info("fuse: object region: %d points outside it were cut (%.1f%% of those the filters kept)",
                    totals["outside_object"], 100 * totals["outside_object"] / max(1, totals["outside_object"]
                                                                                  + totals["after_mask_bbox"]))
    for key, why in (("removed_at_edges", f"in the {cfg.edge_px} px band along the edges of the confident depth "
                                          f"({cfg.edge_rule})"),
                     ("removed_free_space", f"seen through by >= {cfg.free_space_views} source(s)")):
        if key in totals:
            logger.info("fuse: the geometric step removed %d point(s) %s", totals[key], why)
    return {"points": point_filter.get("kept", totals["after_mask_bbox"]), "totals": totals, "images": per_image,
            "notes": notes, "point_confidence": {"scene_scale": round(scale, 6), "scale_from": scale_from,
                                                 "model": pconf.MODEL_NAME, "curve": curve},
            "point_filter": point_filter,
            "masks": ws.has_masks, "object_region": region is not None,
            "min_views_lowered": lowered,
            "ply": str(ws.fused_ply_path), "geometric": cfg.geometric}


def silhouette_test(ws: Workspace, cameras: dict[str, PinholeCamera]):
    """``inside(points [N,3]) -> [N] bool``: inside the object mask of every image that frames the point
    (the visual hull of the masks): a point near a silhouette whose depth mixes the object with what is
    behind it lies inside its own image's mask but outside another view's."""
    from ..geometry.object_region import mask_misses

    cams = [c for _, c in sorted(cameras.items()) if ws.mask_path(c.name).is_file()]
    masks = [load_mask(ws.mask_path(c.name), (c.height, c.width)) for c in cams]
    K = np.stack([c.K for c in cams])
    T = np.stack([c.cam_from_world for c in cams])
    return lambda points: mask_misses(points, K, T, masks) == 0


def _crop(res: FusedView, keep: np.ndarray, why: str) -> FusedView:
    """``res`` without the points where ``keep`` [N] is False (counted as ``why``; the filter mask
    keeps them: it marks what the depth filters kept)."""
    counts = {**res.counts, "after_mask_bbox": int(keep.sum()), why: int((~keep).sum()) + res.counts.get(why, 0)}
    return FusedView(res.xyz[keep], res.colors[keep], res.normals[keep], res.confidence[keep], res.views[keep],
                     counts, res.mask, res.min_views, res.spread[keep], res.depth[keep],
                     res.footprint)


def _load_confidence(ws: Workspace, name: str, shape: tuple[int, int]) -> np.ndarray:
    path = ws.conf_path(name)
    if not path.is_file():
        raise InputError(f"confidence map {path} is missing; rerun the depth stage")
    conf = load_map(path)
    if conf.shape != shape:
        raise InputError(f"confidence map of {name} is {conf.shape[1]}x{conf.shape[0]} but its depth "
                         f"map is {shape[1]}x{shape[0]}; rerun the depth stage")
    return conf


def _refresh(ws: Workspace, cfg: FuseConfig, summary: dict[str, Any]) -> dict[str, Any]:
    from .fuse_filter import refresh

    return refresh(ws, cfg, summary)


STAGE = Stage("fuse", FuseConfig, run, summary="points kept per filter step, per image and in total",
              outputs=lambda ws: [ws.fused_ply_path], volatile=("num_threads", "cache_maps"),
              refresh=_refresh, refresh_keys=("min_point_confidence",))
