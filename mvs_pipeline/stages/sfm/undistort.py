"""Undistortion of an SfM model and its photos to PINHOLE cameras, the input of the depth stages.

pycolmap chooses each undistorted camera (COLMAP's ``UndistortCamera``: the largest view without
blank borders, at most ``max_image_size``) and the model's 2D points move with it as in COLMAP's
undistorter; the photos are warped here, with one remap table per camera, on a few threads, and
written by OpenCV. pycolmap's ``undistort_images`` spent most of its time in its PNG encoder and in a
camera-model call per pixel.

Shapes: H, W the undistorted image's rows and columns.
"""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ...errors import StageError
from ...io.masks import read_mask, resize_mask, write_mask
from ...log import logger, progress
from ...workspace import stem

PREFILTER_SCALE = 1.5
"""From this reduction (photo size / undistorted size) the photo is warped at its own size and then
area-averaged; below it, one bilinear warp (as COLMAP's undistorter: the same pixels)."""


def pinhole_params(width: int, height: int, fx: float, fy: float, cx: float, cy: float, scale: float
                   ) -> tuple[int, int, np.ndarray]:
    """A PINHOLE camera resampled by ``scale``: (width, height, params [4] fx fy cx cy), the same rays
    through the same image edges (COLMAP's convention: the top-left pixel's centre is (0.5, 0.5)).

    >>> pinhole_params(400, 300, 500.0, 500.0, 200.0, 150.0, 2.0)[:2]
    (800, 600)
    """
    w, h = max(1, round(width * scale)), max(1, round(height * scale))
    sx, sy = w / width, h / height
    return w, h, np.array([fx * sx, fy * sy, cx * sx, cy * sy])


