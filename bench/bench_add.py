"""Adding photos to a finished reconstruction (``mvs-recon add``, issue 39) against a run from scratch.

A rendered 36-photo orbit with exact geometry (``mvs_pipeline.data.suite_scenes``, kind ``object``, 36
views; rendered once into data/bench_add/, git-ignored): a full run on the first 30 photos, then
``mvs-recon add`` of the last 6 (the orbit continued), against a full run on all 36 from scratch, one after
the other in this process's hold of the machine, each as its own ``python -m mvs_pipeline`` process, so
each pays the same start-up.

Printed and written to ``--json``: the wall times and their ratio (add / full 36), the photos registered,
how far the 30 old camera centres moved in the add (largest and mean, in % of the centres' spread: mean
distance to their centroid), F / precision / recall at tau = 1 % of the true points' box diagonal of both
clouds (each brought into the ground truth's frame by a similarity on its own cameras, bench_dense.gt_similarity),
and the depth maps the add computed, listed with the reason, checked against the maps' files.

    flock /tmp/heavy.lock python bench/bench_add.py [--config fast] [--set mesh.texture=false] \
        [--json bench/results/add_object.json]

``--photos DIR``: a real photo folder instead (e.g. ../shared/datasets/strecha_herzjesu_p25/images): the
``--new`` photos spread through its sorted sequence (every k-th, not only the end) are added to a full run on
the others; the same figures, but the clouds are compared with each other (no dense ground truth): the
from-scratch cloud brought into the added-to run's frame by a similarity on both runs' cameras, F / precision
/ recall of the added-to cloud against it at tau = 1 % of the diagonal of its 1-99 percentile box. With
``--cameras DIR`` (Strecha ``NAME.camera`` files), each run's camera centres are also scored against them
(bench_sfm.center_errors: rms and max error in % of the centres' spread).

    flock /tmp/heavy.lock python bench/bench_add.py --photos ../shared/datasets/strecha_herzjesu_p25/images \
        --cameras ../shared/datasets/strecha_herzjesu_p25/cameras --config fast --set mesh.texture=false \
        --json bench/results/add_herzjesu.json
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))  # this checkout's package, not an installed one

import numpy as np  # noqa: E402
from bench_dense import gt_similarity  # noqa: E402
from bench_sfm import center_errors, strecha_centers  # noqa: E402
from suite import Truth, score  # noqa: E402

from mvs_pipeline.data.suite_scenes import SuiteRender, render_suite_scene, write_suite_scene  # noqa: E402
from mvs_pipeline.evaluation.pointcloud import align_to_cameras, load_points, precision_recall  # noqa: E402
from mvs_pipeline.geometry.similarity import apply_similarity  # noqa: E402
from mvs_pipeline.io.colmap import read_sparse_model  # noqa: E402
from mvs_pipeline.stages.sfm.extend import centres  # noqa: E402

ROOT = REPO / "data" / "bench_add"


def ensure_scene(kind: str, seed: int, render: SuiteRender) -> Path:
    scene = ROOT / f"{kind}-{seed}-{render.views}"
    if not (scene / "scene.json").is_file():
        t = time.perf_counter()
        write_suite_scene(scene, render_suite_scene(kind, seed, render), render)
        print(f"rendered {scene.name}: {render.views} views {render.width}x{render.height} in "
              f"{time.perf_counter() - t:.0f} s", flush=True)
    return scene


def mvs_recon(*args: str) -> float:
    """Wall seconds of ``python -m mvs_pipeline ARGS`` (this checkout's code); its output to a log beside."""
    t = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "mvs_pipeline", *args], cwd=REPO, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if res.returncode != 0:
        sys.exit(f"bench_add: `mvs-recon {' '.join(args)}` failed:\n{res.stderr[-3000:]}")
    return wall


def stage_times(out: Path) -> dict:
    times = {}
    for stage, folder in (("sfm", "sfm"), ("views", "views"), ("depth", "depth"), ("fuse", "fused"), ("mesh", "mesh")):
        path = out / folder / "summary.json"
        if path.is_file():
            times[stage] = json.loads(path.read_text())["timing"]["wall_s"]
    return times


def cloud_score(out: Path, scene: Path, truth: Truth) -> dict:
    s, R, t = gt_similarity(out, scene)
    return score(apply_similarity(s, R, t, load_points(out / "fused" / "fused.ply")), truth)


