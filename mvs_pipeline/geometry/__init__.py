"""Pure tensor geometry: projection, back-projection, pose algebra, similarity alignment.

Shape key: B batch, N points, H height, W width. Poses are named by direction
(``cam_from_world`` maps world points into the camera frame).
"""

from __future__ import annotations

import importlib
from typing import Any

# torch is imported on first use, so modules that need only the numpy parts (intrinsics, lookat)
# keep the command line quick to start
_LAZY = {"backproject_depth": "camera", "backproject_pixels": "camera", "camera_centers": "camera",
         "depth_to_world_points": "camera", "invert_pose": "camera", "pixel_grid": "camera", "project_points": "camera",
         "transform_points": "camera", "apply_similarity": "similarity", "umeyama": "similarity"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "apply_similarity",
    "backproject_depth",
    "backproject_pixels",
    "camera_centers",
    "depth_to_world_points",
    "invert_pose",
    "pixel_grid",
    "project_points",
    "transform_points",
    "umeyama",
]
