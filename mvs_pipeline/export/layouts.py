"""Exporters of a workspace for other tools: the depth maps here, the cloud and meshes in
:mod:`mvs_pipeline.export.models` (``ply``, ``obj``, ``glb``); :func:`export` picks by format.

* :func:`export_colmap`: a COLMAP dense workspace (``images/``, ``sparse/``,
  ``stereo/depth_maps/<name>.geometric.bin``, ``stereo/normal_maps/<name>.geometric.bin``,
  ``stereo/patch-match.cfg``, ``stereo/fusion.cfg``) that COLMAP's ``stereo_fusion`` and meshers read.
  Normals are computed from the depth maps (COLMAP's fusion ignores images without them).
* :func:`export_mvsnet`: the MVSNet layout read by learned-MVS tools: ``images/<id>.jpg``,
  ``cams/<id>_cam.txt``, ``pair.txt``, ``depth_est/<id>.pfm``, ``confidence/<id>.pfm`` (all at the
  depth maps' resolution) and ``image_names.txt`` mapping ids to image names.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import torch

from ..errors import InputError
from ..geometry.normals import normals_from_depth
from ..io.atomic import write_text_atomic
from ..io.colmap import read_sparse_model
from ..io.colmap_dense import write_colmap_array
from ..io.depthmap import load_map
from ..io.mvsnet import MVSNetCam, write_cam_txt, write_pair_txt, write_pfm
from ..io.views import read_views
from ..log import logger, progress
from ..workspace import Workspace

DEPTH_FORMATS = ("colmap", "mvsnet")
FORMATS = ("ply", "obj", "glb", *DEPTH_FORMATS)


def _depth_names(ws: Workspace) -> list[str]:
    views = read_views(ws.pairs_json_path)
    names = [n for n in views if ws.depth_path(n).is_file()]
    if not names:
        raise InputError(f"no depth maps in {ws.depth_dir}; run the depth stage first (mvs-recon depth OUT)")
    return names


def _prepared_depth(ws: Workspace, name: str, min_confidence: float, filtered: bool) -> np.ndarray:
    depth = load_map(ws.depth_path(name))
    depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
    if min_confidence > 0:
        conf = load_map(ws.conf_path(name))
        if conf.shape != depth.shape:
            raise InputError(f"confidence map of {name} does not match its depth map size; rerun the depth stage")
        depth[conf <= min_confidence] = 0
    if filtered:
        path = ws.filter_mask_path(name)
        if not path.is_file():
            raise InputError(f"no fuse filter mask {path}; run the fuse stage first or export without --filtered")
        mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if mask is None or mask.shape != depth.shape:
            raise InputError(f"fuse filter mask {path} does not match the depth map of {name}")
        depth[mask == 0] = 0
    return depth


def _check_dest(dest: Path, overwrite: bool) -> None:
    if dest.exists() and any(dest.iterdir()):
        if not overwrite:
            raise InputError(f"export folder {dest} is not empty; choose another --to or pass --overwrite")
        shutil.rmtree(dest)
    dest.mkdir(parents=True, exist_ok=True)


def export_colmap(ws: Workspace, dest: Path | str, min_confidence: float = 0.0, filtered: bool = False,
                  overwrite: bool = False) -> dict:
    """Write a COLMAP dense workspace at ``dest``; returns {"images": n, "path": dest}."""
    dest = Path(dest)
    names = _depth_names(ws)
    model = read_sparse_model(ws.sparse_dir, with_points=False)
    views = read_views(ws.pairs_json_path)
    _check_dest(dest, overwrite)
    shutil.copytree(ws.sparse_dir, dest / "sparse")
    stereo = dest / "stereo"
    for name in progress(names, desc="export colmap"):
        if name not in model.cameras:
            raise InputError(f"image {name} has a depth map but no camera in {ws.sparse_dir}")
        cam = model.cameras[name]
        src = ws.images_dir / name
        if not src.is_file():
            raise InputError(f"image {src} not found; the COLMAP workspace needs the undistorted images")
        (dest / "images" / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dest / "images" / name)
        depth = _prepared_depth(ws, name, min_confidence, filtered)
        cam.check_map_size(depth.shape)
        K = torch.from_numpy(cam.K_at(*depth.shape)).float()
        normals, _ = normals_from_depth(torch.from_numpy(depth), K)
        normals = normals.numpy() * (depth > 0)[..., None]
        write_colmap_array(stereo / "depth_maps" / f"{name}.geometric.bin", depth)
        write_colmap_array(stereo / "normal_maps" / f"{name}.geometric.bin", normals)
    write_text_atomic(stereo / "fusion.cfg", "\n".join(names) + "\n")
    lines = []
    for name in names:
        srcs = [s for s in views[name].sources if s in set(names)]
        lines += [name, ", ".join(srcs) if srcs else "__auto__, 20"]
    write_text_atomic(stereo / "patch-match.cfg", "\n".join(lines) + "\n")
    logger.info("export: COLMAP dense workspace with %d images at %s", len(names), dest)
    return {"images": len(names), "path": str(dest)}


def export_mvsnet(ws: Workspace, dest: Path | str, min_confidence: float = 0.0, filtered: bool = False,
                  overwrite: bool = False, depth_num: int = 192) -> dict:
    """Write the MVSNet layout at ``dest``; returns {"images": n, "path": dest}."""
    dest = Path(dest)
    names = _depth_names(ws)
    model = read_sparse_model(ws.sparse_dir, with_points=False)
    views = read_views(ws.pairs_json_path)
    _check_dest(dest, overwrite)
    index = {n: i for i, n in enumerate(names)}
    for name in progress(names, desc="export mvsnet"):
        if name not in model.cameras:
            raise InputError(f"image {name} has a depth map but no camera in {ws.sparse_dir}")
        cam = model.cameras[name]
        i = index[name]
        depth = _prepared_depth(ws, name, min_confidence, filtered)
        cam.check_map_size(depth.shape)
        h, w = depth.shape
        conf = load_map(ws.conf_path(name)) if ws.conf_path(name).is_file() else (depth > 0).astype(np.float32)
        img = cv2.imread(str(ws.images_dir / name), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(f"cannot read image {ws.images_dir / name}")
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA) if img.shape[:2] != (h, w) else img
        (dest / "images").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(dest / "images" / f"{i:08d}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 95])
        v = views[name]
        interval = (v.depth_max - v.depth_min) / max(depth_num - 1, 1)
        write_cam_txt(dest / "cams" / f"{i:08d}_cam.txt",
                      MVSNetCam(cam.K_at(h, w), cam.cam_from_world, v.depth_min, interval, depth_num, v.depth_max))
        write_pfm(dest / "depth_est" / f"{i:08d}.pfm", depth)
        write_pfm(dest / "confidence" / f"{i:08d}.pfm", conf.astype(np.float32))
    pairs = {index[n]: [(index[s], float(sc)) for s, sc in zip(views[n].sources, views[n].scores, strict=False)
                        if s in index] for n in names}
    write_pair_txt(dest / "pair.txt", pairs)
    write_text_atomic(dest / "image_names.txt", "\n".join(f"{index[n]:08d} {n}" for n in names) + "\n")
    logger.info("export: MVSNet layout with %d images at %s", len(names), dest)
    return {"images": len(names), "path": str(dest)}


def written_files(dest: Path | str) -> list[str]:
    """Every file under ``dest``, as sorted paths relative to it."""
    dest = Path(dest)
    return sorted(p.relative_to(dest).as_posix() for p in dest.rglob("*") if p.is_file())


def describe_files(dest: Path | str, files: list[str], max_per_folder: int = 6) -> list[str]:
    """One line per written file (``path  size``); a folder with more than ``max_per_folder`` files
    becomes one line ``folder/  (N files, size)``."""
    dest = Path(dest)
    groups: dict[str, list[str]] = {}
    for f in files:
        groups.setdefault(f.rsplit("/", 1)[0] if "/" in f else "", []).append(f)
    lines = []
    for folder, names in sorted(groups.items()):
        sizes = [(dest / n).stat().st_size for n in names]
        if folder and len(names) > max_per_folder:
            lines.append(f"{folder}/  ({len(names)} files, {_size(sum(sizes))})")
        else:
            lines += [f"{n}  ({_size(s)})" for n, s in zip(names, sizes, strict=True)]
    return lines


def _size(n: int) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} B"


def export(ws: Workspace, fmt: str, dest: Path | str | None = None, overwrite: bool = False, **kwargs) -> dict:
    """Export ``ws`` as ``fmt`` to ``dest`` (default OUT/export/<fmt>); returns {"path", "files", ...}.

    'ply', 'obj', 'glb': the cloud and meshes (:mod:`mvs_pipeline.export.models`); 'colmap',
    'mvsnet': the depth maps (``min_confidence``, ``filtered`` apply to these only).
    """
    if fmt not in FORMATS:
        raise InputError(f"unknown export format '{fmt}'; choose one of {', '.join(FORMATS)}")
    dest = Path(dest) if dest is not None else ws.root / "export" / fmt
    if fmt in DEPTH_FORMATS:
        res = (export_colmap if fmt == "colmap" else export_mvsnet)(ws, dest, overwrite=overwrite, **kwargs)
    else:
        from .models import export_model

        if kwargs.get("min_confidence") or kwargs.get("filtered"):
            raise InputError(f"--min-confidence and --filtered apply to the depth-map exports "
                             f"({', '.join(DEPTH_FORMATS)}), not to {fmt}")
        res = export_model(ws, fmt, dest, prepare=lambda d: _check_dest(d, overwrite))
    res["files"] = written_files(dest)
    return res
