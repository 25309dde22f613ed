"""The mesh trim's variants on suite scenes (tune on the even seeds only): Poisson once per scene, then
each variant's trimming (spacing cap, pixel-footprint factor, carving views) scored against the exact
geometry (mesh F at 1 %, as bench_mesh). Reads the cached workspaces (DATA/runs/SCENE/ours, else the
suite's default run), writes nothing there; the table goes to stdout and data/tmp/tune_SCENES.json.

    [MVS_SUITE_DIR=SUITE] PYTHONPATH=. python bench/tune_mesh_trim.py object-0 block-0 room-0 facades-0 thin-0

("base" is the trim before the footprint test; the default now is "ff1".)
"""
import copy
import json
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d
from bench_dense import gt_similarity
from bench_mesh import SUITE, Truth, find_scene

from mvs_pipeline.evaluation.mesh import mesh_metrics
from mvs_pipeline.geometry.free_space import far_from_cloud, pixel_footprint, voxel_centres
from mvs_pipeline.geometry.similarity import apply_similarity
from mvs_pipeline.stages.mesh.stage import MeshConfig, octree_cell
from mvs_pipeline.stages.mesh.trim import carve_votes, depth_views
from mvs_pipeline.workspace import Workspace

VARIANTS = {  # name: (cap, footprint_factor, carve_views)
    "base": (4, 0, 2), "cap2": (2, 0, 2), "ff1": (4, 1, 2), "ff2": (4, 2, 2), "ff3": (4, 3, 2),
    "ff1c8": (8, 1, 2), "ff2c8": (8, 2, 2), "cv1": (4, 0, 1), "ff2cv1": (4, 2, 1), "ff1cv1": (4, 1, 1),
}
data = Path("data/meshbench")
out = {}
for name in sys.argv[1:]:
    t0 = time.perf_counter()
    _, scene = find_scene(name, data)
    root = data / "runs" / name / "ours"
    if not (root / "fused" / "fused.ply").is_file():
        root = SUITE / "runs" / name / "default"
    ws = Workspace(root)
    s, R, t = gt_similarity(root, scene)
    truth = Truth(scene)
    cfg = MeshConfig()
    pcd = o3d.io.read_point_cloud(str(ws.fused_ply_path))
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh0, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=cfg.depth,
                                                                                point_weight=cfg.point_weight)
    dens = np.asarray(dens)
    mesh0.remove_vertices_by_mask(dens < np.quantile(dens, cfg.trim_quantile))
    cloud = np.asarray(pcd.points)
    cell = octree_cell(cloud, cfg.depth)
    V = np.asarray(mesh0.vertices)
    centres = voxel_centres(cloud, cell / 4)
    K, T, sizes = depth_views(ws)
    fp = pixel_footprint(V, K, T, sizes)
    free, seen, _ = carve_votes(ws, V, cell)
    tau_ws = truth.tau / s
    print(f"\n{name}: {len(cloud)} pts, cell {cell:.4g} = {cell / tau_ws:.2f} tau; footprint/cell q10/50/90 "
          f"{np.quantile(fp[np.isfinite(fp)] / cell, [0.1, 0.5, 0.9]).round(3)}; prep {time.perf_counter() - t0:.0f} s",
          flush=True)
    rows = {}
    for vname, (cap, ff, cv) in VARIANTS.items():
        far = far_from_cloud(V, centres, cell, cap=cap, footprint=fp if ff else None, footprint_factor=ff or 1)
        rem = far | ((free >= cv) & (free > seen))
        m = copy.deepcopy(mesh0)
        m.remove_vertices_by_mask(rem)
        ids, counts, _ = m.cluster_connected_triangles()
        ids, counts = np.asarray(ids), np.asarray(counts)
        m.remove_triangles_by_mask((counts < cfg.min_component_fraction * counts.max())[ids])
        m.remove_degenerate_triangles()
        m.remove_unreferenced_vertices()
        v, f = apply_similarity(s, R, t, np.asarray(m.vertices)), np.asarray(m.triangles)
        r = mesh_metrics(v, f, truth.points, truth.tau, None, (truth.vertices, truth.faces), workers=2).as_dict()
        rows[vname] = {k: round(r[k], 4) for k in ("fscore", "precision", "recall", "coverage")}
        rows[vname]["removed"] = int(rem.sum())
        print(f"  {vname:8s} F {r['fscore']:.4f} P {r['precision']:.4f} R {r['recall']:.4f} cov {r['coverage']:.3f}"
              f"  removed {rem.sum()} of {len(V)}", flush=True)
    out[name] = rows
    print(f"  {name} total {time.perf_counter() - t0:.0f} s", flush=True)
Path("data/tmp").mkdir(parents=True, exist_ok=True)
Path(f"data/tmp/tune_{'_'.join(sys.argv[1:])}.json").write_text(json.dumps(out, indent=1))
