"""Fusion's keep rules against the truth, many at once, on the suite's depth maps: which rule keeps what
is right.

    python bench/bench_rules.py --scenes tune [--rules default,pf0,...] [--json FILE] [--classes]

For every scene (``bench/suite.py``'s folders; the ``default`` run's depth maps) fusion's geometric test is
run once per reference against its listed sources with the loosest thresholds any rule here uses, and per
candidate point (a pixel with confidence > 0.5 and at least one source agreeing within 1 px and 1 %) are
kept: the agreement ratio of every source (max(dist / 1 px, rel / 1 %), inf where it does not agree), the
number of sources whose confident depth (> 0.5) lies behind the point by more than 1 % and 3 % (they see
through it: free-space violations, ``geometry.visibility.sees_past``), the distance in pixels (Chebyshev,
up to 5) to an edge of the reference's confident depth (``geometry.visibility.depth_edges``: an
unconfident or invalid neighbour or a depth jump > 3 %) and the confidence. The fused point is the mean of
the reference depth and the sources agreeing within 1 px and 1 %, as in fusion, so it is the same for
every rule; its exact distance to the true surface is computed once. A rule is then a subset, scored as
``bench/suite.py`` scores clouds (precision at tau, recall of the truth's points within tau, F; at tau and
tau / 2). The ``default`` rule must give the default run's point count (checked).

``--classes``: precision and share of wrong points of the default rule's points by rule that kept them,
edge distance and free-space violations.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
import yaml
from bench_dense import gt_similarity
from scipy.spatial import cKDTree
from suite import ROOT, Truth, resolve

from mvs_pipeline.data.suite_scenes import split
from mvs_pipeline.geometry.camera import backproject_pixels, transform_points
from mvs_pipeline.geometry.consistency import forward_backward, prepare_depth
from mvs_pipeline.geometry.similarity import apply_similarity
from mvs_pipeline.geometry.visibility import near_edges, sees_past
from mvs_pipeline.io.colmap import read_sparse_model
from mvs_pipeline.io.depthmap import load_map
from mvs_pipeline.io.ply import read_point_ply
from mvs_pipeline.io.views import read_views
from mvs_pipeline.stages.fuse import load_view
from mvs_pipeline.workspace import Workspace

MIN_CONF = 0.5
EDGE_RADII = (1, 2, 3, 4, 5)
MARGINS = (0.01, 0.03)


def fail(message: str) -> None:
    print(f"bench_rules: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def candidates(ws: Workspace) -> dict[str, np.ndarray]:
    """Per candidate point of every reference: xyz (SfM frame), sorted agreement ratios [N,S], sources
    listed, free-space violation counts per margin, edge distance (px, 99 = none within 5), confidence."""
    recorded = yaml.safe_load((ws.stage_dir("fuse") / "config.yaml").read_text())
    if recorded.get("max_sources", 0) or recorded.get("geometric", "static") != "static":
        fail(f"{ws.root}: the rules assume static fusion against every listed source")
    model = read_sparse_model(ws.sparse_dir, with_points=False)
    views = read_views(ws.pairs_json_path)
    names = [n for n in views if ws.depth_path(n).is_file()]
    trusted: dict[str, torch.Tensor] = {}
    maps = {}
    for n in names:
        maps[n] = load_view(ws, model.cameras, n)
        conf = torch.from_numpy(np.nan_to_num(load_map(ws.conf_path(n)), nan=0.0))
        d = torch.where(conf > MIN_CONF, maps[n].depth, torch.zeros_like(maps[n].depth))
        trusted[n] = d
    out: dict[str, list] = {k: [] for k in ("xyz", "ratios", "n_src", "viol", "edge", "edge_inv", "conf")}
    for name in names:
        ref = maps[name]
        conf = torch.from_numpy(np.nan_to_num(load_map(ws.conf_path(name)), nan=0.0))
        depth = ref.depth
        h, w = depth.shape
        alive = (depth > 0) & (conf > MIN_CONF)
        idx = torch.nonzero(alive.reshape(-1)).squeeze(1)
        d_ref = depth.reshape(-1)[idx]
        uv = torch.stack([(idx % w).to(depth.dtype), (idx // w).to(depth.dtype)], 1)
        world_from_ref = torch.linalg.inv(ref.cam_from_world.double())
        srcs = [s for s in views[name].sources if s in maps]
        ratios = torch.full((len(srcs), len(idx)), float("inf"))
        viol = torch.zeros((len(MARGINS), len(idx)), dtype=torch.int16)
        depth_sum = d_ref.clone()
        agree = torch.zeros(len(idx))
        for j, sname in enumerate(srcs):
            src = maps[sname]
            src_from_ref = (src.cam_from_world.double() @ world_from_ref).float()
            rep = forward_backward(uv, d_ref, ref.K.float(), src.K.float(), src_from_ref, src.prepared)
            r = torch.maximum(rep.dist / 1.0, rep.rel / 0.01)
            ratios[j] = torch.where(rep.valid & (r < 1.0), r, torch.full_like(r, float("inf")))
            ok = ratios[j] < 1.0
            agree += ok
            depth_sum += torch.where(ok, rep.depth_back, torch.zeros_like(d_ref))
            tp = prepare_depth(trusted[sname])
            for m, margin in enumerate(MARGINS):
                viol[m] += sees_past(rep, tp, margin)
        cand = agree > 0
        fused = (depth_sum / (agree + 1))[cand]
        xyz = transform_points(world_from_ref.float()[None], backproject_pixels(uv[cand], fused, ref.K)[None])[0]
        conf_depth = torch.where(alive, depth, torch.zeros_like(depth))
        for key, jump in (("edge", 0.03), ("edge_inv", float("inf"))):
            edge = torch.full((h, w), 99, dtype=torch.int16)
            for radius in (*reversed(EDGE_RADII), 0):
                edge[near_edges(conf_depth, radius, jump)] = radius
            out[key].append(edge.reshape(-1)[idx[cand]].numpy())
        ratios = torch.sort(ratios[:, cand], 0).values.T
        out["xyz"].append(xyz.numpy())
        out["ratios"].append(np.pad(ratios.numpy(), ((0, 0), (0, 10 - ratios.shape[1])), constant_values=np.inf))
        out["n_src"].append(np.full(int(cand.sum()), len(srcs)))
        out["viol"].append(viol[:, cand].T.numpy())
        out["conf"].append(conf.reshape(-1)[idx[cand]].numpy())
    return {k: np.concatenate(v) for k, v in out.items()}


def agreeing(c: dict, factor: float) -> np.ndarray:
    """Sources [N] agreeing within factor x both thresholds."""
    return (c["ratios"] < factor).sum(1)


def keep_rule(c: dict, min_views: int = 4, tight_views: int = 2, tight_factor: float = 0.5,
              pair_factor: float = 0.25, pair_edge: int = -1, edge_all: int = -1, fs: int = 0,
              fs_margin: int = 0, pair_conf: float = 0.0, fs_pair_only: bool = False,
              edge_key: str = "edge") -> np.ndarray:
    """Keep mask [N] of a static rule with the extra filters this bench tries (edge radii: -1 = off, r =
    drop the points within r px of an edge; ``edge_key`` 'edge_inv': edges of the confident region only,
    no depth jumps)."""
    need = np.minimum(min_views, c["n_src"])
    strict = agreeing(c, 1.0) >= need
    keep = strict.copy()
    if tight_views:
        keep |= (tight_views < need) & (agreeing(c, tight_factor) >= tight_views)
    if pair_factor:
        pair = (agreeing(c, pair_factor) >= 1) & ~keep
        if pair_edge >= 0:
            pair &= c[edge_key] > pair_edge
        if pair_conf:
            pair &= c["conf"] > pair_conf
        if fs and fs_pair_only:
            pair &= c["viol"][:, fs_margin] < fs
        keep |= pair
    if edge_all >= 0:
        keep &= c[edge_key] > edge_all
    if fs and not fs_pair_only:
        keep &= c["viol"][:, fs_margin] < fs
    return keep


RULES = {
    "default": {"edge_all": 0},  # today's defaults: fuse.edge_px 1 (the edge pixels dropped)
    "edge_off": {},
    "mv3": {"edge_all": 0, "min_views": 3},
    "mv2": {"edge_all": 0, "min_views": 2},
    "any": {"edge_all": 0, "min_views": 1},  # every candidate off the edges: what no rule here can exceed
    "any_edge_off": {"min_views": 1},
    "tf0.75": {"edge_all": 0, "tight_factor": 0.75},
    "tv1": {"edge_all": 0, "tight_views": 1},
    "pf0.5": {"edge_all": 0, "pair_factor": 0.5},
    "pf0": {"pair_factor": 0.0},
    "pf0.15": {"pair_factor": 0.15},
    "pf0.1": {"pair_factor": 0.1},
    "tf0.4": {"tight_factor": 0.4},
    "tf0.6": {"tight_factor": 0.6},
    "pair_edge2": {"pair_edge": 2},
    "pair_edge4": {"pair_edge": 4},
    "pair_conf0.8": {"pair_conf": 0.8},
    "edge0": {"edge_all": 0},
    "edge1": {"edge_all": 1},
    "edge2": {"edge_all": 2},
    "edge3": {"edge_all": 3},
    "inv_edge0": {"edge_all": 0, "edge_key": "edge_inv"},
    "inv_edge1": {"edge_all": 1, "edge_key": "edge_inv"},
    "inv_edge2": {"edge_all": 2, "edge_key": "edge_inv"},
    "inv_pair_edge1": {"pair_edge": 1, "edge_key": "edge_inv"},
    "inv_edge1_pf0.15": {"edge_all": 1, "edge_key": "edge_inv", "pair_factor": 0.15},
    "pair_edge1": {"pair_edge": 1},
    "edge0_pair_edge2": {"edge_all": 0, "pair_edge": 2},
    "edge1_pf0.1": {"edge_all": 1, "pair_factor": 0.1},
    "edge1_pf0": {"edge_all": 1, "pair_factor": 0.0},
    "fs1": {"fs": 1},
    "fs2": {"fs": 2},
    "fs1_m3": {"fs": 1, "fs_margin": 1},
    "fs2_m3": {"fs": 2, "fs_margin": 1},
    "fs1_pair": {"fs": 1, "fs_pair_only": True},
    "pf0_fs2": {"pair_factor": 0.0, "fs": 2},
    "fs2_edge1": {"fs": 2, "edge_all": 1},
}


def recorded_rule(ws: Workspace) -> dict:
    """The keep rule of the fusion config a run recorded (its fuse/config.yaml; a run made before
    fuse.edge_px existed has none, i.e. 0)."""
    cfg = yaml.safe_load((ws.stage_dir("fuse") / "config.yaml").read_text())
    if cfg.get("edge_px", 0) and (cfg.get("edge_rule", "all") != "all" or cfg.get("edge_jump", 0.03) != 0.03):
        fail(f"{ws.root}: the rules model fuse.edge_rule all with edge_jump 0.03 only")
    rule = {k: cfg[k] for k in ("min_views", "tight_views", "tight_factor", "pair_factor") if k in cfg}
    if cfg.get("edge_px", 0):
        rule["edge_all"] = cfg["edge_px"] - 1
    return rule


def score_subset(xyz_gt: np.ndarray, err: np.ndarray, keep: np.ndarray, truth: Truth) -> dict:
    """F / precision / recall at tau and tau / 2 of the kept points, as bench/suite.py's score."""
    pts = xyz_gt[keep]
    near, _ = cKDTree(pts).query(truth.points, distance_upper_bound=truth.tau, workers=2)
    row = {}
    for suffix, f in (("", 1.0), ("_half", 0.5)):
        p = float((err[keep] < f).mean()) if keep.any() else 0.0
        r = float((near < f * truth.tau).mean())
        row.update({f"fscore{suffix}": round(2 * p * r / max(p + r, 1e-12), 4), f"precision{suffix}": round(p, 4),
                    f"recall{suffix}": round(r, 4)})
    row["points"] = int(keep.sum())
    return row