def depth_mtimes(out: Path) -> dict[str, int]:
    return {p.name.removesuffix(".depth.npy"): p.stat().st_mtime_ns for p in (out / "depth").glob("*.depth.npy")}


def spread_pick(count: int, new: int) -> list[int]:
    """Indices of ``new`` of ``count`` photos spread through the sequence, neither end included.

    >>> spread_pick(18, 6)
    [1, 4, 7, 10, 13, 16]
    """
    return sorted({int(round(x)) for x in np.linspace(1, count - 2, new)})


def cloud_agreement(added: Path, scratch: Path) -> dict:
    """The from-scratch cloud in the added-to run's frame (a similarity on both runs' cameras: centres and
    axes), and the added-to cloud scored against it at tau = 1 % of the diagonal of its 1-99 % box."""
    a = read_sparse_model(added / "sfm" / "sparse", with_points=False).cameras
    b = read_sparse_model(scratch / "sfm" / "sparse", with_points=False).cameras
    names = sorted(set(a) & set(b))
    pts_added = load_points(added / "fused" / "fused.ply")
    pts_scratch, (s, _, _) = align_to_cameras(
        load_points(scratch / "fused" / "fused.ply"), np.array([b[n].center for n in names]),
        np.array([a[n].center for n in names]), np.array([b[n].cam_from_world[:3, :3] for n in names]),
        np.array([a[n].cam_from_world[:3, :3] for n in names]))
    lo, hi = np.percentile(pts_scratch, [1, 99], axis=0)
    tau = 0.01 * float(np.linalg.norm(hi - lo))
    row = {"cameras_common": len(names), "similarity_scale": round(float(s), 6), "tau": round(tau, 6),
           "points_added": int(len(pts_added)), "points_scratch": int(len(pts_scratch))}
    for suffix, t in (("", tau), ("_half", tau / 2)):
        p, r, f = precision_recall(pts_added, pts_scratch, t)
        row.update({f"fscore{suffix}": round(f, 4), f"precision{suffix}": round(p, 4), f"recall{suffix}": round(r, 4)})
    return row


def three_runs(work: Path, old: list[Path], new: list[Path], everything: list[Path], args: argparse.Namespace
               ) -> tuple[Path, Path, dict]:
    """The bench's three runs, one after the other: a full run on ``old`` into ``work/added``, ``mvs-recon
    add`` of ``new`` to it, a full run on ``everything`` into ``work/scratch`` (photo files, copied into
    their own folders first); the figures every mode reports: times, registered, how far the old centres
    moved, the maps recomputed."""
    if work.exists():
        shutil.rmtree(work)
    folders = {"old": work / "photos_old", "new": work / "photos_new", "all": work / "photos_all"}
    for key, files in (("old", old), ("new", new), ("all", everything)):
        folders[key].mkdir(parents=True)
        for f in files:
            shutil.copy(f, folders[key] / f.name)
    common = ["--config", args.config, *(x for s in args.sets for x in ("--set", s))]
    added, scratch = work / "added", work / "scratch"

    t_old = mvs_recon(str(folders["old"]), str(added), *common)
    old_stages = stage_times(added)
    print(f"full run on {len(old)} photos: {t_old:.1f} s {old_stages}", flush=True)
    before = centres(added / "sfm" / "model")
    before_maps = depth_mtimes(added)
    t_add = mvs_recon("add", str(added), str(folders["new"]))
    print(f"add of {len(new)} photos: {t_add:.1f} s", flush=True)
    t_all = mvs_recon(str(folders["all"]), str(scratch), *common)
    print(f"full run on {len(everything)} photos: {t_all:.1f} s {stage_times(scratch)}", flush=True)

    record = json.loads((added / "sfm" / "additions.json").read_text())["additions"][-1]
    after = centres(added / "sfm" / "model")
    was = np.array([before[n] for n in sorted(before)])
    now = np.array([after[n] for n in sorted(before)])
    spread = float(np.linalg.norm(was - was.mean(0), axis=1).mean())
    moved = np.linalg.norm(now - was, axis=1) / spread
    after_maps = depth_mtimes(added)
    recomputed = sorted(n for n, t in after_maps.items() if before_maps.get(n) != t)
    sfm_added = json.loads((added / "sfm" / "summary.json").read_text())
    sfm_scratch = json.loads((scratch / "sfm" / "summary.json").read_text())
    reasons = record["depth_recomputed"].values()
    row = {
        "times_s": {"full_old": round(t_old, 1), "add": round(t_add, 1), "full_all": round(t_all, 1),
                    "add_steps": record["times_s"], "full_old_stages": old_stages,
                    "full_all_stages": stage_times(scratch)},
        "time_ratio_add_over_full_all": round(t_add / t_all, 4),
        "registered": {"added": len(record["registered"]), "of_new": len(new), "old_model": len(before),
                       "added_to_model": sfm_added["num_registered"], "scratch_model": sfm_scratch["num_registered"],
                       "of_all": len(everything), "left_out": record["left_out"]},
        "old_centres_moved_pct_of_spread": {"max": round(100 * float(moved.max()), 8),
                                            "mean": round(100 * float(moved.mean()), 8)},
        "add_pairing": {"method": record.get("pairing"), "pairs": record.get("pairs")},
        "depth_recomputed": record["depth_recomputed"],
        "depth_recomputed_count": {"new": sum(1 for r in reasons if r == "new photo"),
                                   "old": sum(1 for r in reasons if r != "new photo"),
                                   "total_maps": len(after_maps)},
        "depth_files_rewritten_match_list": recomputed == sorted(Path(n).stem for n in record["depth_recomputed"]),
    }
    return added, scratch, row


