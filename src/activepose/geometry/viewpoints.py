"""Camera placement: look-at poses, view spheres for templates, candidate views above a bin.

Frames follow DESIGN.md §2 (OpenCV camera: x right, y down, z forward; ``T_w_c`` is
camera-to-world). Directions on spheres come from the Fibonacci (golden-angle) spiral, which
spreads ``n`` points with near-equal area per point for any ``n``; everything here is
deterministic unless a seed is given.
"""

from __future__ import annotations

import numpy as np

from activepose.errors import InputError

from . import so3
from .se3 import make_T

__all__ = [
    "look_at",
    "fibonacci_sphere",
    "fibonacci_hemisphere",
    "view_sphere_rotations",
    "candidate_views",
]

_GOLDEN_ANGLE = np.pi * (3.0 - np.sqrt(5.0))
# 1/ρ² with ρ the plastic number: a 1-D low-discrepancy step that, unlike the golden ratio,
# does not resonate with the golden-angle spiral, so spiral neighbours get different values.
_PLASTIC_STEP = 1.0 / 1.32471795724474602596**2
# sin of the angle between viewing direction and up below which the roll is ill-defined.
_PARALLEL_SIN = 1e-6


def _unit(v: np.ndarray, axis: int = -1) -> np.ndarray:
    return v / np.linalg.norm(v, axis=axis, keepdims=True)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera pose ``T_w_c (..., 4, 4)`` at ``eye (..., 3)`` looking at ``target (..., 3)``.

    The camera z axis points from eye to target, x is ``z × up`` (right in the image) and y is
    ``z × x`` (down), so ``up`` (``(3,)`` or ``(..., 3)``) projects upwards in the image. Where
    ``up`` is (anti)parallel to the viewing direction (sine of the angle below 1e-6) the roll is
    undefined and world ``+y`` is used as the up hint instead, or ``+x`` when the viewing
    direction is itself along y. Leading dimensions of the three arguments broadcast.
    Raises ``InputError`` where ``eye == target``.
    """
    eye = np.asarray(eye, dtype=float)
    target = np.asarray(target, dtype=float)
    up = np.asarray(up, dtype=float)
    for name, a in (("eye", eye), ("target", target), ("up", up)):
        if a.ndim < 1 or a.shape[-1] != 3:
            raise InputError(f"{name} must have shape (..., 3), got {a.shape}")
    try:
        batch = np.broadcast_shapes(eye.shape[:-1], target.shape[:-1], up.shape[:-1])
    except ValueError:
        raise InputError(
            f"eye {eye.shape}, target {target.shape} and up {up.shape} do not broadcast"
        ) from None
    eye = np.broadcast_to(eye, batch + (3,))
    f = np.broadcast_to(target, batch + (3,)) - eye
    fn = np.linalg.norm(f, axis=-1, keepdims=True)
    if np.any(fn == 0.0):
        raise InputError(f"eye and target coincide for {int(np.count_nonzero(fn == 0.0))} poses")
    z = f / fn
    upn = np.linalg.norm(up, axis=-1, keepdims=True)
    if np.any(upn == 0.0):
        raise InputError("up must be a non-zero vector")
    up = np.broadcast_to(up / upn, batch + (3,))

    x = np.cross(z, up)
    degenerate = np.linalg.norm(x, axis=-1) < _PARALLEL_SIN
    if np.any(degenerate):
        zd = z[degenerate]
        alt = np.cross(zd, np.array([0.0, 1.0, 0.0]))
        along_y = np.linalg.norm(alt, axis=-1) < _PARALLEL_SIN
        alt[along_y] = np.cross(zd[along_y], np.array([1.0, 0.0, 0.0]))
        x[degenerate] = alt
    x = _unit(x)
    y = np.cross(z, x)
    return make_T(np.stack([x, y, z], axis=-1), eye)


def fibonacci_hemisphere(n: int, max_polar_deg: float = 90.0) -> np.ndarray:
    """``n`` unit vectors ``(n, 3)`` evenly spread over the cap ``z ≥ cos(max_polar_deg)``.

    Equal-area spiral: ``z`` is stratified uniformly over ``[cos(max_polar), 1]`` (point ``i``
    at the centre of its band, so none lies exactly on the pole or the rim) and the azimuth
    advances by the golden angle. ``max_polar_deg`` in ``(0, 180]``; 180 is the whole sphere.
    Order: from the pole outwards.
    """
    n = int(n)
    if n < 1:
        raise InputError(f"n must be >= 1, got {n}")
    if not 0.0 < max_polar_deg <= 180.0:
        raise InputError(f"max_polar_deg must be in (0, 180], got {max_polar_deg}")
    i = np.arange(n)
    z = 1.0 - (1.0 - np.cos(np.radians(max_polar_deg))) * (i + 0.5) / n
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    phi = i * _GOLDEN_ANGLE
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def fibonacci_sphere(n: int) -> np.ndarray:
    """``n`` unit vectors ``(n, 3)`` evenly spread over the whole sphere (golden spiral)."""
    return fibonacci_hemisphere(n, 180.0)


def view_sphere_rotations(
    n_views: int,
    n_inplane: int,
    max_polar_deg: float = 180.0,
    return_directions: bool = False,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """Template orientations ``R_c_o (n_views * n_inplane, 3, 3)`` around a view sphere.

    Convention: ``R_c_o`` maps object-frame vectors into the camera frame and the object sits at
    ``t_c_o = [0, 0, z_r]``, i.e. on the optical axis at the template distance. For view
    direction ``d`` (unit, object frame, from the object origin towards the camera;
    ``fibonacci_hemisphere(n_views, max_polar_deg)`` about object +z) the camera is at ``z_r d``
    looking at the origin with object +z as up hint (see :func:`look_at`), then rotated about its
    optical axis by ``2π j / n_inplane``, ``j = 0 .. n_inplane - 1``. Any ``z_r`` gives the same
    rotations, since ``R_c_o d = -e_z``.

    Index ``k = i_view * n_inplane + j``. With ``return_directions`` also returns ``d`` per
    rotation, ``(n_views * n_inplane, 3)`` (take ``[::n_inplane]`` for the distinct views).
    """
    n_inplane = int(n_inplane)
    if n_inplane < 1:
        raise InputError(f"n_inplane must be >= 1, got {n_inplane}")
    d = fibonacci_hemisphere(n_views, max_polar_deg)
    R_o_c = look_at(d, np.zeros(3), up=(0.0, 0.0, 1.0))[..., :3, :3]
    R_c_o = np.swapaxes(R_o_c, -1, -2)
    alpha = 2.0 * np.pi * np.arange(n_inplane) / n_inplane
    R_roll = so3.exp(alpha[:, None] * np.array([0.0, 0.0, 1.0]))  # about the camera z axis
    R = (R_roll[None, :] @ R_c_o[:, None]).reshape(-1, 3, 3)
    if return_directions:
        return R, np.repeat(d, n_inplane, axis=0)
    return R


def candidate_views(
    n: int = 55,
    center: np.ndarray = (0.0, 0.0, 0.0),
    distance_range: tuple[float, float] = (0.4, 0.8),
    max_polar_deg: float = 45.0,
    seed: int | None = None,
) -> np.ndarray:
    """Candidate camera poses ``T_w_c (n, 4, 4)`` on a spherical cap above a bin.

    World z is up and the bin floor lies at ``center[2]``. Directions from ``center`` to the
    cameras are :func:`fibonacci_hemisphere` points within ``max_polar_deg`` (in ``(0, 90]``) of
    world +z, so every camera is strictly above the floor. Distances to ``center`` follow a
    low-discrepancy sequence over ``distance_range`` (stratified, and neighbouring directions get
    different distances). Every camera looks at ``center`` with world +y as up hint, so the
    image top faces +y and images are not rolled arbitrarily (a top-down view gets camera
    x = world +x).

    ``seed=None`` gives the canonical, deterministic set; an integer seed rotates the spiral about
    z and shifts the distance sequence randomly (reproducible for the same seed).
    """
    n = int(n)
    d_min, d_max = (float(v) for v in distance_range)
    if not 0.0 < d_min <= d_max:
        raise InputError(f"distance_range must satisfy 0 < min <= max, got {distance_range}")
    if not 0.0 < max_polar_deg <= 90.0:
        raise InputError(f"max_polar_deg must be in (0, 90] to stay above the floor, got {max_polar_deg}")
    center = np.asarray(center, dtype=float)
    if center.shape != (3,):
        raise InputError(f"center must have shape (3,), got {center.shape}")

    dirs = fibonacci_hemisphere(n, max_polar_deg)
    offset = 0.5
    if seed is not None:
        rng = np.random.default_rng(seed)
        dirs = dirs @ so3.exp(np.array([0.0, 0.0, rng.uniform(0.0, 2.0 * np.pi)])).T
        offset = rng.uniform()
    s = (offset + np.arange(n) * _PLASTIC_STEP) % 1.0
    dist = d_min + (d_max - d_min) * s
    eye = center + dist[:, None] * dirs
    return look_at(eye, center, up=(0.0, 1.0, 0.0))
