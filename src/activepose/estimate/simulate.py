"""Measurement simulator: what the per-frame front end would report, drawn from ground-truth poses.

For tests and benchmarks of the estimator and of next-best-view without networks. The noise depends
on the view the way real measurements do, through a small :class:`NoiseModel`:

* σ of the 2D centre and of the orientation grows linearly with the depth of the part
  (a farther part covers fewer pixels), with occlusion (low visible fraction) and with
  foreshortening (the part's main face seen edge-on);
* the centre covariance is anisotropic with a random orientation, and the reported covariance is
  the one the noise is drawn from (times ``covariance_scale``: 1 is calibrated);
* orientations come back as a random symmetric equivalent of the truth (a matcher cannot tell
  them apart), with Gaussian noise, or as an outlier with probability ``outlier_rate`` (higher
  for occluded parts): a random rotation, a half-turn about one of the part's principal axes (a
  symmetric-looking flip, the same wrong pose in every view) or a half-turn about the viewing ray
  (the in-plane 180° confusion of silhouette matching);
* parts are detected with a probability that ramps up with the visible fraction; false
  detections can be added.

:class:`NoiseModel.constant` gives view-independent noise (the issue's acceptance setting).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from activepose.errors import InputError
from activepose.geometry import se3, so3

from .scene import Measurements

__all__ = ["NoiseModel", "SimulatedView", "noise_factor", "confusion_axes", "simulate_view", "simulate_views",
           "INLIER", "RANDOM", "FLIP", "INPLANE", "CLUTTER"]

INLIER, RANDOM, FLIP, INPLANE, CLUTTER = 0, 1, 2, 3, 4
"""Kinds of simulated orientation measurement (``SimulatedView.kind``)."""


@dataclass(frozen=True)
class NoiseModel:
    """How noisy simulated measurements are, as a function of the view."""

    sigma_px: float = 1.5
    """Centre noise σ (px, geometric mean of the two axes) of a fully visible part at ``ref_depth``, face-on."""
    rot_sigma_deg: float = 5.0
    """Per-axis σ (degrees) of the orientation error's rotation vector, same conditions."""
    ref_depth: float = 0.6
    """Depth (m) at which the σ above hold."""
    depth_power: float = 1.0
    """σ ∝ (depth / ref_depth) ** depth_power."""
    visibility_gain: float = 2.0
    """σ × (1 + visibility_gain · (1 - visible fraction))."""
    foreshortening_gain: float = 1.0
    """σ × (1 + foreshortening_gain · (1 - |cos|)), cos between viewing ray and the part's ``face_axis``."""
    face_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """Normal of the part's main face, object frame."""
    anisotropy: float = 1.5
    """Largest ratio of the centre covariance's axis lengths (drawn uniformly in [1, anisotropy])."""
    covariance_scale: float = 1.0
    """Reported Σ_u = true Σ_u × this (1: calibrated; > 1 over-reports)."""
    outlier_rate: float = 0.2
    """Probability that a fully visible part's orientation is an outlier."""
    outlier_visibility_gain: float = 1.0
    """Outlier probability × (1 + outlier_visibility_gain · (1 - visible fraction)), capped at 1."""
    outlier_mix: tuple[float, float, float] = (0.4, 0.3, 0.3)
    """Relative frequency of random rotations, principal-axis flips and in-plane half-turns."""
    score_inlier: tuple[float, float] = (0.7, 1.0)
    """Uniform range of the score of a correct orientation."""
    score_outlier: tuple[float, float] = (0.5, 0.9)
    """Uniform range of the score of an outlier (overlapping: scores alone do not expose outliers)."""
    detect_visib: tuple[float, float] = (0.1, 0.4)
    """Detection probability ramps from 0 to 1 over this visible-fraction range."""
    false_detections: float = 0.0
    """Mean number (Poisson) of false detections per view, uniform over the image."""
    image_size: tuple[int, int] = (640, 480)
    """Width, height (px): parts whose centre projects outside are not detected."""

    def __post_init__(self):
        for name in ("sigma_px", "ref_depth"):
            if not getattr(self, name) > 0:
                raise InputError(f"NoiseModel.{name} must be > 0, got {getattr(self, name)}")
        for name in ("rot_sigma_deg", "depth_power", "visibility_gain", "foreshortening_gain", "false_detections"):
            if not getattr(self, name) >= 0:
                raise InputError(f"NoiseModel.{name} must be >= 0, got {getattr(self, name)}")
        if not self.anisotropy >= 1.0:
            raise InputError(f"NoiseModel.anisotropy must be >= 1, got {self.anisotropy}")
        if not self.covariance_scale > 0:
            raise InputError(f"NoiseModel.covariance_scale must be > 0, got {self.covariance_scale}")
        if not 0.0 <= self.outlier_rate <= 1.0:
            raise InputError(f"NoiseModel.outlier_rate must be in [0, 1], got {self.outlier_rate}")
        if len(self.outlier_mix) != 3 or min(self.outlier_mix) < 0 or sum(self.outlier_mix) <= 0:
            raise InputError(f"NoiseModel.outlier_mix must be 3 non-negative weights, got {self.outlier_mix}")
        lo, hi = self.detect_visib
        if not 0.0 <= lo < hi <= 1.0:
            raise InputError(f"NoiseModel.detect_visib must satisfy 0 <= lo < hi <= 1, got {self.detect_visib}")
        if np.linalg.norm(self.face_axis) == 0:
            raise InputError("NoiseModel.face_axis must be non-zero")

    @classmethod
    def constant(cls, sigma_px: float = 1.5, rot_sigma_deg: float = 5.0, outlier_rate: float = 0.2,
                 **kw) -> NoiseModel:
        """View-independent noise: isotropic σ, no growth with depth, occlusion or foreshortening."""
        base = dict(depth_power=0.0, visibility_gain=0.0, foreshortening_gain=0.0, anisotropy=1.0,
                    outlier_visibility_gain=0.0)
        base.update(kw)
        return cls(sigma_px=sigma_px, rot_sigma_deg=rot_sigma_deg, outlier_rate=outlier_rate, **base)


