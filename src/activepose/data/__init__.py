"""Dataset readers and writers (BOP layout)."""

from .bop import BopScene, list_scenes, load_scene, scene_dir
from .robi import RobiScene, list_robi_scenes, load_robi_scene, robi_objects

__all__ = ["BopScene", "list_scenes", "load_scene", "scene_dir", "RobiScene", "list_robi_scenes", "load_robi_scene",
           "robi_objects"]
