"""Why a rendered scene's missing surface is missing, and whether OpenMVS has it: bench_completeness's
missing ground-truth pixels, each with what our depth map and OpenMVS's .dmap hold there.

    python bench/bench_missed.py SOURCE WORKSPACE OPENMVS [--stride 2] [--json FILE]

SOURCE is the MVSNet folder with ground-truth depth (plus ``gt_mesh.ply`` and ``gt_parts.json``, as
bench/suite.py writes them), WORKSPACE a finished mvs-recon workspace (depth and fuse done), OPENMVS the
folder of an OpenMVS DensifyPointCloud run on the same SfM (``depthNNNN.dmap``, ``scene_dense.ply`` with
``view_indices``; bench/suite.py's ``runs/<scene>/openmvs``). Every ``stride``-th GT pixel (both axes) of
every view is a surface point; it is missing (for either tool) when no point of that tool's cloud lies
within tau (1 % of the GT box diagonal, as bench/suite.py scores recall).

Per GT pixel, in its own view: its region (part from the closest GT triangle; for ``object`` parts the
surface normal splits walls facing the walk, walls across it and tops), |cos| surface-ray, where its depth
lies against the view's depth range (``views/pairs.json``), our depth's relative error and confidence, the
fusion mask, how many of our depth sources and of all views see it (GT depth within 1 %), how many of our
20 depth maps and of OpenMVS's .dmaps hold its depth within 1 %, and the views of OpenMVS's nearest point.
Each missing pixel of ours is charged to one reason, first match: ``out of range`` (its depth outside the
view's [depth_min, depth_max]), ``invalid`` (depth 0), ``wrong depth`` (more than 1 % off), ``low
confidence`` (<= fuse.min_confidence), ``fusion`` (not in the fusion mask), ``other``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
from bench_adapt import world_points
from bench_completeness import scene_run
from scipy.spatial import cKDTree

from mvs_pipeline.evaluation.pointcloud import load_points
from mvs_pipeline.geometry.similarity import apply_similarity
from mvs_pipeline.stages.mesh.texture import project

REL = 0.01  # depth agreement, relative (as bench_completeness)
REASONS = ("out of range", "invalid", "wrong depth", "low confidence", "fusion", "other")


def fail(message: str) -> None:
    print(f"bench_missed: error: {message}", file=sys.stderr)
    raise SystemExit(2)


def read_dmap(path: Path) -> dict:
    """An OpenMVS 2.x .dmap: depth [h,w] float32, confidence [h,w] (zeros when absent), K [3,3],
    cam_from_world [4,4], the image ids (reference first, then its neighbours) and the image's file name."""
    raw = path.read_bytes()
    if raw[:2] != b"DR":
        fail(f"{path} is not an OpenMVS depth map")
    flags = raw[2]
    _, _, w, h = np.frombuffer(raw, np.uint32, 4, 4)
    o = 28
    n = int(np.frombuffer(raw, np.uint16, 1, o)[0])
    name = raw[o + 2:o + 2 + n].decode()
    o += 2 + n
    n_ids = int(np.frombuffer(raw, np.uint32, 1, o)[0])
    ids = np.frombuffer(raw, np.uint32, n_ids, o + 4).tolist()
    o += 4 + 4 * n_ids
    K = np.frombuffer(raw, np.float64, 9, o).reshape(3, 3)
    R = np.frombuffer(raw, np.float64, 9, o + 72).reshape(3, 3)
    C = np.frombuffer(raw, np.float64, 3, o + 144)
    o += 168
    depth = np.frombuffer(raw, np.float32, w * h, o).reshape(h, w)
    o += 4 * w * h
    if flags & 2:
        o += 12 * w * h
    conf = np.frombuffer(raw, np.float32, w * h, o).reshape(h, w) if flags & 4 else np.zeros((h, w), np.float32)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ C
    return {"depth": depth, "conf": conf, "K": K, "cam_from_world": T, "ids": ids, "name": name}


