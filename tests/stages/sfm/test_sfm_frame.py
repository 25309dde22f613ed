"""The output frame of SfM: up from level cameras, metres from EXIF GPS (on all, some or too few photos,
with outliers) or from a known distance, and the one-line error for a distance naming no photo."""

from __future__ import annotations

import numpy as np
import pytest

from mvs_pipeline.errors import InputError
from mvs_pipeline.geometry.georef import angle_deg, geodetic_from_enu, rotation_between
from mvs_pipeline.geometry.lookat import look_at
from mvs_pipeline.io.frame import describe_frame, ply_comments, read_frame, write_frame
from mvs_pipeline.stages.sfm.frame import FrameOptions, check_scale_distance, decide_frame

ORIGIN = (46.5197, 6.6323, 380.0)


def capture(n: int = 30, radius: float = 30.0, seed: int = 0, roll_deg: float = 0.5, arc: float = 2 * np.pi):
    """A ring of photos at 20-30 m height looking down at a 50 m scene (true frame: ENU metres), and the
    same cameras in an SfM frame (scale 0.037, turned, moved): names, true centres [N,3], SfM centres
    [N,3], SfM world_from_cam [N,3,3], SfM points [P,3], and the SfM-from-true similarity."""
    rng = np.random.default_rng(seed)
    names = [f"IMG_{i:04d}.jpg" for i in range(n)]
    angles = np.linspace(0, arc, n, endpoint=arc < 2 * np.pi)
    eyes = np.stack([radius * np.cos(angles), radius * np.sin(angles), rng.uniform(20, 30, n)], 1)
    R_true = np.stack([look_at(e, np.array([0, 0, 2.0]), roll=np.radians(rng.normal(0, roll_deg)))[:3, :3].T
                       for e in eyes])
    s0 = 0.037
    R0 = rotation_between(np.array([0, 0, 1.0]), np.array([0.2, -0.9, -0.3])) @ rotation_between(
        np.array([1.0, 0, 0]), np.array([0.6, 0.8, 0]))
    t0 = np.array([1.5, -2.0, 0.7])
    points_true = np.column_stack([rng.uniform(-25, 25, 500), rng.uniform(-25, 25, 500), rng.uniform(0, 8, 500)])
    return (names, eyes, s0 * eyes @ R0.T + t0, R0 @ R_true, s0 * points_true @ R0.T + t0, (s0, R0, t0))


def to_output(frame: dict, x: np.ndarray) -> np.ndarray:
    sim = frame["world_from_sfm"]
    return sim["scale"] * x @ np.asarray(sim["rotation"]).T + np.asarray(sim["translation"])


def output_up(frame: dict, sfm_from_true) -> np.ndarray:
    """The true up (+z of the true frame) in the output frame."""
    R = np.asarray(frame["world_from_sfm"]["rotation"])
    return R @ sfm_from_true[1] @ np.array([0, 0, 1.0])


def gps_of(names, eyes, noise_m: float, seed: int = 1, which=None, outliers=()):
    """EXIF-like fixes (lat, lon, alt) of the photos ``which`` (default all), each off by ``noise_m`` in a
    random direction, the ``outliers`` (indices) 40 m off."""
    rng = np.random.default_rng(seed)
    err = rng.normal(size=eyes.shape)
    err *= noise_m / np.linalg.norm(err, axis=1, keepdims=True)
    for i in outliers:
        err[i] = [40.0, -25.0, 10.0]
    lla = geodetic_from_enu(eyes + err + [100.0, -50.0, 0.0], ORIGIN)
    which = range(len(names)) if which is None else which
    return {names[i]: tuple(float(v) for v in lla[i]) for i in which}


def scale_error(frame, sfm_from_true) -> float:
    return frame["world_from_sfm"]["scale"] * sfm_from_true[0] - 1.0


def test_up_from_level_cameras_without_gps():
    """No GPS: the cameras' x axes (held level, 0.5 deg roll, all pitched down 35-45 deg) give up within
    0.5 deg; the mean camera -y would lean by the pitch on an arc."""
    names, eyes, centres, rotations, points, truth = capture(arc=np.radians(120))
    frame = decide_frame(names, centres, rotations, points, {}, FrameOptions())
    assert frame["unit"] == "unknown" and frame["scale_source"] == "none" and frame["up"] == "+z"
    assert frame["up_source"] == "cameras" and frame["gps"] is None
    assert angle_deg(output_up(frame, truth), [0, 0, 1]) < 0.5
    assert 0.2 < frame["cameras"]["roll_rms_deg"] < 1.0
    assert frame["world_from_sfm"]["scale"] == 1.0
    # origin at the median sparse point
    assert np.abs(to_output(frame, np.median(points, axis=0)[None])).max() < 1e-9
    ups = -rotations[:, :, 1].mean(0)
    assert angle_deg(np.asarray(frame["world_from_sfm"]["rotation"]) @ ups, [0, 0, 1]) > 10  # what it avoids


