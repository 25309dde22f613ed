"""SIFT features of the staged photos into the COLMAP database (``OUT/sfm/database.db``), resumable
per small batch."""

from __future__ import annotations

import os
from pathlib import Path

from ...log import logger, progress
from ...workspace import Workspace
from .colmap import colmap_log, set_options
from .config import SfmConfig


def extract(ws: Workspace, cfg: SfmConfig, staged: Path, names: list[str], shared: bool) -> None:
    """Import the images in name order (so database ids, hence mapping, do not depend on how a run
    was interrupted), then SIFT per small batch (progress bar; finished batches are kept)."""
    import pycolmap

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = cfg.camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = cfg.feature_max_image_size
    extraction.sift.max_num_features = cfg.max_num_features
    extraction.num_threads = cfg.num_threads
    extraction.use_gpu = False
    set_options(extraction, cfg.extraction, "sfm.extraction")
    mode = pycolmap.CameraMode.SINGLE if shared else pycolmap.CameraMode.PER_IMAGE
    if not ws.database_path.is_file():
        pycolmap.Database.open(str(ws.database_path)).close()
    known, done = _database_images(ws.database_path)
    missing = [n for n in names if n not in known]
    if missing:
        if shared and known:
            reader.existing_camera_id = _first_camera_id(ws.database_path)
        with colmap_log(ws.colmap_log_path):
            pycolmap.import_images(ws.database_path, staged, mode, missing, reader)
    todo = [n for n in names if n not in done]
    if done:
        logger.info("sfm: features of %d image(s) already extracted, %d to go", len(names) - len(todo), len(todo))
    batch = max(8, 2 * (os.cpu_count() or 2))  # a call's set-up costs: 2 a call was 16 % slower than 8 (DTU)
    bar = progress(range(len(todo)), desc="sfm: features", total=len(todo))
    for start in range(0, len(todo), batch):
        chunk = todo[start:start + batch]
        with colmap_log(ws.colmap_log_path):
            pycolmap.extract_features(ws.database_path, staged, image_names=chunk, camera_mode=mode,
                                      reader_options=reader, extraction_options=extraction,
                                      device=pycolmap.Device.cpu)
        for _ in chunk:
            next(bar, None)
    for _ in bar:
        pass


def _database_images(database: Path) -> tuple[set[str], set[str]]:
    """Names of the images in the database, and of those whose features are extracted."""
    import pycolmap

    db = pycolmap.Database.open(str(database))
    try:
        images = db.read_all_images()
        return {im.name for im in images}, {im.name for im in images if db.exists_keypoints(im.image_id)}
    finally:
        db.close()


def _first_camera_id(database: Path) -> int | None:
    import pycolmap

    if not database.is_file():
        return None
    db = pycolmap.Database.open(str(database))
    try:
        cams = db.read_all_cameras()
        return int(cams[0].camera_id) if cams else None
    finally:
        db.close()
