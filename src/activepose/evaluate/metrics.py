"""Pose accuracy: ADD* and (5 mm, 10°) over the symmetric ground-truth set, scene-level matching (paper §5.4).

For a symmetry ``(S_k, o_k)`` of the part (``x ↦ S_k x + o_k`` maps it onto itself) the ground truth
``(R, t)`` has the equivalent ``(R S_k, t + R o_k)``; the paper's formula is the ``o_k = 0`` case
(axes through the origin, the BOP convention), which the ``offsets`` default reproduces.

* ``ADD* = min_k mean_x ‖(R_e x + t_e) - (R_gt,k x + t_gt,k)‖`` (metres). Unlike ADD-S (BOP's ``adi``,
  nearest-neighbour matching) it compares corresponding points, so a pose that is wrong but happens to
  overlap the surface is not forgiven. A pose is correct below 10 % of the diameter.
* (5 mm, 10°): correct if, for at least one ``k``, the rotation error to ``R_gt,k`` is below 10° *and*
  the translation error to ``t_gt,k`` below 5 mm.

Scene evaluation matches estimates to ground truth one-to-one (Hungarian assignment on ADD*), and
counts only ground-truth instances whose visible fraction exceeds 0.75 in the views used.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from activepose.errors import InputError
from activepose.geometry import so3

__all__ = [
    "add_star",
    "within_5mm_10deg",
    "symmetric_errors",
    "EvalConfig",
    "SceneEvaluation",
    "match_estimates",
    "evaluate_scene",
]


def _sym_set(symmetries, offsets) -> tuple[np.ndarray, np.ndarray]:
    S = np.asarray(getattr(symmetries, "symmetries", symmetries), dtype=float)
    if offsets is None:
        offsets = getattr(symmetries, "symmetry_offsets", None)
    if S.ndim == 2:
        S = S[None]
    if S.ndim != 3 or S.shape[1:] != (3, 3) or len(S) == 0:
        raise InputError(f"symmetries must have shape (S, 3, 3), got {S.shape}")
    so3.check_rotation(S, "symmetries")
    o = np.zeros((len(S), 3)) if offsets is None else np.asarray(offsets, dtype=float)
    if o.shape != (len(S), 3):
        raise InputError(f"offsets must have shape ({len(S)}, 3) to match symmetries {S.shape}, got {o.shape}")
    return S, o


def _pose_args(R_est, t_est, R_gt, t_gt):
    R_est, t_est, R_gt, t_gt = (np.asarray(a, dtype=float) for a in (R_est, t_est, R_gt, t_gt))
    for name, R in (("R_est", R_est), ("R_gt", R_gt)):
        so3.check_rotation(R, name, atol=1e-4)
    for name, t in (("t_est", t_est), ("t_gt", t_gt)):
        if t.ndim < 1 or t.shape[-1] != 3:
            raise InputError(f"{name} must have shape (..., 3), got {t.shape}")
        if not np.all(np.isfinite(t)):
            raise InputError(f"{name} (shape {t.shape}) contains NaN or infinite values")
    return R_est, t_est, R_gt, t_gt


def add_star(R_est, t_est, R_gt, t_gt, points, symmetries, offsets=None) -> float | np.ndarray:
    """ADD* (metres): mean point distance to the closest symmetric equivalent of the ground truth.

    ``R_est, R_gt (..., 3, 3)`` and ``t_est, t_gt (..., 3)`` broadcast; ``points (N, 3)`` model points (m);
    ``symmetries (S, 3, 3)`` (or an ``ObjectModel``, which also supplies ``offsets (S, 3)``). Returns a
    float for single poses, an array of the broadcast shape otherwise.
    """
    R_est, t_est, R_gt, t_gt = _pose_args(R_est, t_est, R_gt, t_gt)
    S, o = _sym_set(symmetries, offsets)
    x = np.asarray(points, dtype=float)
    if x.ndim != 2 or x.shape[1] != 3 or len(x) == 0:
        raise InputError(f"points must have shape (N, 3), got {x.shape}")
    # Both poses act on x; compare in the ground-truth object frame, where one inverse suffices:
    # R_gtᵀ((R_e x + t_e) - (R_gt (S x + o) + t_gt)) = A x + b - (S x + o).
    A = np.swapaxes(R_gt, -1, -2) @ R_est
    b = np.einsum("...ji,...j->...i", R_gt, t_est - t_gt)
    shape = np.broadcast_shapes(A.shape[:-2], b.shape[:-1])
    A = np.broadcast_to(A, shape + (3, 3)).reshape(-1, 3, 3)
    b = np.broadcast_to(b, shape + (3,)).reshape(-1, 3)
    sym = np.einsum("sij,nj->sni", S, x) + o[:, None, :]  # (S, N, 3)
    out = np.empty(len(A))
    chunk = max(1, 2_000_000 // (len(S) * len(x)))  # bounds the (chunk, S, N, 3) difference block
    for i in range(0, len(A), chunk):
        est = np.einsum("bij,nj->bni", A[i : i + chunk], x) + b[i : i + chunk, None, :]  # (B, N, 3)
        d = np.linalg.norm(est[:, None] - sym[None], axis=-1).mean(axis=-1)  # (B, S)
        out[i : i + chunk] = d.min(axis=-1)
    out = out.reshape(shape)
    return float(out) if out.ndim == 0 else out


def symmetric_errors(R_est, t_est, R_gt, t_gt, symmetries, offsets=None) -> tuple[np.ndarray, np.ndarray]:
    """Rotation error (rad) and translation error (m) to every symmetric equivalent: two ``(..., S)`` arrays."""
    R_est, t_est, R_gt, t_gt = _pose_args(R_est, t_est, R_gt, t_gt)
    S, o = _sym_set(symmetries, offsets)
    R_k = R_gt[..., None, :, :] @ S
    t_k = t_gt[..., None, :] + np.einsum("...ij,sj->...si", R_gt, o)
    re = so3.angle_between(R_est[..., None, :, :], R_k)
    te = np.linalg.norm(t_est[..., None, :] - t_k, axis=-1)
    return re, te


def within_5mm_10deg(R_est, t_est, R_gt, t_gt, symmetries=None, *more, offsets=None,
                     t_thresh_m: float = 0.005, r_thresh_deg: float = 10.0) -> bool | np.ndarray:
    """(5 mm, 10°): both errors below threshold for at least one symmetric equivalent of the ground truth.

    ``within_5mm_10deg(R_est, t_est, R_gt, t_gt, symmetries)``; the argument list of :func:`add_star`,
    ``(R_est, t_est, R_gt, t_gt, points, symmetries)``, is accepted too (the points are not needed).
    ``symmetries`` ``None`` means none (identity only). Batched like :func:`add_star`.
    """
    if more:
        if len(more) != 1:
            raise TypeError("within_5mm_10deg takes (R_est, t_est, R_gt, t_gt, symmetries) "
                            "or (R_est, t_est, R_gt, t_gt, points, symmetries)")
        symmetries = more[0]
    if symmetries is None:
        symmetries = np.eye(3)[None]
    re, te = symmetric_errors(R_est, t_est, R_gt, t_gt, symmetries, offsets)
    ok = np.any((re < np.radians(r_thresh_deg)) & (te < t_thresh_m), axis=-1)
    return bool(ok) if ok.ndim == 0 else ok


# ---------------------------------------------------------------------------- scenes


@dataclass(frozen=True)
class EvalConfig:
    """Thresholds of a scene evaluation."""

    add_fraction: float = 0.1
    """ADD* below this fraction of the diameter is correct."""
    t_thresh_m: float = 0.005
    """Translation threshold of the (5 mm, 10°) metric (m)."""
    r_thresh_deg: float = 10.0
    """Rotation threshold of the (5 mm, 10°) metric (degrees)."""
    min_visib: float = 0.75
    """Ground truth counts only where its visible fraction exceeds this."""
    match_cap: float = 1.0
    """Estimate and ground truth are never matched when ADD* exceeds this many diameters
    (such an estimate is a false positive, that ground truth undetected)."""
    per_view: bool = True
    """Count one trial per (view, ground truth) with enough visibility, as BOP does per image;
    False: one per ground-truth instance visible enough in at least one view."""


@dataclass(frozen=True)
class SceneEvaluation:
    """Accuracy of the estimates of one scene."""

    gt_counted: np.ndarray
    """``(G,)`` trials each ground-truth instance counts for (views with visibility > min_visib, or 0/1)."""
    match: np.ndarray
    """``(G,)`` index of the estimate matched to each ground truth, -1 if none."""
    add_err: np.ndarray
    """``(G,)`` ADD* (m) of the matched estimate, NaN if none."""
    add_ok: np.ndarray
    """``(G,)`` ADD* below the threshold."""
    strict_ok: np.ndarray
    """``(G,)`` within (5 mm, 10°)."""
    n_estimates: int
    """Number of estimates."""
    n_false: int
    """Estimates matched to no ground truth at all (visible enough or not)."""
    false_est: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    """``(E,)`` which estimates are false: matched to no ground truth within the cap (a wrong pairing of
    identical parts, a second estimate of one part, or a detection of nothing)."""

    @property
    def n_trials(self) -> int:
        return int(self.gt_counted.sum())

    def _rate(self, ok: np.ndarray) -> float:
        n = self.gt_counted.sum()
        return float((self.gt_counted * ok).sum() / n) if n else float("nan")

    @property
    def add_rate(self) -> float:
        """Share of counted trials with ADD* correct."""
        return self._rate(self.add_ok)

    @property
    def strict_rate(self) -> float:
        """Share of counted trials within (5 mm, 10°)."""
        return self._rate(self.strict_ok)

    @property
    def detection_rate(self) -> float:
        """Share of counted trials whose ground truth has a matched estimate."""
        return self._rate(self.match >= 0)


def match_estimates(R_est, t_est, R_gt, t_gt, points, symmetries, diameter: float, offsets=None,
                    cap: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one matching of ``E`` estimates to ``G`` ground truths minimising the summed ADD*, capped:
    a ground truth left unmatched costs ``cap · diameter``, and pairs with ADD* above it are never matched.

    ``R (E|G, 3, 3)``, ``t (E|G, 3)``.
    Returns ``match (G,)`` (estimate index or -1) and the ADD* matrix ``(E, G)`` (``inf`` for pairs
    that cannot be within the cap).
    """
    R_est = np.asarray(R_est, dtype=float).reshape(-1, 3, 3)
    t_est = np.asarray(t_est, dtype=float).reshape(-1, 3)
    G = len(np.asarray(R_gt).reshape(-1, 3, 3))
    match = np.full(G, -1)
    if len(R_est) == 0 or G == 0:
        return match, np.zeros((len(R_est), G))
    R_gt = np.asarray(R_gt, dtype=float).reshape(-1, 3, 3)
    t_gt = np.asarray(t_gt, dtype=float).reshape(-1, 3)
    limit = cap * diameter
    # ADD* is at least the distance between the two point-set centroids (Jensen), so most pairs of
    # a bin are ruled out without the (S, N) point comparison.
    S, o = _sym_set(symmetries, offsets)
    xbar = np.asarray(points, dtype=float).mean(axis=0)
    c_est = np.einsum("eij,j->ei", R_est, xbar) + t_est
    c_gt = np.einsum("gij,sj->gsi", R_gt, np.einsum("sij,j->si", S, xbar) + o) + t_gt[:, None]
    lower = np.linalg.norm(c_est[:, None, None] - c_gt[None], axis=-1).min(axis=-1)
    err = np.full((len(R_est), G), np.inf)
    e, g = np.nonzero(lower <= limit)
    if len(e):
        err[e, g] = add_star(R_est[e], t_est[e], R_gt[g], t_gt[g], points, symmetries, offsets)
    # Leaving a ground truth unmatched costs the cap, not a large constant: with a large constant
    # the assignment gives every ground truth some estimate within the cap if it can, and shifts a
    # chain of right matches onto neighbours to do so (a dense bin: three correct estimates of
    # touching parts counted wrong so that a missed part got a neighbour's estimate 39 mm away).
    rows, cols = linear_sum_assignment(np.minimum(err, limit))
    keep = err[rows, cols] < limit
    match[cols[keep]] = rows[keep]
    return match, err


