"""The report's interactive 3D view: the fused cloud, the mesh and the cameras in a small WebGL
viewer of our own (``viewer.js`` beside this file), embedded in the page with its data.

Everything is inline, so the view works offline from ``report.html`` alone: one JSON block (array
layout, bounds, the view frame, the texture as a JPEG data URI) and one base64 block with the binary
arrays. Positions are quantised to uint16 within each geometry's bounding box (1/65535 of its extent),
colours are uint8, UVs uint16. The cloud is subsampled to :data:`MAX_POINTS` and the mesh kept to
:data:`MAX_TRIANGLES` so that a browser draws them smoothly and the page stays a few MB.

Shape key: N points or vertices, F faces, C cameras.
"""

from __future__ import annotations

import base64
import io
import json
from dataclasses import dataclass
from importlib import resources
from typing import Any

import numpy as np

from .html import Html, esc, fmt
from .render import SceneFrame

MAX_POINTS = 200_000
"""Cloud points drawn by the viewer (a random subsample above this)."""
MAX_TRIANGLES = 200_000
"""Mesh triangles drawn by the viewer (above this the vertex-coloured mesh is decimated)."""
MAX_TEXTURE = 2048
"""Longest side of the texture embedded for the viewer (JPEG)."""
CAMERA_RGB = (214, 76, 38)


@dataclass
class ViewerMesh:
    """A mesh for the viewer: vertices [N,3], faces [F,3], vertex colours [N,3] uint8 or None, and
    for a textured mesh per-vertex uvs [N,2] (v = 0 at the bottom row) with texture [S,T,3] uint8."""

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray | None = None
    uvs: np.ndarray | None = None
    texture: np.ndarray | None = None
    source: str = ""


def quantize(points: np.ndarray) -> tuple[np.ndarray, list[float], list[float]]:
    """uint16 [N,3] of points [N,3] within their bounding box, the box minimum [3] and extent [3]:
    point ~= lo + q / 65535 * extent.

    >>> q, lo, ext = quantize(np.array([[0.0, 1, 2], [2, 1, 4]]))
    >>> q.tolist(), lo, ext
    ([[0, 0, 0], [65535, 0, 65535]], [0.0, 1.0, 2.0], [2.0, 0.0, 2.0])
    """
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros((0, 3), np.uint16), [0.0] * 3, [0.0] * 3
    lo, hi = points.min(0), points.max(0)
    ext = hi - lo
    q = np.round((points - lo) / np.where(ext > 0, ext, 1) * 65535)
    return q.clip(0, 65535).astype(np.uint16), lo.tolist(), ext.tolist()


def subsample(n: int, max_n: int, seed: int = 0) -> np.ndarray:
    """Indices of at most ``max_n`` of ``n`` items: all of them, or a sorted random subset."""
    if n <= max_n:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, max_n, replace=False))


def frustum_lines(K: np.ndarray, cam_from_world: np.ndarray, width: int, height: int, depth: float) -> np.ndarray:
    """World line segments [16,3] (8 pairs) of a camera's frustum drawn to ``depth``: centre to the
    four image corners, and the image rectangle. K [3,3], cam_from_world [4,4].

    >>> seg = frustum_lines(np.array([[1.0, 0, 1], [0, 1, 1], [0, 0, 1]]), np.eye(4), 2, 2, 1.0)
    >>> seg.shape, seg[1].tolist()
    ((16, 3), [-1.5, -1.5, 1.0])
    """
    corners_px = np.array([[0, 0], [width, 0], [width, height], [0, height]], np.float64) - 0.5
    rays = np.concatenate([corners_px, np.ones((4, 1))], 1) @ np.linalg.inv(K).T  # z = 1 in the camera
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    center = -R.T @ t
    corners = (rays * depth - t) @ R  # R^T (x - t)
    segs = []
    for i in range(4):
        segs += [center, corners[i]]
    for i in range(4):
        segs += [corners[i], corners[(i + 1) % 4]]
    return np.asarray(segs, np.float32)


def pack(arrays: dict[str, np.ndarray]) -> tuple[dict[str, dict[str, Any]], bytes]:
    """Concatenate flat arrays into one blob (each start aligned to 4 bytes); returns the layout
    {name: {dtype, offset, length}} the viewer reads and the blob."""
    codes = {np.dtype(np.uint8): "u8", np.dtype(np.uint16): "u16", np.dtype(np.uint32): "u32",
             np.dtype(np.float32): "f32"}
    layout, parts, offset = {}, [], 0
    for name, a in arrays.items():
        a = np.ascontiguousarray(a).reshape(-1)
        if a.dtype not in codes:
            raise ValueError(f"viewer array {name} has unsupported dtype {a.dtype}")
        data = a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes()
        layout[name] = {"dtype": codes[a.dtype], "offset": offset, "length": int(a.size)}
        pad = (-len(data)) % 4
        parts.append(data + b"\0" * pad)
        offset += len(data) + pad
    return layout, b"".join(parts)


