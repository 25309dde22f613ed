"""Exports of the fused cloud and the meshes for viewers, the web and other tools.

* ``ply``: ``fused.ply`` (the cloud with colours, normals, confidence, views) and ``mesh.ply``
  (Poisson mesh with vertex colours), as the stages wrote them.
* ``obj``: the textured mesh (``textured.obj`` + ``textured.mtl`` + ``textured.png``) when the mesh
  stage baked one, otherwise ``mesh.obj`` with vertex colours (``v x y z r g b``, which MeshLab and
  Blender read).
* ``glb``: one glTF 2.0 binary per model: the textured mesh (``textured.glb``) or else the mesh with
  vertex colours (``mesh.glb``), and the cloud as glTF points (``cloud.glb``, colours per point).

Each function writes into an empty (or ``overwrite``) folder and returns ``{"files": [...],
"path": dest}``, the files it wrote, relative to ``dest``.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..io.atomic import write_bytes_atomic
from ..log import logger
from ..workspace import Workspace

FORMATS = ("ply", "obj", "glb")


def _need(ws: Workspace, paths: list[Path], what: str) -> None:
    if not any(p.is_file() for p in paths):
        raise InputError(f"nothing to export as {what}: no {' or '.join(str(p.relative_to(ws.root)) for p in paths)} "
                         f"in {ws.root}; run the fuse and mesh stages first (mvs-recon fuse OUT, mvs-recon mesh OUT)")


def _copy(src: Path, dest_dir: Path, files: list[str]) -> None:
    shutil.copy2(src, dest_dir / src.name)
    files.append(src.name)


def _has_texture(ws: Workspace) -> bool:
    return all(p.is_file() for p in (ws.textured_obj_path, ws.textured_mtl_path, ws.texture_png_path))


def _vertex_colour_mesh(ws: Workspace):
    import trimesh

    try:
        return trimesh.load(str(ws.mesh_ply_path), process=False, force="mesh")
    except ValueError as exc:
        raise InputError(f"cannot read {ws.mesh_ply_path}: {exc}") from None


def export_ply(ws: Workspace, dest: Path) -> dict:
    """Copy fused.ply and mesh.ply (whichever exist) to ``dest``."""
    files: list[str] = []
    for src in (ws.fused_ply_path, ws.mesh_ply_path):
        if src.is_file():
            _copy(src, dest, files)
    return {"files": files, "path": str(dest)}


def export_obj(ws: Workspace, dest: Path) -> dict:
    """The textured OBJ with its MTL and PNG, or the vertex-coloured mesh as OBJ."""
    files: list[str] = []
    if _has_texture(ws):
        for src in (ws.textured_obj_path, ws.textured_mtl_path, ws.texture_png_path):
            _copy(src, dest, files)
    else:
        tm = _vertex_colour_mesh(ws)
        write_bytes_atomic(dest / "mesh.obj", tm.export(file_type="obj", include_color=True).encode("utf-8"))
        files.append("mesh.obj")
    return {"files": files, "path": str(dest)}


def export_glb(ws: Workspace, dest: Path) -> dict:
    """textured.glb (or mesh.glb with vertex colours) and cloud.glb (glTF points), +Y up (glTF's) when
    the frame's up is known, the unit in ``asset.extras``."""
    import trimesh

    from ..io.frame import read_frame
    from ..io.gltf import glb_bytes
    from ..io.ply import read_point_ply

    frame = read_frame(ws.frame_json_path)

    files: list[str] = []
    if ws.textured_glb_path.is_file():
        _copy(ws.textured_glb_path, dest, files)
    elif ws.mesh_ply_path.is_file():
        write_bytes_atomic(dest / "mesh.glb", glb_bytes(_vertex_colour_mesh(ws), frame))
        files.append("mesh.glb")
    if ws.fused_ply_path.is_file():
        props = read_point_ply(ws.fused_ply_path)
        xyz = np.stack([props[k] for k in "xyz"], 1).astype(np.float32)
        rgb = (np.stack([props[k] for k in ("red", "green", "blue")], 1).astype(np.uint8)
               if all(k in props for k in ("red", "green", "blue")) else np.full((len(xyz), 3), 200, np.uint8))
        if len(xyz):
            rgba = np.concatenate([rgb, np.full((len(rgb), 1), 255, np.uint8)], 1)
            write_bytes_atomic(dest / "cloud.glb", glb_bytes(trimesh.PointCloud(xyz, colors=rgba), frame))
            files.append("cloud.glb")
    return {"files": files, "path": str(dest)}


NEEDS = {"ply": ("fused_ply_path", "mesh_ply_path"), "obj": ("textured_obj_path", "mesh_ply_path"),
         "glb": ("textured_glb_path", "mesh_ply_path", "fused_ply_path")}


def export_model(ws: Workspace, fmt: str, dest: Path, prepare: Callable[[Path], None] | None = None) -> dict:
    """Export the cloud and meshes of ``ws`` as ``fmt`` ('ply', 'obj' or 'glb') into the folder
    ``dest``; ``prepare(dest)`` (e.g. refuse or empty a non-empty folder) runs once the inputs are known."""
    if fmt not in NEEDS:
        raise InputError(f"unknown model export format '{fmt}'; choose one of {', '.join(FORMATS)}")
    _need(ws, [getattr(ws, name) for name in NEEDS[fmt]], fmt)
    if prepare is not None:
        prepare(dest)
    dest.mkdir(parents=True, exist_ok=True)
    res = {"ply": export_ply, "obj": export_obj, "glb": export_glb}[fmt](ws, dest)
    logger.info("export: %s -> %s (%s)", fmt, dest, ", ".join(res["files"]))
    return res
