"""Data association in a bin of identical parts: detections to objects, and new objects from several views.

* **To existing objects**: detection ``d`` of view ``k`` and object ``m`` are compared by the χ²(2)
  distance of ``u_d`` to the predicted centre, with the predicted covariance ``J Σ_t Jᵀ + Σ_u,d``.
  One-to-one by Hungarian assignment (``scipy.optimize.linear_sum_assignment``); pairs above the
  99 % gate are never matched.
* **New objects**: detections no object explains are pooled over views. Pairs of them in two views
  that satisfy the epipolar constraint (χ²(1) of the algebraic epipolar error, first-order
  propagated from both Σ_u) and triangulate in front of both cameras, with a usable angle between
  the rays and inside the workspace, become candidates. Each candidate gathers *support*: the best
  gated detection of every other view. Identical touching parts make two-view pairing ambiguous
  (the epipolar line of one part crosses its neighbours), so candidates seen in three or more
  views are preferred, greedily; two-view candidates are then settled per pair of views by Hungarian
  assignment. A candidate with support may take detections that a *young* object (two views
  only) holds: that object was probably a wrong pairing and is dissolved by the caller.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from activepose.errors import InputError

from .translation import (
    CHI2_1DOF_99,
    CHI2_2DOF_99,
    chi2_quantile_99,
    deletion_chi2,
    gauss_newton,
    innovation_chi2,
    triangulate_pairs,
)

__all__ = [
    "AssociationConfig",
    "Pool",
    "Hypothesis",
    "assign",
    "associate",
    "fundamental_matrix",
    "epipolar_chi2",
    "propose_objects",
]

CHI2_3DOF_99 = 11.344866730144373  # scipy.stats.chi2.ppf(0.99, 3)


@dataclass(frozen=True)
class AssociationConfig:
    """Gates and limits of association and object creation."""

    gate: float = CHI2_2DOF_99
    """χ²(2) gate of a detection against an object's predicted centre (99 %)."""
    epipolar_gate: float = CHI2_1DOF_99
    """χ²(1) gate of the epipolar error of a pair of detections (99 %)."""
    min_angle_deg: float = 2.0
    """Smallest angle between the two rays that start an object: below it depth is too uncertain."""
    workspace: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None
    """World-frame box ``((x0, y0, z0), (x1, y1, z1))`` (m) new objects must lie in, e.g. the bin
    with a margin. It shortens the stretch of each epipolar line that can hold a partner, the main
    defence against wrong pairings among identical parts. ``None``: anywhere in front of the cameras."""
    duplicate_gate: float = CHI2_3DOF_99
    """A new object closer than this χ²(3) to an existing one is a duplicate and not created."""
    pool_views: int = 16
    """New objects are made from the detections of the last this many views only: every pool detection is paired
    with every other by the epipolar test, so an unbounded pool makes each view of a long session dearer than the
    last; a part unexplained for this many views is one the views since did not find."""
    retire_support: float = 0.2
    """An object detected in fewer than this share of the views it projects into, once they number
    ``retire_after``, is dissolved and its pairs of detections may not start an object again: a wrong pairing of
    identical parts (a "ghost") that a long session would otherwise keep, refine and report in every view."""
    retire_after: int = 16
    """Views an object must have projected into (detected or not) before ``retire_support`` can dissolve it: more
    than a bin estimate of 8 views gives any object, so only long sessions retire."""

    def __post_init__(self):
        if isinstance(self.pool_views, bool) or not isinstance(self.pool_views, int) or self.pool_views < 2:
            raise InputError(f"pool_views must be a whole number >= 2, got {self.pool_views!r}")
        if not 0.0 <= self.retire_support <= 1.0:  # also refuses NaN
            raise InputError(f"retire_support must be in [0, 1], got {self.retire_support}")
        if isinstance(self.retire_after, bool) or not isinstance(self.retire_after, int) or self.retire_after < 1:
            raise InputError(f"retire_after must be a whole number >= 1, got {self.retire_after!r}")
        for name in ("gate", "epipolar_gate", "duplicate_gate"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise InputError(f"{name} must be a positive number, got {v}")
        if not 0.0 <= self.min_angle_deg < 90.0:
            raise InputError(f"min_angle_deg must be in [0, 90), got {self.min_angle_deg}")
        if self.workspace is not None:
            lo, hi = (np.asarray(b, dtype=float) for b in self.workspace)
            if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
                raise InputError(
                    f"workspace must be ((x0, y0, z0), (x1, y1, z1)) with x0 < x1 ..., got {self.workspace}"
                )


def assign(cost: np.ndarray, gate: float) -> tuple[np.ndarray, np.ndarray]:
    """Hungarian assignment on ``cost (R, C)`` keeping pairs below ``gate``: ``(rows, cols)``.

    Entries at or above the gate (or not finite) are replaced by a common large value so that they
    never displace an admissible pair, then dropped from the result.
    """
    cost = np.asarray(cost, dtype=float)
    if cost.size == 0:
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    ok = np.isfinite(cost) & (cost < gate)
    if not ok.any():
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    big = 1e3 * (np.abs(cost[ok]).max() + 1.0) * max(cost.shape)  # outweighs any admissible assignment
    r, c = linear_sum_assignment(np.where(ok, cost, big))
    keep = ok[r, c]
    return r[keep], c[keep]


def associate(
    t: np.ndarray,
    cov_t: np.ndarray,
    u: np.ndarray,
    cov_u: np.ndarray,
    R_c_w: np.ndarray,
    t_c_w: np.ndarray,
    K: np.ndarray,
    gate: float = CHI2_2DOF_99,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Match detections ``u (D, 2)``, ``cov_u (D, 2, 2)`` of one camera to objects ``t (M, 3)``, ``cov_t (M, 3, 3)``.

    Returns object indices, detection indices (one-to-one, χ² below ``gate``) and the χ² matrix ``(M, D)``.
    """
    if len(t) == 0 or len(u) == 0:
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int), np.zeros((len(t), len(u)))
    d2 = innovation_chi2(t, cov_t, u, cov_u, R_c_w, t_c_w, K)
    m, d = assign(d2, gate)
    return m, d, d2


def fundamental_matrix(T_w_a: np.ndarray, K_a: np.ndarray, T_w_b: np.ndarray, K_b: np.ndarray) -> np.ndarray:
    """``F (3, 3)`` with ``x_bᵀ F x_a = 0`` for homogeneous pixels of one point seen by cameras ``a`` and ``b``."""
    T_b_a = np.linalg.inv(T_w_b) @ T_w_a
    R, t = T_b_a[:3, :3], T_b_a[:3, 3]
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    return np.linalg.inv(K_b).T @ tx @ R @ np.linalg.inv(K_a)


def epipolar_chi2(u_a, cov_a, u_b, cov_b, F) -> np.ndarray:
    """χ²(1) of every pair: ``e² / var(e)``, ``e = x_bᵀ F x_a``, ``(A, B)`` for ``u_a (A, 2)``, ``u_b (B, 2)``.

    ``var(e) = g_aᵀ Σ_a g_a + g_bᵀ Σ_b g_b`` with the gradients ``g_a = (Fᵀ x_b)[:2]``, ``g_b = (F x_a)[:2]``.
    """
    xa = np.c_[u_a, np.ones(len(u_a))]
    xb = np.c_[u_b, np.ones(len(u_b))]
    la = xa @ F.T                       # (A, 3) epipolar lines in b
    lb = xb @ F                         # (B, 3) epipolar lines in a
    e = xb @ la.T                       # (B, A)
    ga = lb[:, :2]                      # (B, 2): gradient w.r.t. u_a for each b
    gb = la[:, :2]                      # (A, 2): gradient w.r.t. u_b for each a
    va = np.einsum("bi,aij,bj->ab", ga, cov_a, ga)
    vb = np.einsum("ai,bij,aj->ab", gb, cov_b, gb)
    return e.T**2 / (va + vb)


# ---------------------------------------------------------------------------- new objects


@dataclass(frozen=True)
class Pool:
    """Detections available to start objects, flattened over views."""

    view: np.ndarray
    """``(N,)`` view index of each detection."""
    det: np.ndarray
    """``(N,)`` index of the detection within its view."""
    u: np.ndarray
    """``(N, 2)`` centres (px)."""
    cov: np.ndarray
    """``(N, 2, 2)`` centre covariances (px²)."""
    fresh: np.ndarray
    """``(N,)`` not yet tried against the rest of the pool: every candidate pair has a fresh member."""
    owner: np.ndarray
    """``(N,)`` -1 for unexplained detections, else the id of the young object holding it."""
    forbidden: frozenset = frozenset()
    """``(view_a, det_a, view_b, det_b)`` (``view_a < view_b``) pairs that may not start an object (a
    pairing already found inconsistent, e.g. by its two orientations)."""


@dataclass(frozen=True)
class Hypothesis:
    """A proposed new object."""

    views: np.ndarray
    """``(n,)`` views of its detections, ascending."""
    dets: np.ndarray
    """``(n,)`` detection index in each of those views."""
    pool_index: np.ndarray
    """``(n,)`` rows of the :class:`Pool` used."""
    t_w_o: np.ndarray
    """``(3,)`` Gauss-Newton estimate over its detections."""
    H: np.ndarray
    """``(3, 3)`` information matrix at ``t_w_o``."""
    cost: float
    """Weighted squared reprojection error."""
    steals: tuple[int, ...]
    """Young objects holding some of its detections (to be dissolved if accepted)."""


def _in_workspace(t: np.ndarray, workspace) -> np.ndarray:
    if workspace is None:
        return np.ones(len(t), dtype=bool)
    lo, hi = (np.asarray(b, dtype=float) for b in workspace)
    return np.all((t >= lo) & (t <= hi), axis=1)


def propose_objects(
    pool: Pool,
    T_w_c: np.ndarray,
    R_c_w: np.ndarray,
    t_c_w: np.ndarray,
    K: np.ndarray,
    config: AssociationConfig = AssociationConfig(),
) -> list[Hypothesis]:
    """New objects from the pool, disjoint in their detections, best first.

    Cameras are ``T_w_c (V, 4, 4)`` with ``R_c_w, t_c_w, K`` derived (``(V, 3, 3)``, ``(V, 3)``,
    ``(V, 3, 3)``); pool views index them. A candidate pair has a fresh unexplained member and a
    partner that is unexplained (or, for candidates that find support, held by a young object).
    """
    N = len(pool.view)
    if N < 2:
        return []
    pending = pool.owner < 0
    starter = pool.fresh & pending

    # -- candidate pairs by the epipolar constraint, per pair of views
    pa, pb = [], []
    views = np.unique(pool.view)
    for i, va in enumerate(views):
        ia = np.flatnonzero(pool.view == va)
        for vb in views[i + 1:]:
            ib = np.flatnonzero(pool.view == vb)
            eligible = starter[ia][:, None] | starter[ib][None, :]
            if not eligible.any():
                continue
            F = fundamental_matrix(T_w_c[va], K[va], T_w_c[vb], K[vb])
            d2 = epipolar_chi2(pool.u[ia], pool.cov[ia], pool.u[ib], pool.cov[ib], F)
            a, b = np.nonzero(eligible & (d2 < config.epipolar_gate))
            pa.append(ia[a])
            pb.append(ib[b])
    if not pa:
        return []
    pa, pb = np.concatenate(pa), np.concatenate(pb)
    if pool.forbidden and len(pa):
        keys = zip(pool.view[pa].tolist(), pool.det[pa].tolist(), pool.view[pb].tolist(), pool.det[pb].tolist(),
                   strict=True)
        allowed = np.array([k not in pool.forbidden for k in keys], dtype=bool)
        pa, pb = pa[allowed], pb[allowed]
    if len(pa) == 0:
        return []
    va, vb = pool.view[pa], pool.view[pb]
    t0, angle, ok = triangulate_pairs(pool.u[pa], T_w_c[va], K[va], pool.u[pb], T_w_c[vb], K[vb])
    ok &= (angle >= config.min_angle_deg) & _in_workspace(t0, config.workspace)
    pa, pb, va, vb, t0 = pa[ok], pb[ok], va[ok], vb[ok], t0[ok]
    P = len(pa)
    if P == 0:
        return []

    # -- two-view fits, over the pool's views only: a long session's older views would make every fit cost more
    col = np.searchsorted(views, pool.view)  # each pool row's column
    Rp, tp, Kp = R_c_w[views], t_c_w[views], K[views]
    ca, cb = col[pa], col[pb]
    sel = np.zeros((P, len(views)), dtype=int) - 1      # pool row per (candidate, pool view)
    sel[np.arange(P), ca] = pa
    sel[np.arange(P), cb] = pb
    t, H, cost, ok = _fit(t0, sel, pool, Rp, tp, Kp)

    # -- support from the other views: the best gated detection of each
    cov_t = np.linalg.inv(np.where(ok[:, None, None], H, np.eye(3)))
    d2_all = np.full((P, N), np.inf)
    for w in views:
        rows = np.flatnonzero(pool.view == w)
        d2_all[:, rows] = innovation_chi2(t, cov_t, pool.u[rows], pool.cov[rows], R_c_w[w], t_c_w[w], K[w])
    d2_all[~ok] = np.inf
    support = sel.copy()
    for j, w in enumerate(views):
        rows = np.flatnonzero(pool.view == w)
        d = d2_all[:, rows]
        k = np.argmin(d, axis=1)
        good = (d[np.arange(P), k] < config.gate) & (sel[:, j] < 0)
        support[good, j] = rows[k[good]]
    n_views = (support >= 0).sum(axis=1)
    grown = n_views > 2
    if grown.any():
        t2, H2, cost2, ok2 = _fit(t[grown], support[grown], pool, Rp, tp, Kp)
        # Drop support that fails against the others, once, then require a consistent whole.
        valid = support[grown] >= 0
        d2 = _deletion(t2, H2, support[grown], pool, Rp, tp, Kp)
        bad = valid & (d2 > config.gate)
        bad[np.arange(len(bad)), ca[grown]] = False  # the pair itself stays; the whole is judged below
        bad[np.arange(len(bad)), cb[grown]] = False
        if bad.any():
            sup = support[grown]
            sup[bad] = -1
            support[grown] = sup
            t2, H2, cost2, ok2 = _fit(t2, sup, pool, Rp, tp, Kp)
        t[grown], H[grown], cost[grown], ok[grown] = t2, H2, cost2, ok[grown] & ok2
        n_views = (support >= 0).sum(axis=1)
    dof = 2 * n_views - 3
    consistent = ok & (cost <= chi2_quantile_99(dof))
    used_owned = np.array([np.any(pool.owner[support[p][support[p] >= 0]] >= 0) for p in range(P)])
    # Two-view candidates may not take detections from objects: nothing outweighs the holder then.
    consistent &= (n_views >= 3) | ~used_owned

    # -- selection: most views first, then lowest cost per degree of freedom
    out: list[Hypothesis] = []
    taken = np.zeros(N, dtype=bool)
    multi = np.flatnonzero(consistent & (n_views >= 3))
    multi = multi[np.lexsort((cost[multi] / dof[multi], -n_views[multi]))]
    for p in multi:
        rows = support[p][support[p] >= 0]
        if taken[rows].any():
            continue
        taken[rows] = True
        out.append(_hypothesis(p, support, t, H, cost, pool))
    two = np.flatnonzero(consistent & (n_views == 2))
    two = two[~(taken[pa[two]] | taken[pb[two]])]
    if len(two):
        pairs = np.unique(np.c_[va[two], vb[two]], axis=0)
        for a_view, b_view in pairs[np.lexsort((pairs[:, 0], -pairs[:, 1]))]:  # newest views first
            c = two[(va[two] == a_view) & (vb[two] == b_view)]
            c = c[~(taken[pa[c]] | taken[pb[c]])]
            if len(c) == 0:
                continue
            ra, ia = np.unique(pa[c], return_inverse=True)
            rb, ib = np.unique(pb[c], return_inverse=True)
            M = np.full((len(ra), len(rb)), np.inf)
            M[ia, ib] = cost[c]
            idx = np.full((len(ra), len(rb)), -1)
            idx[ia, ib] = c
            r, s = assign(M, np.inf)
            for i, j in zip(r, s, strict=True):
                p = idx[i, j]
                taken[[pa[p], pb[p]]] = True
                out.append(_hypothesis(p, support, t, H, cost, pool))
    return out


def _fit(t0, sel, pool: Pool, R_c_w, t_c_w, K):
    valid = sel >= 0
    rows = np.where(valid, sel, 0)
    u = pool.u[rows]
    W = np.linalg.inv(pool.cov[rows])
    t, H, cost, _it, ok = gauss_newton(t0, u, W, valid, R_c_w, t_c_w, K, max_iter=10)
    return t, H, cost, ok


def _deletion(t, H, sel, pool: Pool, R_c_w, t_c_w, K):
    valid = sel >= 0
    rows = np.where(valid, sel, 0)
    cov = pool.cov[rows]
    return deletion_chi2(t, H, pool.u[rows], np.linalg.inv(cov), cov, valid, R_c_w, t_c_w, K)


def _hypothesis(p, support, t, H, cost, pool: Pool) -> Hypothesis:
    rows = support[p][support[p] >= 0]
    order = np.argsort(pool.view[rows])
    rows = rows[order]
    owners = pool.owner[rows]
    return Hypothesis(
        views=pool.view[rows].copy(),
        dets=pool.det[rows].copy(),
        pool_index=rows,
        t_w_o=t[p].copy(),
        H=H[p].copy(),
        cost=float(cost[p]),
        steals=tuple(sorted({int(o) for o in owners if o >= 0})),
    )