def _jpeg_data_uri(texture: np.ndarray) -> str:
    from PIL import Image

    img = Image.fromarray(np.ascontiguousarray(texture[..., :3], np.uint8))
    if max(img.size) > MAX_TEXTURE:
        s = MAX_TEXTURE / max(img.size)
        img = img.resize((max(1, round(img.size[0] * s)), max(1, round(img.size[1] * s))), Image.LANCZOS)
    buf = io.BytesIO()
    img.save(buf, format="JPEG", quality=88)
    return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def viewer_data(frame: SceneFrame, cloud_xyz: np.ndarray | None = None, cloud_rgb: np.ndarray | None = None,
                mesh: ViewerMesh | None = None, cameras: list[tuple[np.ndarray, np.ndarray, int, int]] = (),
                cloud_total: int | None = None, cloud_source: str = "fused.ply",
                cloud_confidence: np.ndarray | None = None) -> tuple[dict[str, Any], bytes]:
    """The viewer's (meta, blob) for a cloud [N,3] (+ colours [N,3] uint8, + calibrated point confidences
    [N]), a mesh and cameras given as (K [3,3], cam_from_world [4,4], width, height).

    With confidences the drawn points are ordered from the most to the least confident and their values go
    along as uint16 (value * 65535, ``cloud_conf``): the slider draws the first k points, those at or above
    its threshold."""
    arrays: dict[str, np.ndarray] = {}
    meta: dict[str, Any] = {"frame": {"center": np.asarray(frame.center, float).tolist(), "radius": float(frame.radius),
                                      "up": np.asarray(frame.up, float).tolist(),
                                      "front": np.asarray(frame.front, float).tolist()}}
    if cloud_xyz is not None and len(cloud_xyz):
        keep = subsample(len(cloud_xyz), MAX_POINTS)
        conf = None
        if cloud_confidence is not None and len(cloud_confidence) == len(cloud_xyz):
            conf = np.asarray(cloud_confidence, np.float64)[keep]
            order = np.argsort(-conf, kind="stable")
            keep, conf = keep[order], conf[order]
        q, lo, ext = quantize(np.asarray(cloud_xyz)[keep])
        rgb = (np.asarray(cloud_rgb)[keep] if cloud_rgb is not None else np.full((len(keep), 3), 150)).astype(np.uint8)
        arrays["cloud_pos"], arrays["cloud_rgb"] = q, rgb
        meta["cloud"] = {"count": len(keep), "total": int(cloud_total or len(cloud_xyz)), "lo": lo, "scale": ext,
                         "source": cloud_source}
        if conf is not None:
            arrays["cloud_conf"] = np.floor(np.clip(conf, 0, 1) * 65535).astype(np.uint16)
    if mesh is not None and len(mesh.faces):
        q, lo, ext = quantize(mesh.vertices)
        arrays["mesh_pos"] = q
        faces = np.asarray(mesh.faces).reshape(-1)
        arrays["mesh_idx"] = faces.astype(np.uint16 if len(mesh.vertices) <= 65535 else np.uint32)
        if mesh.colors is not None:
            arrays["mesh_rgb"] = np.asarray(mesh.colors)[:, :3].astype(np.uint8)
        if mesh.uvs is not None and mesh.texture is not None:
            arrays["mesh_uv"] = np.round(np.clip(mesh.uvs, 0, 1) * 65535).astype(np.uint16)
            meta["texture"] = _jpeg_data_uri(mesh.texture)
        meta["mesh"] = {"vertices": len(mesh.vertices), "triangles": len(mesh.faces), "lo": lo, "scale": ext,
                        "source": mesh.source}
    # start just far enough to see the scene's bounding sphere (45 degree field of view); the
    # cameras may lie outside: zooming out shows them
    distance = 1.15 * float(frame.radius) / np.sin(np.deg2rad(22.5))
    if len(cameras):
        cam_dist = float(np.median([np.linalg.norm(-T[:3, :3].T @ T[:3, 3] - frame.center) for _, T, _, _ in cameras]))
        depth = 0.12 * cam_dist if cam_dist > 0 else 0.1 * frame.radius
        lines = np.concatenate([frustum_lines(K, T, w, h, depth) for K, T, w, h in cameras])
        arrays["cam_lines"] = lines
        arrays["cam_rgb"] = np.tile(np.array(CAMERA_RGB, np.uint8), (len(lines), 1))
        meta["cameras"] = {"count": len(cameras)}
    meta["frame"]["distance"] = distance
    layout, blob = pack(arrays)
    meta["arrays"] = layout
    return meta, blob


