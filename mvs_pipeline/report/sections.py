"""One function per report section. Each takes the gathered :class:`RunData` and returns HTML,
showing what exists and saying plainly what is missing."""

from __future__ import annotations

import json
import platform
import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..io.depthmap import load_map
from ..io.frame import describe_frame, read_frame
from ..workspace import STAGES, Workspace, stem
from . import plots, render
from .data import Cloud, Mesh, SparseInfo, TexturedMesh, flat_items, stage_outputs, timing
from .html import Assets, Html, badge, details, esc, figure, fmt, kv_table, note, pre, table, tag

THUMB_W = 240
STAGE_TITLES = {"sfm": "SfM", "views": "view selection", "adapt": "adaptation", "depth": "depth", "fuse": "fusion",
                "mesh": "mesh"}


@dataclass
class RunData:
    ws: Workspace
    assets: Assets
    summaries: dict[str, dict[str, Any] | None]
    sparse: SparseInfo | None
    sparse_error: str | None
    views: dict[str, dict[str, Any]] | None
    views_error: str | None
    names: list[str]
    cloud: Cloud | None
    cloud_error: str | None
    mesh: Mesh | None
    mesh_error: str | None
    frame: render.SceneFrame
    scene_points: np.ndarray  # [N,3] subsample of the cloud (or mesh vertices) that previews frame
    textured: TexturedMesh | None = None
    textured_error: str | None = None


def _missing_stage(ws: Workspace, stage: str, what: str) -> Html:
    return note(f"The {STAGE_TITLES[stage]} stage has not produced {what} yet "
                f"(nothing at {ws.stage_dir(stage).relative_to(ws.root)}/). Run or resume the pipeline "
                f"(`mvs-recon PHOTOS {ws.root}`) and rebuild the report.")


def _unfinished(ws: Workspace, stage: str, summaries) -> Html:
    if summaries.get(stage) is None and stage_outputs(ws, stage):
        return note(f"The {STAGE_TITLES[stage]} stage has not finished (no summary.json): "
                    "showing the partial output.", "warn")
    return ""


# --- overview / timings ------------------------------------------------------------------------
def overview(d: RunData) -> Html:
    rows = []
    total_wall, peak = 0.0, 0.0
    missing = []
    for stage in STAGES:
        summary = d.summaries.get(stage)
        outputs = stage_outputs(d.ws, stage)
        if summary is not None:
            status = badge("done", "ok")
            tex = summary.get("texture") if stage == "mesh" else None
            if isinstance(tex, dict) and tex.get("failed"):
                status += " " + badge("texture failed", "warn")
        elif outputs:
            status = badge("partial", "warn")
        elif stage == "adapt":
            status = badge("off", "info")  # optional: runs only with --adapt
        else:
            status = badge("not run", "bad")
            missing.append(STAGE_TITLES[stage])
        wall, rss = timing(summary)
        total_wall += wall or 0.0
        peak = max(peak, rss or 0.0)
        rows.append([esc(stage), status, esc(outputs or "-"),
                     tag("span", esc(fmt(wall) if wall is not None else "-")),
                     esc(fmt(rss) if rss is not None else "-")])
    rows.append([tag("b", "all"), "", "", tag("b", esc(fmt(round(total_wall, 2)))),
                 tag("b", esc(fmt(peak) if peak else "-"))])
    body = table(["stage", "status", "outputs", "wall time [s]", "peak memory [MiB]"], rows)
    if missing:
        body = note("Partial run: no output yet from " + ", ".join(missing) + ".", "warn") + body
    return body


