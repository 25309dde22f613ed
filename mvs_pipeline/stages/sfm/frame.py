"""The output frame of SfM: the mapped model (``OUT/sfm/model``, COLMAP's arbitrary frame and scale)
turned so that z points up and scaled to metres where something says how, before undistortion, so
that every later stage and file is in that frame (``OUT/sfm/aligned``, described by
``OUT/sfm/frame.json``: :mod:`mvs_pipeline.io.frame`).

Decisions, in order (:func:`decide_frame`, pure numpy; :func:`align` applies it to the model):

* **scale**: ``sfm.scale_distance`` (two photos' camera centres ``METRES`` apart) when given; else the
  photos' EXIF GPS when at least 3 registered photos carry a fix with altitude and a robust similarity
  of their camera centres to the fixes (local east-north-up metres, RANSAC, outliers rejected) is well
  determined: the fixes not on a line, the scale's estimated error below ``sfm.gps_max_scale_error``;
  else none (a warning says why), the unit stays unknown.
* **up**: from the cameras' x axes (:func:`~mvs_pipeline.geometry.georef.level_up`: photos are held
  level, whatever their pitch) and, with GPS, from the fit's vertical, merged by their uncertainties.
* **origin and heading**: with GPS the east-north-up frame at the mean fix (x east, y north); without,
  the median sparse point, heading as SfM left it.

Shapes: N registered photos, P sparse points.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ...errors import InputError
from ...geometry.georef import (
    angle_deg,
    combine_up,
    enu_from_geodetic,
    level_up,
    robust_similarity,
    rotation_between,
    spread,
    tilt_uncertainty_deg,
)
from ...io.frame import describe_frame, read_frame, write_frame
from ...log import logger

MIN_GPS_FIXES = 3
"""Fewest registered photos with a GPS fix that may scale the model (a similarity needs 3 points)."""
GPS_RANSAC_M = 10.0
"""First RANSAC inlier distance for GPS fixes: phones' fixes are off by 2-5 m, outliers by tens."""
GPS_THRESHOLD_RANGE_M = (0.5, 10.0)
"""The inlier distance then adapts to the fit: 2.5x the inliers' median residual (a 3D Gaussian's
99th percentile is 2.2x its median), within this range."""
CAMERA_UP_FLOOR_DEG = 0.05
"""Least uncertainty granted to the cameras' up (SfM's own rotation error)."""
UNLEVEL_ROLL_DEG = 15.0
"""Cameras whose x axes leave the level plane by more than this (rms) were not held level: their up is
flagged as uncertain."""


@dataclass(frozen=True)
class FrameOptions:
    """The sfm options this module reads (see :class:`~mvs_pipeline.stages.sfm.config.SfmConfig`)."""

    frame: str = "auto"
    gps: bool = True
    gps_max_scale_error: float = 0.05
    scale_distance: tuple[str, str, float] | None = None

    @classmethod
    def from_config(cls, cfg: Any) -> FrameOptions:
        from .inputs import staged_name

        d = cfg.scale_distance
        return cls(cfg.frame, cfg.gps, cfg.gps_max_scale_error,
                   (staged_name(str(d[0])), staged_name(str(d[1])), float(d[2])) if d else None)


def check_scale_distance(scale_distance: list | None, names: list[str]) -> None:
    """A ``sfm.scale_distance`` naming a photo that is not among ``names`` (the photos found, or the
    video frames) is one clear error before any work; a photo's staged name (``a.jpg`` for ``a.heic``)
    counts too."""
    from .inputs import staged_name

    if not scale_distance:
        return
    known = set(names) | {staged_name(n) for n in names}
    for name in scale_distance[:2]:
        if str(name) not in known:
            from ...config import nearest

            hint = nearest(str(name), sorted(known))
            raise InputError(f"--scale-distance: no photo named {name!r}"
                             + (f" (did you mean {hint!r}?)" if hint else "")
                             + f"; give two of the {len(known)} photos' names, e.g. {sorted(known)[0]!r}")