def viewer_js() -> str:
    return resources.files("mvs_pipeline.report").joinpath("viewer.js").read_text(encoding="utf-8")


def viewer_html(meta: dict[str, Any], blob: bytes) -> Html:
    """The viewer block: canvas, controls, data and script (everything inline)."""
    parts = []
    if "cloud" in meta:
        c = meta["cloud"]
        parts.append(f"{fmt(c['count'])} of {fmt(c['total'])} points ({esc(c['source'])})")
    if "mesh" in meta:
        m = meta["mesh"]
        parts.append(f"{fmt(m['triangles'])} triangles ({esc(m['source'])})")
    if "cameras" in meta:
        parts.append(f"{fmt(meta['cameras']['count'])} cameras")
    controls = (
        '<label><input type="checkbox" name="mesh"> mesh</label> '
        '<select name="shading" title="mesh shading"><option value="0">grey</option></select> '
        '<label><input type="checkbox" name="cloud"> cloud</label> '
        '<label>point size <input type="range" name="pointsize" min="1" max="8" step="0.5" value="2"></label> '
        + ('<label title="hide the points whose calibrated confidence is below this">min point confidence '
           '<input type="range" name="minconf" min="0" max="400" step="1" value="0"> '
           '<output name="minconf-value">0</output></label> ' if "cloud_conf" in meta.get("arrays", {}) else "")
        + '<label><input type="checkbox" name="cameras"> cameras</label> '
        '<button type="button" name="reset">reset view</button>'
    )
    data = json.dumps(meta, separators=(",", ":")).replace("</", "<\\/")
    b64 = base64.b64encode(blob).decode("ascii")
    return (
        '<div id="mvs-viewer" class="viewer">'
        f'<div class="viewer-bar">{controls}</div>'
        '<canvas aria-label="interactive 3D view"></canvas>'
        '<p class="viewer-msg note warn" style="display:none"></p>'
        f'<p class="muted">{esc(" · ".join(parts))}. Drag to rotate, right-drag or shift-drag to pan, wheel or '
        'pinch to zoom, double-click to reset. The camera frusta are the registered photos.</p>'
        f'<script type="application/json" id="mvs-viewer-meta">{data}</script>'
        f'<script type="application/octet-stream" id="mvs-viewer-data">{b64}</script>'
        f"<script>{viewer_js()}</script></div>"
    )


def plain_viewer_mesh(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None) -> ViewerMesh:
    """mesh.ply for the viewer, decimated (Open3D quadric, colours kept) above MAX_TRIANGLES."""
    if len(faces) > MAX_TRIANGLES:
        try:
            import open3d as o3d

            m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(faces))
            if colors is not None:
                m.vertex_colors = o3d.utility.Vector3dVector(np.asarray(colors, np.float64) / 255)
            m = m.simplify_quadric_decimation(MAX_TRIANGLES)
            cols = (np.clip(np.asarray(m.vertex_colors) * 255, 0, 255).astype(np.uint8)
                    if colors is not None else None)
            return ViewerMesh(np.asarray(m.vertices), np.asarray(m.triangles), cols,
                              source=f"mesh.ply decimated from {len(faces):,} triangles")
        except (ImportError, OSError):
            keep = subsample(len(faces), MAX_TRIANGLES)
            return ViewerMesh(vertices, faces[keep], colors, source="mesh.ply, subsampled triangles")
    return ViewerMesh(vertices, faces, colors, source="mesh.ply")


def viewer_cameras(ws) -> list[tuple[np.ndarray, np.ndarray, int, int]]:
    """(K, cam_from_world, width, height) of every registered photo, or [] without a model."""
    from ..io.colmap import read_sparse_model

    try:
        model = read_sparse_model(ws.sparse_dir, with_points=False)
    except Exception:  # noqa: BLE001 - the SfM section reports a broken model; the viewer just has no cameras
        return []
    return [(c.K, c.cam_from_world, c.width, c.height) for _, c in sorted(model.cameras.items())]
