"""``build_report(ws)``: gather a run's outputs and write ``OUT/report.html`` (+ images in ``OUT/report/``)."""

from __future__ import annotations

import datetime as _dt
import time
from pathlib import Path

import numpy as np

from ..errors import InputError, MVSError
from ..io.atomic import write_text_atomic
from ..log import logger
from ..workspace import STAGES, Workspace
from . import data, render, sections
from .adapt import adapt_section
from .html import Assets, esc, note, page, section

# (anchor, nav title, section title, builder)
SECTIONS = (
    ("overview", "Timings", "Run overview: stages, timings and peak memory", sections.overview),
    ("viewer", "3D", "Interactive 3D view: cloud, mesh and cameras", sections.viewer),
    ("sfm", "SfM", "Structure from motion", sections.sfm),
    ("views", "Views", "View selection and depth ranges", sections.views),
    ("adapt", "Adapt", "Per-scene adaptation and the depth method's self-check", adapt_section),
    ("depth", "Depth", "Depth maps, confidence and filter masks", sections.depth),
    ("fusion", "Fusion", "Fused point cloud", sections.fusion),
    ("mesh", "Mesh", "Mesh", sections.mesh),
    ("versions", "Versions", "Versions", sections.versions),
    ("config", "Config", "Resolved configuration and summaries", sections.configs),
)


def _attempt(what: str, fn):
    """(value, None) or (None, one-line error) for a reader that may meet a corrupt file."""
    try:
        return fn(), None
    except (MVSError, OSError, ValueError, KeyError, RuntimeError) as exc:
        msg = f"could not read {what}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
        logger.warning("report: %s", msg)
        return None, msg


def gather(ws: Workspace, assets: Assets) -> sections.RunData:
    summaries = {stage: data.read_summary(ws, stage) for stage in STAGES}
    sparse, sparse_err = _attempt("the SfM model in sfm/sparse", lambda: data.load_sparse(ws))
    views, views_err = _attempt("views/pairs.json", lambda: data.load_views_raw(ws))
    cloud, cloud_err = _attempt("fused/fused.ply", lambda: data.load_cloud(ws.fused_ply_path))
    mesh, mesh_err = _attempt("mesh/mesh.ply", lambda: data.load_mesh(ws.mesh_ply_path))
    textured, textured_err = _attempt("mesh/textured.glb", lambda: data.load_textured_mesh(ws.textured_glb_path))
    names = data.image_names(ws, sparse, views, summaries.get("fuse"))
    if cloud is not None and len(cloud.xyz):
        scene_pts = cloud.xyz[:: max(1, len(cloud.xyz) // 200_000)]
    elif mesh is not None and len(mesh.vertices):
        scene_pts = mesh.vertices
    else:
        scene_pts = sparse.points if sparse is not None else np.zeros((0, 3))
    frame = render.scene_frame(scene_pts, sparse.centers if sparse else None, sparse.rotations if sparse else None)
    return sections.RunData(ws, assets, summaries, sparse, sparse_err, views, views_err, names,
                            cloud, cloud_err, mesh, mesh_err, frame, np.asarray(scene_pts).reshape(-1, 3),
                            textured, textured_err)


def build_report(ws: Workspace | str | Path, inline: bool = False) -> Path:
    """Write ``OUT/report.html`` for a finished or partial run and return its path.

    Images go to ``OUT/report/`` (referenced relatively) or, with ``inline``, into the page as data
    URIs so that one file can be mailed around. Missing stages are named in the page, never an error;
    a section that fails to build shows its error and the rest of the report is still written.
    """
    ws = ws if isinstance(ws, Workspace) else Workspace(Path(ws))
    if not ws.root.is_dir():
        raise InputError(f"no output folder at {ws.root}; run `mvs-recon PHOTOS {ws.root}` first")
    ws.check_writable()
    t0 = time.perf_counter()
    assets = Assets(ws.report_dir, ws.root, inline=inline)
    run = gather(ws, assets)
    body = []
    for anchor, _, title, builder in SECTIONS:
        try:
            content = builder(run)
        except Exception as exc:  # noqa: BLE001 - one broken section must not cost the whole report
            logger.warning("report: section %s failed: %s: %s", anchor, type(exc).__name__, exc)
            content = note(f"This section could not be built: {type(exc).__name__}: {exc}")
        body.append(section(anchor, title, content))
    stamp = _dt.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    subtitle = f"{esc(ws.root.resolve())} &middot; built {esc(stamp)}"
    html = page("mvs-recon run report", subtitle, [(a, n) for a, n, _, _ in SECTIONS], "".join(body))
    write_text_atomic(ws.report_path, html)
    if not inline:
        assets.prune()
    logger.info("report: wrote %s (%d images, %.1f s)", ws.report_path, len(assets.written),
                time.perf_counter() - t0)
    return ws.report_path