def evaluate_scene(T_est, T_gt, points, symmetries, diameter: float, visib=None, offsets=None,
                   config: EvalConfig = EvalConfig()) -> SceneEvaluation:
    """ADD* and (5 mm, 10°) of world-frame estimates ``T_est (E, 4, 4)`` against ``T_gt (G, 4, 4)``.

    ``visib``: visible fractions ``(V, G)`` in the views used, or ``(G,)``; ``None`` counts every
    ground truth once. Metrics are frame-independent, so one world-frame matching serves every view.
    """
    T_est = np.asarray(T_est, dtype=float).reshape(-1, 4, 4)
    T_gt = np.asarray(T_gt, dtype=float).reshape(-1, 4, 4)
    G = len(T_gt)
    if visib is None:
        counted = np.ones(G)
    else:
        v = np.asarray(visib, dtype=float)
        v = v[None] if v.ndim == 1 else v
        if v.ndim != 2 or v.shape[1] != G:
            raise InputError(f"visib must have shape (V, {G}) or ({G},), got {np.shape(visib)}")
        ok = v > config.min_visib
        counted = ok.sum(axis=0).astype(float) if config.per_view else ok.any(axis=0).astype(float)
    match, err = match_estimates(T_est[:, :3, :3], T_est[:, :3, 3], T_gt[:, :3, :3], T_gt[:, :3, 3],
                                 points, symmetries, diameter, offsets, config.match_cap)
    has = match >= 0
    add_err = np.full(G, np.nan)
    add_err[has] = err[match[has], np.flatnonzero(has)]
    strict = np.zeros(G, dtype=bool)
    if has.any():
        e = match[has]
        strict[has] = within_5mm_10deg(T_est[e, :3, :3], T_est[e, :3, 3], T_gt[has, :3, :3], T_gt[has, :3, 3],
                                       symmetries, offsets=offsets, t_thresh_m=config.t_thresh_m,
                                       r_thresh_deg=config.r_thresh_deg)
    add_ok = has & (np.nan_to_num(add_err, nan=np.inf) < config.add_fraction * diameter)
    return SceneEvaluation(
        gt_counted=counted,
        match=match,
        add_err=add_err,
        add_ok=add_ok,
        strict_ok=strict,
        n_estimates=len(T_est),
        n_false=int(len(T_est) - has.sum()),
        false_est=~np.isin(np.arange(len(T_est)), match[has]),
    )