# --- SfM ---------------------------------------------------------------------------------------
def sfm(d: RunData) -> Html:
    ws, summary, sp = d.ws, d.summaries.get("sfm") or {}, d.sparse
    if sp is None and not summary:
        return note(d.sparse_error, "missing") if d.sparse_error else _missing_stage(ws, "sfm", "a model")
    out = [_unfinished(ws, "sfm", d.summaries)]
    if d.sparse_error:
        out.append(note(d.sparse_error))
    registered, total, missing = _registration(summary, sp)
    items: list[tuple[str, Any]] = []
    if registered is not None:
        items.append(("images registered", f"{fmt(registered)} / {fmt(total)}" if total is not None
                      else f"{fmt(registered)} (total unknown: not in sfm/summary.json)"))
    shown = {"registered", "num_registered", "total", "num_images", "missing", "left_out", "unreadable", "notes"}
    if sp is not None:
        items += [("mean reprojection error [px]", sp.mean_reprojection_error),
                  ("mean track length [images]", sp.mean_track_length),
                  ("sparse points", len(sp.points)),
                  ("observations", sp.num_observations),
                  ("camera models", ", ".join(sp.camera_models))]
        shown |= {"mean_reprojection_error", "mean_track_length", "num_points"}
    frame_info = read_frame(ws.frame_json_path)
    items.append(("frame (unit, scale, up)", describe_frame(frame_info) if ws.frame_json_path.is_file()
                  else "unit unknown, up unknown (no sfm/frame.json)"))
    shown.add("frame")
    items += flat_items(summary, skip=tuple(shown))
    out.append(kv_table(items))
    for warning in frame_info.get("warnings") or []:
        out.append(note(f"Frame: {warning}", "warn"))
    if missing:
        out.append(note(f"{len(missing)} image(s) not registered: " + ", ".join(map(str, missing)), "warn"))
        out.append(_unregistered_thumbs(d, [str(m) for m in missing]))
    elif missing is not None:
        out.append(note("Every image registered.", "info"))
    elif total is not None and registered is not None and total != registered:
        out.append(note(f"{fmt(total - registered)} image(s) not registered (names not recorded).", "warn"))
    unreadable = summary.get("unreadable")
    if isinstance(unreadable, list) and unreadable:
        out.append(note(f"{len(unreadable)} file(s) could not be read as photos: "
                        + ", ".join(map(str, unreadable[:30])), "warn"))
    out.append(_notes(summary))
    if sp is not None and (len(sp.names) or len(sp.points)):
        frame = render.scene_frame(sp.points, sp.centers, sp.rotations)
        pngs = plots.camera_plots(frame, sp.centers, sp.view_dirs, sp.points, sp.colors)
        out.append(tag("div", "".join(
            figure(d.assets.add(f"sfm_{k}.png", png), esc(cap), alt=f"SfM {k} view", cls="plot")
            for k, png, cap in (("top", pngs["top"], "top-down: camera centres (red, arrows = viewing direction) "
                                 "and sparse points"),
                                ("side", pngs["side"], "side view: same, seen along the right axis"))),
            cls="row"))
    elif sp is None:
        out.append(note("No sparse model at sfm/sparse: camera plots unavailable."))
    return "".join(out)


def _unregistered_thumbs(d: RunData, names: list[str], limit: int = 12) -> Html:
    """Thumbnails of photos SfM could not register, from the sfm stage's staged input copies."""
    folder = getattr(d.ws, "sfm_input_dir", None)
    if folder is None or not folder.is_dir():
        return ""
    figs = []
    for name in names[:limit]:
        photo = plots.read_rgb(folder / name)
        if photo is not None:
            src = d.assets.add(f"unregistered_{stem(name)}.jpg", plots.encode_jpeg(plots.resize_width(photo, THUMB_W)))
            figs.append(figure(src, esc(f"{name} (not registered)"), alt=name, cls="thumb"))
    return tag("div", "".join(figs), cls="row") if figs else ""


def _count(value: Any) -> int | None:
    if isinstance(value, bool):
        return None
    if isinstance(value, int):
        return value
    if isinstance(value, (list, tuple, dict)):
        return len(value)
    return None


def _registration(summary: dict[str, Any], sp: SparseInfo | None) -> tuple[int | None, int | None, list | None]:
    """(registered count, total photos, names not registered) from whichever keys the summary has:
    ``num_registered`` / ``registered`` (count or list of names), ``num_images`` / ``total``,
    ``left_out`` / ``missing``; the model's image count when the summary says nothing."""
    registered = _count(summary.get("num_registered"))
    if registered is None:
        registered = _count(summary.get("registered"))
    if registered is None and sp is not None:
        registered = len(sp.names)
    total = _count(summary.get("num_images"))
    if total is None:
        total = _count(summary.get("total"))
    missing = next((summary[k] for k in ("left_out", "missing") if isinstance(summary.get(k), list)), None)
    if total is None and registered is not None and missing is not None:
        total = registered + len(missing)
    return registered, total, missing


