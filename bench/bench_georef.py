"""Models in metres and upright (issue 38): renders with GPS written into their EXIF, SfM only.

A suite scene (``mvs_pipeline/data/suite_scenes.py``, default ``object-1``: objects on a ground, an
orbit with the suite's handheld roll of ~1 deg) is scaled so that its ground is ``--scene-m`` (50) metres
across; its frame is then a local east-north-up frame in metres. Each photo gets an EXIF GPS fix of its
true camera position, displaced in a random direction by 2-5 m (uniform), and ``--outliers`` fixes
30-60 m off (a multipath fix); then ``mvs-recon sfm`` runs with the default config. Measured:

* **scale**: the similarity from the output camera centres (OUT/sfm/sparse) to the true ones: its
  scale - 1 is the scale error (the output should already be in metres);
* **up**: the angle between the output's +z and the true up (that similarity's rotation of +z), and
  the same for the cameras' up alone and for the GPS vertical alone (from OUT/sfm/frame.json);
* **known distance**: the frame of the same mapped model (OUT/sfm/model) scaled by
  ``sfm.scale_distance`` between the two photos farthest apart, at their true distance, through the
  function the stage calls (``stages.sfm.frame.decide_frame``): its scale error.

    python bench/bench_georef.py                      # object-1, 48 photos; JSON into bench/results
    python bench/bench_georef.py --kind block --seed 3 --views 40 --keep /tmp/georef_ws

The render is cached under data/bench_georef (git-ignored). Times are only meaningful on a quiet machine.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from mvs_pipeline.geometry.georef import angle_deg, geodetic_from_enu  # noqa: E402
from mvs_pipeline.geometry.similarity import umeyama  # noqa: E402
from mvs_pipeline.io.colmap import load_reconstruction, read_sparse_model  # noqa: E402
from mvs_pipeline.io.frame import read_frame  # noqa: E402
from mvs_pipeline.pipeline import load_pipeline_config, open_workspace, run_stage  # noqa: E402
from mvs_pipeline.stages.sfm.frame import FrameOptions, decide_frame, model_arrays  # noqa: E402

ORIGIN = (47.3769, 8.5417, 408.0)
"""Where the scene is put on the globe (lat, lon, ellipsoidal height of its ground centre)."""


def render(kind: str, seed: int, views: int, cache: Path) -> dict:
    """Images (RGB uint8 [V,H,W,3]), cam_from_world [V,4,4] and the ground's half size (scene units) of
    the suite scene, rendered once into ``cache``."""
    path = cache / f"{kind}-{seed}-v{views}.npz"
    if path.is_file():
        data = np.load(path)
        return {k: data[k] for k in data.files}
    from mvs_pipeline.data.suite_scenes import SuiteRender, render_suite_scene

    t0 = time.perf_counter()
    scene = render_suite_scene(kind, seed, SuiteRender(views=views))
    verts = np.asarray(scene["mesh"].vertices)
    out = {"images": np.stack(scene["images"]), "cam_from_world": np.asarray(scene["cam_from_world"]),
           "extent": np.array(float(np.ptp(verts[:, :2], axis=0).max())),
           "render_s": np.array(time.perf_counter() - t0)}
    cache.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **out)
    tmp.replace(path)
    return out


def _dms(value: float) -> tuple[int, int, float]:
    v = abs(value)
    d = int(v)
    m = int((v - d) * 60)
    return d, m, (v - d - m / 60) * 3600


def write_photos(folder: Path, images: np.ndarray, fixes: np.ndarray) -> list[str]:
    """JPEGs (quality 95) with an EXIF GPS IFD holding ``fixes`` [V,3] (lat, lon, alt)."""
    from PIL import Image

    folder.mkdir(parents=True, exist_ok=True)
    names = []
    for i, (image, (lat, lon, alt)) in enumerate(zip(images, fixes, strict=True)):
        exif = Image.Exif()
        exif[0x8825] = {0: b"\x02\x03\x00\x00", 1: "N" if lat >= 0 else "S", 2: _dms(lat),
                        3: "E" if lon >= 0 else "W", 4: _dms(lon), 5: b"\x00" if alt >= 0 else b"\x01", 6: abs(alt)}
        name = f"DJI_{i:04d}.jpg"
        Image.fromarray(image).save(folder / name, quality=95, exif=exif)
        names.append(name)
    return names


def gps_fixes(true_enu: np.ndarray, noise: tuple[float, float], outliers: int, seed: int):
    """Fixes [V,3] (ENU metres) of the true positions: each off by U(noise) metres in a random direction,
    ``outliers`` of them 30-60 m off; and the outliers' indices."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=true_enu.shape)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    err = d * rng.uniform(*noise, size=(len(true_enu), 1))
    bad = rng.choice(len(true_enu), outliers, replace=False) if outliers else np.zeros(0, int)
    horizontal = d[bad] * [1, 1, 0.2]
    err[bad] = horizontal / np.linalg.norm(horizontal, axis=1, keepdims=True) * rng.uniform(30, 60, (len(bad), 1))
    return true_enu + err, bad


