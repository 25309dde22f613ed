"""The held-out suite: rendered scenes of varied kinds with exact geometry, ours against OpenMVS 2.3.

Scenes (``mvs_pipeline.data.suite_scenes``) are pure functions of (kind, seed); even seeds are the tuning
half, odd seeds the check half (``split``), and every kind is in both. Tune only on the tuning half;
report both halves beside any figure that chose a default.

    python bench/suite.py generate [--scenes all] [--seeds 0,1]
    python bench/suite.py run --scenes object-0 [--name default] [--config default] [--set fuse.pair_factor=0]
        [--fuse-only] [--runs ours,openmvs]
    python bench/suite.py table [--name default]

``--scenes`` takes names (``object-0``), kinds (``object``: every seed of ``--seeds``), ``tune``, ``check``
or ``all``. Under ``data/suite`` (gitignored): ``scenes/<scene>/`` (the MVSNet folder, ``gt_mesh.ply``,
``gt_parts.json``), ``runs/<scene>/base`` (our SfM + views on the photos, run once, shared by every run
and by OpenMVS), ``runs/<scene>/<name>`` (our depth + fusion with the named setting), and
``runs/<scene>/openmvs`` (DensifyPointCloud on the base's SfM, capped with ``--max-resolution`` at our depth
size, no masks; its cloud and score cached, recomputed only when the base's SfM changes).
``--set views.*`` reruns the views stage in the named run's copy of the base (the SfM stays shared).
``--rescore`` scores the finished runs again without running anything. ``--fuse-only`` reuses the depth
maps of the ``default`` run and reruns fusion alone (for ``fuse.*`` keys).

Scores, in the ground truth's frame (the SfM mapped onto the rendered cameras, bench_dense.gt_similarity):
tau = 1 % of the diagonal of the ground-truth points' box; precision = share of cloud points within tau of
the true surface (exact point-to-mesh distance to ``gt_mesh.ply``); recall = share of ground-truth points
(every GT depth pixel of every view, 400 k sampled) with a cloud point within tau; F; the median point
error (point-to-mesh) in units of tau; points; times. Each scene's rows are merged into
``bench/results/suite_<name>.json``. Timings are only meaningful on a quiet machine: run each scene under
``flock /tmp/heavy.lock``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
from bench_adapt import gt_points
from bench_dense import (
    depth_size,
    fail,
    gt_similarity,
    openmvs_bin,
    parse_sets,
    prepare_base,
    run_mvs_recon,
    run_openmvs,
)
from scipy.spatial import cKDTree

from mvs_pipeline.data.suite_scenes import (
    KINDS,
    SuiteRender,
    render_suite_scene,
    scene_name,
    split,
    write_suite_scene,
)
from mvs_pipeline.evaluation.pointcloud import load_points
from mvs_pipeline.geometry.similarity import apply_similarity
from mvs_pipeline.log import setup_console
from mvs_pipeline.pipeline import load_pipeline_config, open_workspace, run_stage

REPO = Path(__file__).resolve().parent.parent
ROOT = REPO / "data" / "suite"
RESULTS = REPO / "bench" / "results"
RENDER = SuiteRender()
SEEDS = (0, 1)
BASE_CONFIG = "default"  # the SfM and view selection every run shares


def surface_distance(raycast, points: np.ndarray, chunk: int = 1_000_000) -> np.ndarray:
    """Exact distance [N] of points [N,3] to the triangles of an Open3D ``RaycastingScene``, in chunks."""
    import open3d as o3d

    out = np.empty(len(points), np.float32)
    for i in range(0, len(points), chunk):
        q = o3d.core.Tensor(np.ascontiguousarray(points[i:i + chunk], np.float32))
        out[i:i + chunk] = raycast.compute_distance(q).numpy()
    return out


class Truth:
    """The ground truth of a rendered scene: its exact surface (``gt_mesh.ply``), its visible points
    (every GT depth pixel, sampled), tau (1 % of their box's diagonal) and the parts' triangle ranges."""

    def __init__(self, scene_dir: Path, max_points: int = 400_000):
        import open3d as o3d

        self.dir = scene_dir
        mesh = o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(scene_dir / "gt_mesh.ply")))
        self.raycast = o3d.t.geometry.RaycastingScene()
        self.raycast.add_triangles(mesh)
        self.points = gt_points(scene_dir, max_points)
        self.tau = 0.01 * float(np.linalg.norm(self.points.max(0) - self.points.min(0)))
        self.parts = json.loads((scene_dir / "gt_parts.json").read_text())

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Exact distance [N] of points [N,3] (GT frame) to the true surface."""
        return surface_distance(self.raycast, points)

    def closest_triangles(self, points: np.ndarray) -> np.ndarray:
        """Triangle id [N] of the closest point of the true surface to each point [N,3]."""
        import open3d as o3d

        q = o3d.core.Tensor(np.ascontiguousarray(points, np.float32))
        return self.raycast.compute_closest_points(q)["primitive_ids"].numpy().astype(np.int64)


def score(points: np.ndarray, truth: Truth) -> dict:
    """F, precision, recall at tau and at tau / 2 (``_half``), the median error (in tau) and the size of a
    cloud [N,3] in the GT frame."""
    dist = truth.distance(points)
    near, _ = cKDTree(points).query(truth.points, distance_upper_bound=truth.tau, workers=2)
    row: dict = {}
    for suffix, tau in (("", truth.tau), ("_half", truth.tau / 2)):
        precision = float((dist < tau).mean()) if len(points) else 0.0
        recall = float((near < tau).mean())
        f = 2 * precision * recall / max(precision + recall, 1e-12)
        row.update({f"fscore{suffix}": round(f, 4), f"precision{suffix}": round(precision, 4),
                    f"recall{suffix}": round(recall, 4)})
    row.update(median_error_tau=round(float(np.median(dist)) / truth.tau, 4), points=int(len(points)),
               tau=round(truth.tau, 4))
    return row


def resolve(spec: str, seeds: tuple[int, ...]) -> list[str]:
    """Scene names of ``--scenes``: names, kinds, 'tune', 'check' or 'all' (comma-separated)."""
    out: list[str] = []
    for item in [s for s in spec.split(",") if s]:
        if item in ("all", "tune", "check"):
            out += [scene_name(k, s) for s in seeds for k in KINDS if item == "all" or split(s) == item]
        elif item in KINDS:
            out += [scene_name(item, s) for s in seeds]
        else:
            kind, _, seed = item.rpartition("-")
            if kind not in KINDS or not seed.isdigit():
                fail(f"unknown scene {item!r}: give KIND-SEED (kinds: {', '.join(KINDS)}), a kind, tune, check or all")
            out.append(item)
    return list(dict.fromkeys(out))


def parse_name(name: str) -> tuple[str, int]:
    kind, _, seed = name.rpartition("-")
    return kind, int(seed)


def ensure_scene(name: str) -> Path:
    scene_dir = ROOT / "scenes" / name
    if not (scene_dir / "scene.json").is_file():
        kind, seed = parse_name(name)
        t = time.perf_counter()
        write_suite_scene(scene_dir, render_suite_scene(kind, seed, RENDER), RENDER)
        print(f"{name}: rendered {RENDER.views} views {RENDER.width}x{RENDER.height} in "
              f"{time.perf_counter() - t:.0f} s -> {scene_dir}", flush=True)
    return scene_dir


def ensure_base(name: str, scene_dir: Path) -> tuple[Path, float]:
    """Our SfM + views on the scene's photos (run once; its wall time recorded beside it)."""
    run_dir = ROOT / "runs" / name
    record = run_dir / "base_sfm.json"
    base, wall = prepare_base(scene_dir, run_dir, BASE_CONFIG, True, {})
    if not record.is_file():
        record.write_text(json.dumps({"sfm_views_s": round(wall, 1)}))
    return base, json.loads(record.read_text())["sfm_views_s"]


def sfm_hash(base: Path) -> str:
    return hashlib.sha1((base / "sfm" / "sparse" / "images.bin").read_bytes()).hexdigest()[:16]


def run_fuse_only(name: str, dest: Path, config: str, overrides: dict) -> dict:
    """Fusion alone with ``overrides`` on a copy of the ``default`` run's depth maps."""
    if bad := [k for k in overrides if not k.startswith("fuse.")]:
        fail(f"--fuse-only reruns fusion alone; {bad} are not fuse.* keys")
    src = ROOT / "runs" / name / "default"
    if not (src / "depth" / "summary.json").is_file():
        fail(f"--fuse-only needs the default run's depth maps: run `bench/suite.py run --scenes {name}` first")
    if dest.exists():
        shutil.rmtree(dest)
    shutil.copytree(src, dest, ignore=shutil.ignore_patterns("fused", "mesh", "report*"))
    row = {"depth_s": json.loads((src / "suite_times.json").read_text())["depth_s"]}
    with open_workspace(dest) as ws:
        t = time.perf_counter()
        run_stage("fuse", ws, load_pipeline_config(config, overrides)["fuse"])
        row["fuse_s"] = round(time.perf_counter() - t, 1)
    return row


def run_scene(name: str, args, bin_dir: Path | None) -> dict:
    scene_dir = ensure_scene(name)
    kind, seed = parse_name(name)
    base, sfm_s = ensure_base(name, scene_dir)
    s, R, t = gt_similarity(base, scene_dir)
    truth = Truth(scene_dir)
    row: dict = {"kind": kind, "seed": seed, "split": split(seed), "sfm_views_s": sfm_s,
                 "registered": len(list((base / "images").iterdir()))}
    runs = [r for r in args.runs.split(",") if r]
    overrides = parse_sets(args.set)
    if "ours" in runs:
        dest = ROOT / "runs" / name / args.name
        timings = dest / "suite_times.json"
        if args.rescore and timings.is_file():
            ours = json.loads(timings.read_text())
        elif args.rescore:
            fail(f"--rescore: {dest} has no finished run")
        else:
            if args.fuse_only:
                ours = run_fuse_only(name, dest, args.config, overrides)
            else:
                ours = run_mvs_recon(base, dest, args.config, overrides, fuse=True)
            timings.write_text(json.dumps(ours))
        ours.update(score(apply_similarity(s, R, t, load_points(dest / "fused" / "fused.ply")), truth))
        row["ours"] = ours
        print(f"{name} ours ({args.name}): {json.dumps(ours)}", flush=True)
    if "openmvs" in runs:
        dest = ROOT / "runs" / name / "openmvs"
        cached = dest / "run.json"
        key = sfm_hash(base)
        if cached.is_file() and json.loads(cached.read_text()).get("sfm_hash") == key:
            om = json.loads(cached.read_text())
        else:
            om = {**run_openmvs(base, dest, bin_dir, depth_size(base, BASE_CONFIG)), "sfm_hash": key}
            cached.write_text(json.dumps(om, indent=1))
        # the densified cloud is cached, its score is not (a few seconds), so the scores can change
        om = {**om, **score(apply_similarity(s, R, t, load_points(dest / "scene_dense.ply")), truth)}
        row["openmvs"] = om
        print(f"{name} openmvs: {json.dumps(om)}", flush=True)
    return row


def results_path(name: str) -> Path:
    return RESULTS / f"suite_{name}.json"


def merge_results(name: str, scene: str, row: dict, args) -> None:
    path = results_path(name)
    data = json.loads(path.read_text()) if path.is_file() else {"name": name, "scenes": {}}
    data.update(config=args.config, set=args.set, fuse_only=bool(args.fuse_only), render=asdict(RENDER),
                base_config=BASE_CONFIG)
    old = data["scenes"].get(scene, {})
    data["scenes"][scene] = {**old, **row}
    data["scenes"] = dict(sorted(data["scenes"].items(), key=lambda kv: (split(parse_name(kv[0])[1]), kv[0])))
    data["summary"] = summarise(data["scenes"])
    RESULTS.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1) + "\n")


