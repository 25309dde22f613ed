"""Dense reconstruction side by side, one run on one workspace: mvs-recon's depth + fusion with its
defaults, the same depth stage with the network alone (``depth.refine: 0``), and OpenMVS 2.3's
DensifyPointCloud on the same cameras (../shared/peers/openmvs, a benchmark peer, never a dependency).

Prints per run: wall time of the depth stage (per view), of fusion, of OpenMVS's densify; the ratio of the
default depth stage to the network alone and of depth + fusion to OpenMVS; fused points; the share of
pixels consistent with >= 2 views; with ground truth (an MVSNet folder with ``depths/``, e.g. from
``mvs-recon synth``) F-score, precision and recall at 1 % of the object size; with object masks
(``masks/``, bench/prepare_dtu.py writes DTU's) the mask-based figures (precision: share of points inside
the masks of every view that sees them; coverage: share of mask pixels that points land on; their F).
Like for like by default: the masks only score the clouds, neither tool gets them (``--mask-input`` gives
them to our pipeline as ``--masks``, and the row says so), and OpenMVS is capped with ``--max-resolution``
at our depth maps' size (the same pixel count).

    python bench/bench_dense.py PHOTOS [--config fast] [--out /tmp/bench_dense] [--runs default,network,openmvs]
        [--weights W] [--mask-input] [--json J]
    python bench/bench_dense.py OUT    # an mvs-recon workspace whose sfm and views stages are done

PHOTOS is anything ``mvs-recon`` reads (a photo folder, an MVSNet folder with cameras); SfM and view
selection run once into OUT/base and every run starts from a copy of it. OpenMVS needs SfM's sparse
points, which known cameras do not give: ``--sfm`` runs SfM on an MVSNet folder's images instead of
using its cameras, and the clouds are mapped into the ground truth's frame by the similarity that best
maps the SfM cameras (centres and axes: a walk's centres alone leave the roll about their line free) onto
the given ones before they are compared with it. Timings are only meaningful on a
quiet machine: run nothing beside it.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml
from bench_adapt import consistency, gt_points

from mvs_pipeline.errors import MVSError
from mvs_pipeline.evaluation.pointcloud import align_to_cameras, load_points, precision_recall
from mvs_pipeline.geometry.similarity import apply_similarity
from mvs_pipeline.io.colmap import read_sparse_model
from mvs_pipeline.io.masks import load_folder_mask as load_mask
from mvs_pipeline.io.mvsnet import read_cam_txt
from mvs_pipeline.log import setup_console
from mvs_pipeline.pipeline import load_pipeline_config, open_workspace, run_pipeline, run_stage

REPO = Path(__file__).resolve().parent.parent
OPENMVS = REPO.parent / "shared" / "peers" / "openmvs"
RUNS = ("default", "network", "openmvs")


def fail(message: str) -> None:
    print(f"bench_dense: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def parse_sets(items: list[str]) -> dict:
    """``KEY=VALUE`` overrides, each value read as YAML (``3`` a number, ``per_image`` a string)."""
    out = {}
    for item in items:
        key, eq, value = item.partition("=")
        if not eq:
            fail(f"--set/--sfm-set takes KEY=VALUE, got {item!r}")
        out[key] = yaml.safe_load(value)
    return out


def openmvs_bin(spec: str) -> Path:
    """The folder of OpenMVS's binaries: ``spec`` itself, or for 'auto' what build.sh prints."""
    if spec != "auto":
        folder = Path(spec)
    else:
        if not (OPENMVS / "build.sh").is_file():
            fail(f"OpenMVS not found: no {OPENMVS}/build.sh (pass --openmvs BIN_DIR or --runs default,network)")
        res = subprocess.run(["bash", str(OPENMVS / "build.sh")], capture_output=True, text=True)
        if res.returncode != 0:
            fail(f"OpenMVS build.sh failed ({res.stderr.strip().splitlines()[-1:] or res.returncode}); see "
                 f"{OPENMVS}/README.md")
        folder = Path(res.stdout.strip().splitlines()[-1])
    if not (folder / "DensifyPointCloud").is_file() or not (folder / "InterfaceCOLMAP").is_file():
        fail(f"OpenMVS not found: {folder} has no DensifyPointCloud and InterfaceCOLMAP")
    return folder