def noise_factor(noise: NoiseModel, depth: np.ndarray, visib: np.ndarray, cos_face: np.ndarray) -> np.ndarray:
    """Multiplier of both σ: ``(depth/ref)^p · (1 + g_v (1 - visib)) · (1 + g_f (1 - |cos|))``, broadcast."""
    depth = np.asarray(depth, dtype=float)
    return ((depth / noise.ref_depth) ** noise.depth_power
            * (1.0 + noise.visibility_gain * (1.0 - np.clip(visib, 0.0, 1.0)))
            * (1.0 + noise.foreshortening_gain * (1.0 - np.abs(cos_face))))


def confusion_axes(points: np.ndarray, symmetries: np.ndarray | None = None) -> np.ndarray:
    """Principal axes ``(A, 3)`` of a part's points whose half-turn is not one of its ``symmetries``.

    A half-turn about a principal axis is what a silhouette matcher confuses most (the
    symmetric-looking flip); where that half-turn is a true symmetry it is no error at all.
    """
    x = np.asarray(points, dtype=float)
    _, vec = np.linalg.eigh(np.cov((x - x.mean(axis=0)).T))
    axes = vec.T
    if symmetries is None:
        return axes
    S = np.asarray(symmetries, dtype=float)
    flips = so3.exp(np.pi * axes)
    is_sym = np.array([np.min(so3.angle_between(f[None], S)) < np.radians(2.0) for f in flips])
    return axes[~is_sym]


@dataclass(frozen=True)
class SimulatedView:
    """One simulated view: the estimator's input and the truth behind it."""

    measurements: Measurements
    """What the estimator sees."""
    gt_index: np.ndarray
    """``(D,)`` ground-truth instance of each detection, -1 for a false detection."""
    kind: np.ndarray
    """``(D,)`` INLIER, RANDOM, FLIP, INPLANE or CLUTTER."""
    sigma_px: np.ndarray
    """``(D,)`` centre σ used (px)."""
    rot_sigma_deg: np.ndarray
    """``(D,)`` orientation σ used (degrees)."""


