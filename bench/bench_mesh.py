"""The mesh people hold (#35): our mesh and our cloud against the exact truth, and OpenMVS's meshes beside
them on the same cameras.

Per scene (a rendered scene with exact geometry: ``images/``, ``cams/``, ``depths/``, ``gt_mesh.ply``, as
``bench/suite.py`` writes them):

1. **ours**: a finished default workspace (``python -m mvs_pipeline PHOTOS OUT``, defaults; run when absent).
   Seeded with the suite's shared SfM + views when the suite has them for the scene, so that the suite's
   cached OpenMVS dense cloud is on the same cameras. Stage times are read from the stage summaries.
2. **OpenMVS 2.3** (../shared/peers/openmvs, a benchmark peer, never a dependency) on our workspace's SfM:
   DensifyPointCloud with the suite's settings (``--max-resolution`` at our depth size; the suite's cached
   run is reused when it was made on the same SfM), then ReconstructMesh (Delaunay + graph cut) and
   TextureMesh with their defaults (as ``mesh.sh``) on its own dense cloud, and on ours: our fused.ply
   converted to a point cloud with views (each point's views: the reference view it came from plus every
   view whose depth map agrees with it within 1 % of the depth), given to ReconstructMesh with ``-p`` on the
   same scene_dense.mvs. Each step timed; outputs cached under DATA/runs/SCENE/openmvs.
3. **scores**, all in the ground truth's frame (``bench_dense.gt_similarity``: the SfM mapped onto the
   rendered cameras): meshes with ``mvs_pipeline.evaluation.mesh.mesh_metrics`` (``mvs-recon eval mesh``:
   area-uniform surface samples at tau / 4), clouds the same way with their points as the samples:
   precision / recall / F at tau = 1 % of the diagonal of the GT points' box (GT points: every GT depth
   pixel of every view, 400 k sampled, as the suite), normal consistency (GT normals from the closest GT
   triangle), coverage of the GT mesh's area; also ``precision_exact`` (share of samples within tau of
   the exact GT surface, so a surface the photos never saw but which is true is not counted wrong) and
   ``fscore_exact`` (its F with the same recall).
4. **renders**: each mesh (ours textured, OpenMVS textured) ray cast from two photos' viewpoints, next to
   the photo, into RESULTS/mesh_renders/SCENE/ (not committed).

    python bench/bench_mesh.py SCENE [SCENE ...] [--data data/meshbench] [--rescore]

SCENE is a suite scene name (``object-0``: looked up in the suite's cache, then in DATA/scenes) or a scene
folder. Prints a table per scene and writes ``bench/results/mesh_SCENE.json``. Run one scene per
``flock /tmp/heavy.lock`` hold: the timings are only meaningful on a quiet machine.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from bench_adapt import gt_points
from bench_dense import OPENMVS, fail, gt_similarity, openmvs_bin
from scipy.spatial import cKDTree
from suite import surface_distance

from mvs_pipeline.evaluation.mesh import load_mesh, mesh_metrics, sample_surface
from mvs_pipeline.geometry.similarity import apply_similarity
from mvs_pipeline.io.colmap import read_sparse_model
from mvs_pipeline.workspace import Workspace

REPO = Path(__file__).resolve().parent.parent
RESULTS = REPO / "bench" / "results"
SUITE = Path(os.environ.get("MVS_SUITE_DIR", REPO / "data" / "suite"))
"""bench/suite.py's cache (scenes, shared SfM, OpenMVS): this checkout's data/suite, or $MVS_SUITE_DIR."""
VIEW_TOL = 0.01  # relative depth agreement for a view to count as seeing one of our points


# --- ground truth and scores ----------------------------------------------------------------------
class Truth:
    """GT of a rendered scene: visible points (GT depth pixels) with the normals of their closest GT
    triangle, the GT mesh, tau and an exact point-to-surface distance."""

    def __init__(self, scene: Path, max_points: int = 400_000):
        import open3d as o3d

        m = o3d.io.read_triangle_mesh(str(scene / "gt_mesh.ply"))
        self.vertices, self.faces = np.asarray(m.vertices, np.float64), np.asarray(m.triangles, np.int64)
        self.raycast = o3d.t.geometry.RaycastingScene()
        self.raycast.add_triangles(o3d.core.Tensor(self.vertices.astype(np.float32)),
                                   o3d.core.Tensor(self.faces.astype(np.uint32)))
        self.points = gt_points(scene, max_points).astype(np.float64)
        self.tau = 0.01 * float(np.linalg.norm(self.points.max(0) - self.points.min(0)))
        closest = self.raycast.compute_closest_points(o3d.core.Tensor(self.points.astype(np.float32)))
        self.normals = closest["primitive_normals"].numpy().astype(np.float64)

    def distance(self, points: np.ndarray) -> np.ndarray:
        return surface_distance(self.raycast, points)


def _rounded(d: dict) -> dict:
    return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in d.items()}


def score_mesh(vertices: np.ndarray, faces: np.ndarray, truth: Truth) -> dict:
    """mesh_metrics (as ``mvs-recon eval mesh``) plus the exact precision of the same samples."""
    m = mesh_metrics(vertices, faces, truth.points, truth.tau, truth.normals, (truth.vertices, truth.faces),
                     workers=2).as_dict()
    samples, _, _ = sample_surface(vertices, faces, m["spacing"], 0)
    m["precision_exact"] = pe = float((truth.distance(samples) < truth.tau).mean())
    m["fscore_exact"] = 2 * pe * m["recall"] / max(pe + m["recall"], 1e-12)
    m.update(vertices=int(len(vertices)), triangles=int(len(faces)))
    return _rounded(m)


def score_cloud(points: np.ndarray, normals: np.ndarray | None, truth: Truth) -> dict:
    """The figures of :func:`score_mesh` for a cloud, its points taken as the samples."""
    tau = truth.tau
    d_acc, i_acc = cKDTree(truth.points).query(points, workers=2)
    tree = cKDTree(points)
    d_comp, i_comp = tree.query(truth.points, workers=2)
    p, r = float((d_acc < tau).mean()), float((d_comp < tau).mean())
    out = {"threshold": tau, "precision": p, "recall": r, "fscore": 2 * p * r / max(p + r, 1e-12),
           "accuracy_mean": float(d_acc.mean()), "completeness_mean": float(d_comp.mean())}
    if normals is not None:
        n = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        cos = [np.abs(np.sum(n[d_acc < tau] * truth.normals[i_acc[d_acc < tau]], 1)).mean(),
               np.abs(np.sum(truth.normals[d_comp < tau] * n[i_comp[d_comp < tau]], 1)).mean()]
        out["normal_consistency"] = float(np.mean(cos))
    gt_samples, _, _ = sample_surface(truth.vertices, truth.faces, tau / 4, 1)
    # bounded: a GT sample far from every point would otherwise search much of the tree
    out["coverage"] = float((tree.query(gt_samples, distance_upper_bound=tau, workers=2)[0] < tau).mean())
    out["precision_exact"] = pe = float((truth.distance(points) < tau).mean())
    out["fscore_exact"] = 2 * pe * r / max(pe + r, 1e-12)
    out["points"] = int(len(points))
    return _rounded(out)


def read_cloud(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    import open3d as o3d

    pcd = o3d.io.read_point_cloud(str(path))
    return np.asarray(pcd.points, np.float64), (np.asarray(pcd.normals, np.float64) if pcd.has_normals() else None)


# --- our run --------------------------------------------------------------------------------------
def python_env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), str(REPO / "bench"), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def stage_times(ws: Workspace) -> dict:
    out = {}
    for stage in ("sfm", "views", "depth", "fuse", "mesh"):
        s = ws.read_summary(stage) or {}
        out[f"{stage}_s"] = (s.get("timing") or {}).get("wall_s")
    mesh = ws.read_summary("mesh") or {}
    tex = mesh.get("texture") or {}
    out["poisson_s"] = mesh.get("poisson_s")
    out["texture_s"] = ((tex.get("seconds") or {}).get("total") if isinstance(tex, dict) else None)
    out["texture_failed"] = tex.get("failed") if isinstance(tex, dict) else None
    out["textured"] = ws.textured_glb_path.is_file()
    out["fused_points"] = (ws.read_summary("fuse") or {}).get("points")
    out["mesh_triangles"] = mesh.get("triangles")
    return out


def ensure_ours(name: str, scene: Path, run_dir: Path) -> Workspace:
    """Our default workspace for the scene (run when it has no finished mesh stage)."""
    dest = run_dir / "ours"
    ws = Workspace(dest)
    if (ws.read_summary("mesh") or {}).get("ply") and ws.mesh_ply_path.is_file():
        return ws
    base = SUITE / "runs" / name / "base"
    if not dest.exists() and (base / "sfm" / "sparse" / "images.bin").is_file():
        # the suite's SfM + views (our defaults), so its cached OpenMVS cloud is on the same cameras
        shutil.copytree(base, dest, ignore=shutil.ignore_patterns("mvs_pipeline.log"))
        print(f"{name}: ours seeded with the suite's SfM + views ({base})", flush=True)
    t = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "mvs_pipeline", str(scene / "images"), str(dest)], env=python_env(),
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    print(f"{name}: mvs-recon {scene / 'images'} {dest}: exit {res.returncode} in {time.perf_counter() - t:.0f} s",
          flush=True)
    if res.returncode != 0:
        fail(f"our run failed on {name}: {res.stderr.strip().splitlines()[-3:]}")
    return ws


# --- OpenMVS --------------------------------------------------------------------------------------
def sfm_hash(ws: Workspace) -> str:
    return hashlib.sha1((ws.sparse_dir / "images.bin").read_bytes()).hexdigest()[:16]


def colmap_image_order(images_bin: Path) -> list[str]:
    """Image names in the order images.bin stores them (InterfaceCOLMAP's image indices)."""
    import struct

    names = []
    with open(images_bin, "rb") as f:
        (count,) = struct.unpack("<Q", f.read(8))
        for _ in range(count):
            f.read(4 + 8 * 7 + 4)
            name = b""
            while (c := f.read(1)) != b"\0":
                name += c
            (n2d,) = struct.unpack("<Q", f.read(8))
            f.read(24 * n2d)
            names.append(name.decode())
    return names


def peer_bin() -> Path:
    """The peer's prebuilt bin/ when its binaries find their libraries (no apt-get then), else build.sh's."""
    folder = OPENMVS / "bin"
    ok = all((folder / f).is_file() and "not found" not in subprocess.run(
        ["ldd", str(folder / f)], capture_output=True, text=True).stdout
        for f in ("InterfaceCOLMAP", "DensifyPointCloud", "ReconstructMesh", "TextureMesh"))
    return folder if ok else openmvs_bin("auto")


def run_tool(bin_dir: Path, tool: str, args: list[str], cwd: Path) -> float:
    t = time.perf_counter()
    with open(cwd / "openmvs.log", "a") as log:
        res = subprocess.run([str(bin_dir / tool), *args, "--process-priority", "0"], cwd=cwd, stdout=log,
                             stderr=subprocess.STDOUT)
    wall = time.perf_counter() - t
    if res.returncode != 0:
        fail(f"OpenMVS {tool} failed (exit {res.returncode}) in {cwd}; see {cwd / 'openmvs.log'}")
    return round(wall, 1)


def depth_size(ws: Workspace) -> int:
    """The longest side of our depth maps (what DensifyPointCloud is capped at, as the suite does)."""
    return max(max(np.load(p, mmap_mode="r").shape) for p in sorted(ws.depth_dir.glob("*.depth.npy"))[:3])


def ensure_dense(ws: Workspace, name: str, dest: Path, bin_dir: Path) -> dict:
    record = dest / "dense.json"
    key = sfm_hash(ws)
    if record.is_file() and json.loads(record.read_text()).get("sfm_hash") == key:
        return json.loads(record.read_text())
    if dest.exists():
        shutil.rmtree(dest)
    dest.mkdir(parents=True)
    (dest / "in").mkdir()
    (dest / "in" / "images").symlink_to(ws.images_dir.resolve())
    suite = SUITE / "runs" / name / "openmvs"
    cached = suite / "run.json"
    if cached.is_file() and json.loads(cached.read_text()).get("sfm_hash") == key:
        for f in ("scene.mvs", "scene_dense.mvs", "scene_dense.ply"):
            shutil.copy(suite / f, dest / f)
        row = {k: v for k, v in json.loads(cached.read_text()).items() if k != "sfm_hash"}
        row["from"] = str(suite)
    else:
        (dest / "in" / "sparse").mkdir()
        for f in ("cameras.bin", "images.bin", "points3D.bin"):
            shutil.copy(ws.sparse_dir / f, dest / "in" / "sparse" / f)
        run_tool(bin_dir, "InterfaceCOLMAP", ["-i", "in", "-o", "scene.mvs", "--image-folder", "in/images"], dest)
        size = depth_size(ws)
        row = {"densify_s": run_tool(bin_dir, "DensifyPointCloud", [
            "scene.mvs", "--resolution-level", "0", "--min-resolution", "320", "--max-resolution", str(size),
            "--number-views", "5", "--iters", "3", "--number-views-fuse", "3", "--tower-mode", "0"], dest),
            "max_resolution": size}
    row["sfm_hash"] = key
    record.write_text(json.dumps(row, indent=1))
    return row


def write_cloud_with_views(ws: Workspace, path: Path) -> dict:
    """Our fused.ply as the point cloud with views ReconstructMesh takes (PLY: x y z, normals, colours,
    view_indices): each point's reference view (fusion writes the points of each reference image in turn)
    plus every view whose depth map holds its depth within VIEW_TOL; indices in InterfaceCOLMAP's order."""
    import open3d as o3d

    from mvs_pipeline.io.depthmap import load_map

    pcd = o3d.io.read_point_cloud(str(ws.fused_ply_path))
    xyz = np.asarray(pcd.points, np.float64)
    nrm = np.asarray(pcd.normals, np.float32) if pcd.has_normals() else np.zeros((len(xyz), 3), np.float32)
    rgb = (np.clip(np.asarray(pcd.colors) * 255, 0, 255).round().astype(np.uint8) if pcd.has_colors()
           else np.full((len(xyz), 3), 128, np.uint8))
    order = colmap_image_order(ws.sparse_dir / "images.bin")
    index = {n: i for i, n in enumerate(order)}
    per_image = (ws.read_summary("fuse") or {}).get("images") or {}
    counts = [(n, int(c["after_mask_bbox"])) for n, c in per_image.items()]
    if sum(c for _, c in counts) != len(xyz):
        fail(f"{ws.fused_ply_path}: {len(xyz)} points but the fuse summary's images add up to "
             f"{sum(c for _, c in counts)}; cannot tell each point's reference view")
    seen = np.zeros((len(xyz), len(order)), bool)
    start = 0
    for n, c in counts:
        seen[start:start + c, index[n]] = True
        start += c
    cameras = read_sparse_model(ws.sparse_dir, with_points=False).cameras
    for n in order:
        if n not in cameras or not ws.depth_path(n).is_file():
            continue
        depth = load_map(ws.depth_path(n))
        h, w = depth.shape
        cam = cameras[n]
        K = cam.K_at(h, w)
        p = xyz @ cam.cam_from_world[:3, :3].T + cam.cam_from_world[:3, 3]
        z = p[:, 2]
        ok = z > 1e-9
        u = np.full(len(z), -1, np.int64)
        v = np.full(len(z), -1, np.int64)
        u[ok] = np.round(K[0, 0] * p[ok, 0] / z[ok] + K[0, 2]).astype(np.int64)
        v[ok] = np.round(K[1, 1] * p[ok, 1] / z[ok] + K[1, 2]).astype(np.int64)
        ok &= (u >= 0) & (u < w) & (v >= 0) & (v < h)
        d = np.zeros(len(z), np.float32)
        d[ok] = depth[v[ok], u[ok]]
        ok &= np.isfinite(d) & (d > 0) & (np.abs(z - d) < VIEW_TOL * np.maximum(d, 1e-12))
        seen[ok, index[n]] = True
    k = seen.sum(1)
    kmax = int(k.max())
    # each point's view indices first, in increasing order, then padding that the byte mask drops
    idx = np.argsort(~seen, axis=1, kind="stable")[:, :kmax].astype("<u4")
    fixed = np.zeros(len(xyz), np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"),
                                         ("nz", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1"), ("n", "u1")]))
    fixed["x"], fixed["y"], fixed["z"] = xyz.T.astype(np.float32)
    fixed["nx"], fixed["ny"], fixed["nz"] = nrm.T
    fixed["r"], fixed["g"], fixed["b"] = rgb.T
    fixed["n"] = k.astype(np.uint8)
    rows = np.concatenate([fixed.view(np.uint8).reshape(len(xyz), -1), idx.view(np.uint8).reshape(len(xyz), -1)], 1)
    keep = np.concatenate([np.ones((len(xyz), fixed.dtype.itemsize), bool),
                           np.repeat(np.arange(kmax)[None, :] < k[:, None], 4, axis=1)], 1)
    header = ("ply\nformat binary_little_endian 1.0\ncomment mvs_pipeline fused.ply with views (bench_mesh)\n"
              f"element vertex {len(xyz)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property float nx\nproperty float ny\nproperty float nz\nproperty uchar red\nproperty uchar green\n"
              "property uchar blue\nproperty list uchar uint view_indices\nend_header\n")
    with open(path, "wb") as f:
        f.write(header.encode())
        f.write(rows[keep].tobytes())
    return {"points": int(len(xyz)), "mean_views": round(float(k.mean()), 2), "max_views": kmax}


def ensure_openmvs(ws: Workspace, name: str, run_dir: Path, bin_dir: Path, clouds=("omvs", "ours")) -> dict:
    dest = run_dir / "openmvs"
    out = {"dense": ensure_dense(ws, name, dest, bin_dir)}
    key = out["dense"]["sfm_hash"]
    for cloud in clouds:
        record = dest / f"mesh_{cloud}.json"
        if record.is_file() and json.loads(record.read_text()).get("sfm_hash") == key and (
                cloud == "omvs" or json.loads(record.read_text()).get("fused") == _fused_id(ws)):
            out[cloud] = json.loads(record.read_text())
            continue
        row: dict = {"sfm_hash": key}
        args = ["scene_dense.mvs"]
        if cloud == "ours":
            t = time.perf_counter()
            row["conversion"] = write_cloud_with_views(ws, dest / "ours_views.ply")
            row["conversion"]["seconds"] = round(time.perf_counter() - t, 1)
            row["fused"] = _fused_id(ws)
            args += ["-p", "ours_views.ply"]
        stem = f"mesh_{cloud}"
        row["reconstruct_s"] = run_tool(bin_dir, "ReconstructMesh", [*args, "-o", f"{stem}.mvs"], dest)
        row["texture_s"] = run_tool(bin_dir, "TextureMesh", ["scene_dense.mvs", "--mesh-file", f"{stem}.ply",
                                                              "-o", f"{stem}_texture.mvs"], dest)
        record.write_text(json.dumps(row, indent=1))
        out[cloud] = row
    return out


def _seeded(ws: Workspace, name: str) -> bool:
    """Whether our workspace's SfM + views are the suite's (copied: their times are the suite's run)."""
    base = Workspace(SUITE / "runs" / name / "base")
    return (base.sparse_dir / "images.bin").is_file() and sfm_hash(base) == sfm_hash(ws)


def _fused_id(ws: Workspace) -> str:
    st = ws.fused_ply_path.stat()
    return f"{st.st_size}-{int(st.st_mtime)}"


# --- renders --------------------------------------------------------------------------------------
def read_openmvs_textured(path: Path):
    """Vertices [N,3], faces [F,3], corner UVs [F,3,2] (v = 0 at the bottom) and the texture [S,T,3] of
    a binary textured PLY that TextureMesh writes (one texture)."""
    import cv2

    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    lines = data[:end].decode().splitlines()
    texture_file, elements, cur = None, [], None
    for ln in lines:
        parts = ln.split()
        if parts[:2] == ["comment", "TextureFile"]:
            texture_file = parts[2]
        elif parts[:1] == ["element"]:
            cur = [parts[1], int(parts[2]), []]
            elements.append(cur)
        elif parts[:1] == ["property"]:
            cur[2].append(parts[1:])
    types = {"float": "<f4", "float32": "<f4", "uchar": "u1", "uint8": "u1", "int": "<i4", "uint": "<u4",
             "int32": "<i4", "uint32": "<u4", "double": "<f8"}
    pos, arrays = end, {}
    for ename, count, props in elements:
        fields = []
        for p in props:
            if p[0] == "list":
                n = {"vertex_indices": 3, "texcoord": 6}[p[3]]
                fields += [(p[3] + "_n", types[p[1]]), (p[3], types[p[2]], (n,))]
            else:
                fields.append((p[1], types[p[0]]))
        dt = np.dtype(fields)
        arrays[ename] = np.frombuffer(data, dt, count, pos)
        pos += dt.itemsize * count
    vtx, face = arrays["vertex"], arrays["face"]
    if not (face["vertex_indices_n"] == 3).all() or not (face["texcoord_n"] == 6).all():
        raise ValueError(f"{path}: faces with other than 3 corners")
    vertices = np.stack([vtx["x"], vtx["y"], vtx["z"]], 1).astype(np.float64)
    texture = cv2.cvtColor(cv2.imread(str(path.parent / texture_file)), cv2.COLOR_BGR2RGB)
    uvs = face["texcoord"].reshape(-1, 3, 2).astype(np.float64)
    return vertices, face["vertex_indices"].astype(np.int64), uvs, texture


def render_meshes(ws: Workspace, openmvs: Path, out_dir: Path, views: int = 2) -> list[str]:
    """Each mesh from ``views`` photos' viewpoints, a strip per viewpoint: photo | ours | OpenMVS on its
    cloud | OpenMVS on our cloud; returns the written paths."""
    import cv2

    from mvs_pipeline.report.data import load_textured_mesh
    from mvs_pipeline.report.render import mesh_renderer

    cameras = read_sparse_model(ws.sparse_dir, with_points=False).cameras
    names = sorted(cameras)
    picks = [names[int(i)] for i in np.linspace(0, len(names) - 1, views + 2)[1:-1].round()]
    draws = {}
    t = load_textured_mesh(ws.textured_glb_path) if ws.textured_glb_path.is_file() else None
    if t is not None:
        draws["ours (textured)"] = mesh_renderer(t.vertices, t.faces, None, t.uvs[t.faces], t.texture)
    else:
        v, f = load_mesh(ws.mesh_ply_path)
        draws["ours (mesh.ply)"] = mesh_renderer(v, f)
    for stem, label in (("mesh_omvs", "OpenMVS on its cloud"), ("mesh_ours", "OpenMVS on our cloud")):
        path = openmvs / f"{stem}_texture.ply"
        if path.is_file():
            v, f, uvs, texture = read_openmvs_textured(path)
            draws[label] = mesh_renderer(v, f, None, uvs, texture)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name in picks:
        cam = cameras[name]
        photo = cv2.cvtColor(cv2.imread(str(ws.images_dir / name)), cv2.COLOR_BGR2RGB)
        tiles = [("photo", photo)] + [(label, draw(cam)) for label, draw in draws.items()]
        strip = []
        for label, img in tiles:
            img = np.ascontiguousarray(img)
            cv2.putText(img, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
            cv2.putText(img, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
            strip.append(img)
        path = out_dir / f"{Path(name).stem}.png"
        cv2.imwrite(str(path), cv2.cvtColor(np.concatenate(strip, 1), cv2.COLOR_RGB2BGR))
        written.append(str(path))
    return written


# --- one scene ------------------------------------------------------------------------------------
def find_scene(spec: str, data: Path) -> tuple[str, Path]:
    path = Path(spec)
    if path.is_dir():
        return path.name, path
    for root in (SUITE / "scenes", data / "scenes"):
        if (root / spec / "gt_mesh.ply").is_file():
            return spec, root / spec
    fail(f"scene {spec!r} not found in {SUITE / 'scenes'} or {data / 'scenes'} (render it with bench/suite.py)")


def run_scene(spec: str, data: Path, bin_dir: Path, renders: int, clouds=("omvs", "ours")) -> dict:
    name, scene = find_scene(spec, data)
    run_dir = data / "runs" / name
    ws = ensure_ours(name, scene, run_dir)
    omvs = ensure_openmvs(ws, name, run_dir, bin_dir, clouds)
    s, R, t = gt_similarity(ws.root, scene)
    truth = Truth(scene)

    def mesh_row(path: Path) -> dict:
        v, f = load_mesh(path)
        return score_mesh(apply_similarity(s, R, t, v), f, truth)

    dest = run_dir / "openmvs"
    pts, nrm = read_cloud(ws.fused_ply_path)
    om_pts, om_nrm = read_cloud(dest / "scene_dense.ply")
    Rn = R  # normals only rotate
    row = {
        "scene": name, "scene_dir": str(scene), "workspace": str(ws.root), "tau": round(truth.tau, 5),
        "times": stage_times(ws),
        "sfm_views_from_suite": _seeded(ws, name),
        "ours_cloud": score_cloud(apply_similarity(s, R, t, pts), None if nrm is None else nrm @ Rn.T, truth),
        "ours_mesh": mesh_row(ws.mesh_ply_path),
        "openmvs_cloud": score_cloud(apply_similarity(s, R, t, om_pts), None if om_nrm is None else om_nrm @ Rn.T,
                                     truth),
        "openmvs_mesh_on_its_cloud": {**mesh_row(dest / "mesh_omvs.ply"),
                                      "reconstruct_s": omvs["omvs"]["reconstruct_s"],
                                      "texture_s": omvs["omvs"]["texture_s"]},
        "openmvs_mesh_on_our_cloud": ({**mesh_row(dest / "mesh_ours.ply"),
                                       "reconstruct_s": omvs["ours"]["reconstruct_s"],
                                       "texture_s": omvs["ours"]["texture_s"],
                                       "conversion": omvs["ours"]["conversion"]} if "ours" in omvs else None),
        "openmvs_dense": omvs["dense"],
    }
    if (ws.mesh_dir / "textured.obj").is_file():
        tex = ws.textured_glb_path
        if tex.is_file():
            from mvs_pipeline.report.data import load_textured_mesh

            tm = load_textured_mesh(tex)
            row["ours_textured_mesh"] = score_mesh(apply_similarity(s, R, t, tm.vertices), tm.faces, truth)
    row["renders"] = render_meshes(ws, dest, RESULTS / "mesh_renders" / name, renders)
    row["must_show"] = must_show(row)
    return row


def must_show(row: dict) -> dict:
    t, om = row["times"], row["openmvs_mesh_on_its_cloud"]
    omvs_s = om["reconstruct_s"] + om["texture_s"]
    f = row["ours_mesh"]["fscore"]
    return {
        "textured": bool(t["textured"]),
        "mesh_f_ge_openmvs_mesh_f": f >= om["fscore"],
        "mesh_f_ge_cloud_f_minus_0.01": f >= row["ours_cloud"]["fscore"] - 0.01,
        "mesh_stage_over_depth": round(t["mesh_s"] / t["depth_s"], 3),
        "mesh_stage_over_openmvs_mesh_texture": round(t["mesh_s"] / omvs_s, 3),
        "mesh_stage_le_half_depth": t["mesh_s"] <= 0.5 * t["depth_s"],
        "mesh_stage_le_half_openmvs": t["mesh_s"] <= 0.5 * omvs_s,
    }


def print_table(row: dict) -> None:
    t, m = row["times"], row["must_show"]

    def fpr(d: dict) -> str:
        return f"F {d['fscore']:.4f} (P {d['precision']:.4f} / R {d['recall']:.4f})"

    def extra(d: dict) -> str:
        nc = d.get("normal_consistency")
        return ((f"NC {nc:.3f}" if nc is not None else "NC -")
                + f"  cov {d['coverage']:.3f}  P_exact {d['precision_exact']:.4f} F_exact {d['fscore_exact']:.4f}")

    om, oo = row["openmvs_mesh_on_its_cloud"], row["openmvs_mesh_on_our_cloud"]
    print(f"\n=== {row['scene']}  (tau {row['tau']:g}: 1 % of the GT box diagonal) ===")
    for label, d in (("our cloud (fused.ply)", row["ours_cloud"]), ("our mesh (mesh.ply)", row["ours_mesh"]),
                     ("OpenMVS cloud (DensifyPointCloud)", row["openmvs_cloud"]),
                     ("OpenMVS mesh on its cloud", om), ("OpenMVS mesh on our cloud", oo)):
        if d is None:
            continue
        size = f"{d['triangles']:>8d} tris" if "triangles" in d else f"{d['points']:>8d} pts "
        print(f"  {label:34s} {fpr(d)}  {extra(d)}  {size}")
    if "ours_textured_mesh" in row:
        print(f"  {'our textured copy (textured.glb)':34s} {fpr(row['ours_textured_mesh'])}  "
              f"{extra(row['ours_textured_mesh'])}  {row['ours_textured_mesh']['triangles']:>8d} tris")
    tex = "textured" if t["textured"] else f"NOT textured ({t['texture_failed']})"
    suite = " (the suite's SfM run, copied)" if row.get("sfm_views_from_suite") else ""
    print(f"  times: ours sfm {t['sfm_s']} s{suite}, depth {t['depth_s']} s, fuse {t['fuse_s']} s, "
          f"mesh stage {t['mesh_s']} s "
          f"(Poisson {t['poisson_s']} s, texture {t['texture_s']} s; {tex})")
    print(f"         OpenMVS densify {row['openmvs_dense'].get('densify_s')} s; on its cloud ReconstructMesh "
          f"{om['reconstruct_s']} s + TextureMesh {om['texture_s']} s = {om['reconstruct_s'] + om['texture_s']:.1f} s; "
          + (f"on our cloud {oo['reconstruct_s']} s + {oo['texture_s']} s (conversion {oo['conversion']['seconds']} s)"
             if oo else "on our cloud not run (--openmvs-clouds)"))
    print(f"  must show: textured {m['textured']}; mesh F >= OpenMVS mesh F: {m['mesh_f_ge_openmvs_mesh_f']} "
          f"({row['ours_mesh']['fscore']:.4f} vs {om['fscore']:.4f}); mesh F >= cloud F - 0.01: "
          f"{m['mesh_f_ge_cloud_f_minus_0.01']} ({row['ours_mesh']['fscore']:.4f} vs "
          f"{row['ours_cloud']['fscore']:.4f}); "
          f"mesh stage / depth {m['mesh_stage_over_depth']} (<= 0.5: {m['mesh_stage_le_half_depth']}); "
          f"mesh stage / OpenMVS mesh+texture {m['mesh_stage_over_openmvs_mesh_texture']} "
          f"(<= 0.5: {m['mesh_stage_le_half_openmvs']})")
    print(f"  renders: {', '.join(row['renders'])}", flush=True)


def print_summary(rows: list[dict]) -> None:
    """One line per scene: the figures #35's must-show compares."""
    print(f"\n{'scene':10s} | {'cloud F':>7s} | {'mesh F':>6s} {'P':>6s} {'R':>6s} | {'OMVS own':>8s} | "
          f"{'OMVS ours':>9s} | {'depth s':>7s} {'mesh s':>6s} {'OMVS RM+TM s':>12s} | {'mesh/depth':>10s} "
          f"{'mesh/OMVS':>9s} | textured")
    for r in rows:
        t, m, om = r["times"], r["must_show"], r["openmvs_mesh_on_its_cloud"]
        me, oo = r["ours_mesh"], (r["openmvs_mesh_on_our_cloud"] or {}).get("fscore", float("nan"))
        print(f"{r['scene']:10s} | {r['ours_cloud']['fscore']:7.4f} | {me['fscore']:6.4f} {me['precision']:6.4f} "
              f"{me['recall']:6.4f} | {om['fscore']:8.4f} | {oo:9.4f} | "
              f"{t['depth_s']:7.1f} {t['mesh_s']:6.1f} {om['reconstruct_s'] + om['texture_s']:12.1f} | "
              f"{m['mesh_stage_over_depth']:10.3f} {m['mesh_stage_over_openmvs_mesh_texture']:9.3f} | {m['textured']}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenes", nargs="+")
    ap.add_argument("--data", type=Path, default=REPO / "data" / "meshbench", help="cache of runs (gitignored)")
    ap.add_argument("--openmvs", default="auto",
                    help="folder of OpenMVS's binaries (auto: the peer's bin/ when its binaries run, else build.sh)")
    ap.add_argument("--renders", type=int, default=2, help="photo viewpoints to render each mesh from")
    ap.add_argument("--openmvs-clouds", default="omvs,ours",
                    help="the dense clouds OpenMVS meshes: omvs (its own, the must-show's peer), ours, or both")
    ap.add_argument("--table", action="store_true", help="print the tables of bench/results/mesh_SCENE.json only")
    args = ap.parse_args()
    if args.table:
        rows = [json.loads((RESULTS / f"mesh_{spec}.json").read_text()) for spec in args.scenes]
        for row in rows:
            print_table(row)
        print_summary(rows)
        return
    bin_dir = peer_bin() if args.openmvs == "auto" else openmvs_bin(args.openmvs)
    for f in ("ReconstructMesh", "TextureMesh"):
        if not (bin_dir / f).is_file():
            fail(f"OpenMVS {f} not found in {bin_dir}")
    RESULTS.mkdir(parents=True, exist_ok=True)
    rows = []
    for spec in args.scenes:
        row = run_scene(spec, args.data, bin_dir, args.renders, tuple(args.openmvs_clouds.split(",")))
        (RESULTS / f"mesh_{row['scene']}.json").write_text(json.dumps(row, indent=1) + "\n")
        print_table(row)
        rows.append(row)
    print_summary(rows)


if __name__ == "__main__":
    sys.exit(main())