def test_gps_on_every_photo_with_noise_and_outliers():
    """Fixes 4 m off on 40 photos around a 50 m scene, two fixes 40 m off: metres within 3 standard
    errors (the fit's own, about 1.2 % here), the two outliers named, the residual about the noise, up
    within 0.5 deg, x east."""
    names, eyes, centres, rotations, points, truth = capture(n=40)
    gps = gps_of(names, eyes, 4.0, outliers=(3, 17))
    frame = decide_frame(names, centres, rotations, points, gps, FrameOptions())
    assert frame["unit"] == "metre" and frame["scale_source"] == "gps" and frame["up_source"] == "gps+cameras"
    assert sorted(frame["gps"]["outliers"]) == [names[3], names[17]] and frame["gps"]["used"] == 38
    assert 2.5 < frame["gps"]["rms_m"] < 5.5
    assert abs(scale_error(frame, truth)) < 3 * frame["scale_uncertainty"] < 0.05
    assert 0.008 < frame["scale_uncertainty"] < 0.02
    assert angle_deg(output_up(frame, truth), [0, 0, 1]) < 0.5
    east = np.asarray(frame["world_from_sfm"]["rotation"]) @ truth[1] @ np.array([1.0, 0, 0])
    assert angle_deg(east, [1, 0, 0]) < 3
    # camera positions land on their (true) ENU positions around the mean fix
    out = to_output(frame, centres)
    assert np.sqrt(np.mean(np.sum((out - out.mean(0) - (eyes - eyes.mean(0))) ** 2, 1))) < 1.0
    assert "GPS (38 of 40 fixes, 2 outliers" in describe_frame(frame)


def test_gps_on_some_photos_is_used_when_well_spread():
    names, eyes, centres, rotations, points, truth = capture(n=30)
    frame = decide_frame(names, centres, rotations, points, gps_of(names, eyes, 0.5, which=[0, 8, 15, 22]),
                         FrameOptions())
    assert frame["scale_source"] == "gps" and frame["gps"]["with_gps"] == 4 and frame["gps"]["used"] == 4
    assert abs(scale_error(frame, truth)) < 0.02


@pytest.mark.parametrize("which, why", [([0, 9], "GPS on only 2 of 30"),
                                        ([0, 1, 2], "nearly on a line")])
def test_gps_on_too_few_or_bunched_photos_warns_and_gives_no_scale(which, why):
    names, eyes, centres, rotations, points, truth = capture(n=30)
    frame = decide_frame(names, centres, rotations, points, gps_of(names, eyes, 3.0, which=which), FrameOptions())
    assert frame["unit"] == "unknown" and frame["scale_source"] == "none" and frame["up_source"] == "cameras"
    assert any(why in w for w in frame["warnings"]), frame["warnings"]
    assert frame["world_from_sfm"]["scale"] == 1.0
    assert angle_deg(output_up(frame, truth), [0, 0, 1]) < 0.5


def test_gps_too_noisy_for_its_spread_gives_no_scale():
    """Photos taken standing in one spot (3 m apart) with fixes 4 m off: no scale, the reason said."""
    names, eyes, centres, rotations, points, truth = capture(n=20, radius=1.5)
    frame = decide_frame(names, centres, rotations, points, gps_of(names, eyes, 4.0), FrameOptions())
    assert frame["scale_source"] == "none"
    assert any("sfm.gps_max_scale_error" in w or "line" in w for w in frame["warnings"]), frame["warnings"]


def test_gps_off_and_fixes_without_altitude():
    names, eyes, centres, rotations, points, truth = capture(n=12)
    gps = gps_of(names, eyes, 2.0)
    assert decide_frame(names, centres, rotations, points, gps, FrameOptions(gps=False))["scale_source"] == "none"
    no_alt = {n: (lat, lon, None) for n, (lat, lon, _) in gps.items()}
    frame = decide_frame(names, centres, rotations, points, no_alt, FrameOptions())
    assert frame["scale_source"] == "none" and frame["gps"]["without_altitude"] == 12
    assert any("without altitude" in w for w in frame["warnings"])


