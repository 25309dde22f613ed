"""glTF 2.0 binary (GLB) of a mesh or a point cloud in the output frame.

glTF is +Y up in metres; our frame is +Z up (``OUT/sfm/frame.json``), so the geometry is turned
(x, y, z) -> (x, z, -y) on the way out when the frame's up is known, and the unit is written into
``asset.extras`` (``"unit": "metre"`` or ``"unknown"``, ``"up": "+y"``) for tools that read it.
"""

from __future__ import annotations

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
    extras = {"unit": frame.get("unit", "unknown"), "up": "+y" if z_up else "unknown",
              "scale_source": frame.get("scale_source", "none"), "generator": "mvs_pipeline"}

    def add_extras(tree: dict) -> None:
        tree.setdefault("asset", {})["extras"] = extras

    return geometry.export(file_type="glb", tree_postprocessor=add_extras)


def glb_up(data: bytes) -> str:
    """The ``asset.extras.up`` a GLB written by :func:`glb_bytes` declares ("+y" or "unknown"; "unknown"
    for any other GLB): read from its JSON chunk."""
    import json
    import struct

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

