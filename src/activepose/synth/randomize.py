"""Domain randomisation: part materials, bins, lights, cameras, distractor objects and dense piles.

The parts this library is for defeat depth sensors: shiny metal (sharp highlights that make false
edges) and transparent plastic or glass (the background shows through, bent). Materials are drawn
from those families; ``"random"`` mixes them. The ``world`` draws (:func:`random_lights`,
:func:`random_intrinsics`, :func:`random_bin`, :func:`random_distractors`, ...) span the scenes a real
cell shows: other trays, lamps, cameras and clutter. Camera effects are in :mod:`.degrade`.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
import trimesh

from activepose.errors import InputError

from ..geometry.camera import intrinsics
from ..render.types import Light, Material
from .physics import BinSpec

__all__ = ["DISTRACTOR_SHAPES", "MATERIALS", "Distractor", "dense_pile", "random_background", "random_bin",
           "random_bin_material", "random_distractor_material", "random_distractors", "random_intrinsics",
           "random_light", "random_lights", "random_part_material"]

MATERIALS = ("matte", "metal", "transparent", "random")


def random_part_material(kind: str, rng: np.random.Generator) -> Material:
    """A part material of family ``kind`` (one of :data:`MATERIALS`) with randomised parameters."""
    if kind not in MATERIALS:
        raise InputError(f"unknown material {kind!r}; choose one of {', '.join(MATERIALS)}")
    if kind == "random":
        kind = str(rng.choice(["matte", "metal", "transparent"], p=[0.35, 0.45, 0.2]))
    if kind == "matte":
        base = rng.uniform(0.15, 0.9)
        tint = rng.uniform(-0.15, 0.15, 3)
        return Material(albedo=tuple(np.clip(base + tint, 0.02, 1.0)), specular=rng.uniform(0.02, 0.15),
                        shininess=rng.uniform(4, 24))
    if kind == "metal":
        base = rng.uniform(0.45, 0.9)
        tint = rng.uniform(-0.05, 0.05, 3)
        return Material(albedo=tuple(np.clip(base + tint, 0.0, 1.0)), specular=rng.uniform(0.6, 1.0),
                        shininess=rng.uniform(60, 400), metallic=rng.uniform(0.7, 1.0))
    return Material(albedo=tuple(np.clip(rng.uniform(0.85, 1.0) + rng.uniform(-0.08, 0.08, 3), 0, 1)),
                    specular=rng.uniform(0.5, 1.0), shininess=rng.uniform(100, 500),
                    transparency=rng.uniform(0.75, 0.95), refraction_px=rng.uniform(5, 20))


def random_bin_material(rng: np.random.Generator, world: bool = False) -> Material:
    """Bin colours seen in factories (grey, blue, black, green, tan) with texture noise.

    ``world``: also any colour (one bin in four), stronger and finer or coarser texture noise, and
    now and then a speckled, printed-looking surface (fine, strong noise: the renderers have no
    image textures)."""
    palette = np.array([[0.5, 0.5, 0.5], [0.15, 0.25, 0.55], [0.08, 0.08, 0.09],
                        [0.2, 0.4, 0.25], [0.6, 0.5, 0.35], [0.75, 0.75, 0.72]])
    if not world:
        c = palette[rng.integers(len(palette))] * rng.uniform(0.7, 1.3) + rng.uniform(-0.05, 0.05, 3)
        return Material(albedo=tuple(np.clip(c, 0.0, 1.0)), specular=rng.uniform(0.02, 0.3),
                        shininess=rng.uniform(4, 40), noise=rng.uniform(0.1, 0.6),
                        noise_scale_m=rng.uniform(0.004, 0.05))
    c = palette[rng.integers(len(palette))] * rng.uniform(0.6, 1.4) + rng.uniform(-0.08, 0.08, 3)
    if rng.uniform() < 0.25:
        c = rng.uniform(0.03, 0.9, 3)
    speckled = rng.uniform() < 0.15
    noise = rng.uniform(0.6, 0.95) if speckled else rng.uniform(0.0, 0.9)
    scale = rng.uniform(0.0008, 0.003) if speckled else np.exp(rng.uniform(np.log(0.002), np.log(0.1)))
    return Material(albedo=tuple(np.clip(c, 0.0, 1.0)), specular=rng.uniform(0.0, 0.5),
                    shininess=rng.uniform(4, 80), noise=noise, noise_scale_m=scale)


def _light_position_c(rng: np.random.Generator, T_w_c: np.ndarray) -> np.ndarray:
    if rng.uniform() < 0.3:
        return rng.uniform(-0.1, 0.1, 3) * [1, 1, 0.2]
    d = rng.normal(size=3)
    d[2] = abs(d[2]) + 0.5
    p_w = d / np.linalg.norm(d) * rng.uniform(0.5, 1.5)
    return (np.linalg.inv(T_w_c) @ np.r_[p_w, 1.0])[:3]


def random_light(rng: np.random.Generator, T_w_c: np.ndarray) -> Light:
    """A point light above the bin (or beside the camera, like a ring light), in the camera frame."""
    p_c = _light_position_c(rng, T_w_c)
    return Light(position_c=tuple(p_c), intensity=rng.uniform(0.6, 1.4), ambient=rng.uniform(0.1, 0.4))


def random_lights(rng: np.random.Generator, T_w_c: np.ndarray, max_lights: int = 3) -> list[Light]:
    """1 to ``max_lights`` tinted point lights (warm or cool lamps, or white) placed as
    :func:`random_light` places one; their total brightness and ambient span a dim to a bright cell."""
    weights = np.r_[2.0, np.ones(max_lights - 1)]  # one light half the time
    n = 1 + int(rng.choice(max_lights, p=weights / weights.sum()))
    total, ambient = rng.uniform(0.5, 1.6), rng.uniform(0.05, 0.45)
    share = rng.dirichlet(np.full(n, 2.0))
    warm, cool = np.array([1.0, 0.82, 0.6]), np.array([0.72, 0.85, 1.0])
    lights = []
    for i in range(n):
        t = rng.uniform(-1.0, 1.0)  # colour temperature: -1 warm, 0 white, 1 cool
        tint = 1.0 + abs(t) * ((warm if t < 0 else cool) - 1.0)
        lights.append(Light(position_c=tuple(_light_position_c(rng, T_w_c)), intensity=float(total * share[i]),
                            ambient=float(ambient / n), color=tuple(tint / tint.max())))
    return lights


def random_background(rng: np.random.Generator) -> tuple[float, float, float]:
    """A background colour: dark to light, grey or tinted (the renderers' flat clear colour)."""
    grey = rng.uniform(0.0, 0.85)
    return tuple(np.clip(grey + rng.uniform(-0.15, 0.15, 3) * (rng.uniform() < 0.6), 0.0, 1.0))


def random_intrinsics(rng: np.random.Generator, width: int, height: int,
                      hfov_deg: tuple[float, float] = (40.0, 72.0)) -> tuple[np.ndarray, float]:
    """``(K (3, 3), hfov_deg)``: a camera of random horizontal field of view, fx/fy within 1 % and the
    principal point up to 3 % of the image size off centre (an Ensenso N35 at ~45° to a RealSense at ~69°)."""
    hfov = rng.uniform(*hfov_deg)
    fx = 0.5 * width / np.tan(np.radians(hfov) / 2.0)
    fy = fx * (1.0 + rng.uniform(-0.01, 0.01))
    cx = (width - 1) / 2.0 + rng.uniform(-0.03, 0.03) * width
    cy = (height - 1) / 2.0 + rng.uniform(-0.03, 0.03) * height
    return intrinsics(fx, fy, cx, cy), float(hfov)


def random_bin(rng: np.random.Generator, base: BinSpec) -> BinSpec:
    """A tray of another size, shape, height and wall thickness than ``base``: 0.7-1.6 times its
    length, 0.5-1 times as wide as long, 0.25-0.8 times as high as wide, walls of 3-20 mm."""
    size_x = base.size_x * rng.uniform(0.7, 1.6)
    size_y = size_x * rng.uniform(0.5, 1.0)
    return BinSpec(size_x=size_x, size_y=size_y, height=size_y * rng.uniform(0.25, 0.8), wall=rng.uniform(0.003, 0.02))


DENSE_REFERENCE_DIAMETER = 0.05
"""Diameter (m) of the built-in parts, of which a dense pile holds 30 to 40."""


def dense_pile(rng: np.random.Generator, mesh: trimesh.Trimesh, diameter: float, bin: BinSpec,
               others: Sequence[trimesh.Trimesh] = ()) -> tuple[int, BinSpec]:
    """``(n, bin)`` for a pile several layers deep: 30-40 parts of the built-in size (fewer of a larger
    part, more of a smaller one, in proportion to the diameter, within 2x either way), on a floor of
    ``bin``'s shape that their mean projected area, and that of the ``others`` dropped with them,
    covers 1.5-3 times; the walls as high for its width as ``bin``'s, and no lower than 3 cm."""
    n = int(round(rng.uniform(30, 40) * np.clip(DENSE_REFERENCE_DIAMETER / diameter, 0.5, 2.0)))
    # Cauchy: the mean shadow of a convex body is a quarter of its surface.
    area = n * float(mesh.convex_hull.area) / 4.0 + sum(float(m.convex_hull.area) / 4.0 for m in others)
    floor = area / rng.uniform(1.5, 3.0)
    aspect = bin.size_y / bin.size_x
    size_x = float(np.sqrt(floor / aspect))
    height = max(bin.height * size_x / bin.size_x, 0.03)
    return n, replace(bin, size_x=size_x, size_y=size_x * aspect, height=height)


DISTRACTOR_SHAPES = ("box", "cylinder", "sphere", "capsule", "convex")


@dataclass(frozen=True, eq=False)
class Distractor:
    """An object of another shape dropped with the parts: background for the labels, but an occluder."""

    shape: str
    """One of :data:`DISTRACTOR_SHAPES`."""
    mesh: trimesh.Trimesh
    """Watertight convex mesh centred on its bounding box, metres."""
    material: Material
    """Its appearance."""

    @property
    def key(self) -> str:
        """Renderer mesh key, unique to the geometry."""
        h = hashlib.sha1(np.ascontiguousarray(self.mesh.vertices, dtype=np.float64).tobytes()).hexdigest()[:16]
        return f"distractor:{self.shape}:{h}"


def random_distractor_material(rng: np.random.Generator) -> Material:
    """Clutter seen in bins: coloured plastic, cardboard (tan, textured), metal."""
    u = rng.uniform()
    if u < 0.5:
        return Material(albedo=tuple(rng.uniform(0.03, 0.95, 3)), specular=rng.uniform(0.05, 0.5),
                        shininess=rng.uniform(8, 80))
    if u < 0.75:
        c = np.array([0.62, 0.48, 0.32]) * rng.uniform(0.7, 1.2) + rng.uniform(-0.04, 0.04, 3)
        return Material(albedo=tuple(np.clip(c, 0, 1)), specular=rng.uniform(0.0, 0.08), shininess=rng.uniform(2, 10),
                        noise=rng.uniform(0.2, 0.6), noise_scale_m=rng.uniform(0.002, 0.02))
    return random_part_material("metal", rng)


def _distractor_mesh(shape: str, size: float, rng: np.random.Generator) -> trimesh.Trimesh:
    if shape == "box":
        m = trimesh.creation.box(extents=size * np.r_[1.0, rng.uniform(0.2, 1.0, 2)])
    elif shape == "cylinder":
        m = trimesh.creation.cylinder(radius=size * rng.uniform(0.1, 0.5), height=size, sections=24)
    elif shape == "sphere":
        m = trimesh.creation.icosphere(subdivisions=2, radius=size / 2.0)
    elif shape == "capsule":
        radius = size * rng.uniform(0.1, 0.3)
        m = trimesh.creation.capsule(height=size - 2 * radius, radius=radius, count=[12, 12])
    else:
        pts = rng.normal(size=(int(rng.integers(8, 20)), 3)) * rng.uniform(0.3, 1.0, 3)
        m = trimesh.convex.convex_hull(pts)
        m.apply_scale(size / float(m.extents.max()))
    m.apply_translation(-m.bounds.mean(axis=0))
    return m


def random_distractors(rng: np.random.Generator, diameter: float, count: tuple[int, int] = (0, 6)) -> list[Distractor]:
    """``count`` (inclusive range) convex objects of :data:`DISTRACTOR_SHAPES`, each 0.5-2 part
    ``diameter`` long, with their own materials."""
    k = int(rng.integers(count[0], count[1] + 1))
    out = []
    for _ in range(k):
        shape = str(rng.choice(DISTRACTOR_SHAPES))
        mesh = _distractor_mesh(shape, diameter * rng.uniform(0.5, 2.0), rng)
        out.append(Distractor(shape, mesh, random_distractor_material(rng)))
    return out


