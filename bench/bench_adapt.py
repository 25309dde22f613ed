"""Per-scene adaptation against its two alternatives on one photo set, end to end through the stages:

    plane sweep | MVSTER (shipped weights) | MVSTER adapted to the scene (stage adapt)

For each: wall time of adapt (per part) and depth, multi-view consistency of the depth maps (share of
pixels of every image that >= 2 sources agree with at 1 px / 1 %), fused points, and with a ground
truth (an MVSNet folder with ``depths/``, e.g. from ``mvs-recon synth``) the F-score of the fused cloud
at 1 % of the object size; with ``masks/`` in the folder (bench/prepare_dtu.py writes DTU's object masks
there) consistency and fusion are restricted to the masks. SfM (or the known cameras) and the view
selection run once and are shared.

    python bench/bench_adapt.py PHOTOS [--config fast] [--budget 600] [--out /tmp/bench_adapt]
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np

from mvs_pipeline.evaluation.pointcloud import cloud_metrics, load_points
from mvs_pipeline.io.colmap import read_sparse_model
from mvs_pipeline.io.depthmap import load_map
from mvs_pipeline.io.masks import load_folder_mask as load_mask
from mvs_pipeline.io.views import read_views
from mvs_pipeline.log import setup_console
from mvs_pipeline.pipeline import load_pipeline_config, open_workspace, run_pipeline, run_stage
from mvs_pipeline.stages.adapt.pseudo_labels import LabelConfig, label_maps
from mvs_pipeline.workspace import Workspace


def consistency(ws: Workspace, mask_dir: Path | None = None) -> float:
    """Mean over images of the share of pixels (inside the image's mask when ``mask_dir`` is given)
    whose depth >= 2 sources agree with at 1 px / 1 %."""
    cams = read_sparse_model(ws.sparse_dir, with_points=False).cameras
    views = read_views(ws.pairs_json_path)
    names = [n for n in views if ws.depth_path(n).is_file()]
    shares = []
    for name, _, ok in label_maps(names, views, cams,
                                  lambda n: (load_map(ws.depth_path(n)), load_map(ws.conf_path(n))),
                                  LabelConfig(min_views=2)):
        inside = load_mask(mask_dir, name, ok.shape) if mask_dir is not None else np.ones_like(ok, bool)
        shares.append(float((ok & inside).sum() / max(inside.sum(), 1)))
    return float(np.mean(shares))


def world_points(depth: np.ndarray, cam) -> np.ndarray:
    """World points [H,W,3] of a depth map [H,W] (float32) with an MVSNet camera (``read_cam_txt``)."""
    import torch

    from mvs_pipeline.geometry import depth_to_world_points

    return depth_to_world_points(torch.from_numpy(depth)[None], torch.from_numpy(cam.K).float()[None],
                                 torch.from_numpy(cam.cam_from_world).float()[None])[0].numpy()


def gt_points(folder: Path, max_points: int = 400_000) -> np.ndarray | None:
    """World points of an MVSNet folder's GT depth maps (None without depths/)."""
    from mvs_pipeline.io.mvsnet import read_cam_txt

    if not (folder / "depths").is_dir():
        return None
    pts = []
    for path in sorted((folder / "depths").glob("*.npy")):
        depth = np.load(path).astype(np.float32)
        world = world_points(depth, read_cam_txt(folder / "cams" / f"{path.stem}_cam.txt"))
        pts.append(world[depth > 0])
    pts = np.concatenate(pts)
    return pts[np.random.default_rng(0).permutation(len(pts))[:max_points]]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("photos", type=Path)
    ap.add_argument("--config", default="fast")
    ap.add_argument("--budget", type=float, default=600.0, help="adapt.budget_s")
    ap.add_argument("--out", type=Path, default=Path("/tmp/bench_adapt"))
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--methods", default="planesweep,mvster,adapted",
                    help="subset to (re)run on the same --out (the shared SfM and views are reused)")
    args = ap.parse_args()
    setup_console()
    base = args.out / "base"
    mask_dir = args.photos / "masks" if (args.photos / "masks").is_dir() else None
    t0 = time.perf_counter()
    run_pipeline(args.photos, base, config=args.config, until_stage="views",
                 overrides={"sfm.mask_dir": str(mask_dir)} if mask_dir else None)
    results: dict[str, dict] = {"sfm_views_s": round(time.perf_counter() - t0, 1)}
    gt = gt_points(args.photos)
    if mask_dir is not None:
        print(f"{mask_dir}: the whole pipeline inside the masks (--masks), consistency too", flush=True)
    keys = [k for k in ("planesweep", "mvster", "adapted") if k in args.methods.split(",")]
    for key in keys:
        out = args.out / key
        if out.exists():
            shutil.rmtree(out)
        shutil.copytree(base, out)
        common = {"adapt.budget_s": args.budget}
        over = dict(common)
        over.update({"depth.method": key} if key != "adapted" else {"depth.adapt": "on"})
        cfgs = load_pipeline_config(args.config, over)
        row: dict = {}
        with open_workspace(out) as ws:
            if key == "adapted":
                t = time.perf_counter()
                summary = run_stage("adapt", ws, cfgs["adapt"], depth_cfg=cfgs["depth"])
                row["adapt_s"] = round(time.perf_counter() - t, 1)
                row["adapt_parts_s"] = summary["times"]
                row["self_check"] = {"winner": summary["winner"], "consistency": summary["consistency"]}
                # measure the adapted network itself, whatever the self-check chose
                cfgs = load_pipeline_config(args.config, {**common, "depth.method": "mvster",
                                                          "depth.weights": str(ws.adapt_weights_path)})
            t = time.perf_counter()
            run_stage("depth", ws, cfgs["depth"])
            row["depth_s"] = round(time.perf_counter() - t, 1)
            row["consistency"] = round(consistency(ws, mask_dir), 4)
            fuse = run_stage("fuse", ws, cfgs["fuse"])
            row["fused_points"] = fuse["points"]
            if gt is not None:
                pred = load_points(ws.fused_ply_path)
                diag = float(np.linalg.norm(gt.max(0) - gt.min(0)))
                m = cloud_metrics(pred, gt, [0.01 * diag])
                row["fscore_1pct"] = round(float(m.fscore[0.01 * diag]), 4)
        results[key] = row
        print(key, json.dumps(row), flush=True)
    print(f"\n{'method':12s} {'consistency':>11s} {'points':>9s} {'F@1%':>7s} {'depth s':>8s} {'adapt s':>8s}")
    for key in keys:
        r = results[key]
        print(f"{key:12s} {100 * r['consistency']:10.1f}% {r['fused_points']:9d} "
              f"{r.get('fscore_1pct', float('nan')):7.3f} {r['depth_s']:8.1f} {r.get('adapt_s', 0):8.1f}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