def mask_figures(points: np.ndarray, base: Path, mask_dir: Path, stride: int = 4) -> dict[str, float]:
    """Mask-based precision, coverage and F of a cloud [N,3] against the object masks of every image of
    the workspace ``base`` (its undistorted cameras): a point is right when it lies inside the mask of
    every view it projects into; coverage is the mean share of mask pixels (on a grid of ``stride``
    pixels) that some point lands on."""
    model = read_sparse_model(base / "sfm" / "sparse", with_points=False)
    inside_all = np.ones(len(points), bool)
    coverage = []
    for name, cam in model.cameras.items():
        R, t = cam.cam_from_world[:3, :3], cam.cam_from_world[:3, 3]
        p = points @ R.T + t
        z = p[:, 2]
        front = z > 1e-9
        uv = (p[front, :2] / z[front, None]) @ cam.K[:2, :2].T + cam.K[:2, 2]
        u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
        h, w = cam.height, cam.width
        seen = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        mask = load_mask(mask_dir, name, (h, w))
        idx = np.flatnonzero(front)[seen]
        inside_all[idx] &= mask[v[seen], u[seen]]
        hit = np.zeros((h // stride + 1, w // stride + 1), bool)
        hit[v[seen] // stride, u[seen] // stride] = True
        grid = mask[::stride, ::stride]
        coverage.append(float((hit[:grid.shape[0], :grid.shape[1]] & grid).sum() / max(grid.sum(), 1)))
    precision, recall = float(inside_all.mean()), float(np.mean(coverage))
    return {"mask_precision": precision, "mask_coverage": recall,
            "mask_f": 2 * precision * recall / max(precision + recall, 1e-12)}


def gt_similarity(base: Path, source: Path) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) with x_gt = s R x_sfm + t from the SfM frame of workspace ``base`` into the frame of the
    MVSNet folder ``source``'s cameras: fitted to the camera centres and axes of the images both have."""
    model = read_sparse_model(base / "sfm" / "sparse", with_points=False)
    pred, given, rot_pred, rot_given = [], [], [], []
    for name, cam in model.cameras.items():
        path = source / "cams" / f"{Path(name).stem}_cam.txt"
        if path.is_file():
            c = read_cam_txt(path).cam_from_world
            pred.append(cam.center)
            given.append(-c[:3, :3].T @ c[:3, 3])
            rot_pred.append(cam.cam_from_world[:3, :3])
            rot_given.append(c[:3, :3])
    # the rotations too: a walk's centres stand nearly on a line, which leaves the roll about it free
    _, (s, R, t) = align_to_cameras(np.zeros((0, 3)), np.array(pred), np.array(given), np.array(rot_pred),
                                    np.array(rot_given))
    err = np.linalg.norm(apply_similarity(s, R, t, np.array(pred)) - np.array(given), axis=1)
    spread = float(np.linalg.norm(np.array(given) - np.mean(given, 0), axis=1).mean())
    turn = [np.degrees(np.arccos(np.clip((np.trace(g @ R @ p.T) - 1) / 2, -1, 1)))
            for p, g in zip(rot_pred, rot_given, strict=True)]
    print(f"SfM aligned to the given cameras: {len(pred)} centres, error {100 * err.mean() / spread:.3f} % of "
          f"their spread (mean), orientation error {np.mean(turn):.2f} deg (mean)", flush=True)
    return s, R, t


def to_gt_frame(base: Path, source: Path):
    """The map of points from the SfM frame of workspace ``base`` into the frame of ``source``'s cameras
    (:func:`gt_similarity`)."""
    s, R, t = gt_similarity(base, source)
    return lambda points: apply_similarity(s, R, t, points)


def cloud_figures(ply: Path, base: Path, gt: np.ndarray | None, mask_dir: Path | None, align=None) -> dict:
    points = load_points(ply)
    row: dict = {"points": int(len(points))}
    if mask_dir is not None:
        row.update({k: round(v, 4) for k, v in mask_figures(points, base, mask_dir).items()})
    if align is not None:
        points = align(points)
    if gt is not None:
        tau = 0.01 * float(np.linalg.norm(gt.max(0) - gt.min(0)))
        p, r, f = precision_recall(points, gt, tau)
        row.update({"precision_1pct": round(p, 4), "recall_1pct": round(r, 4), "fscore_1pct": round(f, 4)})
    return row


def prepare_base(source: Path, out: Path, config: str, sfm: bool, overrides: dict) -> tuple[Path, float]:
    """The workspace every run copies: ``source`` itself when it is one (its sfm and views done), else
    OUT/base with SfM and view selection run on ``source`` (on its images/ with ``sfm``)."""
    if (source / "mvs_pipeline.log").is_file() or (source / "sfm").is_dir():
        if not (source / "sfm" / "sparse" / "images.bin").is_file():
            fail(f"{source} is a workspace without SfM (no sfm/sparse/images.bin): run "
                 f"`mvs-recon PHOTOS {source} --until views` first")
        if not (source / "views" / "pairs.json").is_file():
            fail(f"{source} has no view selection (views/pairs.json): run `mvs-recon PHOTOS {source} --until views`")
        return source, 0.0
    base = out / "base"
    if sfm and not (source / "images").is_dir():
        fail(f"--sfm needs an MVSNet folder (images/ and cams/), and {source} has no images/")
    t = time.perf_counter()
    try:
        run_pipeline(source / "images" if sfm else source, base, config=config, overrides=overrides,
                     until_stage="views")
    except MVSError as e:
        fail(str(e))
    return base, time.perf_counter() - t


def run_mvs_recon(base: Path, dest: Path, config: str, overrides: dict, fuse: bool) -> dict:
    """Depth (and fusion) with ``config`` + ``overrides`` on a copy of ``base``'s SfM and views; ``views.*``
    overrides rerun the views stage in the copy (the base's SfM is kept, ``sfm.*`` keys are refused)."""
    if bad := [k for k in overrides if k.startswith("sfm.")]:
        fail(f"{bad}: the runs share the base's SfM; sfm.* overrides go to --sfm-set where the script has it")
    redo_views = any(k.startswith("views.") for k in overrides)
    if dest.exists():
        shutil.rmtree(dest)
    skip = ("depth", "fused", "mesh", "adapt", "report*") + (("views",) if redo_views else ())
    shutil.copytree(base, dest, ignore=shutil.ignore_patterns(*skip))
    cfgs = load_pipeline_config(config, overrides)
    row: dict = {}
    with open_workspace(dest) as ws:
        if redo_views:
            t = time.perf_counter()
            run_stage("views", ws, cfgs["views"])
            row["views_s"] = round(time.perf_counter() - t, 1)
        t = time.perf_counter()
        summary = run_stage("depth", ws, cfgs["depth"])
        row["depth_s"] = round(time.perf_counter() - t, 1)
        row["views"] = int(summary["num_images"])
        row["depth_s_per_view"] = round(row["depth_s"] / max(row["views"], 1), 2)
        if fuse:
            t = time.perf_counter()
            run_stage("fuse", ws, cfgs["fuse"])
            row["fuse_s"] = round(time.perf_counter() - t, 1)
    return row


def depth_size(base: Path, config: str) -> int:
    """The longest side of our depth maps on workspace ``base`` with ``config``'s depth stage."""
    import cv2

    longest = max(max(cv2.imread(str(p), cv2.IMREAD_UNCHANGED).shape[:2])
                  for p in sorted((base / "images").iterdir())[:3])
    return min(longest, int(load_pipeline_config(config)["depth"].max_image_size))


def run_openmvs(base: Path, dest: Path, bin_dir: Path, max_resolution: int) -> dict:
    """DensifyPointCloud on the workspace ``base``'s SfM with densify.sh's fixed settings plus
    ``--max-resolution`` (the same pixel count as our depth maps), no masks."""
    if dest.exists():
        shutil.rmtree(dest)
    (dest / "in" / "sparse").mkdir(parents=True)
    (dest / "in" / "images").symlink_to(base.resolve() / "images")
    for f in ("cameras.bin", "images.bin", "points3D.bin"):
        shutil.copy(base / "sfm" / "sparse" / f, dest / "in" / "sparse" / f)
    with open(dest / "openmvs.log", "w") as log:
        subprocess.run([str(bin_dir / "InterfaceCOLMAP"), "-i", "in", "-o", "scene.mvs", "--image-folder",
                        "in/images"], cwd=dest, stdout=log, stderr=subprocess.STDOUT, check=False)
        t = time.perf_counter()
        res = subprocess.run([str(bin_dir / "DensifyPointCloud"), "scene.mvs", "--resolution-level", "0",
                              "--min-resolution", "320", "--max-resolution", str(max_resolution),
                              "--number-views", "5", "--iters", "3", "--number-views-fuse", "3",
                              "--tower-mode", "0", "--process-priority", "0"],
                             cwd=dest, stdout=log, stderr=subprocess.STDOUT, check=False)
        wall = time.perf_counter() - t
    if res.returncode != 0 or not (dest / "scene_dense.ply").is_file():
        fail(f"OpenMVS failed on {base} (exit {res.returncode}); its log: {dest / 'openmvs.log'}")
    return {"densify_s": round(wall, 1), "max_resolution": max_resolution}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("source", type=Path, help="photos / MVSNet folder, or a workspace with sfm and views done")
    ap.add_argument("--config", default="fast", help="preset or YAML of the mvs-recon runs")
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_dense"))
    ap.add_argument("--runs", default=",".join(RUNS), help=f"subset of {','.join(RUNS)}")
    ap.add_argument("--sfm", action="store_true",
                    help="MVSNet folder: SfM on its images (OpenMVS needs sparse points), aligned to its cameras")
    ap.add_argument("--openmvs", default="auto", help="folder of OpenMVS's binaries (auto: build.sh finds them)")
    ap.add_argument("--sfm-set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override of the shared SfM and views (repeatable), e.g. sfm.intrinsics=per_image")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="extra config override of the default run (repeatable), e.g. fuse.min_views=3")
    ap.add_argument("--weights", type=Path, default=None,
                    help="MVSTER checkpoint of both mvs-recon runs (default: the shipped weights)")
    ap.add_argument("--mask-input", action="store_true",
                    help="give the folder's masks/ to our pipeline too (--masks; OpenMVS gets none: not like for "
                         "like); by default they only score both clouds")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    runs = [r for r in args.runs.split(",") if r]
    if not args.source.exists():
        fail(f"{args.source} does not exist")
    if args.weights and not args.weights.is_file():
        fail(f"--weights {args.weights} is not a file")
    if unknown := sorted(set(runs) - set(RUNS)):
        fail(f"unknown runs {unknown}; choose from {','.join(RUNS)}")
    bin_dir = openmvs_bin(args.openmvs) if "openmvs" in runs else None
    setup_console()
    mask_dir = args.source / "masks" if (args.source / "masks").is_dir() else None
    if args.mask_input and mask_dir is None:
        fail(f"--mask-input: {args.source} has no masks/")
    # masks score both clouds; with --mask-input they are also an input of our whole pipeline (--masks:
    # given to the shared SfM, used by every stage), which OpenMVS does not get
    masks_use = "none" if mask_dir is None else "ours input + scoring (OpenMVS: none)" if args.mask_input else \
        "scoring only (neither tool gets them)"
    print(f"masks: {masks_use}", flush=True)
    base, prep_s = prepare_base(args.source.resolve(), args.out, args.config, args.sfm,
                                {**({"sfm.mask_dir": str(mask_dir.resolve())} if args.mask_input else {}),
                                 **parse_sets(args.sfm_set)})
    align = to_gt_frame(base, args.source) if args.sfm else None
    gt = gt_points(args.source)
    common: dict = {}
    if args.weights:
        common["depth.weights"] = str(args.weights.resolve())
    extra = parse_sets(args.set)
    results: dict = {"source": str(args.source), "config": args.config, "masks": masks_use,
                     "sfm_views_s": round(prep_s, 1)}
    for key in runs:
        dest = args.out / key
        if key == "openmvs":
            row = run_openmvs(base, dest, bin_dir, depth_size(base, args.config))
            row.update(cloud_figures(dest / "scene_dense.ply", base, gt, mask_dir, align))
        else:
            own = extra if key == "default" else {"depth.refine": 0}
            overrides = {**common, **own}
            row = run_mvs_recon(base, dest, args.config, overrides, fuse=key == "default")
            with open_workspace(dest) as ws:
                row["consistency"] = round(consistency(ws, mask_dir), 4)
                if key == "default":
                    row.update(cloud_figures(ws.fused_ply_path, base, gt, mask_dir, align))
        results[key] = row
        print(key, json.dumps(row), flush=True)
    print(f"\n{args.source} ({args.config}; SfM + views {prep_s:.0f} s, shared; masks: {masks_use})")
    cols = ("depth_s", "depth_s_per_view", "fuse_s", "densify_s", "consistency", "points", "fscore_1pct",
            "precision_1pct", "recall_1pct", "mask_f", "mask_precision", "mask_coverage")
    print(f"{'run':8s} " + " ".join(f"{c:>16s}" for c in cols))
    for key in runs:
        r = results[key]
        print(f"{key:8s} " + " ".join(f"{r[c]:>16}" if c in r else f"{'-':>16s}" for c in cols))
    d, n, o = results.get("default"), results.get("network"), results.get("openmvs")
    if d and n:
        print(f"depth stage, default / network alone: {d['depth_s'] / max(n['depth_s'], 1e-9):.2f}x "
              f"({d['depth_s']} s / {n['depth_s']} s)")
    if d and o and "densify_s" in o:
        ours = d["depth_s"] + d["fuse_s"]
        print(f"depth + fusion / OpenMVS densify: {ours / max(o['densify_s'], 1e-9):.2f}x ({ours:.1f} s / "
              f"{o['densify_s']:.0f} s)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