def decide_frame(names: list[str], centres: np.ndarray, world_from_cam: np.ndarray, points: np.ndarray,
                 gps: dict[str, tuple[float, float, float | None]], opts: FrameOptions) -> dict[str, Any]:
    """The output frame of a model: ``names`` [N] of its registered photos, their camera ``centres``
    [N,3] and rotations ``world_from_cam`` [N,3,3], its sparse ``points`` [P,3], the EXIF ``gps`` fixes
    by photo name (lat, lon, alt or None). Returns the frame.json record (:mod:`mvs_pipeline.io.frame`),
    its ``world_from_sfm`` as lists."""
    centres = np.asarray(centres, np.float64).reshape(-1, 3)
    world_from_cam = np.asarray(world_from_cam, np.float64).reshape(-1, 3, 3)
    if len(names) != len(centres) or len(centres) != len(world_from_cam) or len(names) == 0:
        raise ValueError(f"decide_frame: {len(names)} names, {len(centres)} centres, {len(world_from_cam)} rotations")
    if opts.frame == "sfm":
        return {"unit": "unknown", "up": "unknown", "scale_source": "none", "scale_uncertainty": None,
                "up_source": "none", "up_uncertainty_deg": None, "world_from_sfm": _sim(1.0, np.eye(3), np.zeros(3)),
                "gps": None, "distance": None, "cameras": None, "warnings": [], "note": "sfm.frame is 'sfm'"}
    warnings: list[str] = []
    up_cam, roll = level_up(world_from_cam)
    # each tilt axis is fixed by about half the cameras' x axes: sqrt(2) / sqrt(N) of the roll
    sigma_cam = max(roll * np.sqrt(2.0 / len(names)), CAMERA_UP_FLOOR_DEG)
    cameras = {"up_in_sfm": up_cam.tolist(), "roll_rms_deg": round(roll, 3), "uncertainty_deg": round(sigma_cam, 4)}
    if roll > UNLEVEL_ROLL_DEG:
        warnings.append(f"the photos were not held level (roll {roll:.0f} deg rms): up from the cameras is uncertain")
    centre = np.median(points, axis=0) if len(points) else centres.mean(0)

    gps_fit, gps_record = (None, None)
    if opts.gps:
        gps_fit, gps_record = _gps_fit(names, centres, gps, opts, warnings)
    if opts.scale_distance is not None:
        if gps_fit is not None:
            gps_record["note"] = "not used: sfm.scale_distance sets the scale"
            gps_fit = None
        return _distance_frame(names, centres, centre, up_cam, sigma_cam, cameras, gps_record, opts, warnings)
    if gps_fit is None:
        R = rotation_between(up_cam, np.array([0.0, 0, 1]))
        return {"unit": "unknown", "up": "+z", "scale_source": "none", "scale_uncertainty": None,
                "up_source": "cameras", "up_uncertainty_deg": round(sigma_cam, 4),
                "world_from_sfm": _sim(1.0, R, -R @ centre), "gps": gps_record, "distance": None, "cameras": cameras,
                "warnings": warnings}

    fit, enu, idx, sigma_gps = gps_fit
    up_gps = fit.R.T @ np.array([0.0, 0, 1])  # the fixes' vertical, in the SfM frame
    up = combine_up(np.stack([up_cam, up_gps]), np.array([sigma_cam, sigma_gps]))
    R = rotation_between(fit.R @ up, np.array([0.0, 0, 1])) @ fit.R  # ENU heading, levelled
    inl = idx[fit.inliers]
    t = enu[fit.inliers].mean(0) - fit.scale * R @ centres[inl].mean(0)
    residuals = np.linalg.norm(fit.scale * centres[idx] @ R.T + t - enu, axis=1)
    sigma_up = 1.0 / np.sqrt(1.0 / sigma_cam ** 2 + 1.0 / sigma_gps ** 2)
    gps_record.update({"rms_m": round(float(np.sqrt(np.mean(residuals[fit.inliers] ** 2))), 3),
                       "residuals_m": {names[i]: round(float(r), 3) for i, r in zip(idx, residuals, strict=True)},
                       "up_in_sfm": up_gps.tolist(), "up_uncertainty_deg": round(sigma_gps, 4),
                       "angle_to_cameras_up_deg": round(angle_deg(up_gps, up_cam), 3)})
    apart = angle_deg(up_gps, up_cam)
    if apart > max(3 * np.hypot(sigma_gps, sigma_cam), 2.0):
        warnings.append(f"the GPS vertical and the cameras' up differ by {apart:.0f} deg (more than their "
                        f"uncertainties, {sigma_gps:.2g} and {sigma_cam:.2g} deg): up follows the "
                        f"{'GPS' if sigma_gps < sigma_cam else 'cameras'}")
    return {"unit": "metre", "up": "+z", "scale_source": "gps",
            "scale_uncertainty": round(float(fit.scale_uncertainty(centres[idx])), 5),
            "up_source": "gps+cameras", "up_uncertainty_deg": round(float(sigma_up), 4),
            "world_from_sfm": _sim(fit.scale, R, t), "gps": gps_record, "distance": None, "cameras": cameras,
            "warnings": warnings}


