"""Must-show evaluation of the shipped weights (docs/training.md):

1. held-out synthetic scenes (exact GT): EPE, e1, e3, >1 %, >3 % (final and per stage) for the
   shipped weights, the same followed by the depth stage's photometric refinement (``depth.refine``:
   local search and neighbour propagation), a randomly initialised MVSTER and the NCC plane-sweep
   baseline, alone and with the same refinement;
2. DTU scan24 with its calibrated cameras (no GT depth): geometric consistency (share of masked
   object pixels whose depth agrees with >= 2 neighbouring views: reprojection < 1 px and relative
   depth difference < 1 %), coverage (share of masked object pixels with a confident depth) and
   calibration (share of those confident pixels that are consistent).

    python bench/eval_weights.py --synth data/synth_test --dtu ../shared/datasets/dtu_scan24 \
        [--weights mvs_pipeline/weights/mvster_synth_v10.pt] [--json out.json]

``--interval-ratios 0.5,1.0,0.5`` runs the MVSTER rows with other range half-widths for stages 2-4 (a
study of the cascade's ranges at inference; the weights are unchanged).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from mvs_pipeline.data.datasets import DataConfig, MVSDataset, collate, find_scenes
from mvs_pipeline.data.stats import axis_neighbours
from mvs_pipeline.evaluation.depth import DepthMetrics, format_table
from mvs_pipeline.geometry import backproject_depth, invert_pose, project_points, transform_points
from mvs_pipeline.io.idr import read_idr_cameras
from mvs_pipeline.models import DEFAULT_WEIGHTS, MVSTER, load_checkpoint
from mvs_pipeline.photometric.sweep import PlaneSweepConfig, plane_sweep
from mvs_pipeline.stages.depth.config import DepthConfig
from mvs_pipeline.stages.depth.mvster import DepthPredictor
from mvs_pipeline.stages.depth.planesweep import PlaneSweepPredictor

METHODS = ("trained", "refined", "random", "ps_cascade", "ps_flat", "ps_refined")
REFINEMENT = {m: DepthConfig().refinement(m) for m in ("mvster", "planesweep")}  # the depth stage's defaults
REFINE = {m: DepthConfig().refine_options(m) for m in ("mvster", "planesweep")}


class Refined:
    """A method (an MVSTER or a plane-sweep config) followed by the depth stage's photometric refinement."""

    def __init__(self, base: MVSTER | PlaneSweepConfig):
        self.base = base


def refine(s: dict, depth: torch.Tensor, method: str) -> torch.Tensor:
    """[1,H,W] ``depth`` [1,H,W] of sample ``s`` refined with the depth stage's defaults for ``method``."""
    depth_range = (float(s["depth_min"][0]), float(s["depth_max"][0]))
    return REFINEMENT[method](s["images"][0], s["K"][0], s["cam_from_world"][0], depth[0],
                              depth_range=depth_range)[0][None]


def refine_name(method: str) -> str:
    """The refinement's part of a row name, e.g. 'NCC refine 0.03 x2 + sweep 64'."""
    opts = REFINE[method]
    sweep = f" + sweep {opts['refine_sweep']}" if opts.get("refine_sweep") else ""
    return f"NCC refine {opts['refine']:g} x{opts['refine_rounds']}{sweep}"


def methods(weights: Path, ps_flat: int, which: tuple[str, ...] = METHODS, overrides: dict | None = None) -> dict:
    """The evaluated methods by row name; ``overrides`` replace the checkpoint's inference settings
    (e.g. ``depth_interval_ratios``) of the two MVSTER rows."""
    overrides = overrides or {}
    out = {}
    if "trained" in which:
        out["MVSTER shipped weights"] = load_checkpoint(weights, **overrides)[0]
    if "refined" in which:
        out[f"MVSTER shipped + {refine_name('mvster')}"] = \
            Refined(load_checkpoint(weights, **overrides)[0])
    if "random" in which:
        torch.manual_seed(0)
        out["MVSTER random init"] = MVSTER().eval()
    if "ps_cascade" in which:
        out["plane sweep NCC cascade 8-8-4-4"] = PlaneSweepConfig(schedule="cascade")
    if "ps_flat" in which:
        out[f"plane sweep NCC flat {ps_flat}"] = PlaneSweepConfig(schedule="flat", num_planes=ps_flat)
    if "ps_refined" in which:
        out[f"plane sweep {ps_flat} + {refine_name('planesweep')}"] = \
            Refined(PlaneSweepConfig(schedule="flat", num_planes=ps_flat))
    return out