def _notes(summary: dict[str, Any] | None) -> Html:
    notes = (summary or {}).get("notes")
    if not isinstance(notes, list) or not notes:
        return ""
    items = "".join(tag("li", esc(n)) for n in notes[:200])
    return details(f"{len(notes)} note(s) from the stage", tag("ul", items), open_=len(notes) <= 5)


# --- views -------------------------------------------------------------------------------------
def views(d: RunData) -> Html:
    if d.views is None:
        return note(d.views_error) if d.views_error else _missing_stage(d.ws, "views", "pairs.json")
    out = [_unfinished(d.ws, "views", d.summaries)]
    summary = d.summaries.get("views")
    num_views = (summary or {}).get("num_views")
    used = num_views - 1 if isinstance(num_views, int) and not isinstance(num_views, bool) else None
    rows = []
    fallback = 0
    for name in sorted(d.views):
        v = d.views[name]
        srcs = v.get("sources") or []
        scores = list(v.get("scores") or [])
        scores += [None] * (len(srcs) - len(scores))
        cells = []
        for k, (src, sc) in enumerate(zip(srcs, scores, strict=False)):
            txt = esc(src) + (tag("span", f" ({fmt(float(sc))})", cls="muted") if _is_num(sc) else "")
            cells.append(tag("span", txt, cls="unused") if used is not None and k >= used else txt)
        src_html = ", ".join(cells)
        rs = v.get("range_source")
        flag = ""
        if rs == "fallback":
            fallback += 1
            flag = " " + badge("fallback range")
        lo, hi = v.get("depth_min"), v.get("depth_max")
        rng = f"{fmt(lo)} – {fmt(hi)}" if lo is not None or hi is not None else "-"
        notes = v.get("notes") or []
        extra = {k: val for k, val in v.items()
                 if k not in ("sources", "scores", "depth_min", "depth_max", "range_source", "num_points", "notes")}
        notes_txt = "; ".join(map(str, notes if isinstance(notes, list) else [notes]))
        if extra:
            notes_txt += ("; " if notes_txt else "") + ", ".join(f"{k}={fmt(x)}" for k, x in extra.items())
        rows.append([esc(name), src_html or badge("no sources", "bad"), esc(rng),
                     esc(rs if rs is not None else "-") + flag, esc(fmt(v.get("num_points"))), esc(notes_txt)])
    msg = f"{len(d.views)} reference images."
    if used is not None:
        msg += (f" With num_views = {num_views} (reference included), depth maps use the first {used} sources;"
                " the others are greyed.")
    if fallback:
        msg += f" {fallback} use a fallback depth range (too few sparse points seen): check those depth maps."
    out.append(note(msg, "warn" if fallback else "info"))
    out.append(table(["image", "source views (score)", "depth range", "range from", "sparse points", "notes"],
                     rows))
    if summary:
        out.append(kv_table(flat_items(summary)) + _notes(summary))
    return "".join(out)


# --- depth -------------------------------------------------------------------------------------
def _depth_files(ws: Workspace, name: str):
    return ws.depth_path(name), ws.conf_path(name), ws.depth_preview_path(name), ws.filter_mask_path(name)


def _map_thumb(assets: Assets, key: str, values: np.ndarray, cmap: str, label: str,
               fixed: tuple[float, float] | None = None) -> Html:
    valid = np.isfinite(values) & (values > 0)
    lo, hi = fixed if fixed is not None else plots.robust_range(values, valid)
    rgb = plots.resize_width(plots.colorize(values, lo, hi, cmap, valid), THUMB_W, nearest=True)
    src = assets.add(key, plots.encode_png(rgb))
    bar = (tag("div", "", cls="scalebar", style=f"background: {plots.css_gradient(cmap)}")
           + tag("div", tag("span", esc(fmt(lo))) + tag("span", esc(label)) + tag("span", esc(fmt(hi))),
                 cls="scalelabels"))
    cap = f"{100 * valid.mean():.0f}% valid, {values.shape[1]}×{values.shape[0]}"
    return (f'<figure class="thumb"><img src="{esc(src)}" alt="{esc(label)}">{bar}'
            f"<figcaption>{esc(cap)}</figcaption></figure>")


