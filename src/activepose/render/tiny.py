"""Fallback renderer: pybullet's TinyRenderer, a software rasteriser that needs no system OpenGL.

Slower than :mod:`.gl` and with fixed-function shading (no highlights, no transparency); normals
are not rendered but derived from the depth image, so they are unreliable at depth edges.
It follows the same OpenCV camera convention, which TinyRenderer reaches with a principal point
shifted by (0, +1) px instead of OpenGL's (+0.5, +0.5) (see tests/render).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from activepose.errors import InputError

from .projection import gl_projection_from_K
from .types import BACKGROUND_ID, Light, RenderItem, RenderOutput

__all__ = ["TinyRenderer"]

# OpenCV camera axes (x right, y down, z forward) to OpenGL eye axes (x right, y up, z backward).
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def _quat_xyzw(R: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat().tolist()


def normals_from_depth(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame unit normals (H, W, 3) from a metric depth image by central differences."""
    H, W = depth.shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    x = (u - K[0, 2]) / K[0, 0] * depth
    y = (v - K[1, 2]) / K[1, 1] * depth
    P = np.stack([x, y, depth], axis=-1)
    du = np.gradient(P, axis=1)
    dv = np.gradient(P, axis=0)
    n = np.cross(du, dv)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    n[depth <= 0] = 0.0
    flip = np.einsum("hwc,hwc->hw", n, P) > 0  # normals face the camera
    n[flip] *= -1.0
    return n.astype(np.float32)


class TinyRenderer:
    """pybullet TinyRenderer backend with the same interface as :class:`.gl.GLRenderer`."""

    backend = "tiny"

    def __init__(self, width: int = 640, height: int = 480, near: float = 0.02, far: float = 5.0):
        import pybullet as p

        self._p = p
        self.width, self.height = int(width), int(height)
        self.near, self.far = float(near), float(far)
        self._cid = p.connect(p.DIRECT)
        self._meshes: dict[str, object] = {}
        self._bodies: dict[str, list[int]] = {}

    def add_mesh(self, key: str, mesh, smooth_angle_deg: float = 30.0) -> None:
        if key in self._meshes:
            return
        self._meshes[key] = mesh
        self._bodies[key] = []

    def has_mesh(self, key: str) -> bool:
        return key in self._meshes

    def _body(self, key: str, slot: int, rgba) -> int:
        p = self._p
        bodies = self._bodies[key]
        while len(bodies) <= slot:
            mesh = self._meshes[key]
            vs = p.createVisualShape(
                p.GEOM_MESH, vertices=np.asarray(mesh.vertices).tolist(),
                indices=np.asarray(mesh.faces).ravel().tolist(), rgbaColor=[1, 1, 1, 1],
                physicsClientId=self._cid,
            )
            bodies.append(p.createMultiBody(baseVisualShapeIndex=vs, physicsClientId=self._cid))
        b = bodies[slot]
        p.changeVisualShape(b, -1, rgbaColor=rgba, physicsClientId=self._cid)
        return b

    def _place(self, items: Sequence[RenderItem]) -> dict[int, int]:
        p = self._p
        used: dict[str, int] = {}
        body_to_inst: dict[int, int] = {}
        for it in items:
            if it.mesh_key not in self._meshes:
                raise KeyError(f"mesh {it.mesh_key!r} was not registered with add_mesh()")
            if it.instance_id <= 0:
                raise InputError(f"instance ids must be > 0 (0 is background), got {it.instance_id}")
            slot = used.get(it.mesh_key, 0)
            used[it.mesh_key] = slot + 1
            b = self._body(it.mesh_key, slot, list(it.material.albedo) + [1.0])
            T = np.asarray(it.T_c_o, float)
            p.resetBasePositionAndOrientation(b, T[:3, 3].tolist(), _quat_xyzw(T[:3, :3]),
                                              physicsClientId=self._cid)
            body_to_inst[b] = it.instance_id
        # Park unused bodies far behind the camera.
        for key, bodies in self._bodies.items():
            for b in bodies[used.get(key, 0):]:
                p.resetBasePositionAndOrientation(b, [0, 0, -1e3], [0, 0, 0, 1], physicsClientId=self._cid)
        return body_to_inst

    def _shoot(self, K: np.ndarray, light: Light, ambient: float):
        p = self._p
        P = gl_projection_from_K(np.asarray(K, float), self.width, self.height, self.near, self.far,
                                 pixel_offset=(0.0, 1.0)) @ _CV_TO_GL
        # The "world" is the camera frame, so the view matrix only changes the axis convention.
        # lightColor goes with every call: pybullet keeps the last one it was given.
        img = p.getCameraImage(
            self.width, self.height, viewMatrix=_CV_TO_GL.T.ravel().tolist(),
            projectionMatrix=P.T.ravel().tolist(), renderer=p.ER_TINY_RENDERER,
            lightDirection=(-np.asarray(light.position_c) * [1, -1, -1]).tolist(),
            lightAmbientCoeff=ambient, lightDiffuseCoeff=0.7 * light.intensity,
            lightSpecularCoeff=0.1, shadow=0, lightColor=[float(c) for c in light.color],
            physicsClientId=self._cid,
        )
        H, W = self.height, self.width
        rgb = np.reshape(np.asarray(img[2], np.uint8), (H, W, 4))[..., :3]
        d = np.reshape(np.asarray(img[3], np.float32), (H, W))
        seg = np.reshape(np.asarray(img[4], np.int64), (H, W))
        n, f = self.near, self.far
        z = 2.0 * f * n / (f + n - (2.0 * d - 1.0) * (f - n))
        return rgb, z.astype(np.float32), seg

    def render(self, K: np.ndarray, items: Sequence[RenderItem], light: Light | Sequence[Light] | None = None,
               background: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> RenderOutput:
        """As :meth:`.gl.GLRenderer.render`; of several lights only the first shades (ambient terms add up)."""
        lights = [Light()] if light is None else [light] if isinstance(light, Light) else list(light)
        if not lights:
            raise InputError("render() needs at least one light, got an empty list")
        body_to_inst = self._place(items)
        ambient = lights[0].ambient if len(lights) == 1 else float(sum(lt.ambient for lt in lights))
        rgb, z, seg = self._shoot(K, lights[0], ambient)
        inst = np.full(seg.shape, BACKGROUND_ID, np.int32)
        for b, i in body_to_inst.items():
            inst[(seg & ((1 << 24) - 1)) == b] = i
        fg = inst != BACKGROUND_ID
        depth = np.where(fg, z, 0.0).astype(np.float32)
        rgb = rgb.copy()
        rgb[~fg] = (np.asarray(background) * 255).astype(np.uint8)
        return RenderOutput(rgb=rgb, depth=depth, instance=inst, normals=normals_from_depth(depth, K))

    def render_masks(self, K: np.ndarray, items: Sequence[RenderItem]) -> np.ndarray:
        out = np.zeros((len(items), self.height, self.width), dtype=bool)
        for i, it in enumerate(items):
            # The segmentation alone: colour, depth and normals of a lone item are not needed.
            (body,) = self._place([it])
            out[i] = (self._shoot(K, Light(), Light().ambient)[2] & ((1 << 24) - 1)) == body
        return out

    def release(self) -> None:
        self._p.disconnect(physicsClientId=self._cid)
