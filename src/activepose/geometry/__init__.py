"""Geometry: SO(3)/SE(3) maps, the pinhole camera, lens distortion and viewpoint sets (pure batched numpy)."""

from . import camera, distortion, se3, so3, viewpoints
from .camera import back_project, project
from .distortion import (
    check_dist,
    distort_image,
    distort_normalized,
    distort_pixels,
    project_points,
    undistort_image,
    undistort_normalized,
    undistort_pixels,
)
from .se3 import inv_T, make_T
from .viewpoints import candidate_views, look_at

__all__ = [
    "so3",
    "se3",
    "camera",
    "distortion",
    "viewpoints",
    "look_at",
    "candidate_views",
    "project",
    "back_project",
    "check_dist",
    "distort_normalized",
    "undistort_normalized",
    "project_points",
    "distort_pixels",
    "undistort_pixels",
    "undistort_image",
    "distort_image",
    "make_T",
    "inv_T",
]
