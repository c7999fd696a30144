"""Test conditions of the real world applied to a stored scene: camera poses off as a calibration's error moves
them, intrinsics off, lens distortion, image degradations.

A :class:`Condition` turns a scene read from disk into what a robot cell would hand the estimator: the images
degraded or distorted, the stated camera poses and intrinsics wrong. The ground truth stays in the world frame
(``scene.T_w_o``), the frame a robot grasps in. Every draw depends only on ``(Condition.seed, scene folder name,
view)``, so conditions are reproducible and apart from the training data's seeds.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from activepose.errors import InputError
from activepose.geometry import se3, so3

__all__ = ["Condition", "ConditionedScene", "perturb_cameras", "conditioned_loader"]

CAMERA_ERRORS = ("hand-eye", "view")


@dataclass(frozen=True)
class Condition:
    """One test condition (all fields off: the scene as stored)."""

    name: str = "clean"
    """Row label."""
    camera_mm: float = 0.0
    """Per-axis σ (mm, camera frame) of the stated camera positions' error."""
    camera_deg: float = 0.0
    """Per-axis σ (degrees) of the stated camera orientations' error."""
    camera_error: str = "hand-eye"
    """``hand-eye``: one error drawn per scene and shared by every view (an eye-in-hand calibration's); ``view``:
    one per view."""
    focal_scale: float = 1.0
    """The intrinsics stated are the true ones with fx, fy times this."""
    dist: tuple[float, ...] | None = None
    """The images are distorted with these OpenCV coefficients (k1, k2, p1, p2[, k3])."""
    dist_given: bool = True
    """Whether the estimator is told ``dist``."""
    degradation: object | None = None
    """A :class:`~activepose.synth.degrade.Degradation` applied to every image."""
    seed: int = 7001
    """Seed of the draws (keep it apart from the training data's)."""

    def __post_init__(self):
        if self.camera_error not in CAMERA_ERRORS:
            raise InputError(f"Condition.camera_error must be one of {CAMERA_ERRORS}, got {self.camera_error!r}")
        if not (np.isfinite(self.focal_scale) and self.focal_scale > 0):
            raise InputError(f"Condition.focal_scale must be finite and > 0, got {self.focal_scale}")


def perturb_cameras(T_w_c: np.ndarray, sigma_mm: float, sigma_deg: float, rng: np.random.Generator,
                    shared: bool = True) -> np.ndarray:
    """``(V, 4, 4)`` camera poses ``T_w_c`` as stated with an error of per-axis σ ``sigma_mm`` / ``sigma_deg`` in
    the camera frame (``T_c_w(stated) = E · T_c_w``): one ``E`` for every view (``shared``, a hand-eye
    calibration's error) or one per view."""
    T_w_c = np.asarray(T_w_c, float).reshape(-1, 4, 4)
    out = np.empty_like(T_w_c)
    E = None
    for v in range(len(T_w_c)):
        if E is None or not shared:
            E = se3.make_T(so3.exp(rng.normal(0.0, np.radians(sigma_deg), 3)), rng.normal(0.0, 1e-3 * sigma_mm, 3))
        out[v] = se3.inv_T(E @ se3.inv_T(T_w_c[v]))
    return out


def _rng(seed: int, *keys) -> np.random.Generator:
    return np.random.default_rng([seed] + [zlib.crc32(str(k).encode()) for k in keys])


class ConditionedScene:
    """A scene (``BopScene``-like: ``path``, ``im_ids``, ``K``, ``T_w_c``, ``gt``, ``T_w_o``, ``rgb(i)``) under a
    :class:`Condition`; every other attribute is the scene's."""

    def __init__(self, scene, condition: Condition):
        self._scene = scene
        self.condition = c = condition
        self.T_w_c_true = np.asarray(scene.T_w_c, float)
        self.K_true = np.asarray(scene.K, float)
        name = getattr(scene, "path", "scene")
        name = getattr(name, "name", str(name))
        self._name = name
        if c.camera_mm > 0 or c.camera_deg > 0:
            self.T_w_c = perturb_cameras(self.T_w_c_true, c.camera_mm, c.camera_deg, _rng(c.seed, name, "camera"),
                                         shared=c.camera_error == "hand-eye")
        else:
            self.T_w_c = self.T_w_c_true
        K = self.K_true.copy()
        K[:, 0, 0] *= c.focal_scale
        K[:, 1, 1] *= c.focal_scale
        self.K = K
        V = len(self.K)
        self.dist = None
        if c.dist is not None and c.dist_given:
            d = np.zeros(5)
            d[: len(c.dist)] = c.dist
            self.dist = np.repeat(d[None], V, axis=0)

    def __getattr__(self, item):
        return getattr(self._scene, item)

    def rgb(self, i: int) -> np.ndarray:
        img = self._scene.rgb(i)
        c = self.condition
        if c.dist is not None:
            from activepose.geometry.distortion import distort_image

            img = distort_image(img, self.K_true[i], c.dist)
        if c.degradation is not None:
            from activepose.synth.degrade import apply_degradation

            img = apply_degradation(img, c.degradation, _rng(c.seed, self._name, "image", i))
        return img


def conditioned_loader(condition: Condition, loader: Callable | None = None) -> Callable:
    """``loader(path) -> scene`` (default :func:`activepose.data.bop.load_scene`) whose scenes are under
    ``condition``; the plain loader for the clean condition."""
    if loader is None:
        from activepose.data.bop import load_scene as loader
    if condition == replace(Condition(), name=condition.name, seed=condition.seed):
        return loader
    return lambda path: ConditionedScene(loader(path), condition)