def compare(centres: dict[str, np.ndarray], truth: dict[str, np.ndarray]) -> dict:
    """Similarity from ``centres`` to ``truth`` (by name): its scale - 1, the angle it turns +z by, and
    the rms centre error after it (metres)."""
    names = sorted(set(centres) & set(truth))
    src = np.stack([centres[n] for n in names])
    dst = np.stack([truth[n] for n in names])
    s, R, t = umeyama(src, dst)
    res = np.linalg.norm(s * src @ R.T + t - dst, axis=1)
    return {"scale_error": s - 1.0, "up_error_deg": angle_deg(R @ [0, 0, 1.0], [0, 0, 1.0]),
            "heading_error_deg": float(np.degrees(np.arctan2(R[1, 0], R[0, 0]))),
            "rms_after_similarity_m": float(np.sqrt(np.mean(res ** 2))), "photos": len(names)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kind", default="object")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--views", type=int, default=48)
    ap.add_argument("--scene-m", type=float, default=50.0, help="Size of the scene's ground, metres.")
    ap.add_argument("--noise", type=float, nargs=2, default=(2.0, 5.0), help="GPS error range, metres.")
    ap.add_argument("--outliers", type=int, default=2)
    ap.add_argument("--noise-seed", type=int, default=0)
    ap.add_argument("--keep", type=Path, default=None, help="Workspace folder to keep (default: temporary).")
    ap.add_argument("--json", type=Path, default=None, help="Default: bench/results/georef_<kind>-<seed>.json")
    args = ap.parse_args()

    scene = render(args.kind, args.seed, args.views, REPO / "data" / "bench_georef")
    k = args.scene_m / float(scene["extent"])
    poses = scene["cam_from_world"]
    true_enu = np.stack([-p[:3, :3].T @ p[:3, 3] for p in poses]) * k
    fixes_enu, bad = gps_fixes(true_enu, tuple(args.noise), args.outliers, args.noise_seed)
    fixes = geodetic_from_enu(fixes_enu, ORIGIN)
    err = np.linalg.norm(fixes_enu - true_enu, axis=1)

    root = args.keep or Path(tempfile.mkdtemp(prefix="bench_georef_"))
    names = write_photos(root / "photos", scene["images"], fixes)
    truth = dict(zip(names, true_enu, strict=True))
    cfgs = load_pipeline_config()
    t0 = time.perf_counter()
    with open_workspace(root / "out") as ws:
        run_stage("sfm", ws, cfgs["sfm"], False, photos=root / "photos")
    sfm_s = time.perf_counter() - t0

    frame = read_frame(ws.frame_json_path)
    model = read_sparse_model(ws.sparse_dir, with_points=False)
    out_centres = {n: c.center for n, c in model.cameras.items()}
    gps_run = compare(out_centres, truth)
    # in absolute terms: the output frame is east-north-up about the mean of the fixes it considered
    # (frame.json gps.residuals_m lists them), so a true position there is its ENU minus that mean
    considered = [names.index(n) for n in (frame.get("gps") or {}).get("residuals_m", names)]
    mean_fix = fixes_enu[considered].mean(0)
    placed_err = np.linalg.norm(np.stack([out_centres[n] + mean_fix - truth[n] for n in sorted(out_centres)]), axis=1)

    # the mapped model (SfM frame): where the true up is in it, and the known distance
    rec = load_reconstruction(ws.sfm_model_dir)
    m_names, m_centres, m_rot, m_points = model_arrays(rec)
    s_t, R_t, _ = umeyama(m_centres, np.stack([truth[n] for n in m_names]))
    true_up_sfm = R_t.T @ [0, 0, 1.0]
    ups = {"cameras": frame["cameras"]["up_in_sfm"], "gps": (frame.get("gps") or {}).get("up_in_sfm")}
    up_alone = {k_: (angle_deg(np.asarray(v), true_up_sfm) if v is not None else None) for k_, v in ups.items()}
    pts = np.stack([truth[n] for n in m_names])
    i, j = np.unravel_index(np.argmax(np.linalg.norm(pts[:, None] - pts[None], axis=2)), (len(pts),) * 2)
    metres = float(np.linalg.norm(pts[i] - pts[j]))
    dist_frame = decide_frame(m_names, m_centres, m_rot, m_points, {},
                              FrameOptions(scale_distance=(m_names[i], m_names[j], metres)))
    sim = dist_frame["world_from_sfm"]
    dist_centres = sim["scale"] * m_centres @ np.asarray(sim["rotation"]).T + np.asarray(sim["translation"])
    dist_run = compare(dict(zip(m_names, dist_centres, strict=True)), truth)

    summary = ws.read_summary("sfm") or {}
    result = {
        "scene": f"{args.kind}-{args.seed}", "views": args.views, "scene_m": args.scene_m,
        "metres_per_scene_unit": k, "render_s": round(float(scene["render_s"]), 1),
        "camera_spread_m": round(float(np.sqrt(((true_enu - true_enu.mean(0)) ** 2).sum(1).mean())), 2),
        "gps_noise_m": {"range": list(args.noise), "mean": round(float(np.delete(err, bad).mean()), 3),
                        "outliers": [names[b] for b in bad], "outlier_m": [round(float(err[b]), 1) for b in bad]},
        "sfm": {"registered": summary.get("num_registered"), "images": summary.get("num_images"),
                "wall_s": round(sfm_s, 1), "mean_reprojection_error": summary.get("mean_reprojection_error")},
        "frame": {k_: frame.get(k_) for k_ in ("unit", "up", "scale_source", "scale_uncertainty", "up_source",
                                                "up_uncertainty_deg", "warnings")},
        "gps_fit": {k_: (frame.get("gps") or {}).get(k_) for k_ in ("with_gps", "used", "outliers", "rms_m",
                                                                   "inlier_threshold_m", "spread_m")},
        "gps_outliers_rejected": sorted((frame.get("gps") or {}).get("outliers") or [])
        == sorted(names[b] for b in bad),
        "gps_scale": {"scale_error": round(gps_run["scale_error"], 5),
                      "up_error_deg": round(gps_run["up_error_deg"], 3),
                      "heading_error_deg": round(gps_run["heading_error_deg"], 3),
                      "rms_after_similarity_m": round(gps_run["rms_after_similarity_m"], 3),
                      "rms_position_m": round(float(np.sqrt(np.mean(placed_err ** 2))), 3)},
        "up_alone_deg": {k_: (round(v, 3) if v is not None else None) for k_, v in up_alone.items()},
        "known_distance": {"images": [m_names[i], m_names[j]], "metres": round(metres, 3),
                           "scale_error": round(dist_run["scale_error"], 6),
                           "up_error_deg": round(dist_run["up_error_deg"], 3)},
        "targets": {"gps_scale_error": 0.01, "up_deg": 1.0, "known_distance_scale_error": 0.005},
    }
    result["pass"] = {"gps_scale": abs(result["gps_scale"]["scale_error"]) <= 0.01,
                      "up": result["gps_scale"]["up_error_deg"] <= 1.0,
                      "known_distance": abs(result["known_distance"]["scale_error"]) <= 0.005}
    dest = args.json or REPO / "bench" / "results" / f"georef_{args.kind}-{args.seed}.json"
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps(result, indent=1))
    print(f"wrote {dest}")


if __name__ == "__main__":
    main()
