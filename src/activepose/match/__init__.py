"""Orientation from edge maps: LINE-2D templates at a canonical distance, canonical re-crop with the
viewing-ray correction, chamfer refinement + re-ranking of the top hypotheses at image resolution, and
the multi-scale ("simultaneous") variant (paper §3.3.1, DESIGN §4-5)."""

from .build import TemplateConfig
from .hypothesis import Match
from .line2d import Line2DParams
from .multiscale import MultiScaleBank
from .orientation import estimate_orientation
from .refine import RerankParams, rerank
from .roi import canonical_side, crop_edge_roi, ray_rotation
from .templates import MatchParams, StaleTemplateBank, TemplateBank

__all__ = [
    "Line2DParams",
    "Match",
    "MatchParams",
    "MultiScaleBank",
    "RerankParams",
    "StaleTemplateBank",
    "TemplateBank",
    "TemplateConfig",
    "canonical_side",
    "crop_edge_roi",
    "estimate_orientation",
    "ray_rotation",
    "rerank",
]
