"""Reading what a (possibly partial) run left in its workspace, tolerantly, for the report.

Every reader returns None (or an empty result) instead of raising when a file is absent, and
raises only on files that exist but cannot be read; the report shows that as a message.
Shape key: N points, C cameras, F faces.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..io.ply import read_point_ply
from ..workspace import Workspace


@dataclass
class SparseInfo:
    """Registered cameras and sparse points of the SfM model, keyed by image name."""

    names: list[str]
    centers: np.ndarray  # [C,3] world camera centres
    rotations: np.ndarray  # [C,3,3] rotation of cam_from_world
    points: np.ndarray  # [N,3]
    colors: np.ndarray  # [N,3] uint8
    mean_reprojection_error: float | None
    mean_track_length: float | None
    num_observations: int | None
    camera_models: list[str] = field(default_factory=list)

    @property
    def view_dirs(self) -> np.ndarray:
        """[C,3] world viewing directions (camera z axes)."""
        return self.rotations[:, 2, :] if len(self.rotations) else np.zeros((0, 3))


def _metric(rec, method: str) -> float | int | None:
    try:
        return getattr(rec, method)()
    except Exception:  # noqa: BLE001 - a metric missing from this pycolmap version is just not shown
        return None


def load_sparse(ws: Workspace) -> SparseInfo | None:
    """The SfM model in OUT/sfm/sparse via pycolmap, or None when there is none."""
    from ..io.colmap import load_reconstruction

    d = ws.sparse_dir
    if not any((d / f"images{ext}").is_file() for ext in (".bin", ".txt")):
        return None
    rec = load_reconstruction(d)
    names, centers, rotations = [], [], []
    for image_id in sorted(rec.reg_image_ids()):
        image = rec.image(image_id)
        T = np.asarray(image.cam_from_world().matrix(), np.float64)
        names.append(image.name)
        rotations.append(T[:3, :3])
        centers.append(-T[:3, :3].T @ T[:3, 3])
    pts, cols = [], []
    for _, p in rec.points3D.items():
        pts.append(np.asarray(p.xyz, np.float64))
        cols.append(np.asarray(p.color, np.uint8))
    models = sorted({str(c.model_name) for c in rec.cameras.values()})
    return SparseInfo(
        names=names,
        centers=np.asarray(centers, np.float64).reshape(-1, 3),
        rotations=np.asarray(rotations, np.float64).reshape(-1, 3, 3),
        points=np.asarray(pts, np.float64).reshape(-1, 3),
        colors=np.asarray(cols, np.uint8).reshape(-1, 3),
        mean_reprojection_error=_metric(rec, "compute_mean_reprojection_error"),
        mean_track_length=_metric(rec, "compute_mean_track_length"),
        num_observations=_metric(rec, "compute_num_observations"),
        camera_models=models,
    )


def load_views_raw(ws: Workspace) -> dict[str, dict[str, Any]] | None:
    """pairs.json as {name: dict}: through io.views when it matches the schema, raw JSON otherwise
    (so a newer or older schema still shows)."""
    from dataclasses import asdict

    from ..errors import InputError
    from ..io.views import read_views

    path = ws.pairs_json_path
    if not path.is_file():
        return None
    try:
        return {name: asdict(v) for name, v in read_views(path).items()}
    except InputError:
        data = json.loads(path.read_text(encoding="utf-8"))
        images = data.get("images", data) if isinstance(data, dict) else {}
        return {str(k): (v if isinstance(v, dict) else {"value": v}) for k, v in images.items()}


@dataclass
class Cloud:
    xyz: np.ndarray  # [N,3]
    colors: np.ndarray | None  # [N,3] uint8
    normals: np.ndarray | None  # [N,3]
    scalars: dict[str, np.ndarray]  # other per-point properties, e.g. confidence, views


def load_cloud(path: Path) -> Cloud | None:
    """A point cloud PLY (our binary writer's format, else anything Open3D reads)."""
    if not path.is_file():
        return None
    try:
        props = read_point_ply(path)
    except (ValueError, KeyError, UnicodeDecodeError):
        props = None
    if props is not None and all(k in props for k in "xyz"):
        xyz = np.stack([props.pop(k) for k in "xyz"], 1).astype(np.float64)
        colors = (np.stack([props.pop(k) for k in ("red", "green", "blue")], 1).astype(np.uint8)
                  if all(k in props for k in ("red", "green", "blue")) else None)
        normals = (np.stack([props.pop(k) for k in ("nx", "ny", "nz")], 1)
                   if all(k in props for k in ("nx", "ny", "nz")) else None)
        return Cloud(xyz, colors, normals, props)
    import open3d as o3d

    pcd = o3d.io.read_point_cloud(str(path))
    colors = (np.asarray(pcd.colors) * 255).astype(np.uint8) if pcd.has_colors() else None
    normals = np.asarray(pcd.normals) if pcd.has_normals() else None
    return Cloud(np.asarray(pcd.points, np.float64), colors, normals, {})


@dataclass
class Mesh:
    vertices: np.ndarray  # [N,3]
    faces: np.ndarray  # [F,3]
    vertex_colors: np.ndarray | None  # [N,3] uint8


def load_mesh(path: Path) -> Mesh | None:
    """A triangle mesh PLY via Open3D, or trimesh when Open3D cannot load."""
    if not path.is_file():
        return None
    try:
        import open3d as o3d

        m = o3d.io.read_triangle_mesh(str(path))
        colors = (np.clip(np.asarray(m.vertex_colors) * 255, 0, 255).astype(np.uint8)
                  if m.has_vertex_colors() else None)
        return Mesh(np.asarray(m.vertices, np.float64), np.asarray(m.triangles, np.int64), colors)
    except (ImportError, OSError):
        import trimesh

        m = trimesh.load(str(path), force="mesh", process=False)
        vc = getattr(m.visual, "vertex_colors", None)
        colors = np.asarray(vc)[:, :3].astype(np.uint8) if vc is not None and len(vc) == len(m.vertices) else None
        return Mesh(np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64), colors)


