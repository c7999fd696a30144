"""Fisher information and entropy of every part's pose, from past and predicted views (paper §4).

Translation (labels ``equ_trans_cov``, ``equ_stack_trans_nbv``, ``equ_cov_trans_nbv``): the centre
measurement of view k constrains ``t_w_o`` through ``J_t = ∂π(R_c_w t + t_c_w)/∂t (2, 3)``; the
information ``Jᵀ Σ_u⁻¹ J`` of views adds (the stacked, block-diagonal form of the paper).

Orientation (``equ_jac_rot_unc``, ``equ_rot_cov``, ``equ_stack_rot_nbv``, ``equ_cov_rot_nbv``): per
mixture component, the template's 3D edge points ``x`` (object frame) are re-projected, ``m =
π(R_c_w (exp(φ) R_w_o x + t) + t_c_w)``, with ``φ`` the world-frame tangent of ``Component.cov``; the
information of one point is ``Jᵀ J / σ_m²`` with ``J = Jπ R_c_w (-[R_w_o x]×)``. ``σ_m² = σ₀² / intensity``
for past views (edge-map intensity, DESIGN: the paper's inverse intensity) and held constant for
predicted views (optionally scaled by predicted visibility, :mod:`activepose.nbv.visibility`).

Entropies are taken from the information directly (``½ (n ln 2πe − ln |I|)``) so no inverse is formed;
a weak prior information (config) keeps a part seen once, or a degenerate geometry, finite.
All functions are batched numpy; shapes are checked at the public boundaries.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from activepose.config import check_fields
from activepose.errors import InputError

__all__ = [
    "InformationConfig",
    "EdgePoints",
    "SceneBelief",
    "PredictedEntropy",
    "project_jacobian_batch",
    "translation_jacobian",
    "translation_information",
    "rotation_jacobian",
    "orientation_information",
    "image_extent_px",
    "resolution_weight",
    "entropy_from_information",
    "gmm_entropy_upper_bound",
    "pose_entropy",
    "build_belief",
    "current_entropy",
    "predict_entropy",
]

_LN_2PIE = np.log(2.0 * np.pi * np.e)
_Z_MIN = 1e-3


@dataclass(frozen=True)
class InformationConfig:
    """Measurement models of the information of a view."""

    sigma_px: float = 1.5
    """σ (px) of a predicted centre measurement, held constant over candidate views (paper)."""
    edge_sigma_px: float = 1.0
    """σ_m (px) of one re-projected edge point at full edge-map intensity."""
    min_intensity: float = 0.05
    """Intensities (and predicted visibilities) below this count as no measurement at all."""
    g_t: float = 1.0
    """Weight of the translation entropy in ``h_6D``."""
    g_phi: float = 1.0
    """Weight of the orientation entropy in ``h_6D``."""
    reference_depth_m: float | None = None
    """``None``: σ (px) of centres and edge points the same at every depth (paper), so a view's information
    grows as ``1/z²`` and the nearest candidates win. A depth ``z_ref`` (m): σ scales as ``z_ref / z``, as the
    learned front end's errors do — it measures in crops resized to one size (MEC-Net) and matches at a
    canonical scale (LINE-2D): the voted centres' pixel error shrinks with distance while their error at
    the part stays about the same. A view's information then depends on its direction and on what it
    sees, not on its distance."""
    resolution_px: float | None = None
    """``None``: σ as above. A size (px): where a part's image (the larger side of its edge points' projected
    extent) is larger than this, σ grows in proportion to it: the front end measures in a window of
    ``box_scale`` × the box resized to the crop (MEC-Net: 1.225 × box into 128 px, so 104 px), and what the
    image holds beyond that resolution is thrown away. Only large parts seen from near are affected (the
    90 mm fandisk nearer than 0.48 m at f = 554 px; no built-in part at 0.4 m or farther)."""
    prior_sigma_t: float = 0.05
    """σ (m) of a weak isotropic prior added to every translation information: a part seen in one
    view, or a degenerate covariance, keeps a finite entropy instead of crashing the loop."""
    prior_sigma_rot_deg: float = 90.0
    """σ (degrees) of the matching weak prior on orientation."""

    def __post_init__(self):
        check_fields(self, min_intensity="fraction", g_t="non-negative", g_phi="non-negative",
                     reference_depth_m="positive", resolution_px="positive")
        for name in ("sigma_px", "edge_sigma_px", "prior_sigma_t", "prior_sigma_rot_deg"):
            if not getattr(self, name) > 0:
                raise InputError(f"InformationConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.resolution_px is not None and not self.resolution_px > 0:
            raise InputError(f"InformationConfig.resolution_px must be > 0 or None, got {self.resolution_px}")
        if self.reference_depth_m is not None and not self.reference_depth_m > 0:
            raise InputError(f"InformationConfig.reference_depth_m must be > 0 or None, got {self.reference_depth_m}")
        if not 0 <= self.min_intensity < 1:
            raise InputError(f"InformationConfig.min_intensity must be in [0, 1), got {self.min_intensity}")

    @property
    def prior_t(self) -> np.ndarray:
        return np.eye(3) / self.prior_sigma_t**2

    @property
    def prior_R(self) -> np.ndarray:
        return np.eye(3) / np.radians(self.prior_sigma_rot_deg) ** 2


# ---------------------------------------------------------------------------- Jacobians


def _cams(T_w_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R_c_w = np.swapaxes(T_w_c[..., :3, :3], -1, -2)
    t_c_w = -(R_c_w @ T_w_c[..., :3, 3:])[..., 0]
    return R_c_w, t_c_w


def project_jacobian_batch(K: np.ndarray, p_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``∂π/∂p_c (..., 2, 3)`` and ``front (...)`` for points ``p_c (..., 3)``, ``K`` broadcasting ``(..., 3, 3)``.

    Points behind the camera get a harmless depth (callers mask with ``front``): scoring many
    candidates must not stop on the one that looks away.
    """
    z = p_c[..., 2]
    front = z > _Z_MIN
    zs = np.where(front, z, 1.0)
    inv_z = 1.0 / zs
    x, y = p_c[..., 0] * inv_z, p_c[..., 1] * inv_z
    fx, s, fy = K[..., 0, 0], K[..., 0, 1], K[..., 1, 1]
    J = np.zeros(np.broadcast_shapes(p_c.shape[:-1], K.shape[:-2]) + (2, 3))
    # u = fx x + s y + cx, v = fy y + cy with x = X/Z, y = Y/Z
    J[..., 0, 0] = fx * inv_z
    J[..., 0, 1] = s * inv_z
    J[..., 0, 2] = -(fx * x + s * y) * inv_z
    J[..., 1, 1] = fy * inv_z
    J[..., 1, 2] = -fy * y * inv_z
    return J, front


