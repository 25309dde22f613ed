"""SIFT features of the staged photos into the COLMAP database (``OUT/sfm/database.db``), resumable
per small batch."""

from __future__ import annotations

import os
from pathlib import Path

from ...log import logger, progress
from ...workspace import Workspace
from .cameras import CameraGroup
from .colmap import colmap_log, set_options
from .config import SfmConfig


def extract(ws: Workspace, cfg: SfmConfig, staged: Path, names: list[str], groups: list[CameraGroup]) -> None:
    """Import the images, one camera per group of ``groups`` (:mod:`.cameras`; the groups in order of
    their first name, each in name order, so database ids, hence mapping, do not depend on how a run
    was interrupted), with the group's EXIF focal length as the camera's prior where pycolmap found
    none; then SIFT per small batch (progress bar; finished batches are kept)."""
    import pycolmap

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = cfg.camera_model
    if ws.sfm_masks_dir.is_dir():  # COLMAP's convention: <mask_path>/<image name>.png, black = no features
        reader.mask_path = str(ws.sfm_masks_dir)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = cfg.feature_max_image_size
    extraction.sift.max_num_features = cfg.max_num_features
    extraction.num_threads = cfg.num_threads
    extraction.use_gpu = False
    set_options(extraction, cfg.extraction, "sfm.extraction")
    mode = pycolmap.CameraMode.SINGLE if len(groups) == 1 else pycolmap.CameraMode.PER_IMAGE
    if not ws.database_path.is_file():
        pycolmap.Database.open(str(ws.database_path)).close()
    known, done = _database_images(ws.database_path)
    singles = [g.names[0] for g in groups if len(g.names) == 1 and g.names[0] not in known]
    calls = [(g.names, pycolmap.CameraMode.SINGLE) for g in groups if len(g.names) > 1]
    calls += [(singles, pycolmap.CameraMode.PER_IMAGE)] if singles else []
    for members, call_mode in sorted(calls, key=lambda c: c[0][0]):
        missing = [n for n in members if n not in known]
        if not missing:
            continue
        reader.existing_camera_id = -1
        if call_mode == pycolmap.CameraMode.SINGLE and len(missing) < len(members):
            reader.existing_camera_id = _camera_of(ws.database_path, next(n for n in members if n in known))
        with colmap_log(ws.colmap_log_path):
            pycolmap.import_images(ws.database_path, staged, call_mode, missing, reader)
    _set_focal_priors(ws.database_path, groups)
    reader.existing_camera_id = -1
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


def _camera_of(database: Path, name: str) -> int:
    import pycolmap

    db = pycolmap.Database.open(str(database))
    try:
        return int(next(im.camera_id for im in db.read_all_images() if im.name == name))
    finally:
        db.close()


def _set_focal_priors(database: Path, groups: list[CameraGroup]) -> None:
    """Give each group's camera its EXIF focal length (in pixels of the staged photo) as a prior
    where pycolmap found none itself (re-encoded, resized or HEIC photos lose the tags it reads)."""
    import pycolmap

    wanted = {g.names[0]: g for g in groups if g.focal_px}
    if not wanted:
        return
    db = pycolmap.Database.open(str(database))
    try:
        camera_of = {im.name: im.camera_id for im in db.read_all_images()}
        for name, group in wanted.items():
            if name not in camera_of:
                continue
            camera = db.read_camera(camera_of[name])
            if camera.has_prior_focal_length:
                continue
            for index in camera.focal_length_idxs():
                camera.params[index] = group.focal_px
            camera.has_prior_focal_length = True
            db.update_camera(camera)
            logger.info("sfm: camera %d (%s, %d photos): focal length %.1f px from EXIF", camera.camera_id,
                        group.device or "unknown device", len(group.names), group.focal_px)
    finally:
        db.close()
