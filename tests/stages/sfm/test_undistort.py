"""Undistortion of a model and its photos: the same cameras, 2D points and pixels as pycolmap's own
undistorter, a progress bar, and an area-averaged warp for much smaller outputs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from frame_fixtures import blob_points, ring_cameras, write_model

from mvs_pipeline.errors import StageError
from mvs_pipeline.stages.sfm import undistort


def distorted_model(tmp_path, model: str, params_of, size=(160, 120), n=3, ext="png"):
    """A COLMAP model of ``n`` ring cameras whose camera is replaced by ``model`` with ``params_of(f, cx, cy)``,
    and smooth textured photos of ``size`` (width, height)."""
    import pycolmap

    cams = ring_cameras(n=n, step_deg=15, ext=ext)
    write_model(tmp_path / "model", cams, blob_points(200))
    rec = pycolmap.Reconstruction(str(tmp_path / "model"))
    for cam in list(rec.cameras.values()):
        f, cx, cy = cam.params[0], cam.params[2], cam.params[3]
        s = size[0] / cam.width
        rec.cameras[cam.camera_id] = pycolmap.Camera(model=model, width=size[0], height=size[1],
                                                     params=params_of(f * s, cx * s, cy * s), camera_id=cam.camera_id)
    if size[0] != cams[0].width:
        for image_id in rec.images:
            for point in rec.images[image_id].points2D:
                point.xy = point.xy * (size[0] / cams[0].width)
    rec.write(str(tmp_path / "model"))
    rng = np.random.default_rng(0)
    (tmp_path / "photos").mkdir()
    for cam in cams:
        noise = rng.integers(0, 255, size=(size[1] // 4, size[0] // 4, 3), dtype=np.uint8)
        cv2.imwrite(str(tmp_path / "photos" / cam.name), cv2.resize(noise, size, interpolation=cv2.INTER_CUBIC))
    return [c.name for c in cams]


@pytest.mark.parametrize("model, params_of, ext", [
    ("SIMPLE_RADIAL", lambda f, cx, cy: [f, cx, cy, 0.08], "png"),
    ("OPENCV", lambda f, cx, cy: [f, 1.02 * f, cx + 3, cy - 2, -0.06, 0.02, 0.001, -0.002], "png"),
    ("SIMPLE_RADIAL", lambda f, cx, cy: [f, cx, cy, 0.08], "jpg"),
])
def test_same_cameras_points_and_pixels_as_pycolmap(tmp_path, model, params_of, ext):
    import pycolmap

    names = distorted_model(tmp_path, model, params_of, ext=ext)
    options = pycolmap.UndistortCameraOptions()
    options.max_image_size = 160
    pycolmap.undistort_images(tmp_path / "ref", tmp_path / "model", tmp_path / "photos", undistort_options=options)
    assert undistort.undistort_images(tmp_path / "model", tmp_path / "photos", tmp_path / "ours", 160) == len(names)
    ref = pycolmap.Reconstruction(str(tmp_path / "ref" / "sparse"))
    ours = pycolmap.Reconstruction(str(tmp_path / "ours" / "sparse"))
    for camera_id, cam in ref.cameras.items():
        assert ours.cameras[camera_id].model_name == "PINHOLE"
        assert (ours.cameras[camera_id].width, ours.cameras[camera_id].height) == (cam.width, cam.height)
        np.testing.assert_allclose(ours.cameras[camera_id].params, cam.params)
    moved = 0.0
    for image_id in ref.reg_image_ids():
        a = np.array([p.xy for p in ref.images[image_id].points2D])
        b = np.array([p.xy for p in ours.images[image_id].points2D])
        np.testing.assert_allclose(b, a, atol=1e-6)
        before = np.array([p.xy for p in pycolmap.Reconstruction(str(tmp_path / "model")).images[image_id].points2D])
        moved = max(moved, float(np.abs(b - before).max()))
    assert moved > 0.5  # the distortion moved the points
    for name in names:
        a = cv2.imread(str(tmp_path / "ref" / "images" / name)).astype(int)
        b = cv2.imread(str(tmp_path / "ours" / "images" / name)).astype(int)
        assert a.shape == b.shape
        # OpenCV's bilinear weights are fixed point; JPEG: both at quality 100, other encoders
        assert np.abs(a - b).max() <= (2 if ext == "png" else 6) and np.abs(a - b).mean() < 0.5


def test_a_much_smaller_output_is_area_averaged(tmp_path):
    """A 4x smaller output samples the whole photo (not every 4th pixel): it matches the full-size
    undistortion shrunk by area averaging, where one bilinear warp aliases fine texture."""
    names = distorted_model(tmp_path, "SIMPLE_RADIAL", lambda f, cx, cy: [f, cx, cy, 0.05], size=(640, 480))
    for name in names:  # fine texture: one-pixel noise
        noise = np.random.default_rng(1).integers(0, 255, size=(480, 640, 3), dtype=np.uint8)
        cv2.imwrite(str(tmp_path / "photos" / name), noise)
    undistort.undistort_images(tmp_path / "model", tmp_path / "photos", tmp_path / "full", 640)
    undistort.undistort_images(tmp_path / "model", tmp_path / "photos", tmp_path / "small", 160)
    full = cv2.imread(str(tmp_path / "full" / "images" / names[0])).astype(float)
    small = cv2.imread(str(tmp_path / "small" / "images" / names[0])).astype(float)
    assert max(small.shape[:2]) == 160
    shrunk = cv2.resize(full, small.shape[1::-1], interpolation=cv2.INTER_AREA)
    inner = (slice(4, -4), slice(4, -4))
    assert np.abs(small - shrunk)[inner].mean() < 4
    assert small[inner].std() < 0.5 * full.std()  # averaged noise, not point samples of it


def test_undistortion_has_a_progress_bar(tmp_path, monkeypatch):
    names = distorted_model(tmp_path, "SIMPLE_RADIAL", lambda f, cx, cy: [f, cx, cy, 0.05])
    steps = []

    def fake_progress(items, desc, total=None, unit="img"):
        for item in items:
            steps.append((desc, total))
            yield item

    monkeypatch.setattr(undistort, "progress", fake_progress)
    undistort.undistort_images(tmp_path / "model", tmp_path / "photos", tmp_path / "out", 160)
    assert steps == [("sfm: undistort", len(names))] * len(names)


def test_a_missing_photo_is_an_error(tmp_path):
    names = distorted_model(tmp_path, "SIMPLE_RADIAL", lambda f, cx, cy: [f, cx, cy, 0.05])
    (tmp_path / "photos" / names[1]).unlink()
    with pytest.raises(StageError, match="cannot read"):
        undistort.undistort_images(tmp_path / "model", tmp_path / "photos", tmp_path / "out", 160)


def test_doctests_of_the_undistortion_and_the_png_check():
    import doctest

    from mvs_pipeline.stages.sfm import inputs

    for module in (undistort, inputs):
        result = doctest.testmod(module)
        assert result.attempted > 0 and result.failed == 0, module.__name__


def test_masks_are_warped_with_their_photos_by_nearest_neighbour(tmp_path):
    """A mask that is the photo's own bright pixels stays the undistorted photo's bright pixels: the
    same warp, 0/255 only, nothing kept outside the photo."""
    from mvs_pipeline.io.masks import read_mask, resize_mask, write_mask
    from mvs_pipeline.workspace import stem

    names = distorted_model(tmp_path, "SIMPLE_RADIAL", lambda f, cx, cy: [f, cx, cy, 0.2])
    v, u = np.mgrid[0:120, 0:160]
    disc = (u - 120) ** 2 + (v - 90) ** 2 < 30 ** 2  # near a corner, where the distortion moves it
    for n in names:
        cv2.imwrite(str(tmp_path / "photos" / n), np.repeat(disc[..., None] * np.uint8(255), 3, axis=2))
        write_mask(tmp_path / "masks" / f"{n}.png", disc)
    undistort.undistort_images(tmp_path / "model", tmp_path / "photos", tmp_path / "out", 160,
                               mask_dir=tmp_path / "masks")
    for n in names:
        image = cv2.imread(str(tmp_path / "out" / "images" / n), cv2.IMREAD_GRAYSCALE)
        mask = read_mask(tmp_path / "out" / "masks" / f"{stem(n)}.png")
        assert mask.shape == image.shape
        assert set(np.unique(cv2.imread(str(tmp_path / "out" / "masks" / f"{stem(n)}.png"), -1))) <= {0, 255}
        warped = image > 127
        assert warped.sum() > 1000 and (mask != warped).sum() < 0.05 * warped.sum()  # edge pixels only
        unwarped = resize_mask(disc, mask.shape)  # what a mask only resized, not warped, would be
        assert (unwarped != warped).sum() > 2 * (mask != warped).sum()


def test_tables_are_held_only_for_the_cameras_in_flight(tmp_path, monkeypatch):
    """One camera per photo (a folder of mixed photos): each camera's remap tables are built once, when
    its photo is warped, and dropped after it, so no more cameras hold tables at once than photos are
    warped at once (all of them were built before the first photo before)."""
    import threading
    import weakref

    import pycolmap

    names = distorted_model(tmp_path, "SIMPLE_RADIAL", lambda f, cx, cy: [f, cx, cy, 0.05], n=8)
    assert len(pycolmap.Reconstruction(str(tmp_path / "model")).cameras) == len(names) == 8
    real = undistort.undistortion_maps
    lock, built, live = threading.Lock(), [], {"now": 0, "peak": 0}

    def dropped() -> None:
        with lock:
            live["now"] -= 1

    def tracked(distorted, *args, **kwargs):
        map_x, map_y = real(distorted, *args, **kwargs)
        with lock:
            built.append(distorted.camera_id)
            live["now"] += 1
            live["peak"] = max(live["peak"], live["now"])
        weakref.finalize(map_x, dropped)
        return map_x, map_y

    monkeypatch.setattr(undistort, "undistortion_maps", tracked)
    assert undistort.undistort_images(tmp_path / "model", tmp_path / "photos", tmp_path / "out", 160, threads=2) == 8
    assert sorted(built) == sorted(set(built)) and len(built) == 8  # each camera's tables built once
    assert live["peak"] <= 2  # the two photos being warped
    assert live["now"] == 0  # nothing kept after the stage
    assert sorted(p.name for p in (tmp_path / "out" / "images").iterdir()) == sorted(names)


def test_tables_in_bands_are_the_same_as_at_once(tmp_path):
    import pycolmap

    cam = pycolmap.Camera(model="OPENCV", width=160, height=120,
                          params=[150.0, 152.0, 81.0, 58.0, -0.06, 0.02, 0.001, -0.002])
    whole = undistort.undistortion_maps(cam, 148.0, 149.0, 80.0, 60.0, 160, 120, band_rows=1000)
    banded = undistort.undistortion_maps(cam, 148.0, 149.0, 80.0, 60.0, 160, 120, band_rows=7)
    for a, b in zip(whole, banded, strict=True):
        assert a.shape == (120, 160) and a.dtype == np.float32
        np.testing.assert_array_equal(a, b)
    assert np.ptp(whole[0] - np.arange(160)) > 1  # the distortion moves the samples
