"""Pictures of a part: RGB in three materials and its edge map, side by side."""

from __future__ import annotations

import numpy as np

from ..geometry.camera import intrinsics
from ..geometry.viewpoints import look_at
from .edges import EdgeParams, edge_maps
from .types import Light, Material, RenderItem

__all__ = ["preview_image"]


def preview_image(model, size: int = 256, backend: str = "auto", direction=(0.5, -0.6, 0.65)) -> np.ndarray:
    """(size, 4·size, 3) uint8: the part in matte, metal and transparent material, then its edge map.

    The camera looks at the part's origin from ``direction`` at a distance that fits its diameter.
    """
    from . import make_renderer

    r = make_renderer(backend, size, size, near=0.005, far=5.0)
    try:
        import trimesh

        r.add_mesh("part", model.mesh)
        # A textured card behind the part, so that the transparent rendering has something to bend.
        r.add_mesh("card", trimesh.creation.box((4 * model.diameter, 4 * model.diameter, 1e-3)))
        d = np.asarray(direction, float)
        dist = 1.6 * model.diameter / (2 * np.tan(np.radians(20.0)))
        T_w_c = look_at(d / np.linalg.norm(d) * dist, np.zeros(3), up=(0.0, 0.0, 1.0))
        T_c_o = np.linalg.inv(T_w_c)
        f = 0.5 * size / np.tan(np.radians(20.0))
        K = intrinsics(f, f, (size - 1) / 2, (size - 1) / 2)
        light = Light(position_c=(0.3 * dist, -0.5 * dist, 0.0), intensity=1.0, ambient=0.3)
        tiles = []
        mats = [Material(albedo=(0.75, 0.45, 0.2), specular=0.08, shininess=10),
                Material(albedo=(0.8, 0.8, 0.82), specular=0.9, shininess=200, metallic=0.9),
                Material(albedo=(0.95, 0.97, 1.0), specular=0.8, shininess=300, transparency=0.85)]
        T_c_card = np.eye(4)
        T_c_card[2, 3] = dist + model.diameter
        card = RenderItem("card", T_c_card, 2, Material(albedo=(0.3, 0.35, 0.45), specular=0.0, noise=0.8,
                                                        noise_scale_m=model.diameter / 6))
        for m in mats:
            tiles.append(r.render(K, [RenderItem("part", T_c_o, 1, m), card], light).rgb)
        out = r.render(K, [RenderItem("part", T_c_o, 1)], light)
        e = edge_maps(out.depth, out.normals, out.instance, EdgeParams())
        tiles.append(np.repeat((e * 255).astype(np.uint8)[..., None], 3, axis=2))
        return np.hstack(tiles)
    finally:
        r.release()