def translation_jacobian(t_w_o: np.ndarray, T_w_c: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``∂π(R_c_w t + t_c_w)/∂t (M, V, 2, 3)`` and ``front (M, V)``; ``t_w_o (M, 3)``, ``T_w_c (V, 4, 4)``,
    ``K (3, 3)`` or ``(V, 3, 3)``."""
    R_c_w, t_c_w = _cams(T_w_c)
    p_c = (R_c_w[None] @ t_w_o[:, None, :, None])[..., 0] + t_c_w[None]
    Jp, front = project_jacobian_batch(np.asarray(K, float), p_c)
    return Jp @ R_c_w[None], front


def translation_information(t_w_o: np.ndarray, T_w_c: np.ndarray, K: np.ndarray, sigma_px=1.5,
                            weight: np.ndarray | None = None) -> np.ndarray:
    """Per-view information ``Jᵀ Σ_u⁻¹ J (M, V, 3, 3)`` of centres with ``Σ_u = σ² I / weight``.

    ``sigma_px``: scalar or ``(M, V)``; ``weight (M, V)`` in [0, 1] (1: fully visible, 0: no
    measurement). Views behind which the part lies give none.
    """
    t_w_o = np.asarray(t_w_o, float).reshape(-1, 3)
    T_w_c = np.asarray(T_w_c, float).reshape(-1, 4, 4)
    J, front = translation_jacobian(t_w_o, T_w_c, K)
    w = front / np.asarray(sigma_px, float) ** 2
    if weight is not None:
        w = w * weight
    return np.swapaxes(J, -1, -2) @ J * w[..., None, None]


def rotation_jacobian(R_w_o: np.ndarray, t_w_o: np.ndarray, points_o: np.ndarray, T_w_c: np.ndarray,
                      K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``∂m/∂φ (..., P, 2, 3)`` of edge points (``equ_jac_rot_unc``) and ``front (..., P)``.

    All broadcast: ``R_w_o (..., 3, 3)``, ``t_w_o (..., 3)``, ``points_o (..., P, 3)``,
    ``T_w_c (..., 4, 4)``, ``K (..., 3, 3)``. ``φ`` perturbs ``R_w_o`` on the left (world tangent,
    the convention of ``Component.cov``): ``∂p_w/∂φ = −[R_w_o x]×``.
    """
    R_c_w, t_c_w = _cams(T_w_c)
    q = (R_w_o[..., None, :, :] @ points_o[..., None])[..., 0]                      # (..., P, 3) world offset
    p_c = (R_c_w[..., None, :, :] @ (q + t_w_o[..., None, :])[..., None])[..., 0] + t_c_w[..., None, :]
    Jp, front = project_jacobian_batch(K[..., None, :, :], p_c)
    A = Jp @ R_c_w[..., None, :, :]                                                 # (..., P, 2, 3)
    # aᵀ(−[q]×) = (q × a)ᵀ: one cross product per row instead of a 3×3 product
    J = np.cross(q[..., None, :], A)
    return J, front


def orientation_information(R_w_o, t_w_o, points_o, T_w_c, K, weight=None, edge_sigma_px: float = 1.0) -> np.ndarray:
    """Information ``Σ_p w_p J_pᵀ J_p / σ_m² (..., 3, 3)`` of one view's edge points (``equ_rot_cov``).

    Shapes as :func:`rotation_jacobian`; ``weight (..., P)`` or ``(...)`` (edge intensity or predicted
    visibility, 1 by default). Equal to summing :func:`rotation_jacobian`'s ``JᵀJ``, computed in the
    camera frame, ``J = Jπ (−[R_c_w q]×) R_c_w``, with the 2×3 products written out per component:
    scoring 55 candidates × 20 parts must not pay numpy's per-call cost of millions of tiny matmuls.
    """
    R_w_o, t_w_o = np.asarray(R_w_o, float), np.asarray(t_w_o, float)
    points_o, T_w_c, K = np.asarray(points_o, float), np.asarray(T_w_c, float), np.asarray(K, float)
    R_c_w, t_c_w = _cams(T_w_c)
    A = R_c_w @ R_w_o                                                        # (..., 3, 3) object → camera
    c = (R_c_w @ t_w_o[..., None])[..., 0] + t_c_w                           # (..., 3) centre, camera frame
    q = points_o @ np.swapaxes(A, -1, -2)                                    # (..., P, 3) offsets, camera frame
    qx, qy, qz = q[..., 0], q[..., 1], q[..., 2]
    z = qz + c[..., 2:3]
    front = z > _Z_MIN
    iz = 1.0 / np.where(front, z, 1.0)
    x, y = (qx + c[..., 0:1]) * iz, (qy + c[..., 1:2]) * iz
    fx, sk, fy = (K[..., i, j][..., None] for i, j in ((0, 0), (0, 1), (1, 1)))
    # rows of Jπ: a = (fx, sk, −fx x − sk y)/z, b = (0, fy, −fy y)/z; row of Jπ(−[q]×) is q × row
    a0, a1, a2 = fx * iz, sk * iz, -(fx * x + sk * y) * iz
    b1, b2 = fy * iz, -fy * y * iz
    u0, u1, u2 = qy * a2 - qz * a1, qz * a0 - qx * a2, qx * a1 - qy * a0
    v0, v1, v2 = qy * b2 - qz * b1, -qx * b2, qx * b1
    w = front / edge_sigma_px**2
    if weight is not None:
        weight = np.asarray(weight, float)
        w = w * (weight if weight.ndim == w.ndim else weight[..., None])
    s00 = (w * (u0 * u0 + v0 * v0)).sum(-1)
    s01 = (w * (u0 * u1 + v0 * v1)).sum(-1)
    s02 = (w * (u0 * u2 + v0 * v2)).sum(-1)
    s11 = (w * (u1 * u1 + v1 * v1)).sum(-1)
    s12 = (w * (u1 * u2 + v1 * v2)).sum(-1)
    s22 = (w * (u2 * u2 + v2 * v2)).sum(-1)
    info_c = np.stack([np.stack([s00, s01, s02], -1), np.stack([s01, s11, s12], -1),
                       np.stack([s02, s12, s22], -1)], -2)
    return np.swapaxes(R_c_w, -1, -2) @ info_c @ R_c_w


def image_extent_px(R_w_o, t_w_o, points_o, T_w_c, K) -> np.ndarray:
    """Larger side (px) of the box of ``points_o (..., P, 3)`` projected at pose ``(R_w_o, t_w_o)`` into
    ``(T_w_c, K)`` (shapes as :func:`orientation_information`); 0 where a point is behind the camera."""
    R_c_w, t_c_w = _cams(np.asarray(T_w_c, float))
    A = R_c_w @ np.asarray(R_w_o, float)
    c = (R_c_w @ np.asarray(t_w_o, float)[..., None])[..., 0] + t_c_w
    p = np.asarray(points_o, float) @ np.swapaxes(A, -1, -2) + c[..., None, :]
    z = p[..., 2]
    ok = np.all(z > _Z_MIN, axis=-1)
    uv = (np.asarray(K, float)[..., None, :2, :] @ p[..., None])[..., 0] / np.where(z > _Z_MIN, z, 1.0)[..., None]
    ext = (uv.max(axis=-2) - uv.min(axis=-2)).max(axis=-1)
    return np.where(ok, ext, 0.0)


def resolution_weight(extent_px: np.ndarray, resolution_px: float | None) -> np.ndarray:
    """Information weight ``min(1, (resolution / extent)²)`` of a part imaged ``extent_px`` wide (σ ∝ extent
    above the resolution); 1 everywhere for ``None``."""
    extent_px = np.asarray(extent_px, float)
    if resolution_px is None:
        return np.ones_like(extent_px)
    return np.minimum(1.0, (resolution_px / np.maximum(extent_px, 1e-9)) ** 2)


# ---------------------------------------------------------------------------- entropies


def entropy_from_information(info: np.ndarray) -> np.ndarray:
    """Differential entropy (nats) ``½ ln((2πe)ⁿ |I⁻¹|)`` of Gaussians with information ``(..., n, n)``
    (``equ_trans_entropy``); NaN where the information is not positive definite."""
    info = np.asarray(info, float)
    n = info.shape[-1]
    sign, logdet = np.linalg.slogdet(info)
    return np.where(sign > 0, 0.5 * (n * _LN_2PIE - logdet), np.nan)


def gmm_entropy_upper_bound(weights: np.ndarray, h: np.ndarray) -> np.ndarray:
    """``Σᵢ wᵢ (−ln wᵢ + hᵢ)`` (``equ_gmm_entropy``), batched: ``weights (..., C)`` (0 = no component),
    ``h (..., C)`` component entropies. NaN where a part has no component."""
    w = np.asarray(weights, float)
    keep = w > 0
    terms = np.where(keep, w * (-np.log(np.where(keep, w, 1.0)) + np.where(keep, h, 0.0)), 0.0)
    return np.where(keep.any(axis=-1), terms.sum(axis=-1), np.nan)


def pose_entropy(h_t: np.ndarray, h_phi: np.ndarray, g_t: float = 1.0, g_phi: float = 1.0) -> np.ndarray:
    """``h_6D = g_t h_t + g_φ h_φ``; a part without orientation counts its translation only."""
    h_phi = np.asarray(h_phi, float)
    return g_t * np.asarray(h_t, float) + g_phi * np.where(np.isnan(h_phi), 0.0, h_phi)


# ---------------------------------------------------------------------------- edge points


@dataclass(frozen=True)
class EdgePoints:
    """3D edge points of a part seen from a set of directions (the template bank's view sphere)."""

    dirs: np.ndarray
    """``(B, 3)`` unit direction from the part to the camera, object frame."""
    points: np.ndarray
    """``(B, P, 3)`` edge points (m, object frame) of the template seen from ``dirs[b]``."""

    def __post_init__(self):
        d, p = np.asarray(self.dirs, float), np.asarray(self.points, float)
        if d.ndim != 2 or d.shape[1] != 3 or p.shape[:1] != d.shape[:1] or p.ndim != 3 or p.shape[2] != 3:
            raise InputError(f"EdgePoints: need dirs (B, 3) and points (B, P, 3), got {d.shape}, {p.shape}")
        object.__setattr__(self, "dirs", d / np.linalg.norm(d, axis=1, keepdims=True))
        object.__setattr__(self, "points", p)

    @classmethod
    def from_bank(cls, bank, n_points: int = 32, symmetries=None) -> EdgePoints:
        """One point set per view-sphere direction of a ``TemplateBank``: ``n_points`` spread evenly over
        the view's dense edge points (``edge_points_o``, ``n_edge``); symmetric copies added so that every
        direction of a symmetric part has a neighbour (the bank keeps one fundamental region)."""
        views, first = np.unique(np.asarray(bank.view), return_index=True)
        R = np.asarray(bank.R_c_o, float)[first]
        # the template camera looks down +z at the part: the camera lies along −z, in the object frame Rᵀ(0, 0, −1)
        d = np.swapaxes(R, -1, -2) @ np.array([0.0, 0.0, -1.0])
        dense = np.asarray(bank.edge_points_o, float)[views]                        # (B, P_max, 3)
        n = np.asarray(bank.n_edge, int)[views]
        idx = (np.arange(n_points)[None] * n[:, None]) // n_points                  # evenly spaced, (B, P)
        pts = np.take_along_axis(dense, idx[..., None], axis=1) * (n > 0)[:, None, None]
        S = np.eye(3)[None] if symmetries is None else np.asarray(symmetries, float).reshape(-1, 3, 3)
        dirs = np.einsum("sij,bj->sbi", S, d).reshape(-1, 3)
        points = np.einsum("sij,bpj->sbpi", S, pts).reshape(-1, n_points, 3)
        return cls(dirs, points)

    @classmethod
    def from_model(cls, model, n_points: int = 32, seed: int = 0) -> EdgePoints:
        """View-independent fallback without a template bank: points of the model's surface sample."""
        rng = np.random.default_rng(seed)
        x = np.asarray(model.points, float)
        x = x[rng.choice(len(x), size=min(n_points, len(x)), replace=False)]
        return cls(np.array([[0.0, 0.0, 1.0]]), x[None])

    def select(self, d_o: np.ndarray) -> np.ndarray:
        """Edge points ``(..., P, 3)`` of the nearest direction to each ``d_o (..., 3)`` (need not be unit)."""
        return self.points[np.argmax(d_o @ self.dirs.T, axis=-1)]


# ---------------------------------------------------------------------------- belief


@dataclass(frozen=True)
class SceneBelief:
    """What the estimator knows of M parts, packed for batched scoring (``C``: most components of a part)."""

    ids: np.ndarray
    """``(M,)`` object ids of the estimator."""
    t: np.ndarray
    """``(M, 3)`` translations (m)."""
    info_t: np.ndarray
    """``(M, 3, 3)`` translation information from the past views, prior included."""
    R: np.ndarray
    """``(M, C, 3, 3)`` component means (identity padding)."""
    w: np.ndarray
    """``(M, C)`` component weights; 0 marks padding."""
    info_R: np.ndarray
    """``(M, C, 3, 3)`` orientation information of each component from its past views, prior included."""

    def __post_init__(self):
        M = len(self.t)
        C = self.w.shape[1] if self.w.ndim == 2 else -1
        shapes = {"t": (M, 3), "info_t": (M, 3, 3), "R": (M, C, 3, 3), "w": (M, C), "info_R": (M, C, 3, 3),
                  "ids": (M,)}
        for name, shape in shapes.items():
            if getattr(self, name).shape != shape:
                raise InputError(f"SceneBelief.{name} must have shape {shape}, got {getattr(self, name).shape}")

    def __len__(self) -> int:
        return len(self.t)

    @classmethod
    def empty(cls) -> SceneBelief:
        return cls(np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros((0, 1, 3, 3)), np.zeros((0, 1)),
                   np.zeros((0, 1, 3, 3)))


def _dirs_to_cameras(R: np.ndarray, t: np.ndarray, T_w_c: np.ndarray) -> np.ndarray:
    """Direction part → camera in the object frame, ``R (..., 3, 3)``, ``t (..., 3)``, ``T_w_c (..., 4, 4)``."""
    return (np.swapaxes(R, -1, -2) @ (T_w_c[..., :3, 3] - t)[..., None])[..., 0]


def build_belief(objects, T_w_c: np.ndarray, K: np.ndarray, edges: EdgePoints,
                 config: InformationConfig = InformationConfig(), intensity=None) -> SceneBelief:
    """Pack ``SceneEstimator.objects()`` with the past cameras ``T_w_c (V, 4, 4)``, ``K (3, 3)|(V, 3, 3)``.

    Translation information: the estimator's ``cov_t⁻¹`` (its Gauss-Newton ``Jᵀ Σ_u⁻¹ J`` over the
    views kept, ``equ_trans_cov``). Orientation information per component: the edge points of its
    past views (the component's measurements), weighted by ``intensity``: a callable
    ``(object id, view) -> [0, 1]`` (the edge-map intensity of that part in that view; default 1).
    """
    objects = list(objects)
    if not objects:
        return SceneBelief.empty()
    T_w_c = np.asarray(T_w_c, float).reshape(-1, 4, 4)
    V = len(T_w_c)
    K = np.broadcast_to(np.asarray(K, float), (V, 3, 3))
    M = len(objects)
    C = max(1, max(len(o.components) for o in objects))
    t = np.array([o.t_w_o for o in objects])
    cov = np.array([o.cov_t for o in objects])
    info_t = np.zeros((M, 3, 3))
    for i, c in enumerate(cov):
        try:
            info_t[i] = np.linalg.inv(0.5 * (c + c.T))
        except np.linalg.LinAlgError:
            pass  # degenerate covariance: the prior below alone
    info_t = np.where(np.all(np.isfinite(info_t), axis=(1, 2))[:, None, None], info_t, 0.0) + config.prior_t
    R = np.tile(np.eye(3), (M, C, 1, 1))
    w = np.zeros((M, C))
    slot_views = np.zeros((M, C, V), dtype=float)  # weight of past view v in component (m, c)
    for i, o in enumerate(objects):
        for c, comp in enumerate(o.components):
            R[i, c], w[i, c] = comp.R_w_o, comp.weight
            for v in comp.measurements:
                if 0 <= v < V:
                    slot_views[i, c, v] = 1.0 if intensity is None else float(intensity(o.id, int(v)))
    slot_views = np.where(slot_views >= config.min_intensity, slot_views, 0.0)
    if config.reference_depth_m is not None:  # the predictions' depth model, for past views alike
        R_c_w, t_c_w = _cams(T_w_c)
        z = ((R_c_w[None] @ t[:, None, :, None])[..., 0] + t_c_w[None])[..., 2]            # (M, V)
        slot_views = slot_views * (np.maximum(z, _Z_MIN) / config.reference_depth_m)[:, None] ** 2
    # every (part, component, past view) at once; the zero weights cost little at these sizes
    d = _dirs_to_cameras(R[:, :, None], t[:, None, None], T_w_c[None, None])          # (M, C, V, 3)
    pts = edges.select(d)                                                              # (M, C, V, P, 3)
    if config.resolution_px is not None:  # the predictions' resolution model, for past views alike
        ext = image_extent_px(R[:, :, None], t[:, None, None], pts, T_w_c[None, None], K[None, None])
        slot_views = slot_views * resolution_weight(ext, config.resolution_px)
    info = orientation_information(R[:, :, None], t[:, None, None], pts, T_w_c[None, None], K[None, None],
                                   slot_views, config.edge_sigma_px)
    info_R = info.sum(axis=2) + config.prior_R
    return SceneBelief(np.array([o.id for o in objects]), t, info_t, R, w, info_R)


@dataclass(frozen=True)
class PredictedEntropy:
    """Entropies (nats) of every part after adding each candidate view: ``(N, M)`` each."""

    h_t: np.ndarray
    """Translation differential entropy (``equ_cov_trans_nbv`` then ``equ_trans_entropy``)."""
    h_phi: np.ndarray
    """Orientation mixture upper bound (``equ_cov_rot_nbv`` then ``equ_gmm_entropy``)."""
    h_6d: np.ndarray
    """``g_t h_t + g_φ h_φ``."""


def current_entropy(belief: SceneBelief, config: InformationConfig = InformationConfig()) -> PredictedEntropy:
    """Entropies ``(1, M)`` of the belief itself (no new view)."""
    h_t = entropy_from_information(belief.info_t)
    h_phi = gmm_entropy_upper_bound(belief.w, entropy_from_information(belief.info_R))
    return PredictedEntropy(h_t[None], h_phi[None], pose_entropy(h_t, h_phi, config.g_t, config.g_phi)[None])


def predict_entropy(belief: SceneBelief, T_w_c: np.ndarray, K: np.ndarray, edges: EdgePoints,
                    config: InformationConfig = InformationConfig(), visib: np.ndarray | None = None
                    ) -> PredictedEntropy:
    """Predicted entropies after each candidate view ``T_w_c (N, 4, 4)`` (``K (3, 3)`` or ``(N, 3, 3)``).

    ``visib (N, M)``: predicted visible fraction of each part from each candidate; ``None`` assumes
    full visibility (the paper: measurement quality constant over candidates). A part projecting
    outside the image (``2·(cx, cy) + 1`` wide) gains nothing from that candidate.
    """
    T_w_c = np.asarray(T_w_c, float).reshape(-1, 4, 4)
    N, M = len(T_w_c), len(belief)
    K = np.broadcast_to(np.asarray(K, float), (N, 3, 3))
    if visib is not None:
        visib = np.asarray(visib, float)
        if visib.shape != (N, M):
            raise InputError(f"visib must have shape ({N}, {M}), got {visib.shape}")
    if M == 0:
        z = np.zeros((N, 0))
        return PredictedEntropy(z, z, z)
    # in-image test of the centre: a part outside the frame is not measured at all
    R_c_w, t_c_w = _cams(T_w_c)
    p_c = (R_c_w[:, None] @ belief.t[None, :, :, None])[..., 0] + t_c_w[:, None]       # (N, M, 3)
    z = p_c[..., 2]
    uv = (K[:, None, :2] @ p_c[..., None])[..., 0] / np.where(z > _Z_MIN, z, 1.0)[..., None]
    size = 2.0 * K[:, None, :2, 2] + 1.0
    seen = (z > _Z_MIN) & np.all((uv >= -0.5) & (uv <= size - 0.5), axis=-1)
    wgt = seen.astype(float)
    if config.reference_depth_m is not None:
        wgt = wgt * (np.maximum(z, _Z_MIN) / config.reference_depth_m) ** 2
    if visib is not None:
        wgt = wgt * np.where(visib >= config.min_intensity, np.clip(visib, 0.0, 1.0), 0.0)

    d = _dirs_to_cameras(belief.R[None], belief.t[None, :, None], T_w_c[:, None, None])   # (N, M, C, 3)
    pts = edges.select(d)                                                                  # (N, M, C, P, 3)
    wgt_c = np.broadcast_to(wgt[..., None], d.shape[:-1])                                  # (N, M, C)
    if config.resolution_px is not None:
        res = resolution_weight(image_extent_px(belief.R[None], belief.t[None, :, None], pts, T_w_c[:, None, None],
                                                K[:, None, None]), config.resolution_px)
        wgt_c = wgt_c * res
        # the centre: at the components' weighted image size
        wsum = np.maximum(belief.w.sum(axis=-1), 1e-12)
        wgt = wgt * (res * belief.w[None]).sum(axis=-1) / wsum[None]

    Jp, front = project_jacobian_batch(K[:, None], p_c)
    Jt = Jp @ R_c_w[:, None]
    I_t = np.swapaxes(Jt, -1, -2) @ Jt * (wgt * front / config.sigma_px**2)[..., None, None]
    h_t = entropy_from_information(belief.info_t[None] + I_t)

    I_R = orientation_information(belief.R[None], belief.t[None, :, None], pts, T_w_c[:, None, None],
                                  K[:, None, None], wgt_c, config.edge_sigma_px)
    h_c = entropy_from_information(belief.info_R[None] + I_R)
    h_phi = gmm_entropy_upper_bound(np.broadcast_to(belief.w, h_c.shape), h_c)
    return PredictedEntropy(h_t, h_phi, pose_entropy(h_t, h_phi, config.g_t, config.g_phi))