@dataclass
class TexturedMesh:
    vertices: np.ndarray  # [N,3]
    faces: np.ndarray  # [F,3]
    uvs: np.ndarray  # [N,2] per vertex, v = 0 at the bottom row of the texture
    texture: np.ndarray  # [S,T,3] uint8


def load_textured_mesh(path: Path) -> TexturedMesh | None:
    """The textured GLB of the mesh stage (geometry, UVs, base-colour texture) via trimesh, in the
    workspace's frame (a GLB written +Y up is turned back to z up, as the cloud and cameras are), or
    None when there is none."""
    if not path.is_file():
        return None
    import trimesh

    from ..io.gltf import glb_up, to_z_up

    tm = trimesh.load(str(path), force="mesh", process=False)
    image = getattr(getattr(tm.visual, "material", None), "baseColorTexture", None)
    uvs = getattr(tm.visual, "uv", None)
    if image is None or uvs is None or len(uvs) != len(tm.vertices):
        raise ValueError(f"{path.name} has no texture or no UVs")
    vertices = np.asarray(tm.vertices, np.float64)
    if glb_up(path.read_bytes()) == "+y":
        vertices = to_z_up(vertices)
    return TexturedMesh(vertices, np.asarray(tm.faces, np.int64),
                        np.asarray(uvs, np.float64), np.asarray(image.convert("RGB")))


def read_summary(ws: Workspace, stage: str) -> dict[str, Any] | None:
    try:
        data = ws.read_summary(stage)
    except (ValueError, OSError):
        return {"error": f"unreadable {ws.stage_summary_path(stage)}"}
    return data if isinstance(data, dict) else ({"value": data} if data is not None else None)


def stage_outputs(ws: Workspace, stage: str) -> str | None:
    """A short description of what a stage left on disk, or None when it left nothing."""
    if stage == "sfm":
        ok = any((ws.sparse_dir / f"images{e}").is_file() for e in (".bin", ".txt"))
        return "sparse model" if ok else None
    if stage == "views":
        return "pairs.json" if ws.pairs_json_path.is_file() else None
    if stage == "adapt":
        return "adapted weights" if ws.adapt_weights_path.is_file() else (
            "teacher maps" if ws.adapt_teacher_dir.is_dir() else None)
    if stage == "depth":
        n = len(list(ws.depth_dir.glob("*.depth.npy"))) if ws.depth_dir.is_dir() else 0
        return f"{n} depth maps" if n else None
    if stage == "fuse":
        return "fused.ply" if ws.fused_ply_path.is_file() else None
    if stage == "mesh":
        return "mesh.ply" if ws.mesh_ply_path.is_file() else None
    return None


def timing(summary: dict[str, Any] | None) -> tuple[float | None, float | None]:
    """(wall seconds, peak RSS MiB) from a summary's "timing" entry (or top-level keys)."""
    if not summary:
        return None, None
    t = summary.get("timing") if isinstance(summary.get("timing"), dict) else summary

    def num(key: str) -> float | None:
        v = t.get(key)
        return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None

    return num("wall_s"), num("peak_rss_mb")


def flat_items(summary: dict[str, Any] | None, skip: tuple[str, ...] = ()) -> list[tuple[str, Any]]:
    """Scalar entries of a summary, nested dicts flattened one level as ``a.b``; big ones skipped.
    ``timing`` and ``notes`` have their own places in the report."""
    out: list[tuple[str, Any]] = []
    for key, value in (summary or {}).items():
        if key in skip or key in ("timing", "notes"):
            continue
        if isinstance(value, dict):
            if len(value) <= 30:
                for k2, v2 in value.items():
                    if not isinstance(v2, (dict, list)) or (isinstance(v2, list) and len(v2) <= 12):
                        out.append((f"{key}.{k2}", v2))
        else:
            out.append((key, value))
    return out


def image_names(ws: Workspace, sparse: SparseInfo | None, views: dict | None,
                fuse_summary: dict | None) -> list[str]:
    """Every image name any stage knows of (sfm, views, fuse), or depth-map stems as a last resort."""
    names: list[str] = []
    seen: set[str] = set()
    sources = [sparse.names if sparse else [], sorted(views or {})]
    per_image = (fuse_summary or {}).get("images")
    if isinstance(per_image, dict):
        sources.append(sorted(per_image))
    for group in sources:
        for n in group:
            if n not in seen:
                seen.add(n)
                names.append(n)
    if not names and ws.depth_dir.is_dir():
        names = sorted(p.name[: -len(".depth.npy")] for p in ws.depth_dir.glob("*.depth.npy"))
    return names