def classes(c: dict, err: np.ndarray, keep: np.ndarray) -> dict:
    e = err[keep] >= 1
    total = max(int(e.sum()), 1)
    need = np.minimum(4, c["n_src"][keep])
    strict = agreeing(c, 1.0)[keep] >= need
    tight = ~strict & ((2 < need) & (agreeing(c, 0.5)[keep] >= 2))
    labels = {"rule": np.where(strict, "min_views", np.where(tight, "tight", "pair")),
              "edge px": np.minimum(c["edge"][keep], 6).astype(str),
              "edge px (no jumps)": np.minimum(c["edge_inv"][keep], 6).astype(str),
              "violations 1%": np.minimum(c["viol"][keep, 0], 3).astype(str),
              "violations 3%": np.minimum(c["viol"][keep, 1], 3).astype(str)}
    out = {}
    for key, lab in labels.items():
        out[key] = {str(v): {"share": round(float((lab == v).mean()), 4),
                             "precision": round(float(1 - e[lab == v].mean()), 4),
                             "wrong_share": round(float(e[lab == v].sum() / total), 4)}
                    for v in sorted(set(lab.tolist()))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", default="tune")
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--rules", default=",".join(RULES))
    ap.add_argument("--classes", action="store_true")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    rules = [r for r in args.rules.split(",") if r]
    if bad := [r for r in rules if r not in RULES]:
        fail(f"unknown rule(s) {bad}; known: {', '.join(RULES)}")
    names = resolve(args.scenes, tuple(int(s) for s in args.seeds.split(",")))
    report = {"rules": {r: RULES[r] for r in rules}, "scenes": {}}
    for scene in names:
        ws = Workspace(ROOT / "runs" / scene / "default")
        if not ws.stage_summary_path("fuse").is_file():
            print(f"{scene}: no finished default run, skipped", flush=True)
            continue
        c = candidates(ws)
        stored = len(read_point_ply(ws.fused_ply_path)["x"])
        ran = recorded_rule(ws)
        kept = int(keep_rule(c, **ran).sum())
        # thresholds compared as ratios here and as products in fusion may round apart on a few points
        if abs(kept - stored) > 1e-4 * stored:
            fail(f"{scene}: the rule of the default run's fusion config {ran} keeps {kept} points, the run has "
                 f"{stored}")
        print(f"{scene}: {len(c['xyz'])} candidates; the default run's rule {ran} keeps {kept}, the run has {stored}")
        truth = Truth(ROOT / "scenes" / scene)
        s, R, t = gt_similarity(ws.root, ROOT / "scenes" / scene)
        xyz = apply_similarity(s, R, t, c["xyz"].astype(np.float64))
        err = truth.distance(xyz) / truth.tau
        rows = {}
        for r in rules:
            rows[r] = score_subset(xyz, err, keep_rule(c, **RULES[r]), truth)
            print(f"{scene:12s} {r:14s} F {rows[r]['fscore']:.4f} P {rows[r]['precision']:.4f} "
                  f"R {rows[r]['recall']:.4f} F/2 {rows[r]['fscore_half']:.4f} points {rows[r]['points']}",
                  flush=True)
        entry = {"split": split(int(scene.rsplit("-", 1)[1])), "rules": rows}
        if args.classes:
            entry["classes"] = classes(c, err, keep_rule(c))
            print(json.dumps(entry["classes"]), flush=True)
        report["scenes"][scene] = entry
    for half in ("tune", "check"):
        sc = [e for e in report["scenes"].values() if e["split"] == half]
        if not sc:
            continue
        print(f"{half} half, {len(sc)} scenes, means:")
        for r in rules:
            m = {k: np.mean([e["rules"][r][k] for e in sc]) for k in ("fscore", "precision", "recall", "fscore_half")}
            worst = (min(e["rules"][r]["fscore"] - e["rules"]["default"]["fscore"] for e in sc)
                     if "default" in rules else 0.0)
            print(f"  {r:14s} F {m['fscore']:.4f} P {m['precision']:.4f} R {m['recall']:.4f} "
                  f"F/2 {m['fscore_half']:.4f}  worst dF vs default {worst:+.4f}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.json.with_suffix(".tmp")
        tmp.write_text(json.dumps(report, indent=1) + "\n")
        tmp.replace(args.json)


if __name__ == "__main__":
    sys.exit(main())