def _placeholder(text: str) -> Html:
    return tag("div", esc(text), cls="broken", style="border-color:#d9dee4;color:#5d6773")


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _is_step(key: str) -> bool:
    """Filter-step counts are ``pixels`` then ``after_<step>`` (points left after each filter)."""
    return key == "pixels" or key.startswith("after_")


def _steps_table(steps: dict[str, Any]) -> Html:
    chain = [(k, v) for k, v in steps.items() if _is_step(k) and _is_num(v)]
    if not chain:
        return kv_table(steps.items())
    first = chain[0][1] or None
    rows = [[esc(k.replace("_", " ")), esc(fmt(v)), esc(f"{100 * v / first:.1f}%" if first else "")]
            for k, v in chain]
    rows += [[esc(k.replace("_", " ")), esc(fmt(v)), ""] for k, v in steps.items() if (k, v) not in chain]
    return table(["filter step", "points kept", f"of {chain[0][0].replace('_', ' ')}"], rows, cls="data steps")


def depth(d: RunData) -> Html:
    ws = d.ws
    fuse_images = (d.summaries.get("fuse") or {}).get("images")
    fuse_images = fuse_images if isinstance(fuse_images, dict) else {}
    out = [_unfinished(ws, "depth", d.summaries)]
    if not ws.depth_dir.is_dir() and d.summaries.get("depth") is None:
        if not fuse_images:
            return _missing_stage(ws, "depth", "depth maps")
        out = [_missing_stage(ws, "depth", "depth maps")]
    summary = d.summaries.get("depth")
    if summary:
        out.append(kv_table(flat_items(summary, skip=("images",))))
    if fuse_images:
        totals = (d.summaries.get("fuse") or {}).get("totals")
        if not isinstance(totals, dict) or not totals:
            totals = {}
            for steps in fuse_images.values():
                for k, v in (steps if isinstance(steps, dict) else {}).items():
                    if _is_step(k) and _is_num(v):
                        totals[k] = totals.get(k, 0) + v
        if totals:
            out.append(tag("h3", "Points kept per filter step, all images") + _steps_table(totals))
    elif d.summaries.get("fuse") is None:
        out.append(note("Fusion has not run: no filter masks or per-step counts yet.", "info"))
    no_depth = []
    fuse_ran = bool(fuse_images) or d.summaries.get("fuse") is not None
    for name in d.names:
        try:
            cells, has_depth = _depth_row(d, name, fuse_images, fuse_ran)
        except Exception as exc:  # noqa: BLE001 - one unreadable map must not hide the other images
            cells, has_depth = [note(f"could not show {name}: {type(exc).__name__}: {exc}")], True
        if not has_depth:
            no_depth.append(name)
        out.append(tag("div", tag("h3", esc(name)) + tag("div", "".join(cells), cls="row"), cls="depthrow"))
    if not d.names:
        out.append(note("No images known yet (no SfM model, view selection or depth maps)."))
    if no_depth and d.names:
        out.insert(1, note(f"{len(no_depth)} of {len(d.names)} images have no depth map: "
                           + ", ".join(no_depth[:20]) + (" ..." if len(no_depth) > 20 else ""), "warn"))
    return "".join(out)


