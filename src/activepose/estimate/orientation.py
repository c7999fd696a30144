"""Object orientation from per-view measurements: symmetry-aware max-mixture on SO(3) (paper §3.3).

A measurement ``R_c_o,k`` with camera pose ``T_w_c,k`` is kept in the world frame as
``M_k = R_w_c,k R_c_o,k`` (a direct, noisy reading of ``R_w_o``). Its symmetric equivalents are
``M_k S_j`` for the object's symmetry rotations ``S_j`` (``R_c_o S_j`` renders the same image).

* Residual (``rot_residual``, ``equ_derivation``): ``r_k = log(M̄_kᵀ R_w_o)`` with ``M̄_k = M_k S_j*``,
  ``j*`` the equivalent closest to the current ``R_w_o`` (``equ6``), chosen anew at every
  Gauss-Newton iteration.
* Left perturbation ``R_w_o ← exp(δ) R_w_o``: ``r_k(δ) ≈ r_k + J_r⁻¹(r_k) R_w_oᵀ δ`` (``equ_jac_orien``).
* Gauss-Newton (``equ11``) with ``Λ_k = score_k · I`` (divided by σ² when a measurement σ is given);
  the component covariance is ``(Σ J_kᵀ Λ_k J_k)⁻¹`` in the world-frame tangent at ``R_w_o``:
  ``R = exp(ε) R_w_o``, ``ε ~ N(0, cov)``.
* Max-mixture (``max_mix_equ``): a new measurement goes to the component with the smallest
  symmetric angle if that angle is below the gate (30°); otherwise it opens a new component.
  Selection is not permanent: after each update the measurements of the touched object are
  re-evaluated and move to a strictly closer component within the gate; components that end up
  within half the gate of each other are merged. Weights ``w_i = c_i / Σ c`` with ``c_i`` the
  summed scores of component ``i``.
* Where symmetry elements are close (a 12-fold axis puts equivalents 30° apart), the per-measurement
  choice of equivalent makes a component's cost multi-modal; its Gauss-Newton then also starts from
  every member measurement (one batched call) and keeps the lowest cost.

:class:`MixtureBank` holds the mixtures of many objects in flat arrays so that one scene update is
a handful of batched numpy calls; :class:`OrientationMixture` is the one-object interface of
DESIGN §5 under the same rules, with compiled kernels and what it learnt kept between calls: a
call costs the same whatever the number of components, plus one pass over the members of the
component it refits (``_ReferenceMixture``, the interface on a one-object bank as it used to be,
is the reference it is tested against).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from activepose.errors import InputError
from activepose.geometry import se3, so3

from .translation import differential_entropy

__all__ = [
    "Component",
    "OrientationMixture",
    "MixtureBank",
    "check_symmetries",
    "symmetric_residual",
    "symmetric_angle",
    "orientation_jacobian",
    "gauss_newton_orientation",
    "mixture_entropy_upper_bound",
]

_LOG = logging.getLogger(__name__)


# ---------------------------------------------------------------------------- pure functions


def check_symmetries(symmetries) -> np.ndarray:
    """Symmetry rotations ``(S, 3, 3)`` from an array or anything with ``.symmetries`` (an ``ObjectModel``).

    The identity is put first (added if missing): the measurement itself is always a candidate.
    Symmetries are taken as rotations about axes through the object origin (BOP's usual case and
    every built-in part's); a model whose ``symmetry_offsets`` are not zero gets a warning, since its
    origin, whose 2D projection the translation uses, then moves between equivalent poses.
    """
    offsets = getattr(symmetries, "symmetry_offsets", None)
    if offsets is not None and len(offsets) and np.abs(offsets).max() > 1e-6:
        _LOG.warning("symmetry axes do not pass through the object origin (largest offset %.2f mm): equivalent "
                     "poses have different origins, which the estimator does not model", 1e3 * np.abs(offsets).max())
    S = getattr(symmetries, "symmetries", symmetries)
    S = np.asarray(S, dtype=float)
    if S.ndim == 2:
        S = S[None]
    if S.ndim != 3 or S.shape[1:] != (3, 3) or len(S) == 0:
        raise InputError(f"symmetries must have shape (S, 3, 3), got {S.shape}")
    so3.check_rotation(S, "symmetries")
    is_id = np.all(np.abs(S - np.eye(3)) < 1e-9, axis=(1, 2))
    if not is_id.any():
        S = np.concatenate([np.eye(3)[None], S])
    elif not is_id[0]:
        S = np.concatenate([S[is_id][:1], S[~is_id]])
    return np.ascontiguousarray(S)


def symmetric_residual(R: np.ndarray, M: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Residual ``log((M S_j*)ᵀ R) (..., 3)`` and ``j* (...)``, the symmetric equivalent of ``M`` closest to ``R``.

    ``R`` and ``M`` broadcast ``(..., 3, 3)``; ``S (S, 3, 3)``. The closest equivalent maximises
    ``tr(S_jᵀ Mᵀ R)`` (the geodesic angle is monotone in the trace), one contraction for all ``j``.
    """
    A = np.swapaxes(M, -1, -2) @ R
    j = np.argmax(np.einsum("sab,...ab->...s", S, A), axis=-1)
    E = np.swapaxes(S[j], -1, -2) @ A
    return so3.log(E), j


def symmetric_angle(R: np.ndarray, M: np.ndarray, S: np.ndarray) -> np.ndarray:
    """Smallest geodesic angle (rad) between ``R`` and the equivalents ``M S_j``; broadcasts ``(..., 3, 3)``."""
    A = np.swapaxes(M, -1, -2) @ R
    tr = np.einsum("sab,...ab->...s", S, A).max(axis=-1)
    # arccos is coarse near 0, but angles here are compared with a gate of tens of degrees.
    return np.arccos(np.clip(0.5 * (tr - 1.0), -1.0, 1.0))


def orientation_jacobian(r: np.ndarray, R_w_o: np.ndarray) -> np.ndarray:
    """``∂r/∂δ = J_r⁻¹(r) R_w_oᵀ (..., 3, 3)`` for the left perturbation ``exp(δ) R_w_o`` (``equ_jac_orien``)."""
    return so3.right_jacobian_inv(r) @ np.swapaxes(R_w_o, -1, -2)


def gauss_newton_orientation(
    R0: np.ndarray,
    M: np.ndarray,
    w: np.ndarray,
    S: np.ndarray,
    max_iter: int = 20,
    tol: float = 1e-7,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Gauss-Newton on SO(3) for ``B`` components at once (paper ``equ11``).

    Args:
        R0: ``(B, 3, 3)`` starting rotations ``R_w_o``.
        M: ``(B, N, 3, 3)`` world-frame measurements ``R_w_c R_c_o``.
        w: ``(B, N)`` scalar weights (``Λ = w I``); 0 leaves a measurement out.
        S: ``(S, 3, 3)`` symmetry rotations, re-selected per measurement at every iteration (``equ6``).

    Returns:
        ``R (B, 3, 3)``, information ``Σ w JᵀJ (B, 3, 3)`` at ``R``, the cost ``Σ w |r|² (B,)`` there and
        the iteration count ``(B,)``.
    """
    R = np.array(R0, dtype=float, copy=True)
    B, N = w.shape
    active = w.sum(axis=1) > 0
    iters = np.zeros(B, dtype=int)

    def normal_equations(R):
        r, _j = symmetric_residual(R[:, None], M, S)
        J = orientation_jacobian(r, R[:, None])                   # (B, N, 3, 3)
        # Σ_n w_n J_nᵀ J_n as one (B, 3, 3N) @ (B, 3N, 3) product.
        Jw = np.swapaxes((J * w[..., None, None]).reshape(B, 3 * N, 3), -1, -2)
        cost = np.einsum("bn,bni,bni->b", w, r, r)
        return Jw @ J.reshape(B, 3 * N, 3), (Jw @ r.reshape(B, 3 * N, 1))[..., 0], cost

    H, g, cost = normal_equations(R)
    for _ in range(max_iter):
        if not np.any(active):
            break
        Hs = np.where(active[:, None, None], H, np.eye(3))
        delta = -np.linalg.solve(Hs, g[..., None])[..., 0]
        delta[~active] = 0.0
        R[active] = so3.exp(delta[active]) @ R[active]
        iters += active
        # After a step below tol, H and the cost are kept from the point before it (closer than tol):
        # one evaluation fewer per call, on a problem where numpy's call overhead is the cost.
        active &= np.linalg.norm(delta, axis=1) > tol
        if not np.any(active):
            break
        H_new, g_new, cost_new = normal_equations(R)
        H[active], g[active], cost[active] = H_new[active], g_new[active], cost_new[active]
    # Re-orthonormalise: repeated products drift from SO(3) at the 1e-15 level per step.
    R = so3.project_to_so3(R)
    return R, H, cost, iters


def mixture_entropy_upper_bound(weights: np.ndarray, covs: np.ndarray) -> float:
    """Upper bound ``Σ wᵢ (-ln wᵢ + h(Σᵢ))`` (nats) of a Gaussian mixture's entropy (paper ``equ_gmm_entropy``).

    ``weights (N,)`` summing to one, ``covs (N, n, n)``.
    """
    w = np.asarray(weights, dtype=float)
    if len(w) == 0:
        return float("nan")
    h = differential_entropy(covs)
    keep = w > 0
    return float(np.sum(w[keep] * (-np.log(w[keep]) + h[keep])))


# ---------------------------------------------------------------------------- state


@dataclass(frozen=True)
class Component:
    """One Gaussian of an orientation mixture."""

    R_w_o: np.ndarray
    """``(3, 3)`` mean orientation in the world frame."""
    weight: float
    """``c_i / Σ c``: this component's share of the summed measurement scores."""
    cov: np.ndarray
    """``(3, 3)`` covariance (rad²) of ``ε`` in ``R = exp(ε) R_w_o`` (world-frame tangent)."""
    score: float
    """``c_i``: summed scores of the measurements in this component."""
    measurements: tuple[int, ...]
    """Slots (the order of ``add`` calls, or the scene's view indices) of its measurements."""


class MixtureBank:
    """Orientation mixtures of many objects in flat arrays, updated in batches.

    Measurements live in ``(object, slot)`` cells (a scene uses the view index as slot; one
    measurement per object per view). Components are rows of flat arrays tagged with their object.
    """

    def __init__(self, symmetries, gate_deg: float = 30.0, sigma_deg: float | None = None,
                 max_iter: int = 20, merge_fraction: float = 0.5):
        """``symmetries``: ``(S, 3, 3)`` or an ``ObjectModel``. ``gate_deg``: acceptance gate of a component.
        ``sigma_deg``: per-axis σ of one measurement of score 1, which scales the covariances
        (``None``: ``Λ = score · I`` as in the paper, covariances in rad² per unit score).
        ``merge_fraction``: components closer than this fraction of the gate are merged."""
        if not (np.isfinite(gate_deg) and 0.0 < gate_deg <= 180.0):
            raise InputError(f"gate_deg must be in (0, 180], got {gate_deg}")
        if sigma_deg is not None and not (np.isfinite(sigma_deg) and sigma_deg > 0):
            raise InputError(f"sigma_deg must be a positive number or None, got {sigma_deg}")
        self.S = check_symmetries(symmetries)
        # Multi-modal only where equivalents are close (a 12-fold axis: 30°; a continuous one): with
        # half-turns alone (180° apart) no noisy measurement lies between two equivalents.
        self.multimodal = len(self.S) > 1 and bool(so3.angle_between(self.S[1:], np.eye(3)).min() < np.pi / 2)
        self.gate = np.radians(gate_deg)
        self.merge = merge_fraction * self.gate
        self.info_scale = 1.0 if sigma_deg is None else 1.0 / np.radians(sigma_deg) ** 2
        self.max_iter = int(max_iter)
        self.n_obj = 0
        self.n_slots = 0
        self.meas = np.zeros((0, 0, 3, 3))
        self.score = np.zeros((0, 0))
        self.assign = np.zeros((0, 0), dtype=int)
        self.n_comp = 0
        self.comp_obj = np.zeros(0, dtype=int)
        self.comp_R = np.zeros((0, 3, 3))
        self.comp_H = np.zeros((0, 3, 3))
        self.comp_alive = np.zeros(0, dtype=bool)

    # -- storage -------------------------------------------------------------

    def _grow(self, n_obj: int, n_slots: int) -> None:
        cap_o, cap_s = self.meas.shape[:2]
        if n_obj <= cap_o and n_slots <= cap_s:
            return
        new_o = max(n_obj, 2 * cap_o, 4) if n_obj > cap_o else cap_o
        new_s = max(n_slots, 2 * cap_s, 4) if n_slots > cap_s else cap_s
        meas = np.tile(np.eye(3), (new_o, new_s, 1, 1))
        score = np.zeros((new_o, new_s))
        assign = np.full((new_o, new_s), -1, dtype=int)
        meas[:cap_o, :cap_s] = self.meas
        score[:cap_o, :cap_s] = self.score
        assign[:cap_o, :cap_s] = self.assign
        self.meas, self.score, self.assign = meas, score, assign

    def add_objects(self, n: int) -> np.ndarray:
        """Room for ``n`` more objects; returns their indices."""
        self._grow(self.n_obj + n, self.n_slots)
        ids = np.arange(self.n_obj, self.n_obj + n)
        self.n_obj += n
        return ids

    def _new_components(self, obj: np.ndarray, R: np.ndarray) -> np.ndarray:
        n = len(obj)
        cap = len(self.comp_obj)
        if self.n_comp + n > cap:
            new = max(self.n_comp + n, 2 * cap, 8)
            self.comp_obj = np.concatenate([self.comp_obj, np.zeros(new - cap, dtype=int)])
            self.comp_R = np.concatenate([self.comp_R, np.tile(np.eye(3), (new - cap, 1, 1))])
            self.comp_H = np.concatenate([self.comp_H, np.zeros((new - cap, 3, 3))])
            self.comp_alive = np.concatenate([self.comp_alive, np.zeros(new - cap, dtype=bool)])
        ids = np.arange(self.n_comp, self.n_comp + n)
        self.comp_obj[ids] = obj
        self.comp_R[ids] = R
        self.comp_alive[ids] = True
        self.n_comp += n
        return ids

    # -- updates -------------------------------------------------------------

    def add(self, obj: np.ndarray, slot: np.ndarray, M: np.ndarray, score: np.ndarray) -> np.ndarray:
        """Add world-frame measurements ``M (B, 3, 3)`` with ``score (B,)`` at cells ``(obj, slot) (B,)``.

        Inputs are trusted (validated by the caller). Cells must be empty. Several measurements of
        one object are processed one after another, in the order given. Returns, per measurement,
        whether an existing component accepted it (``False``: it opened a new one).
        """
        obj = np.asarray(obj, dtype=int)
        slot = np.asarray(slot, dtype=int)
        self._grow(self.n_obj, int(slot.max()) + 1 if len(slot) else self.n_slots)
        self.n_slots = max(self.n_slots, int(slot.max()) + 1 if len(slot) else 0)
        if np.any(self.assign[obj, slot] >= 0):
            raise InputError("measurement cells already hold a measurement")
        accepted = np.zeros(len(obj), dtype=bool)
        # Rank of each measurement among those of its object: round r takes the r-th of each.
        order = np.argsort(obj, kind="stable")
        first = np.r_[True, obj[order][1:] != obj[order][:-1]]
        start = np.maximum.accumulate(np.where(first, np.arange(len(obj)), 0))
        rank = np.empty(len(obj), dtype=int)
        rank[order] = np.arange(len(obj)) - start
        for r in range(int(rank.max()) + 1 if len(obj) else 0):
            sel = np.flatnonzero(rank == r)
            accepted[sel] = self._add_round(obj[sel], slot[sel], M[sel], score[sel])
        return accepted

    def _add_round(self, obj, slot, M, score) -> np.ndarray:
        self.meas[obj, slot] = M
        self.score[obj, slot] = score
        comp, theta = self._nearest(obj, M)
        accepted = (comp >= 0) & (theta < self.gate)
        if np.any(~accepted):
            comp = comp.copy()
            comp[~accepted] = self._new_components(obj[~accepted], M[~accepted])
        self.assign[obj, slot] = comp
        self._optimise(np.unique(comp))
        self._reassign(np.unique(obj))
        return accepted

    def remove(self, obj: np.ndarray, slot: np.ndarray) -> None:
        """Take the measurements at cells ``(obj, slot)`` out; their components are re-optimised or dropped."""
        obj = np.asarray(obj, dtype=int)
        slot = np.asarray(slot, dtype=int)
        comp = self.assign[obj, slot]
        self.assign[obj, slot] = -1
        self.score[obj, slot] = 0.0
        self._optimise(np.unique(comp[comp >= 0]))

    def clear(self, obj: np.ndarray) -> None:
        """Remove every measurement and component of objects ``obj``."""
        obj = np.asarray(obj, dtype=int)
        self.assign[obj] = -1
        self.score[obj] = 0.0
        self.comp_alive[: self.n_comp][np.isin(self.comp_obj[: self.n_comp], obj)] = False

    def _same_object_pairs(self, obj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """All ``(i, component)`` pairs with the component alive and of object ``obj[i]``: two ``(P,)`` arrays.

        A scene holds many objects; comparing only within an object keeps the work linear in them.
        """
        n = self.n_comp
        rows = np.flatnonzero(self.comp_alive[:n])
        rows = rows[np.isin(self.comp_obj[rows], obj)]
        rows = rows[np.argsort(self.comp_obj[rows], kind="stable")]
        co = self.comp_obj[rows]
        start = np.searchsorted(co, obj, "left")
        cnt = np.searchsorted(co, obj, "right") - start
        i = np.repeat(np.arange(len(obj)), cnt)
        offset = np.arange(len(i)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        return i, rows[np.repeat(start, cnt) + offset]

    def _nearest(self, obj: np.ndarray, M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Closest alive component of the same object (``-1`` if none) and its symmetric angle, per measurement."""
        best_c = np.full(len(obj), -1)
        best_t = np.full(len(obj), np.inf)
        i, c = self._same_object_pairs(obj)
        if len(i) == 0:
            return best_c, best_t
        theta = symmetric_angle(self.comp_R[c], M[i], self.S)
        order = np.lexsort((theta, i))  # by measurement, smallest angle first
        first = np.r_[True, i[order][1:] != i[order][:-1]]
        pick = order[first]
        best_c[i[pick]] = c[pick]
        best_t[i[pick]] = theta[pick]
        return best_c, best_t

    def _optimise(self, comps: np.ndarray) -> None:
        comps = np.asarray(comps, dtype=int)
        comps = comps[self.comp_alive[comps]]
        if len(comps) == 0:
            return
        o = self.comp_obj[comps]
        ns = self.n_slots
        w = self.score[o, :ns] * (self.assign[o, :ns] == comps[:, None])
        empty = w.sum(axis=1) <= 0
        self.comp_alive[comps[empty]] = False
        comps, o, w = comps[~empty], o[~empty], w[~empty]
        if len(comps) == 0:
            return
        M = self.meas[o, :ns]
        R, H, cost, _ = gauss_newton_orientation(self.comp_R[comps], M, w, self.S, self.max_iter)
        multi = (w > 0).sum(axis=1) >= 3
        if self.multimodal and multi.any():
            # With a symmetry group, each measurement's choice of equivalent makes the cost multi-modal
            # (a 12-fold axis puts equivalents 30° apart: a start from one noisy measurement can settle
            # between two). Restart from every member measurement, all in one batched call, and keep
            # the lowest cost: numpy's per-call overhead, not the batch size, is what costs here.
            rows = np.flatnonzero(multi)
            Mm, wm = M[rows], w[rows]
            starts = np.where((wm > 0)[..., None, None], Mm, R[rows][:, None])   # (b, N, 3, 3)
            b, N = wm.shape
            R2, H2, cost2, _ = gauss_newton_orientation(
                starts.reshape(b * N, 3, 3), np.repeat(Mm, N, axis=0), np.repeat(wm, N, axis=0), self.S, self.max_iter
            )
            cost2 = cost2.reshape(b, N)
            k = np.argmin(cost2, axis=1)
            better = cost2[np.arange(b), k] < cost[rows] - 1e-12
            pick = np.arange(b) * N + k
            R[rows[better]] = R2[pick[better]]
            H[rows[better]] = H2[pick[better]]
        self.comp_R[comps] = R
        self.comp_H[comps] = H * self.info_scale

    def _reassign(self, objs: np.ndarray, rounds: int = 3) -> None:
        """Move measurements of ``objs`` to strictly closer components within the gate; merge close components."""
        n = self.n_comp
        per_obj = np.bincount(self.comp_obj[:n][self.comp_alive[:n]], minlength=self.n_obj)
        objs = objs[per_obj[objs] >= 2]  # with one component there is nothing to move or merge
        if len(objs) == 0:
            return
        for _ in range(rounds):
            changed = self._merge(objs)
            oo, ss = np.nonzero(self.assign[objs, : self.n_slots] >= 0)
            oo = objs[oo]
            if len(oo):
                cur = self.assign[oo, ss]
                comp, theta = self._nearest(oo, self.meas[oo, ss])
                theta_cur = symmetric_angle(self.comp_R[cur], self.meas[oo, ss], self.S)
                move = (comp >= 0) & (comp != cur) & (theta < self.gate) & (theta < theta_cur - 1e-9)
                if np.any(move):
                    self.assign[oo[move], ss[move]] = comp[move]
                    self._optimise(np.unique(np.r_[cur[move], comp[move]]))
                    changed = True
            if not changed:
                break

    def _merge(self, objs: np.ndarray) -> bool:
        comps = np.flatnonzero(self.comp_alive[: self.n_comp])
        comps = comps[np.isin(self.comp_obj[comps], objs)]
        if len(comps) < 2 or len(np.unique(self.comp_obj[comps])) == len(comps):
            return False  # no object has two components
        i, c = self._same_object_pairs(self.comp_obj[comps])
        a, b = comps[i], c
        keep_pair = a < b
        a, b = a[keep_pair], b[keep_pair]
        theta = symmetric_angle(self.comp_R[a], self.comp_R[b], self.S)
        close = theta < self.merge
        if not close.any():
            return False
        score = self.component_scores()
        merged: set[int] = set()
        touched = []
        for ca, cb in zip(a[close], b[close], strict=True):
            if ca in merged or cb in merged:
                continue
            keep, drop = (ca, cb) if score[ca] >= score[cb] else (cb, ca)
            o = self.comp_obj[drop]
            self.assign[o][self.assign[o] == drop] = keep
            self.comp_alive[drop] = False
            merged.add(int(drop))
            touched.append(keep)
        self._optimise(np.array(touched))
        return True

    # -- queries -------------------------------------------------------------

    def component_scores(self) -> np.ndarray:
        """``c_i`` per component row (0 for dead rows), ``(n_comp,)``."""
        n = self.n_comp
        c = np.zeros(n)
        a = self.assign[: self.n_obj, : self.n_slots]
        m = a >= 0
        np.add.at(c, a[m], self.score[: self.n_obj, : self.n_slots][m])
        return c * self.comp_alive[:n]

    def components(self, obj: int) -> list[Component]:
        """Components of object ``obj``, heaviest first."""
        return self.components_of(np.array([obj]))[0]

    def components_of(self, objs: np.ndarray) -> list[list[Component]]:
        """Components of each of ``objs``, heaviest first: one pass over the bank for all of them."""
        objs = np.asarray(objs, dtype=int)
        n = self.n_comp
        out: list[list[Component]] = [[] for _ in objs]
        rows = np.flatnonzero(self.comp_alive[:n] & np.isin(self.comp_obj[:n], objs))
        if len(rows) == 0:
            return out
        c = self.component_scores()
        total = np.bincount(self.comp_obj[rows], weights=c[rows], minlength=self.n_obj)
        cov = np.linalg.inv(self.comp_H[rows])
        cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
        where = {int(r): i for i, r in enumerate(rows)}
        members: dict[int, list[int]] = {int(r): [] for r in rows}
        a = self.assign[: self.n_obj, : self.n_slots]
        for o_, s_ in zip(*np.nonzero(np.isin(a, rows)), strict=True):
            members[int(a[o_, s_])].append(int(s_))
        index = {int(o): i for i, o in enumerate(objs)}
        for r in rows[np.lexsort((-c[rows], self.comp_obj[rows]))]:
            o = int(self.comp_obj[r])
            out[index[o]].append(Component(
                R_w_o=self.comp_R[r].copy(),
                weight=float(c[r] / total[o]),
                cov=cov[where[int(r)]],
                score=float(c[r]),
                measurements=tuple(sorted(members[int(r)])),
            ))
        return out

    def best(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per object: heaviest component's ``R_w_o (n_obj, 3, 3)``, its covariance ``(n_obj, 3, 3)`` and
        ``has (n_obj,)`` (False where an object has no measurement; identity and NaN there)."""
        n = self.n_comp
        R = np.tile(np.eye(3), (self.n_obj, 1, 1))
        cov = np.full((self.n_obj, 3, 3), np.nan)
        has = np.zeros(self.n_obj, dtype=bool)
        if n == 0:
            return R, cov, has
        c = self.component_scores()
        # Heaviest per object: sort rows by (object, score) and take the last of each object.
        rows = np.flatnonzero(c > 0)
        order = np.lexsort((c[rows], self.comp_obj[rows]))
        rows = rows[order]
        last = np.r_[self.comp_obj[rows][1:] != self.comp_obj[rows][:-1], True]
        top = rows[last]
        o = self.comp_obj[top]
        R[o] = self.comp_R[top]
        cov[o] = np.linalg.inv(self.comp_H[top])
        has[o] = True
        return R, cov, has


# ---------------------------------------------------------------------------- one object, per call

# Compiled kernels of the one-object mixture. They are plain functions here and compiled on the first
# OrientationMixture (``_kernels``), so that importing this module does not import numba. Each is
# self-contained (no jitted callee), which keeps numba's on-disk cache valid across processes. Their
# arithmetic is that of the numpy functions named beside them, which the tests compare them with.


def _k_rigid_ok(R, T, atol):  # pragma: no cover - compiled
    """True if ``R (3, 3)`` and ``T (4, 4)`` pass ``so3.check_rotation`` / ``se3.check_T`` with half of ``atol``
    to spare (finite, orthonormal, det +1, last row ``[0, 0, 0, 1]``): the numpy checks cannot then fail."""
    for i in range(3):
        for j in range(3):
            if not np.isfinite(R[i, j]):
                return False
    for i in range(4):
        for j in range(4):
            if not np.isfinite(T[i, j]):
                return False
    lim = 0.5 * atol
    for j in range(4):
        if abs(T[3, j] - (1.0 if j == 3 else 0.0)) > lim:
            return False
    A = np.empty((3, 3))
    for m in range(2):
        for i in range(3):
            for j in range(3):
                A[i, j] = R[i, j] if m == 0 else T[i, j]
        for i in range(3):
            for j in range(3):
                d = A[0, i] * A[0, j] + A[1, i] * A[1, j] + A[2, i] * A[2, j] - (1.0 if i == j else 0.0)
                if not abs(d) < lim:
                    return False
        det = (A[0, 0] * (A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1]) - A[0, 1] * (A[1, 0] * A[2, 2] - A[1, 2] * A[2, 0])
               + A[0, 2] * (A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]))
        if not abs(det - 1.0) < lim:
            return False
    return True


def _k_polar(X):  # pragma: no cover - compiled
    """``so3.project_to_so3`` of near-rotations ``X (B, 3, 3)``, in place: their orthogonal polar factor by
    Newton-Schulz steps ``X ← X (I - (XᵀX - I)/2)``, which reach rounding level in two or three steps from the
    1e-5 that ``check_rotation`` lets through (the SVD gives the same factor, det +1, at several times the cost)."""
    E = np.empty((3, 3))
    Y = np.empty((3, 3))
    for b in range(X.shape[0]):
        for _ in range(8):
            err = 0.0
            for i in range(3):
                for j in range(3):
                    E[i, j] = X[b, 0, i] * X[b, 0, j] + X[b, 1, i] * X[b, 1, j] + X[b, 2, i] * X[b, 2, j]
                    E[i, j] -= 1.0 if i == j else 0.0
                    err = max(err, abs(E[i, j]))
            if err < 1e-15:
                break
            for i in range(3):
                for j in range(3):
                    Y[i, j] = X[b, i, j] - 0.5 * (X[b, i, 0] * E[0, j] + X[b, i, 1] * E[1, j] + X[b, i, 2] * E[2, j])
            X[b] = Y


# Series of asin(s)/s in s² and of so3.right_jacobian_inv's c(θ) = 1/θ² - cot(θ/2)/(2θ) in θ², to rounding below 0.1.
_ASIN = np.array([1.0, 1 / 6, 3 / 40, 5 / 112, 35 / 1152, 63 / 2816, 231 / 13312, 143 / 10240, 6435 / 557056])
_JINV_C = np.array([1 / 12, 1 / 720, 1 / 30240, 1 / 1209600, 1 / 47900160, 1382 / 2615348736000])


def _k_gauss_newton(R0, M9, idx, w, S, max_iter, tol):  # pragma: no cover - compiled
    """:func:`gauss_newton_orientation` of ``B`` starts ``R0 (B, 3, 3)`` on the measurements ``M9[idx] (n, 9)``
    (rows of ``M``) with weights ``w[idx] (n,)``; returns ``R (B, 3, 3)`` (not re-orthonormalised: ``_k_polar``),
    ``H (B, 3, 3)`` and ``cost (B,)`` with the reference's iteration and stopping rule.

    One pass over the measurements per evaluation: the trace and ``vee`` of ``E = S_jᵀ Mᵀ R`` are linear in
    ``M``'s entries, and with ``J = J_r⁻¹(r) Rᵀ`` the sums are ``Σ JᵀJ = R (Σ I + α (rrᵀ - |r|² I)) Rᵀ`` with
    ``α = 2c - 1/4 - c²|r|²`` (``J_r⁻¹ = I + W/2 + c W²``, ``W = [r]×``: the odd terms cancel) and
    ``Σ Jᵀ r = R Σ r`` (``W r = 0``). Below 0.1 rad, ``θ = asin |vee|`` and ``c`` come from their series
    (exact to rounding there; ``arctan2``, ``sin`` and ``cos`` would cost more than the rest of the pass).
    """
    B = R0.shape[0]
    n = idx.shape[0]
    nS = S.shape[0]
    R_out = np.empty((B, 3, 3))
    H_out = np.empty((B, 3, 3))
    cost_out = np.empty(B)
    L = np.empty((nS, 4, 9))
    R = np.empty((3, 3))
    H = np.empty((3, 3))
    X = np.empty((3, 3))
    A = np.empty((3, 3))
    E = np.empty((3, 3))
    Q = np.empty((3, 3))
    a = np.empty((3, 4))
    r = np.empty(3)
    u = np.empty(3)
    gv = np.empty(3)
    g = np.empty(3)
    delta = np.empty(3)
    wsum = 0.0
    for kk in range(n):
        wsum += w[idx[kk]]
    for b in range(B):
        R[:, :] = R0[b]
        cost = 0.0
        it = 0
        while True:
            # tr and vee of S_sᵀ Mᵀ R, as linear forms in M[d, c]: dot and half cross product of R[d] and S_s[c].
            for s in range(nS):
                for d in range(3):
                    for c in range(3):
                        q = 3 * d + c
                        L[s, 0, q] = R[d, 0] * S[s, c, 0] + R[d, 1] * S[s, c, 1] + R[d, 2] * S[s, c, 2]
                        L[s, 1, q] = 0.5 * (R[d, 1] * S[s, c, 2] - R[d, 2] * S[s, c, 1])
                        L[s, 2, q] = 0.5 * (R[d, 2] * S[s, c, 0] - R[d, 0] * S[s, c, 2])
                        L[s, 3, q] = 0.5 * (R[d, 0] * S[s, c, 1] - R[d, 1] * S[s, c, 0])
            # Σ w α r rᵀ (upper triangle), Σ w r, Σ w (1 - α t²) and the cost, in scalars (registers).
            x00 = x01 = x02 = x11 = x12 = x22 = 0.0
            g0 = g1 = g2 = 0.0
            diag = 0.0
            cost = 0.0
            for kk in range(n):
                k = idx[kk]
                j = 0
                if nS > 1:
                    best = -np.inf
                    for s in range(nS):
                        t = 0.0
                        for q in range(9):
                            t += L[s, 0, q] * M9[k, q]
                        if t > best:
                            best = t
                            j = s
                tr = 0.0
                v0 = 0.0
                v1 = 0.0
                v2 = 0.0
                for q in range(9):
                    m = M9[k, q]
                    tr += L[j, 0, q] * m
                    v0 += L[j, 1, q] * m
                    v1 += L[j, 2, q] * m
                    v2 += L[j, 3, q] * m
                # r = so3.log(E), t = |r|
                cs = min(max((tr - 1.0) / 2.0, -1.0), 1.0)
                s2 = v0 * v0 + v1 * v1 + v2 * v2
                sn = np.sqrt(s2)
                if sn <= 0.1 and cs > 0.0:
                    f = _ASIN[8]
                    for i in range(7, -1, -1):
                        f = f * s2 + _ASIN[i]
                    r[0] = v0 * f
                    r[1] = v1 * f
                    r[2] = v2 * f
                    t = sn * f
                else:
                    th = np.arctan2(sn, cs)
                    if th < 1e-4:
                        f = 1.0 + th * th / 6.0
                        r[0] = v0 * f
                        r[1] = v1 * f
                        r[2] = v2 * f
                    elif th > np.pi - 1e-3:
                        # Near π the axis comes from the symmetric part of E itself, as in so3.log.
                        for i in range(3):
                            for c in range(3):
                                A[i, c] = (M9[k, i] * R[0, c] + M9[k, 3 + i] * R[1, c] + M9[k, 6 + i] * R[2, c])
                        for i in range(3):
                            for c in range(3):
                                E[i, c] = S[j, 0, i] * A[0, c] + S[j, 1, i] * A[1, c] + S[j, 2, i] * A[2, c]
                        cs = min(max((E[0, 0] + E[1, 1] + E[2, 2] - 1.0) / 2.0, -1.0), 1.0)
                        u[0] = 0.5 * (E[2, 1] - E[1, 2])
                        u[1] = 0.5 * (E[0, 2] - E[2, 0])
                        u[2] = 0.5 * (E[1, 0] - E[0, 1])
                        sn = np.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
                        th = np.arctan2(sn, cs)
                        if th < 1e-4:
                            for i in range(3):
                                r[i] = u[i] * (1.0 + th * th / 6.0)
                        elif th > np.pi - 1e-3:
                            omc = 1.0 - cs
                            for i in range(3):
                                for c in range(3):
                                    Q[i, c] = (0.5 * (E[i, c] + E[c, i]) - (cs if i == c else 0.0)) / omc
                            kk = 0
                            for i in range(1, 3):
                                if max(Q[i, i], 0.0) > max(Q[kk, kk], 0.0):
                                    kk = i
                            dk = np.sqrt(max(Q[kk, kk], 0.0))
                            for i in range(3):
                                r[i] = Q[kk, i] / dk
                            sg = -1.0 if r[0] * u[0] + r[1] * u[1] + r[2] * u[2] < 0.0 else 1.0
                            nr = np.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
                            for i in range(3):
                                r[i] = r[i] * sg / nr * th
                        else:
                            for i in range(3):
                                r[i] = u[i] * (th / sn)
                    else:
                        f = th / sn
                        r[0] = v0 * f
                        r[1] = v1 * f
                        r[2] = v2 * f
                    t = np.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
                # c(t) of so3.right_jacobian_inv
                if t < 0.1:
                    y = t * t
                    cc = _JINV_C[5]
                    for i in range(4, -1, -1):
                        cc = cc * y + _JINV_C[i]
                else:
                    cc = 1.0 / (t * t) - np.cos(0.5 * t) / (2.0 * t * np.sin(0.5 * t))
                wk = w[k]
                al = wk * (2.0 * cc - 0.25 - cc * cc * t * t)
                r0, r1, r2 = r[0], r[1], r[2]
                x00 += al * r0 * r0
                x01 += al * r0 * r1
                x02 += al * r0 * r2
                x11 += al * r1 * r1
                x12 += al * r1 * r2
                x22 += al * r2 * r2
                g0 += wk * r0
                g1 += wk * r1
                g2 += wk * r2
                diag += wk - al * t * t
                cost += wk * (r0 * r0 + r1 * r1 + r2 * r2)
            X[0, 0], X[0, 1], X[0, 2] = x00 + diag, x01, x02
            X[1, 0], X[1, 1], X[1, 2] = x01, x11 + diag, x12
            X[2, 0], X[2, 1], X[2, 2] = x02, x12, x22 + diag
            gv[0], gv[1], gv[2] = g0, g1, g2
            for i in range(3):      # H = R X Rᵀ, g = R gv
                for c in range(3):
                    A[i, c] = R[i, 0] * X[0, c] + R[i, 1] * X[1, c] + R[i, 2] * X[2, c]
                g[i] = R[i, 0] * gv[0] + R[i, 1] * gv[1] + R[i, 2] * gv[2]
            for i in range(3):
                for c in range(3):
                    H[i, c] = A[i, 0] * R[c, 0] + A[i, 1] * R[c, 1] + A[i, 2] * R[c, 2]
            if not wsum > 0.0 or it >= max_iter:
                break
            # delta = -H⁻¹ g: Gaussian elimination with partial pivoting (np.linalg.solve's LU).
            for i in range(3):
                for c in range(3):
                    a[i, c] = H[i, c]
                a[i, 3] = -g[i]
            for c in range(3):
                p = c
                for i in range(c + 1, 3):
                    if abs(a[i, c]) > abs(a[p, c]):
                        p = i
                if p != c:
                    for q in range(4):
                        tmp = a[c, q]
                        a[c, q] = a[p, q]
                        a[p, q] = tmp
                for i in range(c + 1, 3):
                    f = a[i, c] / a[c, c]
                    for q in range(c, 4):
                        a[i, q] -= f * a[c, q]
            for i in range(2, -1, -1):
                acc = a[i, 3]
                for c in range(i + 1, 3):
                    acc -= a[i, c] * delta[c]
                delta[i] = acc / a[i, i]
            # R ← exp(delta) R (so3.exp)
            th = np.sqrt(delta[0] * delta[0] + delta[1] * delta[1] + delta[2] * delta[2])
            if th < 1e-6:
                ca = 1.0 - th * th / 6.0
                cb = 0.5 - th * th / 24.0
            else:
                ca = np.sin(th) / th
                sh = np.sin(0.5 * th)
                cb = 2.0 * sh * sh / (th * th)
            Q[:, :] = 0.0
            Q[0, 1] = -delta[2]
            Q[0, 2] = delta[1]
            Q[1, 0] = delta[2]
            Q[1, 2] = -delta[0]
            Q[2, 0] = -delta[1]
            Q[2, 1] = delta[0]
            for i in range(3):
                for c in range(3):
                    E[i, c] = ((1.0 if i == c else 0.0) + ca * Q[i, c]
                               + cb * (Q[i, 0] * Q[0, c] + Q[i, 1] * Q[1, c] + Q[i, 2] * Q[2, c]))
            for i in range(3):
                for c in range(3):
                    A[i, c] = E[i, 0] * R[0, c] + E[i, 1] * R[1, c] + E[i, 2] * R[2, c]
            R[:, :] = A
            it += 1
            if not th > tol:
                break  # H and cost stay those of the point before this step, as in the reference
        R_out[b] = R
        H_out[b] = H
        cost_out[b] = cost
    return R_out, H_out, cost_out


def _k_refresh(M9, rows, K, ids, near, c_near):  # pragma: no cover - compiled
    """For each of ``rows``: the component of ``ids`` (ascending) with the largest symmetric trace
    ``max_s tr(S_sᵀ Mᵀ R_c)`` (the smallest :func:`symmetric_angle`, first on ties) into ``near`` and that trace
    into ``c_near`` (``-1`` and ``-inf`` without components). ``K (C, S·9)``: rows of ``R_c S_sᵀ``."""
    nS = K.shape[1] // 9
    for i in rows:
        best = -np.inf
        bi = -1
        for c in ids:
            v = -np.inf
            for s in range(nS):
                t = 0.0
                for q in range(9):
                    t += M9[i, q] * K[c, 9 * s + q]
                v = max(v, t)
            if v > best:
                best = v
                bi = c
        near[i] = bi
        c_near[i] = best


def _k_column(M9, n, K, c, assign, near, c_near, c_cur):  # pragma: no cover - compiled
    """Component ``c`` moved: its symmetric trace to measurements ``0..n-1`` into ``c_cur`` (its members) and
    ``near`` / ``c_near`` (where it is now the closest). Returns the rows whose closest it was and that it
    moved away from: their closest must be searched anew (``_k_refresh``)."""
    nS = K.shape[1] // 9
    out = np.empty(n, dtype=np.int64)
    m = 0
    for i in range(n):
        v = -np.inf
        for s in range(nS):
            t = 0.0
            for q in range(9):
                t += M9[i, q] * K[c, 9 * s + q]
            v = max(v, t)
        if assign[i] == c:
            c_cur[i] = v
        if near[i] == c:
            if v < c_near[i]:
                out[m] = i
                m += 1
            else:
                c_near[i] = v
        elif v > c_near[i] or (v == c_near[i] and c < near[i]):
            near[i] = c
            c_near[i] = v
    return out[:m]


def _k_pairs(R9, K, c, alive, merge, close):  # pragma: no cover - compiled
    """Row and column ``c`` of the symmetric ``close`` matrix: alive pairs within ``merge`` rad, the angle of pair
    ``a < b`` taken as ``symmetric_angle(R_a, R_b)`` as ``MixtureBank._merge`` does. Returns the change in the
    number of close pairs."""
    nS = K.shape[1] // 9
    change = 0
    for d in range(R9.shape[0]):
        now = False
        if d != c and alive[d] and alive[c]:
            lo, hi = (d, c) if d < c else (c, d)
            v = -np.inf
            for s in range(nS):
                t = 0.0
                for q in range(9):
                    t += R9[hi, q] * K[lo, 9 * s + q]
                v = max(v, t)
            now = np.arccos(min(max(0.5 * (v - 1.0), -1.0), 1.0)) < merge
        change += int(now) - int(close[c, d])
        close[c, d] = now
        close[d, c] = now
    return change


def _k_moves(n, near, assign, c_near, c_cur, gate):  # pragma: no cover - compiled
    """Measurements ``0..n-1`` that ``MixtureBank._reassign`` moves: to a strictly closer component within the gate."""
    out = np.empty(n, dtype=np.int64)
    m = 0
    for i in range(n):
        if near[i] >= 0 and near[i] != assign[i]:
            tn = np.arccos(min(max(0.5 * (c_near[i] - 1.0), -1.0), 1.0))
            tc = np.arccos(min(max(0.5 * (c_cur[i] - 1.0), -1.0), 1.0))
            if tn < gate and tn < tc - 1e-9:
                out[m] = i
                m += 1
    return out[:m]


_KERNELS = None


def _kernels():
    """The compiled kernels (numba, on-disk cache), compiled or loaded on the first call."""
    global _KERNELS
    if _KERNELS is None:
        import numba

        jit = numba.njit(cache=True, nogil=True)
        _KERNELS = SimpleNamespace(rigid_ok=jit(_k_rigid_ok), polar=jit(_k_polar), gauss_newton=jit(_k_gauss_newton),
                                   refresh=jit(_k_refresh), column=jit(_k_column), pairs=jit(_k_pairs),
                                   moves=jit(_k_moves))
    return _KERNELS


def _world_measurement(R_c_o, T_w_c, score, rigid_ok=None) -> tuple[np.ndarray, float]:
    """``(M = R_w_c R_c_o (3, 3), score)`` of one measurement after :meth:`OrientationMixture.add`'s checks.

    ``rigid_ok``: the compiled pre-check; where it passes, the numpy checks are skipped (they cannot fail then),
    elsewhere they run and raise as they always did. ``M`` is not yet projected onto SO(3).
    """
    R_c_o = np.asarray(R_c_o, dtype=float)
    T_w_c = np.asarray(T_w_c, dtype=float)
    fast = rigid_ok is not None and R_c_o.shape == (3, 3) and T_w_c.shape == (4, 4)
    # Contiguous copies only for the kernel: one compiled version for transposed or sliced inputs too.
    if not (fast and rigid_ok(np.ascontiguousarray(R_c_o), np.ascontiguousarray(T_w_c), 1e-5)):
        R_c_o = so3.check_rotation(R_c_o, "R_c_o")
        if R_c_o.shape != (3, 3):
            raise InputError(f"R_c_o must have shape (3, 3), got {R_c_o.shape}")
        if T_w_c.shape != (4, 4):
            raise InputError(f"T_w_c must have shape (4, 4), got {T_w_c.shape}")
        se3.check_T(T_w_c, "T_w_c")
    score = float(score)
    if not (np.isfinite(score) and score > 0.0):
        raise InputError(f"score must be a positive finite number (it is the measurement's weight), got {score}")
    return T_w_c[:3, :3] @ R_c_o, score


class _SingleMixture:
    """One object's max-mixture under :class:`MixtureBank`'s rules, at a cost per measurement that does not grow
    with the number of components.

    The bank re-measures every measurement against every component after each update (``_reassign``) and
    compares every pair of components (``_merge``): with scattered measurements, hundreds of components times
    thousands of measurements per call. Here those answers are kept and updated only where a component moved:

    * per measurement: the symmetric trace to its own component (``c_cur``) and the closest alive component
      with its trace (``near``, ``c_near``), the largest trace being the smallest angle;
    * per component: ``K = R S_sᵀ`` (its symmetric equivalents, flattened, ``(S·9,)``), and which other
      components lie within the merge distance (``close``, with the pair count ``n_close``).

    Components keep the bank's row numbering (appended, never reused): ties between equal scores and the
    order of merges depend on it. A component's Gauss-Newton runs over its members only.
    """

    def __init__(self, symmetries, gate_deg: float, sigma_deg: float | None):
        # The bank's constructor is where the parameters are checked and derived: the same rules, one place.
        bank = MixtureBank(symmetries, gate_deg=gate_deg, sigma_deg=sigma_deg)
        self.S = bank.S
        self.multimodal = bank.multimodal
        self.gate, self.merge = bank.gate, bank.merge
        self.info_scale, self.max_iter = bank.info_scale, bank.max_iter
        _kernels()  # compiled (or loaded) now rather than in the first add
        self.n = 0
        self.nc = 0
        self.n_alive = 0
        self.n_close = 0
        self.stale: set[int] = set()
        self._grow_measurements(16)
        self._grow_components(8)

    # -- storage -------------------------------------------------------------

    def _grow_measurements(self, cap: int) -> None:
        n = self.n
        meas = np.tile(np.eye(3), (cap, 1, 1))
        w = np.zeros(cap)
        assign, near = np.full(cap, -1), np.full(cap, -1)
        c_near, c_cur = np.full(cap, -np.inf), np.full(cap, -np.inf)
        if n:
            meas[:n], w[:n], assign[:n] = self.meas[:n], self.w[:n], self.assign[:n]
            near[:n], c_near[:n], c_cur[:n] = self.near[:n], self.c_near[:n], self.c_cur[:n]
        self.meas, self.w, self.assign, self.near, self.c_near, self.c_cur = meas, w, assign, near, c_near, c_cur
        self.m9 = meas.reshape(cap, 9)

    def _grow_components(self, cap: int) -> None:
        nc, nS = self.nc, len(self.S)
        R = np.tile(np.eye(3), (cap, 1, 1))
        H = np.zeros((cap, 3, 3))
        K = np.zeros((cap, 9 * nS))
        alive = np.zeros(cap, dtype=bool)
        close = np.zeros((cap, cap), dtype=bool)
        if nc:
            R[:nc], H[:nc], K[:nc], alive[:nc] = self.R[:nc], self.H[:nc], self.K[:nc], self.alive[:nc]
            close[:nc, :nc] = self.close[:nc, :nc]
        self.R, self.H, self.K, self.alive, self.close = R, H, K, alive, close
        self.R9 = R.reshape(cap, 9)

    def _set_mean(self, c: int, R: np.ndarray) -> None:
        self.R[c] = R
        self.K[c] = (R @ np.swapaxes(self.S, -1, -2)).reshape(-1)

    # -- updates -------------------------------------------------------------

    def add(self, M: np.ndarray, score: float) -> bool:
        """Add world-frame measurement ``M (3, 3)`` (a rotation) with ``score > 0`` as slot ``n``: ``MixtureBank.add``
        of one measurement. Returns whether an existing component accepted it."""
        n = self.n
        if n == len(self.w):
            self._grow_measurements(2 * n)
        self.meas[n] = M
        self.w[n] = score
        self.n = n + 1
        row = np.array([n])
        _kernels().refresh(self.m9, row, self.K, np.flatnonzero(self.alive[: self.nc]), self.near, self.c_near)
        c = int(self.near[n])
        accepted = bool(c >= 0 and _angle(self.c_near[n]) < self.gate)
        if not accepted:
            if self.nc == len(self.alive):
                self._grow_components(2 * self.nc)
            c = self.nc
            self.nc += 1
            self.n_alive += 1
            self.alive[c] = True
            self._set_mean(c, M)
        self.assign[n] = c
        self._optimise([c])
        self._reassign()
        return accepted

    def _optimise(self, comps) -> None:
        """``MixtureBank._optimise``: refit each alive component of ``comps`` to its members; drop empty ones."""
        for c in sorted({int(c) for c in comps}):
            if not self.alive[c]:
                continue
            members = np.flatnonzero(self.assign[: self.n] == c)
            if len(members) == 0:
                self._kill([c])
                continue
            R, H, cost = _kernels().gauss_newton(self.R[c][None], self.m9, members, self.w, self.S, self.max_iter, 1e-7)
            _kernels().polar(R)
            R, H = R[0], H[0]
            if self.multimodal and len(members) >= 3:
                # MixtureBank restarts from every measurement slot: a member's own measurement, or, for every
                # other slot, the mean just found. Those all give the same result; the first of them stands for
                # them, at its slot, so that the lowest cost is taken from the same place on ties.
                starts, slots = self.meas[members], members
                rest = np.flatnonzero(self.assign[: self.n] != c)
                if len(rest):
                    starts, slots = np.concatenate([starts, R[None]]), np.r_[members, rest[0]]
                R2, H2, cost2 = _kernels().gauss_newton(np.ascontiguousarray(starts), self.m9, members, self.w, self.S,
                                                    self.max_iter, 1e-7)
                _kernels().polar(R2)
                order = np.argsort(slots)
                k = order[np.argmin(cost2[order])]
                if cost2[k] < cost[0] - 1e-12:
                    R, H = R2[k], H2[k]
            self._set_mean(c, R)
            self.H[c] = H * self.info_scale
            self.stale.add(c)
            self.n_close += _kernels().pairs(self.R9[: self.nc], self.K, c, self.alive, self.merge, self.close)

    def _flush(self) -> None:
        """Bring ``near``, ``c_near`` and ``c_cur`` up to date with the components that moved since the last call.

        Deferred to where they are read (``_reassign`` with two components or more): with one component, as
        when all measurements agree, they are never read and each call saves a pass over the measurements.
        Applying the moves one component at a time keeps each row's closest right whatever the order.
        """
        for c in sorted(self.stale):
            worse = _kernels().column(self.m9, self.n, self.K, c, self.assign, self.near, self.c_near, self.c_cur)
            if len(worse):
                self._refresh(worse)
        self.stale.clear()

    def _refresh(self, rows: np.ndarray) -> None:
        _kernels().refresh(self.m9, rows, self.K, np.flatnonzero(self.alive[: self.nc]), self.near, self.c_near)

    def _kill(self, comps) -> None:
        for c in comps:
            self.alive[c] = False
            self.n_alive -= 1
            self.stale.discard(c)
            self.n_close += _kernels().pairs(self.R9[: self.nc], self.K, c, self.alive, self.merge, self.close)
        rows = np.flatnonzero(np.isin(self.near[: self.n], comps))
        if len(rows):
            self._refresh(rows)

    def _reassign(self, rounds: int = 3) -> None:
        """``MixtureBank._reassign``: move measurements to strictly closer components within the gate; merge."""
        if self.n_alive < 2:
            return
        for _ in range(rounds):
            changed = self._merge()
            self._flush()
            move = _kernels().moves(self.n, self.near, self.assign, self.c_near, self.c_cur, self.gate)
            if len(move):
                cur = self.assign[move]
                new = self.near[move]
                self.assign[move] = new
                self._optimise(np.r_[cur, new])
                changed = True
            if not changed:
                break

    def _merge(self) -> bool:
        """``MixtureBank._merge``: greedy over close pairs ``(a, b)``, ``a < b`` in order; the heavier one stays."""
        if self.n_alive < 2 or self.n_close == 0:
            return False
        a, b = np.nonzero(np.triu(self.close[: self.nc, : self.nc], 1))
        score = self.scores()
        merged: set[int] = set()
        touched = []
        assign = self.assign[: self.n]
        for ca, cb in zip(a.tolist(), b.tolist(), strict=True):
            if ca in merged or cb in merged:
                continue
            keep, drop = (ca, cb) if score[ca] >= score[cb] else (cb, ca)
            assign[assign == drop] = keep
            merged.add(drop)
            touched.append(keep)
        self._kill(sorted(merged))
        self._optimise(touched)
        return True

    # -- queries -------------------------------------------------------------

    def scores(self) -> np.ndarray:
        """``c_i`` per component row (0 for dead rows), ``(nc,)``; summed in slot order as the bank does."""
        c = np.bincount(self.assign[: self.n], weights=self.w[: self.n], minlength=self.nc)[: self.nc]
        return c * self.alive[: self.nc]

    def components(self) -> list[Component]:
        """``MixtureBank.components``: heaviest first."""
        rows = np.flatnonzero(self.alive[: self.nc])
        if len(rows) == 0:
            return []
        c = self.scores()
        total = np.bincount(np.zeros(len(rows), dtype=int), weights=c[rows])[0]
        cov = np.linalg.inv(self.H[rows])
        cov = 0.5 * (cov + np.swapaxes(cov, -1, -2))
        # Members of every row at once: slots sorted by component (stably, so each run is in slot order).
        order = np.argsort(self.assign[: self.n], kind="stable")
        lo = np.searchsorted(self.assign[: self.n][order], rows, "left")
        hi = np.searchsorted(self.assign[: self.n][order], rows, "right")
        out = []
        for i in np.argsort(-c[rows], kind="stable"):
            r = rows[i]
            out.append(Component(R_w_o=self.R[r].copy(), weight=float(c[r] / total), cov=cov[i], score=float(c[r]),
                                 measurements=tuple(order[lo[i]: hi[i]].tolist())))
        return out

    def best(self) -> np.ndarray | None:
        """Mean ``(3, 3)`` of the heaviest component (first row on ties), ``None`` before any measurement."""
        rows = np.flatnonzero(self.alive[: self.nc])
        if len(rows) == 0:
            return None
        return self.R[rows[np.argmax(self.scores()[rows])]].copy()


def _angle(trace: float) -> float:
    """:func:`symmetric_angle` from its largest trace."""
    return float(np.arccos(np.clip(0.5 * (trace - 1.0), -1.0, 1.0)))


class OrientationMixture:
    """Symmetry-aware max-mixture of Gaussians on SO(3) for one object (DESIGN §5 contract).

    >>> mix = OrientationMixture(model.symmetries, gate_deg=30)     # doctest: +SKIP
    >>> mix.add(R_c_o, T_w_c, score)                                 # doctest: +SKIP
    >>> mix.best(), [(c.R_w_o, c.weight, c.cov) for c in mix.components]  # doctest: +SKIP

    The rules are :class:`MixtureBank`'s for one object; ``add`` keeps what it learnt between calls, so that
    its cost does not grow with the number of components (``_ReferenceMixture`` is the bank itself).
    """

    def __init__(self, symmetries, gate_deg: float = 30.0, sigma_deg: float | None = None):
        """``symmetries``: ``(S, 3, 3)`` rotations (identity added first if missing) or an ``ObjectModel``.
        ``gate_deg``: acceptance gate. ``sigma_deg``: see :class:`MixtureBank`."""
        self._mix = _SingleMixture(symmetries, gate_deg, sigma_deg)

    @property
    def symmetries(self) -> np.ndarray:
        """``(S, 3, 3)`` symmetry rotations in use, identity first."""
        return self._mix.S

    @property
    def n_measurements(self) -> int:
        """Number of measurements added."""
        return self._mix.n

    def add(self, R_c_o: np.ndarray, T_w_c: np.ndarray, score: float = 1.0) -> bool:
        """Add one measurement ``R_c_o (3, 3)`` seen from camera ``T_w_c (4, 4)`` with confidence ``score > 0``.

        Returns ``True`` if an existing component accepted it, ``False`` if it opened a new one.
        Raises ``InputError`` for a non-rotation, a non-rigid pose or a score that is not a positive number;
        the mixture is then as it was.
        """
        k = _kernels()
        M, score = _world_measurement(R_c_o, T_w_c, score, k.rigid_ok)
        M = np.ascontiguousarray(M)[None]
        k.polar(M)
        return self._mix.add(M[0], score)

    @property
    def components(self) -> list[Component]:
        """The Gaussian components, heaviest first."""
        return self._mix.components()

    def best(self) -> np.ndarray:
        """``R_w_o (3, 3)`` of the heaviest component. Raises ``InputError`` before any measurement."""
        R = self._mix.best()
        if R is None:
            raise InputError("OrientationMixture.best(): no measurement added yet")
        return R

    def entropy(self) -> float:
        """Upper bound of the mixture's entropy (nats) from the component covariances (``equ_gmm_entropy``)."""
        comps = self.components
        return mixture_entropy_upper_bound(np.array([c.weight for c in comps]),
                                           np.array([c.cov for c in comps]).reshape(-1, 3, 3))


class _ReferenceMixture(OrientationMixture):
    """:class:`OrientationMixture` on a one-object :class:`MixtureBank`, as it was before it kept its answers
    between calls: slow (every call re-measures every measurement against every component) and the reference
    that the tests hold the fast one to."""

    def __init__(self, symmetries, gate_deg: float = 30.0, sigma_deg: float | None = None):
        self._bank = MixtureBank(symmetries, gate_deg=gate_deg, sigma_deg=sigma_deg)
        self._bank.add_objects(1)
        self._n = 0

    @property
    def symmetries(self) -> np.ndarray:
        return self._bank.S

    @property
    def n_measurements(self) -> int:
        return self._n

    def add(self, R_c_o: np.ndarray, T_w_c: np.ndarray, score: float = 1.0) -> bool:
        M, score = _world_measurement(R_c_o, T_w_c, score)
        M = so3.project_to_so3(M)
        acc = self._bank.add(np.array([0]), np.array([self._n]), M[None], np.array([score]))
        self._n += 1
        return bool(acc[0])

    @property
    def components(self) -> list[Component]:
        return self._bank.components(0)

    def best(self) -> np.ndarray:
        comps = self.components
        if not comps:
            raise InputError("OrientationMixture.best(): no measurement added yet")
        return comps[0].R_w_o
