"""Incremental or global mapping with pycolmap, keeping the largest model in ``OUT/sfm/model``, and the
mapper's options (the pruning of its global bundle adjustments included)."""

from __future__ import annotations

import shutil
from pathlib import Path

from ...errors import StageError
from ...log import logger
from ...workspace import Workspace
from . import inputs
from .colmap import CallbackProgress, colmap_log, set_options
from .config import MIN_REGISTERED, SfmConfig


def map_images(ws: Workspace, cfg: SfmConfig, staged: Path, num_images: int):
    """Incremental or global mapping of ``num_images`` photos; keeps the model with most registered
    images in OUT/sfm/model."""
    import pycolmap

    target = ws.sfm_model_dir
    if (target / "images.bin").is_file():
        logger.info("sfm: reusing the mapped model in %s", target)
        return pycolmap.Reconstruction(str(target))
    options = mapper_options(cfg, num_images)
    work = ws.sfm_dir / "models"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    if cfg.mapper == "global":
        logger.info("sfm: global mapping")
    else:
        pruned, why = prune_decision(cfg, num_images)
        logger.info("sfm: incremental mapping; global bundle adjustments with %s (%s)",
                    "the points needed to cover each image" if pruned else "every point", why)
    with colmap_log(ws.colmap_log_path):
        if cfg.mapper == "global":
            models = pycolmap.global_mapping(ws.database_path, staged, work, options)
        else:
            bar = CallbackProgress(num_images, "sfm: mapping (registered)")
            try:
                models = pycolmap.incremental_mapping(ws.database_path, staged, work, options,
                                                      initial_image_pair_callback=lambda: (bar(), bar()),
                                                      next_image_callback=bar)
            finally:
                bar.close()
    if not models:
        shutil.rmtree(work, ignore_errors=True)
        raise StageError(
            "SfM could not register any image pair (0 registered); the photos may not overlap or lack "
            "texture: take more overlapping photos, or try sfm.intrinsics: shared"
        )
    sizes = {k: r.num_reg_images() for k, r in models.items()}
    best = max(sizes, key=lambda k: (sizes[k], -k))
    if len(models) > 1:
        logger.warning("sfm: %d models (sizes %s); keeping the largest (%d images)", len(models),
                       sorted(sizes.values(), reverse=True), sizes[best])
    rec = models[best]
    inputs.write_model_atomic(rec, target)
    shutil.rmtree(work, ignore_errors=True)
    return rec


PRUNE_KEY = "mapper.ba_global_ignore_redundant_points3D"


def prune_decision(cfg: SfmConfig, num_images: int) -> tuple[bool, str]:
    """Whether the incremental mapper's global bundle adjustments keep only the points needed to cover
    each image, for ``num_images`` photos, and why (for the log): the pycolmap key in ``cfg.mapping``
    when given, else ``cfg.prune_global_ba`` (auto: from ``cfg.prune_min_images`` photos)."""
    if PRUNE_KEY in cfg.mapping:
        return bool(cfg.mapping[PRUNE_KEY]), f"sfm.mapping {PRUNE_KEY}"
    if cfg.prune_global_ba != "auto":
        return cfg.prune_global_ba == "always", f"sfm.prune_global_ba: {cfg.prune_global_ba}"
    pruned = num_images >= cfg.prune_min_images
    return pruned, (f"sfm.prune_global_ba: auto, {num_images} photos {'>=' if pruned else '<'} "
                    f"prune_min_images {cfg.prune_min_images}")


def mapper_options(cfg: SfmConfig, num_images: int = 0):
    """pycolmap options of ``cfg.mapper`` (CPU only) for ``num_images`` photos, with ``cfg.mapping``
    applied and checked (a key set there wins over the options this derives)."""
    import pycolmap

    if cfg.mapper == "global":
        options = pycolmap.GlobalPipelineOptions()
        options.mapper.num_threads = cfg.num_threads
        options.mapper.random_seed = cfg.seed
        options.mapper.global_positioning.use_gpu = False
        options.mapper.bundle_adjustment.ceres.use_gpu = False
    else:
        options = pycolmap.IncrementalPipelineOptions()
        options.mapper.ba_global_ignore_redundant_points3D = prune_decision(cfg, num_images)[0]
    options.num_threads = cfg.num_threads
    options.random_seed = cfg.seed
    options.min_model_size = MIN_REGISTERED
    set_options(options, cfg.mapping, "sfm.mapping")
    return options