def _depth_row(d: RunData, name: str, fuse_images: dict, fuse_ran: bool) -> tuple[list[Html], bool]:
    """Thumbnails of one image (photo, depth, confidence, filter mask, step counts); has it depth?"""
    ws = d.ws
    depth_p, conf_p, preview_p, mask_p = _depth_files(ws, name)
    key = stem(name)
    cells = []
    photo = plots.read_rgb(ws.images_dir / name)
    if photo is not None:
        small = plots.resize_width(photo, THUMB_W)
        cells.append(figure(d.assets.add(f"photo_{key}.jpg", plots.encode_jpeg(small)),
                            esc(f"photo {photo.shape[1]}×{photo.shape[0]}"), alt="photo", cls="thumb"))
    else:
        cells.append(_placeholder(f"photo not found in images/{name}"))
    has_depth = True
    if depth_p.is_file():
        cells.append(_map_thumb(d.assets, f"depth_{key}.png", load_map(depth_p), "turbo", "depth"))
    elif preview_p.is_file():
        cells.append(figure(d.assets.add(f"depth_{key}.png", preview_p.read_bytes()), "depth preview",
                            alt="depth preview", cls="thumb"))
    else:
        has_depth = False
        cells.append(_placeholder("no depth map"))
    if conf_p.is_file():
        cm = load_map(conf_p)
        fixed = (0.0, 1.0) if np.nanmax(cm, initial=0) <= 1.0 else None
        cells.append(_map_thumb(d.assets, f"conf_{key}.png", cm, "viridis", "confidence", fixed))
    elif depth_p.is_file():
        cells.append(_placeholder("no confidence map"))
    if mask_p.is_file():
        mask = plots.read_rgb(mask_p)
        cells.append(_mask_thumb(d.assets, key, mask[..., 0] > 127, photo) if mask is not None
                     else _placeholder(f"unreadable filter mask {mask_p.name}"))
    elif fuse_ran:
        cells.append(_placeholder("no filter mask"))
    steps = fuse_images.get(name)
    if isinstance(steps, dict) and steps:
        cells.append(tag("div", _steps_table(steps)))
    return cells, has_depth


def _mask_thumb(assets: Assets, key: str, kept: np.ndarray, photo: np.ndarray | None) -> Html:
    """Filter mask over the photo: kept pixels in colour, dropped ones dimmed and tinted red."""
    if photo is not None:
        import cv2

        base = cv2.resize(photo, (kept.shape[1], kept.shape[0]), interpolation=cv2.INTER_AREA).astype(np.float32)
        dropped = base * 0.3 + np.array([110, 0, 0], np.float32)
        rgb = np.where(kept[..., None], base, dropped).clip(0, 255).astype(np.uint8)
    else:
        rgb = np.where(kept[..., None], 255, 40).astype(np.uint8).repeat(3, -1)
    small = plots.resize_width(rgb, THUMB_W, nearest=True)
    src = assets.add(f"mask_{key}.png", plots.encode_png(small))
    return figure(src, esc(f"final filter mask: {100 * kept.mean():.0f}% kept (red = dropped)"),
                  alt="filter mask", cls="thumb")


# --- fusion and mesh ---------------------------------------------------------------------------
def _renders(d: RunData, prefix: str, draw) -> Html:
    """The same three viewpoints for the cloud and the mesh, so their previews compare directly."""
    figs, assets = [], d.assets
    for cam in render.preview_cameras(d.frame, d.scene_points):
        img = draw(cam)
        figs.append(figure(assets.add(f"{prefix}_{cam.name}.png", plots.encode_png(img)),
                           esc(f"{cam.name} ({100 * render.coverage(img):.0f}% of the frame covered)"),
                           alt=f"{prefix} {cam.name}", cls="render"))
    return tag("div", "".join(figs), cls="row")


def fusion(d: RunData) -> Html:
    ws, summary = d.ws, d.summaries.get("fuse")
    if d.cloud is None and summary is None:
        return note(d.cloud_error) if d.cloud_error else _missing_stage(ws, "fuse", "fused.ply")
    out = [_unfinished(ws, "fuse", d.summaries)]
    if summary:
        out.append(tag("h3", "Totals") + kv_table(flat_items(summary, skip=("images",))) + _notes(summary))
    if d.cloud is None:
        out.append(note(d.cloud_error or "fused/fused.ply is missing: no cloud preview."))
        return "".join(out)
    c = d.cloud
    items: list[tuple[str, Any]] = [("points in fused.ply", len(c.xyz)),
                                    ("colours", c.colors is not None), ("normals", c.normals is not None)]
    if len(c.xyz):
        ext = np.percentile(c.xyz, 99, axis=0) - np.percentile(c.xyz, 1, axis=0)
        items.append(("extent (1-99 percentile) x, y, z", [round(float(e), 4) for e in ext]))
    for k, v in c.scalars.items():
        if len(v):
            items.append((f"{k}: mean / median", f"{fmt(float(np.mean(v)))} / {fmt(float(np.median(v)))}"))
    out.append(tag("h3", "fused.ply") + kv_table(items))
    out.append(_point_confidence(d))
    out.append(tag("h3", "Fused cloud previews")
               + _renders(d, "cloud", lambda cam: render.splat_points(cam, c.xyz, c.colors, c.normals)))
    return "".join(out)