def _gps_fit(names, centres, gps, opts: FrameOptions, warnings: list[str]):
    """The robust similarity of camera centres to GPS (or None, with a warning why) and the record."""
    with_gps = [i for i, n in enumerate(names) if gps.get(n)]
    idx = np.array([i for i in with_gps if gps[names[i]][2] is not None], int)
    record: dict[str, Any] = {"with_gps": len(with_gps), "registered": len(names),
                              "without_altitude": len(with_gps) - len(idx), "used": 0, "outliers": []}
    if not with_gps:
        return None, None
    if len(idx) < MIN_GPS_FIXES:
        no_alt = record["without_altitude"]
        warnings.append(f"GPS on only {len(idx)} of {len(names)} registered photos"
                        + (f" ({no_alt} more without altitude)" if no_alt else "")
                        + f": no scale from GPS (needs {MIN_GPS_FIXES} fixes)")
        record["rejected"] = "too few fixes"
        return None, record
    fixes = np.array([gps[names[i]] for i in idx], np.float64)
    origin = tuple(float(v) for v in fixes.mean(0))
    enu = enu_from_geodetic(fixes[:, 0], fixes[:, 1], fixes[:, 2], origin=origin)
    record["origin"] = {"lat": origin[0], "lon": origin[1], "alt_m": origin[2], "frame": "east-north-up"}
    src = centres[idx]
    fit = robust_similarity(src, enu, threshold=GPS_RANSAC_M)
    if fit.inliers.sum() >= MIN_GPS_FIXES:
        lo, hi = GPS_THRESHOLD_RANGE_M
        threshold = float(np.clip(2.5 * np.median(fit.residuals[fit.inliers]), lo, hi))
        fit = robust_similarity(src, enu, threshold=threshold)
        record["inlier_threshold_m"] = round(threshold, 3)
    record["used"] = int(fit.inliers.sum())
    record["outliers"] = [names[i] for i in idx[~fit.inliers]]
    record["rms_m"] = round(fit.rms, 3)
    ext = spread(enu[fit.inliers]) if fit.inliers.sum() else np.zeros(3)
    record["spread_m"] = [round(float(v), 3) for v in ext]
    sigma_axis = fit.sigma_axis
    rel = fit.scale_uncertainty(src)
    why = None
    if fit.inliers.sum() < MIN_GPS_FIXES:
        why = f"fewer than {MIN_GPS_FIXES} fixes agree with the camera positions"
    elif ext[1] < 2 * sigma_axis or ext[1] < 1e-3:
        why = (f"the fixes lie nearly on a line ({ext[0]:.1f} m by {ext[1]:.1f} m rms, GPS residual "
               f"{sigma_axis:.1f} m per axis)")
    elif rel > opts.gps_max_scale_error:
        why = (f"the fixes spread {ext[0]:.1f} m for a GPS error of {sigma_axis:.1f} m per axis: scale error "
               f"+-{100 * rel:.1f} % > sfm.gps_max_scale_error {100 * opts.gps_max_scale_error:g} %")
    if why:
        warnings.append(f"GPS on {len(idx)} photos not used for the scale: {why}")
        record["rejected"] = why
        return None, record
    return (fit, enu, idx, tilt_uncertainty_deg(sigma_axis, float(ext[1]), int(fit.inliers.sum()))), record


def _distance_frame(names, centres, centre, up_cam, sigma_cam, cameras, gps_record, opts, warnings) -> dict:
    a, b, metres = opts.scale_distance
    record = {"images": [a, b], "metres": metres}
    R = rotation_between(up_cam, np.array([0.0, 0, 1]))
    where = {n: i for i, n in enumerate(names)}
    missing = [n for n in (a, b) if n not in where]
    d = float(np.linalg.norm(centres[where[a]] - centres[where[b]])) if not missing else 0.0
    if missing or d <= 1e-12 or metres <= 0:
        why = (f"{' and '.join(missing)} not registered" if missing else
               "the two photos were taken from the same place" if d <= 1e-12 else "the distance is not positive")
        warnings.append(f"sfm.scale_distance not used: {why}; the unit stays unknown")
        record["rejected"] = why
        return {"unit": "unknown", "up": "+z", "scale_source": "none", "scale_uncertainty": None,
                "up_source": "cameras", "up_uncertainty_deg": round(sigma_cam, 4),
                "world_from_sfm": _sim(1.0, R, -R @ centre), "gps": gps_record, "distance": record,
                "cameras": cameras, "warnings": warnings}
    s = metres / d
    record["sfm_distance"] = d
    return {"unit": "metre", "up": "+z", "scale_source": "distance", "scale_uncertainty": None,
            "up_source": "cameras", "up_uncertainty_deg": round(sigma_cam, 4),
            "world_from_sfm": _sim(s, R, -s * R @ centre), "gps": gps_record, "distance": record,
            "cameras": cameras, "warnings": warnings,
            "note": "the scale is as exact as the distance given and the two camera centres"}