@torch.no_grad()
def eval_synthetic(root: Path, weights: Path, count: int, views: int, ps_flat: int, which: tuple[str, ...],
                   overrides: dict | None = None) -> dict:
    cfg = DataConfig(root=str(root), num_views=views, crop=[256, 320])
    ds = MVSDataset(find_scenes(cfg), cfg, train=False)
    idx = np.unique(np.linspace(0, len(ds) - 1, min(count, len(ds))).round().astype(int))
    rows, times = {}, {}
    for name, m in methods(weights, ps_flat, which, overrides).items():
        metrics = DepthMetrics()
        t0 = time.perf_counter()
        for i in idx:
            s = collate([ds.get(int(i))])
            if isinstance(m, torch.nn.Module):
                out = m(s["images"], s["K"], s["cam_from_world"], s["depth_min"], s["depth_max"])
                metrics.add_output(out, s["depth"], s["mask"])
                depth = out["depth"]
            elif isinstance(m, Refined) and isinstance(m.base, torch.nn.Module):
                out = m.base(s["images"], s["K"], s["cam_from_world"], s["depth_min"], s["depth_max"])
                depth = refine(s, out["depth"], "mvster")
                metrics.add("final", depth, s["depth"], s["mask"])
            else:  # the plane sweep, refined or not
                r = plane_sweep(s["images"][0], s["K"][0], s["cam_from_world"][0], float(s["depth_min"][0]),
                                float(s["depth_max"][0]), m.base if isinstance(m, Refined) else m)
                depth = refine(s, r["depth"][None], "planesweep") if isinstance(m, Refined) else r["depth"][None]
                metrics.add("final", depth, s["depth"], s["mask"])
            # EPE is a mean: a few pixels beyond the range (far half-bins) can dominate it
            clamped = depth.clamp(float(s["depth_min"][0]), float(s["depth_max"][0]))
            metrics.add("clamped", clamped, s["depth"], s["mask"])
        res = metrics.result()
        times[name] = (time.perf_counter() - t0) / len(idx)
        rows[name] = res["final"]
        # sub-rows named after their method (two refined methods share the last word of their name)
        short = name.replace("MVSTER shipped", "MVSTER").replace(" + NCC refine", " + refine")
        rows[f"  {short}, clamped to range"] = res["clamped"]
        for k in ("stage1", "stage2", "stage3"):
            if k in res:
                rows[f"  {short}, {k}"] = res[k]
        print(f"  {name}: {times[name]:.1f} s/view", flush=True)
    print(format_table(rows, f"Synthetic held-out set {root} ({len(idx)} reference views, {views} views each, "
                             "256x320)"))
    return {"rows": rows, "seconds_per_view": times, "views": len(idx)}


# ---------------------------------------------------------------------------- DTU scan24


def neighbours(poses: np.ndarray, ref: int, k: int) -> list[int]:
    """The k views whose optical axes are closest to the reference's (excluding itself)."""
    return [i for i, _ in axis_neighbours(poses, ref, k)]


