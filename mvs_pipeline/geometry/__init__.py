"""Pure tensor geometry: projection, back-projection, pose algebra, similarity alignment.

Shape key: B batch, N points, H height, W width. Poses are named by direction
(``cam_from_world`` maps world points into the camera frame).
"""

from .camera import (
    backproject_depth,
    camera_centers,
    depth_to_world_points,
    invert_pose,
    pixel_grid,
    project_points,
    transform_points,
)
from .similarity import apply_similarity, umeyama

__all__ = [
    "apply_similarity",
    "backproject_depth",
    "camera_centers",
    "depth_to_world_points",
    "invert_pose",
    "pixel_grid",
    "project_points",
    "transform_points",
    "umeyama",
]
