"""Geometry: SO(3)/SE(3) maps, the pinhole camera and viewpoint sets (pure batched numpy)."""

from . import camera, se3, so3, viewpoints
from .camera import back_project, project
from .se3 import inv_T, make_T
from .viewpoints import candidate_views, look_at

__all__ = [
    "so3",
    "se3",
    "camera",
    "viewpoints",
    "look_at",
    "candidate_views",
    "project",
    "back_project",
    "make_T",
    "inv_T",
]