def _point_confidence(d: RunData) -> Html:
    """The curve of ``--min-point-confidence``: share of points kept and expected precision (the mean
    calibrated confidence of the kept points) per threshold, from fusion's summary (every fused point), or
    from fused.ply's ``point_confidence`` when the summary has none."""
    from ..stages.point_confidence import confidence_curve

    info = (d.summaries.get("fuse") or {}).get("point_confidence") or {}
    rows = info.get("curve")
    if not rows and d.cloud is not None and len(d.cloud.scalars.get("point_confidence", ())):
        rows = confidence_curve(d.cloud.scalars["point_confidence"])
    if not rows:
        return ""
    applied = (d.summaries.get("fuse") or {}).get("point_filter") or {}
    png = d.assets.add("point_confidence_curve.png", plots.confidence_curve_plot(rows))
    fig = figure(png, esc("points kept and expected precision against the threshold"),
                 alt="point confidence curve", cls="render")
    head = ["--min-point-confidence", "points kept", "expected precision"]
    body = [[f"{r['threshold']:g}", f"{100 * r['kept']:.1f}%", f"{r['expected_precision']:.4f}"] for r in rows]
    text = ("Every fused point carries <code>point_confidence</code>: the calibrated probability that it lies "
            "within 1% of the scene's size of the true surface (fitted once on rendered scenes, "
            "docs/dense.md). The expected precision at a threshold is the mean of the kept points' values, no "
            "ground truth needed. <code>mvs-recon fuse OUT --min-point-confidence X</code> keeps only the "
            "points at or above X in fused.ply (every point stays in fused_unfiltered.ply); the viewer's "
            "slider hides the same points.")
    if applied.get("threshold"):
        text += esc(f" This run applied {applied['threshold']:g}: {fmt(applied.get('removed', 0))} points removed.")
    return tag("h3", "Point confidence") + tag("p", text) + tag("div", fig, cls="row") + table(head, body)


def mesh(d: RunData) -> Html:
    ws, summary, m = d.ws, d.summaries.get("mesh"), d.mesh
    if m is None and summary is None:
        return note(d.mesh_error) if d.mesh_error else _missing_stage(ws, "mesh", "mesh.ply")
    out = [_unfinished(ws, "mesh", d.summaries)]
    items = flat_items(summary)
    if m is None:
        out.append(kv_table(items) + _notes(summary))
        out.append(note(d.mesh_error or "mesh/mesh.ply is missing: no mesh preview."))
        return "".join(out)
    items = [("vertices in mesh.ply", len(m.vertices)), ("triangles in mesh.ply", len(m.faces)),
             ("vertex colours", m.vertex_colors is not None)] + [
                 (k, v) for k, v in items if k not in ("vertices", "triangles")]
    out.append(kv_table(items) + _notes(summary))
    out.append(tag("h3", "Mesh previews")
               + _renders(d, "mesh", render.mesh_renderer(m.vertices, m.faces, m.vertex_colors)))
    out.append(_textured_mesh(d))
    return "".join(out)