def consistency(depths: dict, Ks: dict, poses: dict, ref: int, others: list[int], rel: float = 0.01,
                px: float = 1.0) -> torch.Tensor:
    """Per-pixel count [h,w] of views among ``others`` whose depth agrees with the reference's
    (forward-backward reprojection < px pixels and relative depth difference < rel)."""
    d0 = torch.from_numpy(depths[ref]).double()[None]
    h, w = d0.shape[-2:]
    K0 = torch.from_numpy(Ks[ref]).double()[None]
    T0 = torch.from_numpy(poses[ref]).double()[None]
    pts_ref = backproject_depth(d0, K0).reshape(1, -1, 3)
    world = transform_points(invert_pose(T0), pts_ref)
    count = torch.zeros(h, w, dtype=torch.int32)
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    for j in others:
        dj = torch.from_numpy(depths[j]).double()
        Kj = torch.from_numpy(Ks[j]).double()[None]
        Tj = torch.from_numpy(poses[j]).double()[None]
        uv, z = project_points(transform_points(Tj, world), Kj)
        hj, wj = dj.shape
        grid = torch.stack([2 * uv[0, :, 0] / (wj - 1) - 1, 2 * uv[0, :, 1] / (hj - 1) - 1], -1).reshape(1, h, w, 2)
        dj_s = F.grid_sample(dj[None, None], grid, mode="nearest", align_corners=True)[0, 0]
        # back: the source's depth at that pixel, lifted and projected into the reference
        pj = backproject_depth(torch.ones(1, h, w, dtype=torch.float64), Kj).reshape(1, -1, 3)
        pix_j = torch.cat([uv[0], torch.ones_like(uv[0, :, :1])], -1)
        rays_j = pix_j @ torch.linalg.inv(Kj[0]).T
        back_world = transform_points(invert_pose(Tj), rays_j[None] * dj_s.reshape(1, -1, 1))
        uv0, z0 = project_points(transform_points(T0, back_world), K0)
        del pj
        dist = torch.hypot(uv0[0, :, 0].reshape(h, w) - u, uv0[0, :, 1].reshape(h, w) - v)
        ok = (z.reshape(h, w) > 0) & (dj_s > 0) & (dist < px) & \
             ((z0.reshape(h, w) - d0[0]).abs() < rel * d0[0]) & (d0[0] > 0)
        count += ok.int()
    return count