def test_known_distance_sets_the_scale_before_gps():
    names, eyes, centres, rotations, points, truth = capture(n=20)
    metres = float(np.linalg.norm(eyes[2] - eyes[11]))
    opts = FrameOptions(scale_distance=(names[2], names[11], metres))
    frame = decide_frame(names, centres, rotations, points, gps_of(names, eyes, 3.0), opts)
    assert frame["unit"] == "metre" and frame["scale_source"] == "distance"
    assert abs(scale_error(frame, truth)) < 1e-9
    assert frame["gps"]["note"].startswith("not used")
    out = to_output(frame, centres)
    assert np.linalg.norm(out[2] - out[11]) == pytest.approx(metres)
    assert angle_deg(output_up(frame, truth), [0, 0, 1]) < 0.5
    # a photo named but not registered: a warning, the unit unknown, the run goes on
    frame = decide_frame(names[1:], centres[1:], rotations[1:], points, {},
                         FrameOptions(scale_distance=(names[0], names[11], metres)))
    assert frame["unit"] == "unknown" and any("not registered" in w for w in frame["warnings"])


def test_scale_distance_naming_no_photo_is_one_clear_error():
    names = ["a.jpg", "b.jpg", "IMG_1.HEIC"]
    check_scale_distance(["a.jpg", "IMG_1.jpg", 2.0], names)  # a HEIC photo by its staged name
    check_scale_distance(None, names)
    with pytest.raises(InputError, match=r"no photo named 'c\.jpg' \(did you mean") as exc:
        check_scale_distance(["c.jpg", "b.jpg", 2.0], names)
    assert "\n" not in str(exc.value)


def test_sfm_frame_keeps_the_model_as_mapped():
    names, eyes, centres, rotations, points, truth = capture(n=8)
    frame = decide_frame(names, centres, rotations, points, {}, FrameOptions(frame="sfm"))
    assert frame["up"] == "unknown" and np.allclose(to_output(frame, centres), centres)


def test_frame_file_round_trip_and_ply_comments(tmp_path):
    names, eyes, centres, rotations, points, truth = capture(n=20)
    frame = decide_frame(names, centres, rotations, points, gps_of(names, eyes, 3.0), FrameOptions())
    write_frame(tmp_path / "frame.json", frame)
    back = read_frame(tmp_path / "frame.json")
    assert back["version"] == 1 and back["unit"] == "metre" and back["world_from_sfm"] == frame["world_from_sfm"]
    assert read_frame(tmp_path / "missing.json")["unit"] == "unknown"
    assert ply_comments(back)[:2] == ["unit metre", "up +z"]


def test_align_writes_the_turned_model_and_its_frame(tmp_path):
    """On a COLMAP model (world +y up, arbitrary units) with exact GPS of 10x its centres: the model in
    OUT/sfm/aligned has its cameras at their ENU metres about the mean fix and z up; OUT/sfm/model is
    left as it was."""
    import pycolmap
    from frame_fixtures import blob_points, ring_cameras, write_model

    from mvs_pipeline.io.photos import PhotoExif
    from mvs_pipeline.stages.sfm.config import SfmConfig
    from mvs_pipeline.stages.sfm.frame import align, model_arrays
    from mvs_pipeline.workspace import Workspace

    ws = Workspace(tmp_path / "ws")
    cams = ring_cameras(8, step_deg=40)
    write_model(ws.sfm_model_dir, cams, blob_points())
    rec = pycolmap.Reconstruction(str(ws.sfm_model_dir))
    names, centres, _, _ = model_arrays(rec)
    enu_from_model = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]) * 10  # y up -> z up, 10 m per unit
    enu = centres @ enu_from_model.T
    lla = geodetic_from_enu(enu, ORIGIN)
    exifs = {n: PhotoExif(gps=tuple(float(v) for v in lla[i])) for i, n in enumerate(names)}
    frame = align(ws, SfmConfig(), rec, exifs)
    assert frame["unit"] == "metre" and read_frame(ws.frame_json_path)["scale_source"] == "gps"
    out_names, out_centres, out_rot, _ = model_arrays(pycolmap.Reconstruction(str(ws.sfm_aligned_dir)))
    assert out_names == names
    assert np.abs(out_centres - (enu - enu.mean(0))).max() < 1e-3
    assert angle_deg(-out_rot[:, :, 1].mean(0), [0, 0, 1]) < 15  # cameras look slightly down: -y is near up
    assert np.allclose(model_arrays(pycolmap.Reconstruction(str(ws.sfm_model_dir)))[1], centres)
    assert not frame["warnings"]
    # fixes that put the sky below: the GPS vertical wins over 8 cameras, and the log says they disagree
    flipped = geodetic_from_enu(enu * [1, -1, -1], ORIGIN)
    exifs = {n: PhotoExif(gps=tuple(float(v) for v in flipped[i])) for i, n in enumerate(names)}
    frame = align(ws, SfmConfig(), rec, exifs)
    assert any("GPS vertical and the cameras' up differ by 180" in w for w in frame["warnings"]), frame["warnings"]