def _textured_mesh(d: RunData) -> Html:
    """The texture atlas and renders of the textured mesh (textured.glb), when the stage baked one."""
    t = d.textured
    info = (d.summaries.get("mesh") or {}).get("texture") or {}
    if isinstance(info, dict) and info.get("failed"):
        return (tag("h3", "Textured mesh") + note(f"Texturing failed: {info['failed']}. mesh/mesh.ply above is the "
                                                  "untextured mesh (its vertex colours come from the cloud).", "warn"))
    if t is None:
        return note(d.textured_error) if d.textured_error else ""
    atlas = plots.encode_png(t.texture if max(t.texture.shape[:2]) <= 1024 else t.texture[::2, ::2])
    secs = (info.get("seconds") or {}).get("total")
    cap = (f"{t.texture.shape[1]}x{t.texture.shape[0]} atlas, {len(t.faces):,} triangles"
           + (f", {len(info.get('photos', []))} photos, {secs} s" if info else ""))
    fig = figure(d.assets.add("texture_atlas.png", atlas), esc(cap), alt="texture atlas", cls="render")
    draw = render.mesh_renderer(t.vertices, t.faces, None, t.uvs[t.faces], t.texture)
    return (tag("h3", "Textured mesh (mesh/textured.glb, .obj)") + tag("div", fig, cls="row")
            + _renders(d, "textured", draw))


# --- interactive 3D view -----------------------------------------------------------------------
def viewer(d: RunData) -> Html:
    """The WebGL view of the cloud (or the sparse points before fusion), the mesh and the cameras."""
    from . import viewer as v

    cloud_xyz, cloud_rgb, cloud_conf, source = None, None, None, "fused.ply"
    if d.cloud is not None and len(d.cloud.xyz):
        cloud_xyz, cloud_rgb = d.cloud.xyz, d.cloud.colors
        cloud_conf = d.cloud.scalars.get("point_confidence")
    elif d.sparse is not None and len(d.sparse.points):
        cloud_xyz, cloud_rgb, source = d.sparse.points, d.sparse.colors, "SfM sparse points"
    mesh = None
    if d.textured is not None and len(d.textured.faces) <= v.MAX_TRIANGLES:
        t = d.textured
        mesh = v.ViewerMesh(t.vertices, t.faces, None, t.uvs, t.texture, source="textured.glb")
    if mesh is None and d.mesh is not None and len(d.mesh.faces):
        mesh = v.plain_viewer_mesh(d.mesh.vertices, d.mesh.faces, d.mesh.vertex_colors)
    cams = v.viewer_cameras(d.ws) if d.sparse is not None else []
    meta, blob = v.viewer_data(d.frame, cloud_xyz, cloud_rgb, mesh, cams, cloud_source=source,
                               cloud_confidence=cloud_conf)
    if not any(k in meta for k in ("cloud", "mesh", "cameras")):
        return note("Nothing to show in 3D yet: no cameras, cloud or mesh. Run or resume the pipeline.")
    return v.viewer_html(meta, blob)


# --- versions and configs ----------------------------------------------------------------------
def _version(dist: str) -> str:
    from importlib import metadata

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"


def versions(d: RunData) -> Html:
    from .. import __version__

    cv = _version("opencv-python-headless")
    items = [("mvs_pipeline", __version__), ("python", sys.version.split()[0]),
             ("platform", platform.platform()), ("torch", _version("torch")), ("pycolmap", _version("pycolmap")),
             ("open3d", _version("open3d")), ("numpy", _version("numpy")),
             ("opencv", cv if cv != "not installed" else _version("opencv-python")),
             ("trimesh", _version("trimesh")), ("matplotlib", _version("matplotlib"))]
    return kv_table(items) + note("Versions of the environment that built this report.", "info")


def configs(d: RunData) -> Html:
    out = []
    for stage in STAGES:
        path = d.ws.stage_config_path(stage)
        body = pre(path.read_text(encoding="utf-8")) if path.is_file() else note(
            f"no {path.relative_to(d.ws.root)} (stage not started)", "info")
        summary = d.summaries.get(stage)
        if summary is not None:
            text = json.dumps(summary, indent=1, default=str)
            body += details("summary.json", pre(text[:20000] + ("\n..." if len(text) > 20000 else "")))
        out.append(details(f"{stage}: {STAGE_TITLES[stage]}", body, open_=path.is_file()))
    logs = [p for p in (d.ws.log_path, d.ws.colmap_log_path) if p.is_file()]
    if logs:
        links = ", ".join(tag("a", esc(p.relative_to(d.ws.root)), href=p.relative_to(d.ws.root).as_posix())
                          for p in logs)
        out.append(tag("p", "Logs: " + links, cls="note info"))
    return "".join(out)