@torch.no_grad()
def eval_dtu(root: Path, weights: Path, refs: list[int], max_size: int, ps_flat: int, which: tuple[str, ...],
             overrides: dict | None = None) -> dict:
    Ks_full, poses_all = read_idr_cameras(root / "cameras_sphere.npz")
    dmin, dmax = 425.0, 935.0
    needed = sorted(set(refs))
    images = {}

    def image(i):
        if i not in images:
            images[i] = cv2.cvtColor(cv2.imread(str(root / "images" / f"{i:06d}.png")), cv2.COLOR_BGR2RGB)
        return images[i]

    results = {}
    for name, m in methods(weights, ps_flat, which, overrides).items():
        t0 = time.perf_counter()
        depths, confs, Ks = {}, {}, {}
        if isinstance(m, torch.nn.Module):
            pred = DepthPredictor(m, device="cpu", max_image_size=max_size)
        elif isinstance(m, Refined) and isinstance(m.base, torch.nn.Module):
            pred = DepthPredictor(m.base, device="cpu", max_image_size=max_size, refinement=REFINEMENT["mvster"])
        elif isinstance(m, Refined):
            pred = PlaneSweepPredictor(m.base, device="cpu", max_image_size=max_size,
                                       refinement=REFINEMENT["planesweep"])
        else:
            pred = PlaneSweepPredictor(m, device="cpu", max_image_size=max_size)
        conf_thr = 0.5
        for i in needed:
            views = [i] + neighbours(poses_all, i, 4)
            r = pred.predict(np.stack([image(v) for v in views]), Ks_full[views], poses_all[views], dmin, dmax)
            depths[i], confs[i], Ks[i] = r.depth, r.confidence, r.K
        cons_shares, cov_shares, calib = [], [], []
        for i in needed:
            h, w = depths[i].shape
            mask = cv2.resize(cv2.imread(str(root / "mask" / f"{i:03d}.png"), cv2.IMREAD_GRAYSCALE), (w, h),
                              interpolation=cv2.INTER_NEAREST) > 127
            others = [j for j in needed if j != i]
            cnt = consistency(depths, Ks, {j: poses_all[j] for j in needed}, i, others).numpy()
            cons_shares.append(float(((cnt >= 2) & mask).sum() / max(mask.sum(), 1)))
            confident = (confs[i] > conf_thr) & mask
            cov_shares.append(float(confident.sum() / max(mask.sum(), 1)))
            calib.append(float((confident & (cnt >= 2)).sum() / max(confident.sum(), 1)))
        results[name] = {"consistent_pct": 100 * float(np.mean(cons_shares)),
                         "confident_pct": 100 * float(np.mean(cov_shares)),
                         "confident_consistent_pct": 100 * float(np.mean(calib)),
                         "seconds_per_view": (time.perf_counter() - t0) / len(needed),
                         "size": list(depths[needed[0]].shape)}
        print(f"  {name}: {results[name]}", flush=True)
    print(f"DTU scan24 ({len(needed)} views {needed}, each with its 4 nearest views, max side {max_size}; "
          "consistency among these views; MVSTER confident = stage-4 probability > 0.5; refined MVSTER and "
          "plane sweep: NCC > 0.5)")
    print(f"{'':34s} {'consistent >=2 views %':>22s} {'confident %':>12s} {'of them consistent %':>21s} "
          f"{'s/view':>7s}")
    for name, r in results.items():
        print(f"{name:34s} {r['consistent_pct']:22.1f} {r['confident_pct']:12.1f} "
              f"{r['confident_consistent_pct']:21.1f} {r['seconds_per_view']:7.1f}")
    return results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", type=Path, default=DEFAULT_WEIGHTS)
    ap.add_argument("--synth", type=Path, default=None, help="held-out synthetic set (mvs-recon synth, other seed)")
    ap.add_argument("--synth-views", type=int, default=24, help="reference views evaluated")
    ap.add_argument("--dtu", type=Path, default=None, help="../shared/datasets/dtu_scan24")
    ap.add_argument("--dtu-refs", default="23,15,22,24,33", help="DTU views (consistency among them)")
    ap.add_argument("--max-size", type=int, default=640)
    ap.add_argument("--ps-flat", type=int, default=96, help="planes of the flat plane-sweep baseline")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--methods", default=",".join(METHODS), help=f"subset of {','.join(METHODS)}")
    ap.add_argument("--interval-ratios", default=None, metavar="R1,R2,R3",
                    help="MVSTER rows: half-widths of stages 2-4's ranges in steps of the stage before "
                         "(inference only; default: the checkpoint's, 0.5,0.5,0.5 as the official code)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    out = {"weights": str(args.weights)}
    which = tuple(m for m in args.methods.split(",") if m)
    unknown = set(which) - set(METHODS)
    if unknown:
        ap.error(f"unknown methods {sorted(unknown)}; choose from {','.join(METHODS)}")
    overrides = {}
    if args.interval_ratios:
        try:
            ratios = [float(x) for x in args.interval_ratios.split(",")]
        except ValueError:
            ratios = []
        if len(ratios) != 3 or min(ratios) <= 0:
            ap.error(f"--interval-ratios needs three positive numbers, got {args.interval_ratios!r}")
        overrides["depth_interval_ratios"] = (*ratios, 1.0)  # the 4th is unused (no stage after the last)
        out["depth_interval_ratios"] = ratios
    if args.synth:
        out["synthetic"] = eval_synthetic(args.synth, args.weights, args.synth_views, 5, args.ps_flat, which,
                                            overrides)
    if args.dtu:
        out["dtu_scan24"] = eval_dtu(args.dtu, args.weights, [int(x) for x in args.dtu_refs.split(",")],
                                     args.max_size, args.ps_flat, which, overrides)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
