"""Stage ``mesh`` (optional): screened Poisson surface from the fused cloud, ``OUT/mesh/mesh.ply``.

Steps: optional voxel thinning of the cloud, Open3D screened Poisson (octree ``depth``), removal of
vertices whose Poisson density is below the ``trim_quantile`` (the surface Poisson invents far from
any point), removal of connected pieces smaller than ``min_component_fraction`` of the largest,
optional quadric decimation. Vertex colours are interpolated by Poisson from the point colours.
With ``texture`` on (the default), :mod:`mvs_pipeline.stages.mesh.texture` then bakes a textured copy
(``textured.obj``/``.mtl``/``.png``, ``textured.glb``) from the registered photos and recolours the
vertices from them. OBJ and GLB copies of the plain mesh are written through trimesh on request.

mesh.ply is written (atomically, with ``mesh.json`` after it) before texturing starts: a run killed
while texturing resumes from it and redoes only the texture, and a texturing failure is a warning
that keeps the untextured mesh (the summary's ``texture.failed`` and the report say why).
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from ...config import Bounds, check_bounds, to_dict
from ...errors import ConfigError, InputError, MVSError, StageError
from ...io.atomic import atomic_path, write_bytes_atomic, write_text_atomic
from ...io.frame import ply_comments, read_frame
from ...log import Steps, logger
from ...workspace import Workspace
from ..base import Stage
from .trim import unseen_vertices

EXPORT_FORMATS = ("obj", "glb")
STAGE_VOLATILE = ("num_threads",)
"""Config keys that do not change the mesh (never a reason to refuse a rerun or to redo Poisson)."""


@dataclass
class MeshConfig:
    depth: int = 8
    """Poisson octree depth (grid up to 2^depth per side). 8: on bench_mesh's object-0 (2.1 M points) mesh F
    0.998 in 4.7 s of Poisson against 0.994 in 16.7 s at 9 (the texture carries the fine detail); 10-11
    finer and much slower."""
    trim_quantile: float = 0.05
    """Remove vertices whose Poisson density is in the lowest this fraction (0 = keep all)."""
    min_component_fraction: float = 0.01
    """Remove connected pieces with fewer triangles than this fraction of the largest piece. (It was 0.05:
    once fusion kept more of the bundled example's ground, its two balls, 4.3 % of the ground's triangles
    and not joined to it in the mesh, were removed; its floaters have < 0.4 %.)"""
    trim_distance: float = 1.0
    """Remove the surface farther than this many Poisson octree cells from every fused point (the skirt
    past a ground's edge, webs across gaps no photo saw); 0 = keep it."""
    carve_views: int = 2
    """Remove the surface that at least this many depth maps see through (more than ``trim_distance``
    cells in front of what they saw, and more of them see through it than see it: bubbles over
    texture-less ground); 0 = keep it."""
    target_triangles: int = 0
    """Quadric decimation to about this many triangles (0 = no decimation)."""
    voxel_size: float = 0.0
    """Thin the cloud to one point per voxel of this size before Poisson (0 = auto: only above max_points)."""
    max_points: int = 3_000_000
    """Above this many points the cloud is voxel-thinned (auto voxel size) to bound time and memory."""
    point_weight: float = 4.0
    """Screening weight: how strongly the surface is pulled through the points."""
    exports: list[str] = field(default_factory=list)
    """Extra formats written beside mesh.ply: any of 'obj', 'glb'."""
    num_threads: int = 0
    """Threads for Poisson and the UV atlas (0 = Open3D's choice)."""
    texture: bool = True
    """Bake a textured mesh from the registered photos (OUT/mesh/textured.obj/.mtl/.png and textured.glb)
    and colour mesh.ply's vertices from the photos; off: mesh.ply keeps Poisson's colours from the cloud."""
    texture_size: int = 2048
    """Width and largest height of the texture atlas in pixels: the photo crops are copied at one texel per
    photo pixel and scaled down only when they would not fit."""
    texture_photos: int = 20
    """Photos a triangle can take its colour from, picked for coverage and resolution (0 = every registered photo)."""
    texture_max_triangles: int = 150_000
    """The textured mesh is a copy decimated to at most this many triangles (0 = as many as mesh.ply)."""
    texture_exposure: bool = True
    """Even out exposure differences: one colour gain per photo, from the colours overlapping photos share."""

    BOUNDS: ClassVar[dict[str, Bounds]] = {
        "depth": Bounds(4, 14), "trim_quantile": Bounds(0, 1, hi_open=True), "min_component_fraction": Bounds(0, 1),
        "trim_distance": Bounds(0), "carve_views": Bounds(0, 100000),
        "target_triangles": Bounds(0), "voxel_size": Bounds(0), "max_points": Bounds(1000), "point_weight": Bounds(0),
        "num_threads": Bounds(0, 1024), "texture_size": Bounds(256, 16384), "texture_photos": Bounds(0, 100000),
        "texture_max_triangles": Bounds(0),
    }

    def __post_init__(self) -> None:
        check_bounds(self)
        bad = sorted(set(self.exports) - set(EXPORT_FORMATS))
        if bad:
            raise ValueError(f"unknown mesh export format(s) {bad}; choose from {list(EXPORT_FORMATS)}")

    def texture_options(self) -> dict[str, Any]:
        """The keyword arguments of :func:`~mvs_pipeline.stages.mesh.texture.texture_mesh`: the texture keys
        and ``num_threads``, as plain values (the texture code never sees this class)."""
        return {k: getattr(self, k) for k in TEXTURE_KEYS}


TEXTURE_KEYS = ("texture_size", "texture_photos", "texture_max_triangles", "texture_exposure", "num_threads")


def _auto_voxel(points: np.ndarray, max_points: int) -> float:
    extent = points.max(0) - points.min(0)
    area = 2 * (extent[0] * extent[1] + extent[1] * extent[2] + extent[0] * extent[2])
    return float(np.sqrt(max(area, 1e-12) / max_points))


def octree_cell(points: np.ndarray, depth: int, scale: float = 1.1) -> float:
    """Side of a Poisson octree cell at ``depth`` for points [N,3]: Open3D's cube is ``scale`` times the
    largest side of their box.

    >>> octree_cell(np.array([[0.0, 0, 0], [2.56, 1, 1]]), 8, scale=1.0)
    0.01
    """
    return float(scale * (points.max(0) - points.min(0)).max() / 2 ** depth)


def read_cloud(path: Path):
    """The Open3D point cloud (points, normals, colours) of the fused PLY, read as one block and
    converted a column triple at a time (:func:`~mvs_pipeline.io.ply.read_vertex_records`, half of
    Open3D's reading time on 2.8 M points); a PLY of another layout goes through Open3D's reader."""
    import open3d as o3d
    from numpy.lib.recfunctions import structured_to_unstructured

    from ...io.ply import read_vertex_records

    try:
        rec = read_vertex_records(path)
        names = set(rec.dtype.names or ())
    except (ValueError, KeyError, UnicodeDecodeError):
        return o3d.io.read_point_cloud(str(path))
    if not {"x", "y", "z"} <= names:
        return o3d.io.read_point_cloud(str(path))

    def vec(fields: list[str], scale: float = 1.0):
        block = structured_to_unstructured(rec[fields]).astype(np.float64)
        return o3d.utility.Vector3dVector(block * scale if scale != 1.0 else block)

    pcd = o3d.geometry.PointCloud(vec(["x", "y", "z"]))
    if {"nx", "ny", "nz"} <= names:
        pcd.normals = vec(["nx", "ny", "nz"])
    if {"red", "green", "blue"} <= names:
        pcd.colors = vec(["red", "green", "blue"], 1 / 255 if rec.dtype["red"] == np.uint8 else 1.0)
    return pcd


def small_components(faces: np.ndarray, fraction: float) -> tuple[np.ndarray, int]:
    """[F] bool of the faces [F,3] in edge-connected pieces with fewer faces than ``fraction`` of the
    largest piece, and how many such pieces (Open3D's cluster_connected_triangles' pieces, at a
    fifth of its time).

    >>> small, n = small_components(np.array([[0, 1, 2], [1, 2, 3], [2, 3, 4], [5, 6, 7]]), 0.5)
    >>> small.tolist(), n
    ([False, False, False, True], 1)
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from .atlas import face_adjacency

    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    if len(faces) == 0:
        return np.zeros(0, bool), 0
    pairs = face_adjacency(faces)
    graph = coo_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])), shape=(len(faces),) * 2)
    _, ids = connected_components(graph, directed=False)
    counts = np.bincount(ids)
    small = counts < fraction * counts.max()
    return small[ids], int(small.sum())


def poisson_mesh(pcd, cfg: MeshConfig, unseen: Callable[[np.ndarray, np.ndarray, float], tuple[np.ndarray, dict]]
                 | None = None, keep: Any = None) -> tuple[Any, dict[str, Any]]:
    """Poisson + trimming + cleaning + decimation of an Open3D point cloud with normals.

    ``unseen(vertices [N,3], cloud [P,3], max_distance)`` gives the vertices [N] bool of invented surface
    (:func:`mvs_pipeline.stages.mesh.trim.unseen_vertices` on the workspace); called with
    ``trim_distance`` cells when that is > 0. ``keep`` (vertices [N,3] -> [N] bool) removes the vertices
    it rejects after trimming (object masks, region: :func:`object_filter`)."""
    import open3d as o3d

    info: dict[str, Any] = {"points": len(pcd.points)}
    if cfg.voxel_size > 0 or len(pcd.points) > cfg.max_points:
        voxel = cfg.voxel_size or _auto_voxel(np.asarray(pcd.points), cfg.max_points)
        pcd = pcd.voxel_down_sample(voxel)
        info["voxel_size"] = voxel
        info["points_after_thinning"] = len(pcd.points)
        logger.info("mesh: thinned cloud to %d points (voxel %.4g)", len(pcd.points), voxel)
    if not pcd.has_normals():
        pcd.estimate_normals()
        pcd.orient_normals_consistent_tangent_plane(20)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pcd, depth=cfg.depth, point_weight=cfg.point_weight, n_threads=cfg.num_threads or -1)
    density = np.asarray(density)
    info["poisson_vertices"] = len(mesh.vertices)
    if cfg.trim_quantile > 0 and len(density):
        cut = np.quantile(density, cfg.trim_quantile)
        mesh.remove_vertices_by_mask(density < cut)
        info["trim_density"] = float(cut)
    if unseen is not None and cfg.trim_distance > 0 and len(mesh.vertices):
        cell = octree_cell(np.stack([pcd.get_min_bound(), pcd.get_max_bound()]), cfg.depth)  # the box is enough
        remove, trim_info = unseen(np.asarray(mesh.vertices), np.asarray(pcd.points), cfg.trim_distance * cell)
        mesh.remove_vertices_by_mask(remove)
        info.update(octree_cell=round(cell, 6), **trim_info)
    if keep is not None and len(mesh.vertices):
        inside = keep(np.asarray(mesh.vertices))
        mesh.remove_vertices_by_mask(~inside)
        info["outside_removed"] = int((~inside).sum())
        logger.info("mesh: removed %d of %d vertices outside the object (masks / object region)",
                    info["outside_removed"], len(inside))
    if cfg.min_component_fraction > 0 and len(mesh.triangles):
        small, count = small_components(np.asarray(mesh.triangles), cfg.min_component_fraction)
        mesh.remove_triangles_by_mask(small)
        mesh.remove_unreferenced_vertices()
        info["components_removed"] = count
    if cfg.target_triangles > 0 and len(mesh.triangles) > cfg.target_triangles:
        mesh = mesh.simplify_quadric_decimation(cfg.target_triangles)
    mesh.remove_degenerate_triangles()
    mesh.remove_unreferenced_vertices()
    mesh.compute_vertex_normals()
    info["vertices"] = len(mesh.vertices)
    info["triangles"] = len(mesh.triangles)
    return mesh, info


CARVE_MARGIN = 0.002
"""Mesh vertices are carved outside the object masks dilated by this share of the image diagonal
(2 px at 1000 px): the fused points are inside every framing mask, and a wider margin kept the Poisson
surface's overhang beyond the silhouettes (DTU scan24: mesh mask precision 0.94 at 1 %)."""


def object_filter(ws: Workspace) -> Any:
    """``keep(vertices [N,3]) -> [N] bool`` of the object: inside every framing view's mask (``--masks``,
    dilated by :data:`CARVE_MARGIN`, at least a pixel) and inside the object region (``--object``);
    None when the workspace has neither."""
    from ...geometry.object_region import mask_misses, region_test
    from ...io.colmap import read_sparse_model
    from ...io.masks import dilate_mask, load_mask
    from ...io.region import read_object_region

    region = read_object_region(ws.object_region_path)
    if not ws.has_masks and region is None:
        return None
    cameras = read_sparse_model(ws.sparse_dir, with_points=False).cameras
    in_region = region_test(region, cameras) if region is not None else None
    masked = [c for _, c in sorted(cameras.items()) if ws.mask_path(c.name).is_file()] if ws.has_masks else []
    masks = [dilate_mask(load_mask(ws.mask_path(c.name), (c.height, c.width)),
                         max(1, round(CARVE_MARGIN * float(np.hypot(c.width, c.height))))) for c in masked]
    K = np.stack([c.K for c in masked]) if masked else None
    T = np.stack([c.cam_from_world for c in masked]) if masked else None

    def keep(vertices: np.ndarray) -> np.ndarray:
        ok = np.ones(len(vertices), bool)
        if masked:
            ok &= mask_misses(vertices, K, T, masks) == 0
        if in_region is not None:
            ok &= in_region(vertices)
        return ok

    return keep


def write_mesh(path, mesh, comments: list[str] | tuple[str, ...] = ()) -> None:
    """Binary PLY with vertex colours and normals, written atomically; ``comments`` (the frame's unit
    and up: :func:`~mvs_pipeline.io.frame.ply_comments`) go into its header."""
    import open3d as o3d

    from ...io.ply import add_header_comments

    with atomic_path(path, suffix=".ply") as tmp:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh, write_ascii=False, compressed=False):
            raise StageError(f"Open3D could not write the mesh to {path}")
        add_header_comments(tmp, comments)


