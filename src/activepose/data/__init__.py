"""Dataset readers and writers (BOP layout)."""

from .bop import BopScene, list_scenes, load_scene, scene_dir

__all__ = ["BopScene", "list_scenes", "load_scene", "scene_dir"]