def undistortion_maps(distorted, fx: float, fy: float, cx: float, cy: float, width: int, height: int,
                      band_rows: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """Where each pixel of a PINHOLE image (``width`` x ``height``, fx fy cx cy) samples the image of
    the pycolmap camera ``distorted``: ``(map_x, map_y)``, float32 [H, W] each, in cv2.remap's pixel
    indices (COLMAP pixel coordinates minus 0.5). Computed in bands of ``band_rows`` rows, so the
    float64 rays of a 24 MP photo (0.6 GB at once) never exist together."""
    map_x = np.empty((height, width), np.float32)
    map_y = np.empty((height, width), np.float32)
    u = np.arange(width, dtype=np.float64) + 0.5
    for r0 in range(0, height, max(1, band_rows)):
        r1 = min(height, r0 + max(1, band_rows))
        uu, vv = np.meshgrid(u, np.arange(r0, r1, dtype=np.float64) + 0.5)
        rays = np.stack([(uu.ravel() - cx) / fx, (vv.ravel() - cy) / fy, np.ones(uu.size)], axis=1)
        src = np.asarray(distorted.img_from_cam(rays, check_cheirality=False), dtype=np.float64) - 0.5
        map_x[r0:r1] = src[:, 0].reshape(r1 - r0, width)
        map_y[r0:r1] = src[:, 1].reshape(r1 - r0, width)
    return map_x, map_y


class MapsInUse:
    """The remap tables of the cameras whose photos are being warped: a camera's are built when its
    first photo needs them and dropped after its last one, so only the cameras of the photos in flight
    hold tables (a folder where each photo has its own camera held them all at once: about 15 MB a
    camera at 1600x1200, 7.7 GB for 500). Thread-safe; each camera's tables are built once.

    >>> maps = MapsInUse(lambda cid: f"maps of {cid}", {1: 2, 2: 1})
    >>> maps.get(1), maps.get(1), maps.live
    ('maps of 1', 'maps of 1', 1)
    >>> maps.release(1); maps.live, maps.built
    (1, 1)
    >>> maps.release(1); maps.live, maps.peak
    (0, 1)
    """

    def __init__(self, build: Callable[[int], Any], uses: dict[int, int]) -> None:
        self._build, self._left = build, dict(uses)
        self._maps: dict[int, Any] = {}
        self._guard = threading.Lock()
        self._building = {cid: threading.Lock() for cid in uses}
        self.built = self.peak = 0

    @property
    def live(self) -> int:
        """Cameras whose tables are held now."""
        return len(self._maps)

    def get(self, camera_id: int) -> Any:
        """The tables of ``camera_id`` (built on first use)."""
        with self._building[camera_id]:
            with self._guard:
                if camera_id in self._maps:
                    return self._maps[camera_id]
            maps = self._build(camera_id)
            with self._guard:
                self._maps[camera_id] = maps
                self.built += 1
                self.peak = max(self.peak, len(self._maps))
            return maps

    def release(self, camera_id: int) -> None:
        """One photo of ``camera_id`` is done (warped or failed): its tables go after the last one."""
        with self._guard:
            self._left[camera_id] -= 1
            if self._left[camera_id] <= 0:
                self._maps.pop(camera_id, None)


def undistort_model(rec, options) -> dict[int, tuple[object, object]]:
    """Replace every camera of the pycolmap Reconstruction ``rec`` (in place) by its undistorted
    PINHOLE camera for ``options`` (pycolmap.UndistortCameraOptions), moving each image's 2D points
    with it. Returns ``{camera_id: (distorted camera, undistorted camera)}``."""
    import pycolmap

    cameras = {}
    for camera_id in list(rec.cameras):
        distorted = pycolmap.Camera(rec.cameras[camera_id].todict())  # a copy: the entry is replaced
        undistorted = pycolmap.undistort_camera(options, distorted)
        undistorted.camera_id = camera_id
        rec.cameras[camera_id] = undistorted
        cameras[camera_id] = (distorted, undistorted)
    for image_id in rec.images:
        image = rec.images[image_id]
        if image.num_points2D() == 0:
            continue
        distorted, undistorted = cameras[image.camera_id]
        xy = np.array([p.xy for p in image.points2D], dtype=np.float64)
        rays = np.asarray(distorted.cam_from_img(xy), dtype=np.float64)
        moved = np.asarray(undistorted.img_from_cam(np.column_stack([rays, np.ones(len(rays))]),
                                                    check_cheirality=False), dtype=np.float64)
        for point, new_xy in zip(image.points2D, moved, strict=True):
            point.xy = new_xy
    return cameras


def undistorted_cameras(rec, max_image_size: int) -> dict[str, list[float]]:
    """The PINHOLE parameters (fx, fy, cx, cy) each registered image of ``rec`` gets when undistorted
    (``rec`` is not changed)."""
    import pycolmap

    options = pycolmap.UndistortCameraOptions()
    options.max_image_size = max_image_size
    params = {cid: [float(p) for p in pycolmap.undistort_camera(options, rec.cameras[cid]).params]
              for cid in rec.cameras}
    return {rec.images[i].name: params[rec.images[i].camera_id] for i in rec.reg_image_ids()}


def undistort_images(model: Path, image_dir: Path, out_dir: Path, max_image_size: int,
                     threads: int | None = None, names: list[str] | None = None,
                     mask_dir: Path | None = None) -> int:
    """Undistort the COLMAP model in ``model`` and its registered images (read from ``image_dir``):
    PINHOLE images into ``out_dir/images`` (same names, PNG stays PNG, JPEG at quality 100) and the
    model into ``out_dir/sparse``, on ``threads`` threads (None or < 1: one per core, up to 8).
    ``names``: write only these images (photos added to a model whose other images are undistorted
    already). With ``mask_dir`` (masks ``<name>.png`` of the photos' pixels) each mask is warped the
    same way (nearest neighbour, nothing kept outside the photo) into ``out_dir/masks/<stem>.png``.
    Returns the number of images written."""
    import cv2
    import pycolmap

    from ...runtime.resources import in_threads

    rec = pycolmap.Reconstruction(str(model))
    logger.info("sfm: undistorting %d images to PINHOLE (max image size %d)",
                rec.num_reg_images() if names is None else len(names), max_image_size)
    options = pycolmap.UndistortCameraOptions()
    options.max_image_size = max_image_size
    cameras = undistort_model(rec, options)

    def build(camera_id: int) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
        distorted, undistorted = cameras[camera_id]
        fx, fy, cx, cy = (float(p) for p in undistorted.params)
        size = w, h = int(undistorted.width), int(undistorted.height)
        scale = min(distorted.width / w, distorted.height / h)
        if scale >= PREFILTER_SCALE:  # warped at the photo's size, then area-averaged: no aliasing
            w, h, (fx, fy, cx, cy) = pinhole_params(w, h, fx, fy, cx, cy, scale)
        return (*undistortion_maps(distorted, fx, fy, cx, cy, w, h), size)

    camera_of = {rec.images[i].name: rec.images[i].camera_id for i in rec.reg_image_ids()}
    # a camera's photos one after the other: its tables are built once and dropped after its last photo
    order = sorted(camera_of if names is None else set(names) & set(camera_of), key=lambda n: (camera_of[n], n))
    maps = MapsInUse(build, Counter(camera_of[n] for n in order))
    (out_dir / "images").mkdir(parents=True, exist_ok=True)

    def one(name: str) -> None:
        try:
            warp(name)
        finally:
            maps.release(camera_of[name])

    def warp(name: str) -> None:
        image = cv2.imread(str(image_dir / name), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        if image is None:
            raise StageError(f"cannot read {image_dir / name} to undistort it; rerun the sfm stage with --overwrite")
        map_x, map_y, size = maps.get(camera_of[name])
        out = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        if out.shape[1::-1] != size:
            out = cv2.resize(out, size, interpolation=cv2.INTER_AREA)
        target = out_dir / "images" / name
        target.parent.mkdir(parents=True, exist_ok=True)
        # JPEG at quality 100 as COLMAP's undistorter wrote it: these images are read by every later stage
        params = [cv2.IMWRITE_JPEG_QUALITY, 100] if target.suffix.lower() in (".jpg", ".jpeg") else []
        if not cv2.imwrite(str(target), out, params):
            raise StageError(f"cannot write {target} (disk full?)")
        if mask_dir is not None:
            _undistort_mask(mask_dir / f"{name}.png", out_dir / "masks" / f"{stem(name)}.png", map_x, map_y, size)

    for _ in progress(in_threads(one, order, threads), desc="sfm: undistort", total=len(order)):
        pass
    (out_dir / "sparse").mkdir(parents=True, exist_ok=True)
    rec.write(str(out_dir / "sparse"))
    logger.debug("sfm: undistortion tables built for %d camera(s), at most %d held at once", maps.built, maps.peak)
    return len(order)


def _undistort_mask(src: Path, target: Path, map_x: np.ndarray, map_y: np.ndarray, size: tuple[int, int]) -> None:
    """A staged mask warped like its photo (nearest neighbour; 0 outside the photo), at ``size`` (w, h)."""
    import cv2

    mask = read_mask(src)
    if mask is None:
        raise StageError(f"cannot read the staged mask {src}; rerun the sfm stage with --overwrite")
    out = cv2.remap(mask.astype(np.uint8), map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=0) > 0
    write_mask(target, resize_mask(out, (size[1], size[0])))