def write_row(row: dict, path: Path | None) -> None:
    print(json.dumps(row, indent=1))
    if path:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(row, indent=1) + "\n")


def folder_runs(args: argparse.Namespace) -> None:
    """The bench on a real photo folder (``--photos``)."""
    from mvs_pipeline.stages.sfm.inputs import find_photos

    photos = Path(args.photos).resolve()
    names = find_photos(photos).names
    pick = spread_pick(len(names), args.new)
    new = [names[i] for i in pick]
    old = [n for n in names if n not in new]
    print(f"{photos}: {len(names)} photos; full run on {len(old)}, then add {len(new)}: {', '.join(new)}", flush=True)
    added, scratch, runs = three_runs(ROOT / "runs" / f"folder-{photos.parent.name}-{photos.name}",
                                      [photos / n for n in old], [photos / n for n in new],
                                      [photos / n for n in names], args)
    row = {"photos_dir": str(photos), "config": args.config, "sets": args.sets,
           "photos": {"all": len(names), "old": len(old), "new": len(new), "new_names": new},
           **runs, "cloud_added_vs_scratch": cloud_agreement(added, scratch)}
    if args.cameras:
        ref = strecha_centers(Path(args.cameras), names)
        row["centres_vs_given_cameras"] = {}
        for key, out in (("added", added), ("scratch", scratch)):
            errors = center_errors(out / "sfm" / "sparse", ref)
            row["centres_vs_given_cameras"][key] = {m: round(v, 4) if isinstance(v, float) else v
                                                    for m, v in errors.items()}
    write_row(row, args.json)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--kind", default="object")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--views", type=int, default=36)
    ap.add_argument("--new", type=int, default=6, help="photos added (the last ones of the orbit)")
    ap.add_argument("--config", default="fast")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="SECTION.KEY=VALUE for every run")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--render-only", action="store_true")
    ap.add_argument("--photos", type=Path, default=None, help="a real photo folder instead of the render")
    ap.add_argument("--cameras", type=Path, default=None, help="--photos: Strecha NAME.camera files to score "
                    "both runs' camera centres against")
    args = ap.parse_args()
    if args.photos is not None:
        folder_runs(args)
        return

    scene = ensure_scene(args.kind, args.seed, SuiteRender(views=args.views))
    if args.render_only:
        return
    images = sorted((scene / "images").iterdir())
    old, new = images[:-args.new], images[-args.new:]
    added, scratch, runs = three_runs(ROOT / "runs" / scene.name, old, new, images, args)
    truth = Truth(scene)
    row = {"scene": scene.name, "config": args.config, "sets": args.sets,
           "photos": {"old": len(old), "new": len(new)}, **runs,
           "cloud_added": cloud_score(added, scene, truth), "cloud_scratch": cloud_score(scratch, scene, truth)}
    row["fscore_difference"] = round(row["cloud_added"]["fscore"] - row["cloud_scratch"]["fscore"], 4)
    write_row(row, args.json)


if __name__ == "__main__":
    main()
