"""SfM on big unordered photo sets: pairs matched, registration, accuracy and time against the photo count.

Renders one big scene with the synthetic-data renderer (``mvs_pipeline.data``): a walk along a street
of facades with objects on the pavement, where each photo overlaps only its neighbours, and an orbit at
two heights around an object near the start of the street. The photos get shuffled file names, so name
order tells nothing. For each N a subset of that rig is rendered (walk and orbit
grow with N at a fixed spacing), then the sfm stage runs on them and the bench prints
pairs matched, registered/total, the camera-centre error as % of the spread of the true centres (RMS of
the distances to their centroid), and the SfM wall time.

    python bench/bench_sfm_scale.py                          # N = 50 100 200 300, retrieval
    python bench/bench_sfm_scale.py --sizes 50 --compare     # also today's pairing (sfm.matcher: sequential
                                                             # above 60 photos, as before retrieval)
    python bench/bench_sfm_scale.py --compare 300            # today's pairing at 300 photos only
    python bench/bench_sfm_scale.py --keep /tmp/scale --threads 1
    python bench/bench_sfm_scale.py --sizes 300 --keep data/scale --render-only   # render, time nothing

Each run prints what each step of SfM took (features, matching and verification per round with the
pairs it rejected, mapping, undistortion); rows and steps go to ``bench/results/sfm_scale_<config>.json``
(``--json``). Rendered photos are cached under ``--keep`` (or a temporary folder). Timings are only meaningful on a
quiet machine.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from mvs_pipeline.geometry.lookat import look_at  # noqa: E402
from mvs_pipeline.pipeline import load_pipeline_config, open_workspace, run_stage  # noqa: E402

ORBIT_SHARE = 0.2
"""Share of the photos on the two orbit rings (the rest walk along the street)."""
ORBIT_STEP_DEG = 12.0
WALK_STEP_DEG = 3.5
"""Walk spacing: the angle one step subtends at the facades (neighbours overlap, far frames do not)."""


def street_rig(n: int, height: int, width: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, dict]:
    """Intrinsics [N,3,3] and cam_from_world [N,4,4] of an ``n``-camera rig, and its layout: a walk
    along the street (x >= 0, looking at the facades along +y) and two rings around an object on the
    pavement near the start of the walk (the first walk frames see it in front of the facades). Walk
    and rings grow with ``n`` at a fixed spacing, so a smaller rig is a subset of a bigger one (same
    cameras, same scene). Walk frames come first, then the rings."""
    n_orbit = int(round(ORBIT_SHARE * n)) if n >= 40 else 0
    n_walk = n - n_orbit
    dist = 1000.0
    step = dist * np.tan(np.deg2rad(WALK_STEP_DEG))

    def jitter(kind: int, i: int) -> np.random.Generator:
        return np.random.default_rng([seed, kind, i])

    poses = []
    for i in range(n_walk):
        rng = jitter(0, i)
        eye = np.array([i * step, -dist, 160.0]) + rng.normal(0, 0.05 * step, 3)
        target = eye + np.array([rng.normal(0, 40), 1000.0, -60 + rng.normal(0, 20)])
        poses.append(look_at(eye, target, roll=rng.normal(0, 0.02)))
    centre = np.array([300.0, -0.55 * dist, 60.0])
    radius = 380.0
    for k in range(n_orbit):
        rng = jitter(1, k)
        ring, j = k % 2, k // 2
        elev = np.deg2rad(18.0 if ring == 0 else 48.0)
        # from the street side (az -90 deg) around towards the walk, then behind the object
        az = np.deg2rad(-90.0 + ORBIT_STEP_DEG * (j + 0.5 * ring))
        eye = centre + radius * np.array([np.cos(az) * np.cos(elev), np.sin(az) * np.cos(elev), np.sin(elev)])
        poses.append(look_at(eye, centre + rng.normal(0, 10, 3), roll=rng.normal(0, 0.02)))
    f = 0.5 * width / np.tan(np.deg2rad(50.0) / 2)
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    return np.stack([K] * n), np.stack(poses), {"dist": dist, "orbit_centre": centre, "n_walk": n_walk,
                                                 "n_orbit": n_orbit}


def render_street(folder: Path, n: int, height: int = 480, width: int = 640, seed: int = 0,
                  max_n: int | None = None) -> dict[str, np.ndarray]:
    """Render the ``n``-photo street rig into ``folder`` under shuffled names; returns the
    true camera centres [3] by file name (also in ``centres.json`` beside ``folder``). The scene is built for a
    rig of ``max_n`` cameras (default ``n``) so that every N renders the same street."""
    import cv2

    from mvs_pipeline.data.render import Renderer, render_view
    from mvs_pipeline.data.synthetic import _random_object, build_scene
    from mvs_pipeline.data.textures import random_material

    record = folder.parent / "centres.json"
    if record.is_file():
        return {k: np.array(v) for k, v in json.loads(record.read_text()).items()}
    folder.mkdir(parents=True, exist_ok=True)
    big_K, big_poses, layout = street_rig(max_n or n, height, width, seed)
    Ks, poses, _ = street_rig(n, height, width, seed)
    centres_all = np.stack([-p[:3, :3].T @ p[:3, 3] for p in big_poses])
    rng = np.random.default_rng(seed + 1)
    scene, _ = build_scene(rng, "walk", richness=1.5, centres=centres_all)
    if layout["n_orbit"]:
        kind = "heightfield"
        while kind in ("heightfield", "cone", "torus"):  # a solid object that stands out of the ground
            mesh, smooth, kind = _random_object(rng, 220.0)
        bb = mesh.get_axis_aligned_bounding_box()
        low, mid = np.asarray(bb.get_min_bound()), np.asarray(bb.get_center())
        mesh.translate([layout["orbit_centre"][0] - mid[0], layout["orbit_centre"][1] - mid[1], -low[2]])
        scene.add(mesh, random_material(rng, vivid=True), smooth=smooth)
    renderer = Renderer(scene)
    order = np.random.default_rng(seed + 2).permutation(n)
    centres = {}
    for rank, i in enumerate(order):
        name = f"IMG_{(7919 * rank + 104729 * seed) % 100000:05d}.jpg"
        view = render_view(renderer, Ks[i], poses[i], height, width, supersample=1)
        cv2.imwrite(str(folder / name), cv2.cvtColor(view.image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 92])
        centres[name] = -poses[i][:3, :3].T @ poses[i][:3, 3]
    record.write_text(json.dumps({k: v.tolist() for k, v in centres.items()}))
    return centres


def centre_error_pct(sparse_dir: Path, truth: dict[str, np.ndarray]) -> tuple[float, float]:
    """(RMS, max) distance of the similarity-aligned SfM centres to the true ones, in % of the spread."""
    from mvs_pipeline.geometry.similarity import apply_similarity, umeyama
    from mvs_pipeline.io.colmap import read_sparse_model

    model = read_sparse_model(sparse_dir, with_points=False).cameras
    names = sorted(set(model) & set(truth))
    src = np.stack([model[n].center for n in names])
    dst = np.stack([truth[n] for n in names])
    s, R, t = umeyama(src, dst)
    err = np.linalg.norm(apply_similarity(s, R, t, src) - dst, axis=1)
    all_true = np.stack(list(truth.values()))
    spread = float(np.sqrt((np.linalg.norm(all_true - all_true.mean(0), axis=1) ** 2).mean()))
    return 100 * float(np.sqrt((err ** 2).mean())) / spread, 100 * float(err.max()) / spread


def run_one(photos: Path, truth: dict, out: Path, config: str, overrides: dict) -> dict:
    from mvs_pipeline.config import from_dict, to_dict
    from mvs_pipeline.stages.sfm.stage import SfmConfig

    cfg = from_dict(SfmConfig, {**to_dict(load_pipeline_config(config)["sfm"]), **overrides})
    shutil.rmtree(out, ignore_errors=True)  # a fresh SfM each time: a kept workspace would be reused as done
    with open_workspace(out) as ws:
        t0 = time.perf_counter()
        summary = run_stage("sfm", ws, cfg, overwrite=True, photos=photos)
        wall = time.perf_counter() - t0
    rms, worst = centre_error_pct(ws.sparse_dir, truth)
    pairing = summary.get("pairing", {})
    return {"pairing": pairing.get("method", summary["matcher"]), "pairs": pairing.get("pairs"),
            "registered": summary["num_registered"], "total": summary["num_images"], "rms_pct": rms,
            "max_pct": worst, "time_s": wall, "matching_s": pairing.get("pairing_and_matching_s"),
            "mapping_s": summary.get("mapping_s"), "steps_s": summary.get("steps_s"),
            "matching": summary.get("matching_steps")}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", nargs="+", type=int, default=[50, 100, 200, 300])
    parser.add_argument("--config", default="fast", help="preset or YAML file (its sfm section is used)")
    parser.add_argument("--size", default="480x640", help="rendered image size HEIGHTxWIDTH")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=-1, help="sfm.num_threads")
    parser.add_argument("--mapper", choices=["incremental", "global"], help="sfm.mapper (default: the config's)")
    parser.add_argument("--compare", nargs="*", type=int, metavar="N",
                        help="also run today's pairing (exhaustive up to 60 photos, else sequential in name "
                             "order): at the sizes N given, at every size without N")
    parser.add_argument("--keep", type=Path, help="keep photos and workspaces under this folder")
    parser.add_argument("--render-only", action="store_true", help="render (cache) the photos, run nothing")
    parser.add_argument("--json", type=Path, help="results file (default bench/results/sfm_scale_<config>.json)")
    args = parser.parse_args(argv)
    from mvs_pipeline.log import setup_console

    setup_console()
    h, w = (int(x) for x in args.size.split("x"))
    root = args.keep or Path(tempfile.mkdtemp(prefix="bench_sfm_scale_"))
    base = {"num_threads": args.threads, **({"mapper": args.mapper} if args.mapper else {})}
    rows = []
    for n in args.sizes:
        runs = {"retrieval": {"matcher": "auto"}}
        if args.compare is not None and (not args.compare or n in args.compare):
            # before retrieval: every pair up to 60 photos, else sequential in name order
            runs["today"] = {"matcher": "exhaustive" if n <= 60 else "sequential"}
        photos = root / f"street_{n}" / "photos"
        t0 = time.perf_counter()
        truth = render_street(photos, n, h, w, args.seed, max_n=max(args.sizes))
        print(f"rendered {n} photos in {time.perf_counter() - t0:.0f} s -> {photos}", flush=True)
        if args.render_only:
            continue
        for label, over in runs.items():
            row = {"N": n, "run": label, **run_one(photos, truth, root / f"street_{n}" / label, args.config,
                                                   {**base, **over})}
            rows.append(row)
            print(json.dumps(row), flush=True)
    print(f"\n{'N':>4} {'run':<10} {'pairing':<11} {'pairs':>6} {'registered':>11} {'rms %':>7} {'max %':>7} "
          f"{'time s':>7}")
    for r in rows:
        print(f"{r['N']:>4} {r['run']:<10} {r['pairing']:<11} {r['pairs'] or 0:>6} "
              f"{r['registered']:>5}/{r['total']:<5} {r['rms_pct']:>7.3f} {r['max_pct']:>7.3f} {r['time_s']:>7.1f}")
    if not rows:
        return 0
    out = args.json or REPO / "bench" / "results" / f"sfm_scale_{Path(args.config).stem}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"config": args.config, "size": args.size, "seed": args.seed, "rows": rows}, indent=1))
    for r in rows:
        print_steps(r)
    print(f"results: {out}")
    return 0


def print_steps(row: dict) -> None:
    """What each step of one run took (summaries without per-step times give matching and mapping)."""
    steps = row.get("steps_s") or {"pairing_and_matching": row.get("matching_s"), "mapping": row.get("mapping_s")}
    print(f"{row['N']} {row['run']}: " + ", ".join(f"{k.replace('_', ' ')} {v:.1f} s" for k, v in steps.items()
                                                   if v is not None))
    for what, st in (row.get("matching") or {}).items():
        print(f"  {what}: {st['pairs']} pairs matched and verified in {st['time_s']:.1f} s "
              f"({1000 * st['time_s'] / max(1, st['pairs']):.0f} ms a pair{', guided' if st.get('guided') else ''}): "
              f"{st['verified']} verified, {st['failed']} rejected by RANSAC, {st['below_floor']} below the "
              "inlier floor")


if __name__ == "__main__":
    raise SystemExit(main())
