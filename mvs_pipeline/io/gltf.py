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