def meets_bar(row: dict) -> bool:
    """#34's bar on one scene's row: F above OpenMVS's, precision >= OpenMVS's - 0.005, recall >= OpenMVS's."""
    ours, om = row["ours"], row["openmvs"]
    return (ours["fscore"] > om["fscore"] and ours["precision"] >= om["precision"] - 0.005
            and ours["recall"] >= om["recall"])


def summarise(scenes: dict) -> dict:
    """Per half: means of both tools' F, precision, recall over the scenes both have, and on how many
    scenes ours meets #34's bar (F above OpenMVS's, precision >= OpenMVS's - 0.005, recall >= OpenMVS's)."""
    out = {}
    for half in ("tune", "check"):
        rows = [r for r in scenes.values() if r["split"] == half and "ours" in r and "openmvs" in r]
        if not rows:
            continue
        out[half] = {"scenes": len(rows)}
        for tool in ("ours", "openmvs"):
            for k in ("fscore", "precision", "recall", "fscore_half", "precision_half", "median_error_tau"):
                out[half][f"{tool}_{k}"] = round(float(np.mean([r[tool][k] for r in rows])), 4)
        out[half]["meets_bar"] = sum(meets_bar(r) for r in rows)
    return out


def print_table(name: str) -> None:
    path = results_path(name)
    if not path.is_file():
        fail(f"no results for {name!r} ({path}); run `bench/suite.py run --name {name}` first")
    data = json.loads(path.read_text())
    only = " (fusion only)" if data["fuse_only"] else ""
    print(f"suite {name}: config {data['config']} {' '.join(data['set'])}{only}")
    head = (f"{'scene':14s} {'half':5s} | {'ours F':>7s} {'P':>6s} {'R':>6s} {'F/2':>6s} {'med/t':>6s} {'points':>9s} "
            f"{'dep+fus s':>9s} | {'OMVS F':>7s} {'P':>6s} {'R':>6s} {'F/2':>6s} {'med/t':>6s} {'points':>9s} "
            f"{'dens s':>7s} | bar")
    print(head)
    for scene, r in data["scenes"].items():
        cells = [f"{scene:14s} {r['split']:5s}"]
        o = r.get("ours")
        cells.append(f"{o['fscore']:7.4f} {o['precision']:6.4f} {o['recall']:6.4f} {o['fscore_half']:6.4f} "
                     f"{o['median_error_tau']:6.3f} {o['points']:9d} {o['depth_s'] + o['fuse_s']:9.1f}"
                     if o else f"{'-':>57s}")
        m = r.get("openmvs")
        cells.append(f"{m['fscore']:7.4f} {m['precision']:6.4f} {m['recall']:6.4f} {m['fscore_half']:6.4f} "
                     f"{m['median_error_tau']:6.3f} {m['points']:9d} {m['densify_s']:7.1f}" if m else f"{'-':>55s}")
        cells.append(("yes" if meets_bar(r) else "no") if o and m else "-")
        print(" | ".join(cells))
    for half, sm in data.get("summary", {}).items():
        print(f"{half} half, {sm['scenes']} scenes: mean F ours {sm['ours_fscore']:.4f} (P {sm['ours_precision']:.4f} "
              f"R {sm['ours_recall']:.4f}) | OpenMVS {sm['openmvs_fscore']:.4f} (P {sm['openmvs_precision']:.4f} "
              f"R {sm['openmvs_recall']:.4f}); F at tau/2 ours {sm['ours_fscore_half']:.4f} | OpenMVS "
              f"{sm['openmvs_fscore_half']:.4f}; ours meets #34's bar on {sm['meets_bar']}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("command", choices=("generate", "run", "table"))
    ap.add_argument("--scenes", default="all")
    ap.add_argument("--seeds", default=",".join(map(str, SEEDS)), help="seeds of kinds / tune / check / all")
    ap.add_argument("--name", default="default", help="name of the setting (results: bench/results/suite_NAME.json)")
    ap.add_argument("--config", default="default", help="preset or YAML of our depth + fusion")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    ap.add_argument("--fuse-only", action="store_true", help="rerun fusion alone on the default run's depth maps")
    ap.add_argument("--runs", default="ours,openmvs")
    ap.add_argument("--rescore", action="store_true", help="score the finished runs again, running nothing")
    ap.add_argument("--openmvs", default="auto", help="folder of OpenMVS's binaries (auto: build.sh finds them)")
    args = ap.parse_args()
    if args.command == "table":
        print_table(args.name)
        return
    if args.name == "default" and (args.set or args.fuse_only or args.config != "default"):
        fail("--name default is the defaults' row: give another --name for --set / --fuse-only / --config")
    seeds = tuple(int(s) for s in args.seeds.split(",") if s)
    names = resolve(args.scenes, seeds)
    setup_console()
    if args.command == "generate":
        for name in names:
            ensure_scene(name)
        return
    bin_dir = openmvs_bin(args.openmvs) if "openmvs" in args.runs else None
    for name in names:
        row = run_scene(name, args, bin_dir)
        merge_results(args.name, name, row, args)
    print_table(args.name)


if __name__ == "__main__":
    sys.exit(main())
