"""The paper's comparison methods (§5, "Baselines and Implementations for Pose Estimation"): single-view
estimators, CosyPose's multi-view fusion with known cameras, and a numpy PnP for keypoint baselines.

Every method takes the same per-view input as ours (:class:`ViewInput`: camera pose, ``K``, the front end's
detections with MEC-Net's centre, edge map and mask, and depth for RGB-D variants) and returns world-frame
:class:`MethodPose` objects.

The PVNet baseline (:mod:`.pvnet`, :mod:`.pvnet_train`) imports torch; its names load on first attribute access,
so importing this package stays light.
"""

import importlib

from .cosypose import (
    CosyPose,
    CosyPoseConfig,
    bundle_adjust,
    match_candidates,
    model_subset,
    reprojection_jacobian,
    reprojection_residuals,
    retract,
    symmetric_distance,
    symmetric_distance_reference,
)
from .methods import METHODS, OURS, MethodFactory, MethodRun, check_methods, run_method
from .pnp import epnp, ransac_pnp, reprojection_errors, solve_pnp
from .protocol import Candidate, Method, MethodPose, SingleViewEstimator, ViewInput, check_measurement
from .singleview import Line2DDepth, Line2DDepthConfig, Line2DMultiScale, surface_offset, translation_from_center

_LAZY = {
    **{name: "activepose.baselines.pvnet" for name in (
        "PVNet", "PVNetConfig", "PVNetNetwork", "export_pvnet_weights", "farthest_point_sampling", "keypoint_pose",
        "load_pvnet", "load_pvnet_for", "pvnet_keypoints", "vote_keypoints")},
    **{name: "activepose.baselines.pvnet_train" for name in ("evaluate_keypoint_crops", "train_pvnet")},
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'activepose.baselines' has no attribute {name!r}")


__all__ = [
    "METHODS",
    "OURS",
    "MethodFactory",
    "MethodRun",
    "check_methods",
    "run_method",
    "Candidate",
    "CosyPose",
    "CosyPoseConfig",
    "Line2DDepth",
    "Line2DDepthConfig",
    "Line2DMultiScale",
    "Method",
    "MethodPose",
    "PVNet",
    "PVNetConfig",
    "PVNetNetwork",
    "SingleViewEstimator",
    "ViewInput",
    "bundle_adjust",
    "check_measurement",
    "epnp",
    "evaluate_keypoint_crops",
    "export_pvnet_weights",
    "farthest_point_sampling",
    "keypoint_pose",
    "load_pvnet",
    "load_pvnet_for",
    "match_candidates",
    "model_subset",
    "pvnet_keypoints",
    "ransac_pnp",
    "reprojection_errors",
    "reprojection_jacobian",
    "reprojection_residuals",
    "retract",
    "solve_pnp",
    "surface_offset",
    "symmetric_distance",
    "symmetric_distance_reference",
    "train_pvnet",
    "translation_from_center",
    "vote_keypoints",
]