def read_view_counts(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Points [N,3] and the number of views [N] of an OpenMVS scene_dense.ply (binary, view_indices)."""
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end].decode().splitlines()
    props = [ln.split() for ln in header if ln.startswith("property")]
    n = int(next(ln.split()[2] for ln in header if ln.startswith("element vertex")))
    sizes = {"float32": 4, "float": 4, "uint8": 1, "uchar": 1, "uint32": 4, "int32": 4}
    pts, counts = np.empty((n, 3), np.float32), np.zeros(n, np.int32)
    o = end
    for i in range(n):
        for p in props:
            if p[1] == "list":
                c = raw[o]
                if p[-1] == "view_indices":
                    counts[i] = c
                o += 1 + c * sizes[p[3]]
            else:
                if p[2] in "xyz":
                    pts[i, "xyz".index(p[2])] = np.frombuffer(raw, np.float32, 1, o)[0]
                o += sizes[p[1]]
    return pts, counts


def lookup(depth: np.ndarray, X: np.ndarray, K: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                                         np.ndarray]:
    """Map depth at the projections of X [N,3] (0 outside), their z [N] and the pixel index [N]."""
    h, w = depth.shape
    uv, z = project(X, K, T)
    u, v = np.round(uv[:, 0]), np.round(uv[:, 1])
    inside = (z > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
    idx = np.where(inside, np.clip(v, 0, h - 1).astype(int) * w + np.clip(u, 0, w - 1).astype(int), 0)
    d = np.where(inside, depth.reshape(-1)[idx], 0.0)
    return d, z, idx


def agrees(d: np.ndarray, z: np.ndarray) -> np.ndarray:
    return (d > 0) & (np.abs(d - z) < REL * z)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("source", type=Path)
    ap.add_argument("workspace", type=Path)
    ap.add_argument("openmvs", type=Path)
    ap.add_argument("--stride", type=int, default=2)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    src, ws, om_dir, st = args.source, args.workspace, args.openmvs, args.stride
    for need in (src / "depths", src / "gt_mesh.ply", ws / "fused" / "fused.ply", ws / "views" / "pairs.json",
                 om_dir / "scene_dense.ply"):
        if not need.exists():
            fail(f"{need} is missing")
    import open3d as o3d

    fuse_cfg, n_sources, (s, R, t), model, by_stem, pairs, stems, cams, gts = scene_run(src, ws)
    ours = {k: np.load(ws / "depth" / f"{k}.depth.npy") for k in stems}
    confs = {k: np.load(ws / "depth" / f"{k}.conf.npy") for k in stems}
    dmaps = {}
    for p in sorted(om_dir.glob("depth*.dmap")):
        m = read_dmap(p)
        dmaps[m["ids"][0]] = m
    om_stem = {i: Path(m["name"]).stem for i, m in dmaps.items()}
    dmap_of = {v: dmaps[i] for i, v in om_stem.items()}
    worlds = {k: world_points(gts[k], cams[k]) for k in stems}
    every = np.concatenate([worlds[k][gts[k] > 0] for k in stems])
    tau = 0.01 * float(np.linalg.norm(every.max(0) - every.min(0)))
    tree_ours = cKDTree(apply_similarity(s, R, t, load_points(ws / "fused" / "fused.ply")))
    om_pts, om_views = read_view_counts(om_dir / "scene_dense.ply")
    tree_om = cKDTree(apply_similarity(s, R, t, om_pts.astype(np.float64)))
    mesh = o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(src / "gt_mesh.ply")))
    raycast = o3d.t.geometry.RaycastingScene()
    raycast.add_triangles(mesh)
    tri_part = np.zeros(int(mesh.triangle.indices.shape[0]), np.int8)  # 0 ground, 1 object
    for part, ranges in json.loads((src / "gt_parts.json").read_text()).items():
        for a, b in ranges:
            tri_part[a:b] = 0 if part == "ground" else 1
    centres = np.stack([-c.cam_from_world[:3, :3].T @ c.cam_from_world[:3, 3] for c in cams.values()])
    walk = np.linalg.svd(centres - centres.mean(0))[2][0]
    rows = []
    for k in stems:
        g = gts[k][::st, ::st]
        valid = g > 0
        X = worlds[k][::st, ::st][valid]
        w_ = worlds[k]
        normal = np.cross(np.gradient(w_, axis=1), np.gradient(w_, axis=0))[::st, ::st][valid]
        normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-12
        c = cams[k]
        centre = -c.cam_from_world[:3, :3].T @ c.cam_from_world[:3, 3]
        ray = (X - centre) / np.linalg.norm(X - centre, axis=1, keepdims=True)
        cos = np.abs((normal * ray).sum(1))
        q = o3d.core.Tensor(np.ascontiguousarray(X, np.float32))
        part = tri_part[raycast.compute_closest_points(q)["primitive_ids"].numpy().astype(np.int64)]
        if k == stems[0]:
            up_votes = normal[part == 0]
            up = np.median(up_votes * np.sign(up_votes @ up_votes[0])[:, None], 0)
            up /= np.linalg.norm(up)
        # region: ground; object tops (normal along up); walls facing the walk; walls across it
        nu, nw = np.abs(normal @ up), np.abs(normal @ walk)
        region = np.where(part == 0, 0, np.where(nu > 0.8, 1, np.where(nw < 0.5, 2, 3)))
        miss_ours = ~(tree_ours.query(X, distance_upper_bound=tau)[0] < tau)
        d_om_near, i_om = tree_om.query(X, distance_upper_bound=tau)
        miss_om = ~(d_om_near < tau)
        om_nviews = np.where(miss_om, 0, om_views[np.minimum(i_om, len(om_views) - 1)])
        Y = (X - t) @ R / s  # SfM frame
        sfm = model.cameras[by_stem[k]]
        h, w = ours[k].shape
        d, z, idx = lookup(ours[k], Y, sfm.K_at(h, w), sfm.cam_from_world)
        conf = confs[k].reshape(-1)[idx]
        kept = (cv2.imread(str(ws / "fused" / "masks" / f"{k}.png"), cv2.IMREAD_GRAYSCALE) > 0).reshape(-1)[idx]
        info = pairs[by_stem[k]]
        lo, hi = float(info["depth_min"]), float(info["depth_max"])
        rng = np.where(z < lo, -1, np.where(z > hi, 1, 0))
        rel = np.where(d > 0, np.abs(d - z) / z, np.inf)
        dm = dmap_of[k]
        d_om, z_om, _ = lookup(dm["depth"], Y, dm["K"], dm["cam_from_world"])
        om_ok = agrees(d_om, z_om)
        srcs = [Path(n).stem for n in info["sources"][:n_sources]]
        om_srcs = [om_stem[i] for i in dm["ids"][1:] if i in om_stem]
        vis = np.zeros(len(X), np.int32)
        svis = np.zeros(len(X), np.int32)
        om_svis = np.zeros(len(X), np.int32)
        n_ours = agrees(d, z).astype(np.int32)
        n_om = om_ok.astype(np.int32)
        for j in stems:
            if j == k:
                continue
            cj = cams[j]
            gj, zj, _ = lookup(gts[j], X, cj.K, cj.cam_from_world)
            seen = agrees(gj, zj)
            vis += seen
            svis += seen & (j in srcs)
            om_svis += seen & (j in om_srcs)
            sj = model.cameras[by_stem[j]]
            hj, wj = ours[j].shape
            n_ours += agrees(*lookup(ours[j], Y, sj.K_at(hj, wj), sj.cam_from_world)[:2]) & seen
            n_om += agrees(*lookup(dmap_of[j]["depth"], Y, dmap_of[j]["K"], dmap_of[j]["cam_from_world"])[:2]) & seen
        grey = cv2.cvtColor(cv2.imread(str(src / "images" / f"{k}.jpg")), cv2.COLOR_BGR2GRAY).astype(np.float32)
        mean = cv2.blur(grey, (7, 7))
        tex = np.sqrt(np.maximum(cv2.blur(grey * grey, (7, 7)) - mean * mean, 0))[::st, ::st][valid]
        reason = np.select([rng != 0, d <= 0, rel > REL, conf <= float(fuse_cfg.get("min_confidence", 0.5)), ~kept],
                           [0, 1, 2, 3, 4], 5)
        rows.append(np.column_stack([np.full(len(X), int(k)), region, cos, rng, rel, conf, miss_ours, miss_om,
                                     reason, vis, svis, om_svis, n_ours, n_om, om_nviews, tex, z / lo, z / hi,
                                     om_ok]))
        print(f"{k}: {int(miss_ours.sum())} / {len(X)} missing (OpenMVS {int(miss_om.sum())}); range "
              f"[{lo:.3g}, {hi:.3g}], GT depth {np.percentile(z, 1):.3g}..{np.percentile(z, 99):.3g}, "
              f"OpenMVS range file sources {om_srcs}, ours {srcs}", flush=True)
    a = np.concatenate(rows)
    cols = ("view", "region", "cos", "range", "rel", "conf", "miss_ours", "miss_om", "reason", "vis", "svis",
            "om_svis", "n_ours", "n_om", "om_nviews", "tex", "z_over_min", "z_over_max", "om_ok")
    tables = report(a, cols)
    if args.json:
        np.save(args.json.with_suffix(".npy"), a.astype(np.float32))
        args.json.write_text(json.dumps({"tau": tau, "stride": st, "columns": cols, "tables": tables}, indent=1))


def report(a: np.ndarray, cols: tuple[str, ...]) -> dict:
    """Print the tables of per-pixel rows a [N,len(cols)] and return them ({title: {class: [share of GT,
    recall ours, recall OpenMVS, % of our misses, % of our misses OpenMVS covers]}})."""
    out: dict = {}
    c = {n: a[:, i] for i, n in enumerate(cols)}
    total = len(a)
    mo, mm = c["miss_ours"] > 0, c["miss_om"] > 0
    print(f"\nGT pixels {total}: recall ours {1 - mo.mean():.4f}, OpenMVS {1 - mm.mean():.4f}; missed by ours "
          f"{int(mo.sum())}, of them covered by OpenMVS {int((mo & ~mm).sum())} ({(mo & ~mm).sum() / total:.4f} "
          "of all GT)")

    def table(title: str, key: np.ndarray, names: list[str]) -> None:
        gain = max((mo & ~mm).sum(), 1)
        rows = out.setdefault(title, {})
        print(f"\n{title:32s} {'share GT':>9s} {'R ours':>7s} {'R OMVS':>7s} {'miss%':>6s} {'OM has%':>8s}")
        for i, n in enumerate(names):
            m = key == i
            if not m.any():
                continue
            print(f"  {n:30s} {m.mean():9.4f} {1 - mo[m].mean():7.4f} {1 - mm[m].mean():7.4f} "
                  f"{100 * (m & mo).sum() / mo.sum():6.1f} {100 * (m & mo & ~mm).sum() / gain:8.1f}")
            rows[n] = [round(float(x), 4) for x in (m.mean(), 1 - mo[m].mean(), 1 - mm[m].mean(),
                                                    100 * (m & mo).sum() / mo.sum(), 100 * (m & mo & ~mm).sum() / gain)]

    table("region", c["region"], ["ground", "object top", "wall facing walk", "wall across walk"])
    table("|cos| surface-ray", np.digitize(c["cos"], [0.2, 0.4, 0.6]), ["<0.2", "0.2-0.4", "0.4-0.6", ">=0.6"])
    table("GT depth vs view range", c["range"] + 1, ["below min", "inside", "above max"])
    table("reason (ours missing)", np.where(mo, c["reason"], -1), list(REASONS))
    table("depth sources seeing it", np.minimum(c["svis"], 3), ["0", "1", "2", ">=3"])
    table("OpenMVS sources seeing it", np.minimum(c["om_svis"], 3), ["0", "1", "2", ">=3"])
    table("views seeing it", np.digitize(c["vis"], [1, 2, 3, 5, 8]), ["0", "1", "2", "3-4", "5-7", ">=8"])
    table("our maps right there", np.minimum(c["n_ours"], 4), ["0", "1", "2", "3", ">=4"])
    table("OpenMVS maps right there", np.minimum(c["n_om"], 4), ["0", "1", "2", "3", ">=4"])
    table("texture (grey std 7x7)", np.digitize(c["tex"], [2, 5, 10, 20]), ["<2", "2-5", "5-10", "10-20", ">=20"])
    above = mo & (c["range"] > 0)
    if above.any():
        r = c["z_over_max"][above]
        print(f"\nours missing above the range: GT depth / depth_max median {np.median(r):.3f}, p90 "
              f"{np.percentile(r, 90):.3f}; OpenMVS's own map right there on {c['om_ok'][above].mean():.3f}")
    for name, m in (("missing (ours)", mo), ("missing, OpenMVS has it", mo & ~mm)):
        print(f"\n{name}: by region x reason (share of this set)")
        grid = out.setdefault(f"{name}: region x reason", {})
        for i, rn in enumerate(["ground", "object top", "wall facing walk", "wall across walk"]):
            cells = [(m & (c["region"] == i) & (c["reason"] == j)).sum() / max(m.sum(), 1) for j in range(len(REASONS))]
            grid[rn] = dict(zip(REASONS, [round(float(x), 4) for x in cells], strict=True))
            print(f"  {rn:18s} " + " ".join(f"{x:8.3f}" for x in cells))
        print("  " + " " * 18 + " ".join(f"{x[:8]:>8s}" for x in REASONS))
    inside_wrong = mo & (c["reason"] == 2)
    if inside_wrong.any():
        e = c["rel"][inside_wrong]
        print(f"\nwrong depth (in range): rel error median {np.median(e):.3f}, share < 3 % {np.mean(e < 0.03):.3f}; "
              f"OpenMVS own map right {c['om_ok'][inside_wrong].mean():.3f}; conf median "
              f"{np.median(c['conf'][inside_wrong]):.3f}")
    near = mo & ~mm
    if near.any():
        print(f"OpenMVS points covering our misses: views per point median {np.median(c['om_nviews'][near]):.0f}, "
              f"share with 2 views {np.mean(c['om_nviews'][near] <= 2):.3f}")
    return out


if __name__ == "__main__":
    sys.exit(main())