def simulate_view(
    T_w_o: np.ndarray,
    T_w_c: np.ndarray,
    K: np.ndarray,
    noise: NoiseModel = NoiseModel(),
    rng: np.random.Generator | int | None = None,
    visib: np.ndarray | None = None,
    symmetries: np.ndarray | None = None,
    flip_axes: np.ndarray | None = None,
) -> SimulatedView:
    """Detections of parts ``T_w_o (N, 4, 4)`` by a camera ``T_w_c (4, 4)``, ``K (3, 3)``, in random order.

    ``visib (N,)``: visible fractions in this view (default 1). ``symmetries (S, 3, 3)``: the
    orientation is reported as a random equivalent. ``flip_axes (A, 3)``: axes of the flip outliers
    (default: the object axes; see :func:`confusion_axes`).
    """
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    T_w_o = se3.check_T(np.asarray(T_w_o, dtype=float).reshape(-1, 4, 4), "T_w_o")
    T_w_c = se3.check_T(np.asarray(T_w_c, dtype=float), "T_w_c")
    N = len(T_w_o)
    visib = np.ones(N) if visib is None else np.asarray(visib, dtype=float).reshape(N)
    S = np.eye(3)[None] if symmetries is None else np.asarray(symmetries, dtype=float).reshape(-1, 3, 3)
    axes = np.eye(3) if flip_axes is None or len(flip_axes) == 0 else np.asarray(flip_axes, dtype=float)
    K = np.asarray(K, dtype=float)
    W, Hh = noise.image_size

    T_c_o = se3.inv_T(T_w_c) @ T_w_o
    p = T_c_o[:, :3, 3]
    z = p[:, 2]
    front = z > 1e-3
    zs = np.where(front, z, 1.0)
    u_true = (p @ K[:2].T) / zs[:, None]
    inside = front & (u_true[:, 0] >= -0.5) & (u_true[:, 0] <= W - 0.5) & (u_true[:, 1] >= -0.5) \
        & (u_true[:, 1] <= Hh - 0.5)
    lo, hi = noise.detect_visib
    p_det = np.clip((visib - lo) / (hi - lo), 0.0, 1.0)
    det = np.flatnonzero(inside & (rng.uniform(size=N) < p_det))
    n = len(det)

    ray = p[det] / np.linalg.norm(p[det], axis=1, keepdims=True)
    face = np.asarray(noise.face_axis, dtype=float)
    face = T_c_o[det, :3, :3] @ (face / np.linalg.norm(face))
    f = noise_factor(noise, z[det], visib[det], np.einsum("ni,ni->n", ray, face))
    sigma = noise.sigma_px * f
    a = rng.uniform(1.0, noise.anisotropy, size=n)
    phi = rng.uniform(0.0, np.pi, size=n)
    c, s = np.cos(phi), np.sin(phi)
    Rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    L = Rot * (sigma[:, None] * np.stack([np.sqrt(a), 1.0 / np.sqrt(a)], -1))[:, None, :]  # Rot · diag
    cov_true = L @ np.swapaxes(L, -1, -2)
    u = u_true[det] + np.einsum("nij,nj->ni", L, rng.normal(size=(n, 2)))

    # Orientation: a random symmetric equivalent with noise, or an outlier.
    R_true = T_c_o[det, :3, :3] @ S[rng.integers(len(S), size=n)]
    rot_sigma = noise.rot_sigma_deg * f
    R = so3.exp(np.radians(rot_sigma)[:, None] * rng.normal(size=(n, 3))) @ R_true
    p_out = np.clip(noise.outlier_rate * (1.0 + noise.outlier_visibility_gain * (1.0 - visib[det])), 0.0, 1.0)
    out = rng.uniform(size=n) < p_out
    mix = np.asarray(noise.outlier_mix, dtype=float)
    kind = np.where(out, 1 + rng.choice(3, size=n, p=mix / mix.sum()), INLIER)
    k = kind == RANDOM
    if k.any():
        R[k] = so3.random_rotation(rng, int(k.sum()))
    k = kind == FLIP
    if k.any():
        ax = axes[rng.integers(len(axes), size=int(k.sum()))]
        R[k] = R[k] @ so3.exp(np.pi * ax)
    k = kind == INPLANE
    if k.any():
        R[k] = so3.exp(np.pi * ray[k]) @ R[k]
    lo_i, hi_i = noise.score_inlier
    lo_o, hi_o = noise.score_outlier
    score = np.where(out, rng.uniform(lo_o, hi_o, size=n), rng.uniform(lo_i, hi_i, size=n))
    gt = det.copy()

    n_false = int(rng.poisson(noise.false_detections)) if noise.false_detections > 0 else 0
    if n_false:
        u = np.concatenate([u, np.c_[rng.uniform(0, W - 1, n_false), rng.uniform(0, Hh - 1, n_false)]])
        s_f = np.full(n_false, noise.sigma_px)
        cov_true = np.concatenate([cov_true, s_f[:, None, None] ** 2 * np.eye(2)])
        R = np.concatenate([R, so3.random_rotation(rng, n_false)])
        score = np.concatenate([score, rng.uniform(lo_o, hi_o, size=n_false)])
        gt = np.concatenate([gt, np.full(n_false, -1)])
        kind = np.concatenate([kind, np.full(n_false, CLUTTER)])
        sigma = np.concatenate([sigma, s_f])
        rot_sigma = np.concatenate([rot_sigma, np.full(n_false, np.nan)])
    order = rng.permutation(len(u))
    meas = Measurements(u=u[order], cov_u=noise.covariance_scale * cov_true[order], R_c_o=R[order],
                        score=score[order])
    return SimulatedView(measurements=meas, gt_index=gt[order], kind=kind[order], sigma_px=sigma[order],
                         rot_sigma_deg=rot_sigma[order])


def simulate_views(
    T_w_o: np.ndarray,
    T_w_c: np.ndarray,
    K: np.ndarray,
    noise: NoiseModel = NoiseModel(),
    rng: np.random.Generator | int | None = None,
    visib: np.ndarray | None = None,
    symmetries: np.ndarray | None = None,
    flip_axes: np.ndarray | None = None,
) -> list[SimulatedView]:
    """:func:`simulate_view` for cameras ``T_w_c (V, 4, 4)``; ``K (3, 3)`` or ``(V, 3, 3)``; ``visib (V, N)``."""
    rng = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    T_w_c = np.asarray(T_w_c, dtype=float).reshape(-1, 4, 4)
    V = len(T_w_c)
    K = np.broadcast_to(np.asarray(K, dtype=float), (V, 3, 3))
    vis = [None] * V if visib is None else list(np.asarray(visib, dtype=float))
    return [simulate_view(T_w_o, T_w_c[v], K[v], noise, rng, vis[v], symmetries, flip_axes) for v in range(V)]