def export_trimesh(ply_path, fmt: str, frame: dict[str, Any] | None = None):
    """Write ``mesh.<fmt>`` (obj or glb) beside ``ply_path`` through trimesh; returns the path. A GLB
    is turned to glTF's +Y up and carries the unit of ``frame`` (:mod:`mvs_pipeline.io.gltf`)."""
    import trimesh

    from ...io.frame import UNKNOWN
    from ...io.gltf import glb_bytes

    out = ply_path.with_suffix(f".{fmt}")
    tm = trimesh.load(str(ply_path), process=False, force="mesh")
    if fmt == "glb":
        write_bytes_atomic(out, glb_bytes(tm, frame or UNKNOWN))
        return out
    with atomic_path(out, suffix=f".{fmt}") as tmp:
        tm.export(str(tmp), file_type=fmt)
    return out


def _fused_identity(ws: Workspace) -> dict[str, int]:
    """Size and modification time of the fused cloud: which cloud a mesh.ply was made from."""
    st = ws.fused_ply_path.stat()
    return {"bytes": st.st_size, "mtime_ns": st.st_mtime_ns}


def _mesh_record(ws: Workspace, cfg: MeshConfig) -> dict[str, Any]:
    return {"config": {k: v for k, v in to_dict(cfg).items() if k not in STAGE_VOLATILE},
            "fused": _fused_identity(ws)}


