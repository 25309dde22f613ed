"""glTF 2.0 binary (GLB) of a mesh or a point cloud in the output frame.

glTF is +Y up in metres; our frame is +Z up (``OUT/sfm/frame.json``), so the geometry is turned
(x, y, z) -> (x, z, -y) on the way out when the frame's up is known, and the unit is written into
``asset.extras`` (``"unit": "metre"`` or ``"unknown"``, ``"up": "+y"``) for tools that read it.
"""

from __future__ import annotations

import json
import struct
from typing import Any

import numpy as np

Y_UP_FROM_Z_UP = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])
"""glTF coordinates of a point in a z-up frame: (x, y, z) -> (x, z, -y)."""


def glb_bytes(geometry, frame: dict[str, Any]) -> bytes:
    """The GLB of a trimesh Trimesh or PointCloud (in our frame; left unchanged) for ``frame`` (the
    frame.json record, :func:`mvs_pipeline.io.frame.read_frame`)."""
    z_up = frame.get("up") == "+z"
    if z_up:
        geometry = geometry.copy()
        geometry.apply_transform(Y_UP_FROM_Z_UP)
    extras = _extras(frame, z_up)

    def add_extras(tree: dict) -> None:
        tree.setdefault("asset", {})["extras"] = extras

    return geometry.export(file_type="glb", tree_postprocessor=add_extras)


def _extras(frame: dict[str, Any], z_up: bool) -> dict[str, Any]:
    return {"unit": frame.get("unit", "unknown"), "up": "+y" if z_up else "unknown",
            "scale_source": frame.get("scale_source", "none"), "generator": "mvs_pipeline"}


def textured_glb_bytes(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, uvs: np.ndarray, png: bytes,
                       frame: dict[str, Any], material: str = "textured") -> bytes:
    """The GLB of a textured mesh with one UV and normal per vertex: vertices [M,3] and normals [M,3] in
    our frame (turned +Y up when ``frame``'s up is +z, as :func:`glb_bytes`), faces [F,3], uvs [M,2] with
    v = 0 at the texture's bottom (OBJ's convention; glTF's v runs down), and ``png`` the encoded
    texture, stored as it is (no second encoding). One PBR material, base colour from the texture,
    not metallic, fully rough, double sided.

    >>> glb = textured_glb_bytes(np.eye(3), np.array([[0, 1, 2]]), np.eye(3), np.zeros((3, 2)), b"png", {})
    >>> glb[:4], glb_up(glb), len(glb) % 4
    (b'glTF', 'unknown', 0)
    """
    vertices = np.asarray(vertices, np.float64).reshape(-1, 3)
    faces = np.asarray(faces, np.int64).reshape(-1, 3)
    m = len(vertices)
    if np.shape(normals) != (m, 3) or np.shape(uvs) != (m, 2) or (len(faces) and (faces.min() < 0 or faces.max() >= m)):
        raise ValueError(f"vertices [M,3], normals [M,3], uvs [M,2] and faces indexing them expected, got "
                         f"{vertices.shape}, {np.shape(normals)}, {np.shape(uvs)}, faces up to "
                         f"{faces.max() if len(faces) else None}")
    z_up = frame.get("up") == "+z"
    turn = Y_UP_FROM_Z_UP[:3, :3] if z_up else np.eye(3)
    position = (vertices @ turn.T).astype("<f4")
    normal = (np.asarray(normals, np.float64) @ turn.T).astype("<f4")
    texcoord = np.stack([uvs[:, 0], 1.0 - uvs[:, 1]], 1).astype("<f4")
    index = faces.astype("<u4").reshape(-1)
    blobs = [index.tobytes(), position.tobytes(), normal.tobytes(), texcoord.tobytes(), bytes(png)]
    views, offset = [], 0
    for blob in blobs:
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(blob)})
        offset += (len(blob) + 3) // 4 * 4
    body = b"".join(blob + b"\0" * ((-len(blob)) % 4) for blob in blobs)
    lo, hi = (position.min(0).tolist(), position.max(0).tolist()) if m else ([0.0] * 3, [0.0] * 3)
    doc = {
        "asset": {"version": "2.0", "generator": "mvs_pipeline", "extras": _extras(frame, z_up)},
        "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 1, "NORMAL": 2, "TEXCOORD_0": 3}, "indices": 0,
                                    "material": 0, "mode": 4}]}],
        "materials": [{"name": material, "doubleSided": True, "pbrMetallicRoughness": {
            "baseColorTexture": {"index": 0}, "metallicFactor": 0.0, "roughnessFactor": 1.0}}],
        "textures": [{"source": 0}], "images": [{"bufferView": 4, "mimeType": "image/png"}],
        "accessors": [
            {"bufferView": 0, "componentType": 5125, "count": int(len(index)), "type": "SCALAR"},
            {"bufferView": 1, "componentType": 5126, "count": m, "type": "VEC3", "min": lo, "max": hi},
            {"bufferView": 2, "componentType": 5126, "count": m, "type": "VEC3"},
            {"bufferView": 3, "componentType": 5126, "count": m, "type": "VEC2"}],
        "bufferViews": views, "buffers": [{"byteLength": len(body)}],
    }
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * ((-len(text)) % 4)
    total = 12 + 8 + len(text) + 8 + len(body)
    return (struct.pack("<4sII", b"glTF", 2, total) + struct.pack("<I4s", len(text), b"JSON") + text
            + struct.pack("<I4s", len(body), b"BIN\0") + body)


def glb_up(data: bytes) -> str:
    """The ``asset.extras.up`` a GLB written by :func:`glb_bytes` declares ("+y" or "unknown"; "unknown"
    for any other GLB): read from its JSON chunk."""
    if len(data) < 20 or data[:4] != b"glTF":
        return "unknown"
    length, kind = struct.unpack_from("<II", data, 12)
    if kind != 0x4E4F534A:  # "JSON"
        return "unknown"
    try:
        doc = json.loads(data[20:20 + length])
    except ValueError:
        return "unknown"
    up = ((doc.get("asset") or {}).get("extras") or {}).get("up")
    return up if up == "+y" else "unknown"


def to_z_up(vertices: np.ndarray) -> np.ndarray:
    """Vertices [N,3] of a +Y-up GLB (:func:`glb_bytes`) back in our z-up frame: (x, y, z) -> (x, -z, y)."""
    return np.asarray(vertices, np.float64) @ Y_UP_FROM_Z_UP[:3, :3]

