"""Synthetic training and test data: physics-made bins rendered from many views, in BOP layout."""

from .dataset import SynthConfig, default_K, generate_dataset, recorded_bin, render_scene, scene_geometry
from .physics import BinSpec, bin_mesh, convex_decomposition, drop_parts
from .randomize import MATERIALS

__all__ = [
    "BinSpec",
    "MATERIALS",
    "SynthConfig",
    "bin_mesh",
    "convex_decomposition",
    "default_K",
    "drop_parts",
    "generate_dataset",
    "recorded_bin",
    "render_scene",
    "scene_geometry",
]