def _reusable_mesh(ws: Workspace, cfg: MeshConfig) -> tuple[Any, dict[str, Any]] | None:
    """The mesh.ply of an interrupted run of this config on this cloud (e.g. killed while texturing),
    with its summary so far; None when there is none or it does not match (then Poisson runs)."""
    import open3d as o3d

    if not (ws.mesh_ply_path.is_file() and ws.mesh_info_path.is_file()):
        return None
    try:
        stored = json.loads(ws.mesh_info_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if {k: stored.get(k) for k in ("config", "fused")} != json.loads(json.dumps(_mesh_record(ws, cfg))):
        return None
    mesh = o3d.io.read_triangle_mesh(str(ws.mesh_ply_path))
    info = stored.get("info") or {}
    if len(mesh.triangles) == 0 or len(mesh.triangles) != info.get("triangles"):
        return None
    if not mesh.has_vertex_normals():
        mesh.compute_vertex_normals()
    return mesh, info


def _clear(ws: Workspace) -> None:
    """A fresh start (first run, changed config, new cloud): nothing of an earlier mesh is reused."""
    for path in (ws.mesh_ply_path, ws.mesh_info_path, *_textured_paths(ws),
                 *(ws.mesh_ply_path.with_suffix(f".{fmt}") for fmt in EXPORT_FORMATS)):
        path.unlink(missing_ok=True)


def _textured_paths(ws: Workspace) -> list[Path]:
    return [ws.textured_obj_path, ws.textured_mtl_path, ws.texture_png_path, ws.textured_glb_path]


def _outputs(ws: Workspace) -> list[Path]:
    """What a finished run must still have to be skipped: mesh.ply, and the textured GLB unless the
    texture was off or failed (a failed texture is not retried on every run: the warning said why)."""
    summary = ws.read_summary("mesh") or {}
    tex = summary.get("texture")
    return [ws.mesh_ply_path] + ([ws.textured_glb_path] if isinstance(tex, dict) and "failed" not in tex else [])


def _failure_reason(exc: BaseException) -> str:
    """One line for the log and the summary: our own errors as they read, others with their type."""
    lines = [ln for ln in str(exc).splitlines() if ln.strip()]
    text = re.sub(r"\x1b\[[0-9;]*m", "", lines[0] if lines else repr(exc)).strip()  # Open3D colours its errors
    return (text if isinstance(exc, MVSError) else f"{type(exc).__name__}: {text}")[:500]


def prepare(ws: Workspace, cfg: MeshConfig) -> dict[str, Any]:
    """Before anything is written: the fused cloud exists and, with ``texture``, the photos to
    texture from do (so a missing photo stops the run before Poisson, not after)."""
    if not ws.fused_ply_path.is_file():
        raise InputError(f"no fused cloud at {ws.fused_ply_path}; run the fuse stage first (mvs-recon fuse OUT)")
    if cfg.texture:
        from .texture import registered_photos

        registered_photos(ws)
    return {}


def run(ws: Workspace, cfg: MeshConfig) -> dict[str, Any]:
    """Mesh ``ws.fused_ply_path`` into ``ws.mesh_ply_path`` (+ requested exports) and, with ``texture``,
    bake the textured copy; returns the summary.

    mesh.ply (and mesh.json beside it) is written before texturing starts, so a run killed while
    texturing resumes from it and redoes only the texture. A texturing failure (the UV atlas, the
    projection, memory, ...) is a warning: the untextured mesh stays, the summary's ``texture`` says
    ``failed`` and why, and the stage finishes. Bad input (missing or unreadable photos) stays an error.
    """
    if not ws.fused_ply_path.is_file():
        raise InputError(f"no fused cloud at {ws.fused_ply_path}; run the fuse stage first (mvs-recon fuse OUT)")
    notes: list[str] = []
    steps = Steps("mesh", ["poisson", *(["texture"] if cfg.texture else []), *(["exports"] if cfg.exports else [])])
    try:
        return _run(ws, cfg, steps, notes)
    finally:
        steps.close()


def _run(ws: Workspace, cfg: MeshConfig, steps: Steps, notes: list[str]) -> dict[str, Any]:
    steps.start("poisson")
    reused = _reusable_mesh(ws, cfg)
    if reused is not None:
        mesh, info = reused
        info = {**info, "reused_mesh": True}
        logger.info("mesh: reusing %s of the interrupted run (same config and cloud); only texturing is redone",
                    ws.mesh_ply_path)
    else:
        pcd = read_cloud(ws.fused_ply_path)
        if len(pcd.points) < 100:
            raise StageError(f"the fused cloud has only {len(pcd.points)} points; too few for a Poisson mesh")
        t0 = time.perf_counter()
        mesh, info = poisson_mesh(pcd, cfg, lambda v, c, d: unseen_vertices(ws, v, c, d, cfg.carve_views),
                                  object_filter(ws))
        info["poisson_s"] = round(time.perf_counter() - t0, 2)
        if len(mesh.triangles) == 0:
            raise StageError("the Poisson mesh is empty after trimming; lower mesh.trim_quantile")
        # the untextured mesh first: whatever happens while texturing, it is on disk
        write_mesh(ws.mesh_ply_path, mesh, ply_comments(read_frame(ws.frame_json_path)))
        write_text_atomic(ws.mesh_info_path, json.dumps({**_mesh_record(ws, cfg), "info": info}, indent=1))
    if cfg.texture:
        from .texture import texture_mesh

        steps.start("texture")
        before = np.asarray(mesh.vertex_colors).copy() if mesh.has_vertex_colors() else None
        try:
            # also recolours the vertices from the photos
            info["texture"] = texture_mesh(ws, mesh, **cfg.texture_options())
        except (InputError, ConfigError):
            raise
        except Exception as exc:  # noqa: BLE001  (any failure of the atlas or the bake keeps the mesh)
            reason = _failure_reason(exc)
            for path in _textured_paths(ws):  # no half-written texture of this attempt beside mesh.ply
                path.unlink(missing_ok=True)
            info["texture"] = {"failed": reason}
            notes.append(f"texturing failed ({reason}); mesh/mesh.ply is the untextured mesh")
            logger.warning("mesh: texturing failed (%s); kept the untextured mesh %s (rerun with "
                           "--overwrite and other mesh.texture_* settings, or set mesh.texture: false)",
                           reason, ws.mesh_ply_path)
        after = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else None
        if after is not None and (before is None or not np.array_equal(before, after)):
            # the photos' colours (computed before the atlas)
            write_mesh(ws.mesh_ply_path, mesh, ply_comments(read_frame(ws.frame_json_path)))
    exports = {}
    if cfg.exports:
        steps.start("exports")
    for fmt in cfg.exports:
        try:
            exports[fmt] = str(export_trimesh(ws.mesh_ply_path, fmt, read_frame(ws.frame_json_path)))
        except (ValueError, ImportError) as exc:
            raise ConfigError(f"could not export the mesh as {fmt}: {exc}") from None
    logger.info("mesh: %d vertices, %d triangles -> %s", info["vertices"], info["triangles"], ws.mesh_ply_path)
    return {**info, "ply": str(ws.mesh_ply_path), "exports": exports, **({"notes": notes} if notes else {})}


STAGE = Stage("mesh", MeshConfig, run, summary="vertices, triangles, trimming, texture and exports",
              prepare=prepare, outputs=_outputs, clear=_clear, volatile=STAGE_VOLATILE)