def _sim(s: float, R: np.ndarray, t: np.ndarray) -> dict[str, Any]:
    return {"scale": float(s), "rotation": np.asarray(R, float).tolist(), "translation": np.asarray(t, float).tolist()}


def model_arrays(rec) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """(names [N], centres [N,3], world_from_cam [N,3,3], points [P,3]) of a pycolmap Reconstruction."""
    names, centres, rotations = [], [], []
    for image_id in sorted(rec.reg_image_ids()):
        image = rec.image(image_id)
        T = np.asarray(image.cam_from_world().matrix(), np.float64)
        names.append(image.name)
        rotations.append(T[:, :3].T)
        centres.append(-T[:, :3].T @ T[:, 3])
    points = np.array([p.xyz for p in rec.points3D.values()], np.float64).reshape(-1, 3)
    return names, np.array(centres).reshape(-1, 3), np.array(rotations).reshape(-1, 3, 3), points


def align(ws, cfg, rec, exifs: dict | None = None) -> dict[str, Any]:
    """Decide the frame of the mapped model ``rec`` (pycolmap Reconstruction of OUT/sfm/model, left as
    it is) from its cameras, its points and the photos' EXIF (``exifs``: PhotoExif by staged name),
    write the transformed model to OUT/sfm/aligned and the decision to OUT/sfm/frame.json, log it.
    Returns the frame record."""

    from .inputs import write_model_atomic

    names, centres, rotations, points = model_arrays(rec)
    gps = {n: e.gps for n, e in (exifs or {}).items() if e is not None and e.gps}
    frame = decide_frame(names, centres, rotations, points, gps, FrameOptions.from_config(cfg))
    aligned = _transformed(rec, frame["world_from_sfm"])
    write_frame(ws.frame_json_path, frame)
    write_model_atomic(aligned, ws.sfm_aligned_dir)
    _log(frame)
    return frame


def _transformed(rec, sim: dict[str, Any]):
    """A copy of the pycolmap Reconstruction ``rec`` moved by the similarity record ``sim``."""
    import pycolmap

    out = pycolmap.Reconstruction(rec)
    out.transform(pycolmap.Sim3d(sim["scale"], pycolmap.Rotation3d(np.asarray(sim["rotation"])),
                                 np.asarray(sim["translation"])))
    return out


def realign(ws, rec):
    """Write the changed model ``rec`` (OUT/sfm/model's frame, e.g. after photos were added) to
    OUT/sfm/aligned through the similarity OUT/sfm/frame.json recorded, so the old cameras stay where
    every later stage saw them. Returns the folder to undistort from: OUT/sfm/aligned, or OUT/sfm/model
    for a workspace made before frames were recorded."""
    from .inputs import write_model_atomic

    if not ws.frame_json_path.is_file():
        return ws.sfm_model_dir
    write_model_atomic(_transformed(rec, read_frame(ws.frame_json_path)["world_from_sfm"]), ws.sfm_aligned_dir)
    return ws.sfm_aligned_dir


def _log(frame: dict[str, Any]) -> None:
    g = frame.get("gps") or {}
    if g.get("with_gps"):
        logger.info("sfm: GPS: %d of %d registered photos have a fix (%d without altitude); %d used, %d outliers%s%s",
                    g["with_gps"], g["registered"], g["without_altitude"], g.get("used", 0), len(g.get("outliers", [])),
                    f" ({', '.join(g['outliers'][:5])}{' ...' if len(g['outliers']) > 5 else ''})" if g.get("outliers")
                    else "", f", rms residual {g['rms_m']:.2f} m" if "rms_m" in g else "")
    cams = frame.get("cameras") or {}
    if cams:
        logger.info("sfm: cameras' up from their x axes: roll %.2f deg rms%s", cams["roll_rms_deg"],
                    f"; GPS vertical {g['angle_to_cameras_up_deg']:.2f} deg from it" if "angle_to_cameras_up_deg" in g
                    else "")
    for w in frame.get("warnings", []):
        logger.warning("sfm: %s", w)
    logger.info("sfm: frame: %s (scale %.6g; OUT/sfm/frame.json)", describe_frame(frame),
                frame["world_from_sfm"]["scale"])

