"""Symmetry groups of rigid parts: group algebra, numerical detection, model inspection.

A symmetry is a rigid map ``p ↦ R p + t`` that maps the part's surface onto itself; ``t`` is
zero when the rotation axes pass through the origin (BOP meshes are centred, so usually).

Detection (:func:`detect_symmetries`) works on surface samples:

1. Every rotation fixes the area-weighted surface centroid ``c`` and leaves the surface's second
   moment tensor about ``c`` invariant. So an ``n ≥ 3``-fold axis is an eigenvector whose two
   companion moments are equal, and 2-fold axes are eigenvectors or lie in the plane of an
   equal pair. Candidates: the coordinate axes through the bounding-box centre first (CAD files
   are usually aligned), then the principal axes through ``c``; 2-fold axes swept in the plane
   perpendicular to every ``n ≥ 3``-fold / continuous axis and to the odd axis of an equal pair;
   a sphere search when all three moments are equal (cubic-like parts).
2. A rotation is a symmetry when the 95 % quantile of the distances from rotated query samples
   to the surface is at most ``tol · diameter`` (default 2 %) above the sampling noise (the same
   statistic for the identity). The distance to the surface is approximated from a dense
   reference sample: the distance to the tangent plane of the nearest reference point, plus
   whatever exceeds the sampling spacing tangentially. A quantile, not the maximum, so that small
   details (a thread, four small radial holes in a bushing) do not hide a symmetry that the
   images can hardly resolve either — BOP's ``models_info`` ignores such details the same way.
   Calibrated on the shared CAD parts: declared symmetries score ≤ 1.7 %, the closest
   non-symmetries (a hex nut's flip, 10° about its axis) ≥ 3.2 %.
3. A promising axis is refined when it passes only marginally (direction and position,
   Nelder–Mead on the mean clipped distance), snapped to a coordinate axis / the origin when that
   still passes, and classified: continuous when 7 unrelated angles pass; else the order is the
   largest ``N`` (among the passing ``2..max_order`` and their lcm) whose *whole* group ``C_N``
   passes. A single near-miss angle can pass alone (2π/13 for a 12-tooth gear; 10° about the
   long axis of a slender part moves little), but ``C_N`` always holds an element of ≥ 120°.
4. The generators are closed to a finite group, continuous axes discretised every
   ``continuous_step_deg``, and every element is re-checked.

Limits: proper rotations only (mirror symmetry is not a rigid motion); a part symmetric about two
continuous axes (a sphere) keeps one; axes of order > ``max_order`` are found only through
divisors (e.g. 72 from 8 and 9), otherwise they look continuous or lower.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from activepose.geometry import so3

if TYPE_CHECKING:
    from activepose.objects.model import ObjectModel

__all__ = [
    "SymmetryReport",
    "rotation_about",
    "bop_matrix",
    "close_group",
    "discretise_continuous",
    "symmetry_group",
    "same_rotation_set",
    "detect_symmetries",
    "describe_symmetries",
    "symmetry_errors",
    "inspect_model",
    "write_models_info",
]

_LOG = logging.getLogger(__name__)

DEFAULT_TOL = 0.02
DEFAULT_QUANTILE = 0.95
# Fractions of a turn with no common structure: a part passing all of them is continuous.
_CONTINUOUS_FRACTIONS = np.array([0.0917, 0.2383, 0.3719, 0.4643, 0.6311, 0.7777, 0.9137])
_DEGENERATE_GAP = 0.05  # relative eigenvalue gap under which two moments count as equal
_SNAP_DEG = 1.5
_SNAP_CENTRE = 0.01  # of the diameter


# ============================================================================ group algebra


def rotation_about(axis: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Rotation(s) by ``angle`` (rad) about ``axis`` (normalised here), broadcast together:
    axis ``(..., 3)``, angle ``(...)`` → ``(..., 3, 3)``."""
    a = np.asarray(axis, dtype=float)
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    return so3.exp(np.asarray(angle, dtype=float)[..., None] * a)


def bop_matrix(R: np.ndarray, t: np.ndarray, scale: float = 1.0) -> list[float]:
    """BOP row of 16 floats (row-major 4x4) for ``R`` ``(3,3)``, ``t`` ``(3,)`` scaled by ``scale``."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=float) * scale
    return [float(v) for v in T.ravel()]


def _features(R: np.ndarray, t: np.ndarray, length_scale: float) -> np.ndarray:
    return np.concatenate([R.reshape(-1, 9), t.reshape(-1, 3) / length_scale], axis=1)


def close_group(
    R: np.ndarray,
    t: np.ndarray | None = None,
    *,
    length_scale: float = 1.0,
    max_size: int = 5000,
    atol: float = 1e-5,
) -> tuple[np.ndarray, np.ndarray]:
    """The group generated by rigid maps ``R`` ``(n, 3, 3)``, ``t`` ``(n, 3)``.

    Returns ``(S, 3, 3)``, ``(S, 3)``: identity first, then the given elements (deduplicated, in
    order), then products. ``atol`` compares matrix entries and ``t / length_scale``.
    Raises ``ValueError`` when the set does not close within ``max_size`` elements (e.g. axes
    that share no fixed point, which generate translations).
    """
    R = np.asarray(R, dtype=float).reshape(-1, 3, 3)
    t = np.zeros((len(R), 3)) if t is None else np.asarray(t, dtype=float).reshape(-1, 3)
    GR = [np.eye(3)[None], R]
    Gt = [np.zeros((1, 3)), t]
    GR_arr, Gt_arr = _dedupe(np.concatenate(GR), np.concatenate(Gt), length_scale, atol)
    gens_R, gens_t = GR_arr[1:], Gt_arr[1:]
    if len(gens_R) == 0:
        return GR_arr, Gt_arr
    frontier_R, frontier_t = GR_arr, Gt_arr
    while len(frontier_R):
        # Right-multiply the newest elements by every generator: (F·g)(p) = F(g p).
        PR = np.einsum("fij,gjk->fgik", frontier_R, gens_R).reshape(-1, 3, 3)
        Pt = (np.einsum("fij,gj->fgi", frontier_R, gens_t) + frontier_t[:, None, :]).reshape(-1, 3)
        PR, Pt = _dedupe(PR, Pt, length_scale, atol)
        tree = cKDTree(_features(GR_arr, Gt_arr, length_scale))
        d, _ = tree.query(_features(PR, Pt, length_scale))
        new = d > atol
        frontier_R, frontier_t = PR[new], Pt[new]
        GR_arr = np.concatenate([GR_arr, frontier_R])
        Gt_arr = np.concatenate([Gt_arr, frontier_t])
        if len(GR_arr) > max_size:
            raise ValueError(
                f"symmetry set does not close to a finite group within {max_size} elements "
                "(do all axes pass through one point?)"
            )
    return so3.project_to_so3(GR_arr), Gt_arr


def _dedupe(R: np.ndarray, t: np.ndarray, length_scale: float, atol: float) -> tuple[np.ndarray, np.ndarray]:
    """First occurrence of every distinct rigid map, order kept."""
    if len(R) <= 1:
        return R, t
    F = _features(R, t, length_scale)
    pairs = cKDTree(F).query_pairs(atol, output_type="ndarray")
    keep = np.ones(len(R), dtype=bool)
    if len(pairs):
        pairs = np.sort(pairs, axis=1)
        keep[np.unique(pairs[:, 1])] = False  # any element equal to an earlier one goes
    return R[keep], t[keep]


def discretise_continuous(axis: np.ndarray, offset: np.ndarray, step_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Rotations about the line ``offset + s·axis`` every ≤ ``step_deg``: ``(n,3,3)``, ``(n,3)``.

    ``n = ceil(360 / step_deg)`` so that the set is a group (the true step divides 360°).
    """
    n = max(1, math.ceil(360.0 / step_deg - 1e-9))
    R = rotation_about(axis, 2.0 * np.pi * np.arange(n) / n)
    o = np.asarray(offset, dtype=float).reshape(3)
    return R, o - R @ o


def symmetry_group(
    R_discrete: np.ndarray,
    t_discrete: np.ndarray,
    continuous: Sequence[tuple[np.ndarray, np.ndarray]],
    step_deg: float,
    length_scale: float = 1.0,
    atol: float = 1e-5,
) -> tuple[np.ndarray, np.ndarray]:
    """Finite group from discrete maps ``(D,3,3)``/``(D,3)`` and continuous ``(axis, offset)``s."""
    Rs = [np.asarray(R_discrete, dtype=float).reshape(-1, 3, 3)]
    ts = [np.asarray(t_discrete, dtype=float).reshape(-1, 3)]
    for axis, offset in continuous:
        Rc, tc = discretise_continuous(axis, offset, step_deg)
        Rs.append(Rc)
        ts.append(tc)
    return close_group(np.concatenate(Rs), np.concatenate(ts), length_scale=length_scale, atol=atol)


def same_rotation_set(A: np.ndarray, B: np.ndarray, tol_deg: float = 1.0) -> bool:
    """True when rotation sets ``(S,3,3)`` and ``(S',3,3)`` match one-to-one within ``tol_deg``."""
    A = np.asarray(A, dtype=float).reshape(-1, 3, 3)
    B = np.asarray(B, dtype=float).reshape(-1, 3, 3)
    if len(A) != len(B):
        return False
    ang = so3.angle_between(A[:, None], B[None, :])
    tol = np.radians(tol_deg)
    return bool(np.all(ang.min(axis=1) <= tol) and np.all(ang.min(axis=0) <= tol))


def _axis_of(R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit axes ``(S,3)`` with a canonical sign and angles ``(S,)`` of rotations ``(S,3,3)``."""
    w = so3.log(R)
    ang = np.linalg.norm(w, axis=-1)
    axes = w / np.where(ang > 1e-12, ang, 1.0)[:, None]
    return _canonical_sign(axes), ang


def _canonical_sign(axes: np.ndarray) -> np.ndarray:
    """Flip each axis so its largest component is positive (an axis and its negative are one axis)."""
    axes = np.atleast_2d(np.asarray(axes, dtype=float))
    mag = np.abs(axes)
    k = np.argmax(mag >= mag.max(axis=1, keepdims=True) - 1e-3, axis=1)  # first of near-ties
    sgn = np.sign(axes[np.arange(len(axes)), k])
    sgn[sgn == 0] = 1.0
    return axes * sgn[:, None]


def _cyclic_axes(R: np.ndarray) -> list[tuple[np.ndarray, int]]:
    """Maximal cyclic subgroups of a finite rotation group ``(S,3,3)``: ``[(axis (3,), order)]``."""
    if len(R) <= 1:
        return []
    ax, ang = _axis_of(R)
    ax = ax[ang > 1e-6]
    out: list[list[Any]] = []
    for a in ax:
        for entry in out:
            if abs(float(entry[0] @ a)) > np.cos(np.radians(1.0)):
                entry[1] += 1
                break
        else:
            out.append([a, 2])
    return sorted(((np.asarray(a), int(n)) for a, n in out), key=lambda e: (-e[1], tuple(-np.abs(e[0]))))


# ============================================================================ detection


@dataclass(frozen=True)
class SymmetryReport:
    """Result of :func:`detect_symmetries`, in the units of the mesh it ran on.

    Attributes:
        discrete: ``[(axis (3,), order)]``, maximal cyclic subgroups of the discrete part.
        continuous: continuous axes ``(3,)``.
        rotations: ``(S, 3, 3)`` whole group, identity first, continuous axes discretised.
        translations: ``(S, 3)``: ``p ↦ R p + t`` (zero when ``offset`` is the origin).
        offset: ``(3,)`` the point every axis passes through.
        discrete_rotations / discrete_translations: ``(D, 3, 3)`` / ``(D, 3)`` the group of the
            discrete generators alone (identity first): what BOP lists as ``symmetries_discrete``.
        diameter: of the mesh, mesh units. ``scale_to_mm``: millimetres per mesh unit.
        tol, noise: acceptance tolerance and sampling noise, fractions of the diameter.
        axis_scores: ``[(axis, order or 0 for continuous, score)]`` for accepted axes.
    """

    discrete: list[tuple[np.ndarray, int]]
    continuous: list[np.ndarray]
    rotations: np.ndarray
    translations: np.ndarray
    offset: np.ndarray
    discrete_rotations: np.ndarray
    discrete_translations: np.ndarray
    continuous_step_deg: float
    diameter: float
    scale_to_mm: float
    tol: float
    noise: float
    seconds: float
    axis_scores: list[tuple[np.ndarray, int, float]]

    @property
    def is_symmetric(self) -> bool:
        return len(self.rotations) > 1

    def summary(self) -> str:
        """Short text, e.g. ``"none"``, ``"12-fold about z"``, ``"continuous about y + 2-fold about x"``."""
        return _summary_text(self.discrete, self.continuous)

    def to_models_info(self) -> dict[str, Any]:
        """BOP ``symmetries_discrete`` / ``symmetries_continuous`` (millimetres); empty keys omitted."""
        out: dict[str, Any] = {}
        if len(self.discrete_rotations) > 1:
            out["symmetries_discrete"] = [
                bop_matrix(R, t, self.scale_to_mm)
                for R, t in zip(self.discrete_rotations[1:], self.discrete_translations[1:], strict=True)
            ]
        if self.continuous:
            off = [float(v) for v in self.offset * self.scale_to_mm]
            out["symmetries_continuous"] = [{"axis": [float(v) for v in a], "offset": off} for a in self.continuous]
        return out

    def to_symmetries(self) -> dict[str, Any]:
        """Keyword arguments for ``ObjectModel.with_symmetries`` (mesh units)."""
        T = np.tile(np.eye(4), (max(len(self.discrete_rotations) - 1, 0), 1, 1))
        T[:, :3, :3] = self.discrete_rotations[1:]
        T[:, :3, 3] = self.discrete_translations[1:]
        return {
            "symmetries_discrete": T,
            "symmetries_continuous": [{"axis": a, "offset": self.offset} for a in self.continuous],
        }


def _summary_text(discrete: list[tuple[np.ndarray, int]], continuous: list[np.ndarray]) -> str:
    parts = [f"continuous about {_axis_name(a)}" for a in continuous]
    twofold = [a for a, n in discrete if n == 2]
    parts += [f"{n}-fold about {_axis_name(a)}" for a, n in discrete if n > 2]
    if len(twofold) > 2:
        parts.append(f"{len(twofold)} × 2-fold")
    else:
        parts += [f"2-fold about {_axis_name(a)}" for a in twofold]
    return " + ".join(parts) if parts else "none"


def describe_symmetries(model: ObjectModel) -> str:
    """The declared group of a model in the words of :meth:`SymmetryReport.summary`."""
    disc = model.symmetries_discrete
    R = np.concatenate([np.eye(3)[None], disc[:, :3, :3]]) if len(disc) else np.eye(3)[None]
    continuous = [np.asarray(c["axis"]) for c in model.symmetries_continuous]
    return _summary_text(_cyclic_axes(R), [_canonical_sign(a)[0] for a in continuous])


def _axis_name(a: np.ndarray) -> str:
    a = np.asarray(a, dtype=float)
    k = int(np.argmax(np.abs(a)))
    if abs(a[k]) > np.cos(np.radians(0.5)):
        return ("-" if a[k] < 0 else "") + "xyz"[k]
    return "[" + ", ".join(f"{v:.3f}" for v in a) + "]"


class _SurfaceDistance:
    """Distances from points to a mesh surface, approximated from a dense surface sample.

    With ``q`` the nearest reference sample, ``n`` its face normal and ``h`` the sample spacing,
    ``d = sqrt(d_n² + max(0, d_t - 1.5 h)²)`` where ``d_n``/``d_t`` are the normal/tangential parts
    of ``p - q``: exact on flat faces, without the ``~h`` floor of a nearest-sample distance.
    Distances are clipped at ``cap`` (set by the detector above any threshold it compares with),
    which lets the KD-tree stop early for points far off the surface.
    """

    def __init__(self, mesh: trimesh.Trimesh, diameter: float, n_ref: int | None, n_query: int, seed: int,
                 cap: float = 0.25):
        area = float(mesh.area)
        if n_ref is None:
            # Spacing ≈ 0.6 % of the diameter; the tangential slack absorbs the spacing, and
            # query time grows quickly with the tree size (3.6 µs/point at 100k, 1.4 at 20k).
            n_ref = int(np.clip(area / (0.006 * diameter) ** 2, 20_000, 50_000))
        ref, fi = trimesh.sample.sample_surface(mesh, n_ref, seed=seed)
        self.ref = np.asarray(ref, dtype=float)
        self.normals = np.asarray(mesh.face_normals[fi], dtype=float)
        self.tree = cKDTree(self.ref)
        self.h = float(np.sqrt(area / n_ref))
        q, _ = trimesh.sample.sample_surface(mesh, n_query, seed=seed + 1)
        self.query = np.asarray(q, dtype=float)
        self.diameter = float(diameter)
        self.cap = cap * self.diameter  # cap: fraction of the diameter

    def distances(self, P: np.ndarray) -> np.ndarray:
        """``(M, 3) -> (M,)`` approximate distances to the surface, clipped at ``cap``."""
        slack = 1.5 * self.h
        # eps: a neighbour within 1.3× the nearest distance is as good here, and ~1.6× faster.
        d, i = self.tree.query(P, eps=0.3, distance_upper_bound=self.cap + slack)
        hit = np.isfinite(d)
        out = np.full(len(P), self.cap)
        ih = i[hit]
        diff = P[hit] - self.ref[ih]
        dn = np.abs(np.einsum("ij,ij->i", diff, self.normals[ih]))
        dt = np.sqrt(np.maximum(d[hit] ** 2 - dn * dn, 0.0))
        out[hit] = np.minimum(np.sqrt(dn * dn + np.maximum(dt - slack, 0.0) ** 2), self.cap)
        return out

    def _rigid_dist(self, R: np.ndarray, t: np.ndarray, n: int | None) -> np.ndarray:
        Q = self.query if n is None else self.query[:n]
        out = np.empty((len(R), len(Q)))
        chunk = max(1, 400_000 // len(Q))
        for s in range(0, len(R), chunk):
            X = np.einsum("sij,nj->sni", R[s : s + chunk], Q) + t[s : s + chunk, None, :]
            out[s : s + chunk] = self.distances(X.reshape(-1, 3)).reshape(len(X), len(Q))
        return out

    def score_rigid(
        self, R: np.ndarray, t: np.ndarray, n: int | None = None, q: float = DEFAULT_QUANTILE
    ) -> np.ndarray:
        """``(S,3,3)``, ``(S,3)`` → ``(S,)`` distance quantile, fraction of the diameter."""
        R = np.asarray(R, dtype=float).reshape(-1, 3, 3)
        t = np.asarray(t, dtype=float).reshape(-1, 3)
        return np.quantile(self._rigid_dist(R, t, n), q, axis=1) / self.diameter

    def score(
        self, R: np.ndarray, centre: np.ndarray, n: int | None = None, q: float = DEFAULT_QUANTILE
    ) -> np.ndarray:
        """Rotations ``(S,3,3)`` about ``centre`` ``(3,)`` → ``(S,)`` quantile scores."""
        R = np.asarray(R, dtype=float).reshape(-1, 3, 3)
        c = np.asarray(centre, dtype=float)
        return self.score_rigid(R, c - R @ c, n, q)

    def mean(self, R: np.ndarray, centre: np.ndarray, n: int) -> float:
        """Mean clipped distance (fraction of the diameter): the refinement objective.

        Clipping makes it robust to the parts that do not match at all (small asymmetric details).
        """
        R = np.asarray(R, dtype=float).reshape(-1, 3, 3)
        c = np.asarray(centre, dtype=float)
        return float(self._rigid_dist(R, c - R @ c, n).mean() / self.diameter)


@dataclass
class _Axis:
    direction: np.ndarray  # (3,) unit
    point: np.ndarray  # (3,) on the axis
    order: int  # 0: continuous
    score: float


def _surface_moments(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted surface centroid ``(3,)`` and exact second moment ``(3,3)`` about it."""
    tri = np.asarray(mesh.triangles, dtype=float)
    A = np.asarray(mesh.area_faces, dtype=float)
    c = (A[:, None] * tri.mean(axis=1)).sum(axis=0) / A.sum()
    v = tri - c
    s = v.sum(axis=1)
    # ∫_T x xᵀ dA = A/12 (Σ v_i v_iᵀ + s sᵀ), s = Σ v_i
    M = np.einsum("f,fij->ij", A / 12.0, np.einsum("fki,fkj->fij", v, v) + np.einsum("fi,fj->fij", s, s))
    return c, M


def _perp_basis(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing ``a`` to a right-handed frame, aligned with coordinate axes if possible."""
    a = a / np.linalg.norm(a)
    # The most perpendicular coordinate axis: exactly perpendicular ones give clean snapped flips.
    e = np.zeros(3)
    e[int(np.argmin(np.abs(a)))] = 1.0
    u = e - (e @ a) * a
    u /= np.linalg.norm(u)
    return u, np.cross(a, u)


def _project_point(point: np.ndarray, line_point: np.ndarray, direction: np.ndarray) -> np.ndarray:
    d = point - line_point
    return line_point + (d @ direction) * direction


class _Detector:
    """The search state: the scorer, the acceptance threshold (fraction of the diameter, noise
    included), the sampling noise and the centroid every axis passes through."""

    def __init__(self, sd: _SurfaceDistance, thr: float, noise: float, max_order: int, centroid: np.ndarray):
        self.sd = sd
        self.thr = thr
        self.sd_noise = noise
        self.max_order = max_order
        self.centroid = centroid
        self.orders = np.arange(2, max_order + 1)

    # -------- probing one axis

    def _angles(self) -> np.ndarray:
        return np.concatenate([2 * np.pi * _CONTINUOUS_FRACTIONS, 2 * np.pi / self.orders])

    def _scores(self, direction: np.ndarray, point: np.ndarray, n: int | None) -> np.ndarray:
        return self.sd.score(rotation_about(direction, self._angles()), point, n)

    def probe(self, direction: np.ndarray, point: np.ndarray) -> _Axis | None:
        """Classify a candidate axis, refining it first when it passes only marginally."""
        direction = direction / np.linalg.norm(direction)
        nc = len(_CONTINUOUS_FRACTIONS)
        coarse = self._scores(direction, point, 500)
        promising = np.flatnonzero(coarse[nc:] <= 2.0 * self.thr)
        if len(promising) == 0 and not np.all(coarse[:nc] <= 2.0 * self.thr):
            return None
        # The largest promising angle constrains the axis best.
        i = 0 if len(promising) == 0 else int(promising[0])
        if coarse[nc + i] > self.sd_noise + 0.3 * (self.thr - self.sd_noise):
            direction, point = self.refine(direction, point, np.array([2 * np.pi / self.orders[i]]))
            coarse = self._scores(direction, point, 500)
        axis = self.classify(direction, point, coarse)
        if axis is None:
            return None
        return self.snap(axis)

    def classify(self, direction: np.ndarray, point: np.ndarray, coarse: np.ndarray | None = None
                 ) -> _Axis | None:
        """Continuous, order ``n`` or nothing.

        ``coarse``: 500-sample scores of :meth:`_angles`, to skip what clearly fails. A near-miss
        angle can pass alone (2π/13 for a 12-tooth gear, 10° about the long axis of a slender
        part), so the order is the largest N whose whole group C_N passes — C_N holds an element
        of at least 120°, where a diameter-relative tolerance is meaningful.
        """
        nc = len(_CONTINUOUS_FRACTIONS)
        if coarse is None:
            coarse = self._scores(direction, point, 500)
        coarse_ok = coarse <= 2.0 * self.thr
        if np.sum(coarse_ok[:nc]) >= 4:
            cont = self.sd.score(rotation_about(direction, 2 * np.pi * _CONTINUOUS_FRACTIONS), point)
            n_ok = int(np.sum(cont <= self.thr))
            # All unrelated angles pass; or most of them and every order: continuous, marginally.
            if n_ok == nc or (n_ok >= 4 and np.all(coarse_ok[nc:])):
                return _Axis(direction, point, 0, float(cont.max()))
        passing = self.orders[coarse_ok[nc:]]
        if len(passing) == 0:
            return None
        options = {int(n) for n in passing}
        lcm = int(np.lcm.reduce(passing.astype(object)))
        if lcm <= 360:
            options.add(lcm)
        for order in sorted(options, reverse=True):
            # Two elements far from the identity and from a half turn (which a 2-fold axis
            # passes) reject most wrong orders before the whole group is scored.
            ks = np.unique(np.clip(np.round(order * np.array([0.3719, 0.6311])), 1, order - 1))
            if np.any(self.sd.score(rotation_about(direction, 2 * np.pi * ks / order), point, 500)
                      > 2.0 * self.thr):
                continue
            group = rotation_about(direction, 2 * np.pi * np.arange(1, order) / order)
            if np.any(self.sd.score(group, point, 500) > 2.0 * self.thr):
                continue
            scores = self.sd.score(group, point)
            if np.all(scores <= self.thr):
                return _Axis(direction, point, order, float(scores.max()))
        return None

    def refine(self, direction: np.ndarray, point: np.ndarray, angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nelder–Mead on the axis direction (2 dof) and position (2 dof) for rotations by ``angles``."""
        from scipy.optimize import minimize

        u, v = _perp_basis(direction)
        d = self.sd.diameter

        def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            a = direction + x[0] * u + x[1] * v
            return a / np.linalg.norm(a), point + d * (x[2] * u + x[3] * v)

        def f(x: np.ndarray) -> float:
            a, p = unpack(x)
            return self.sd.mean(rotation_about(a, angles), p, 600)

        simplex = np.vstack([np.zeros(4), np.diag([0.02, 0.02, 0.01, 0.01])])
        res = minimize(f, np.zeros(4), method="Nelder-Mead",
                       options={"initial_simplex": simplex, "xatol": 1e-4, "fatol": 1e-6, "maxiter": 200})
        x = res.x if res.fun <= f(np.zeros(4)) else np.zeros(4)
        a, p = unpack(x)
        return a, _project_point(self.centroid, p, a)

    def _axis_score(self, direction: np.ndarray, point: np.ndarray, order: int) -> float:
        """Worst score over the axis' group (continuous: the unrelated test angles)."""
        if order == 0:
            angles = 2 * np.pi * _CONTINUOUS_FRACTIONS
        else:
            angles = 2 * np.pi * np.arange(1, order) / order
        return float(self.sd.score(rotation_about(direction, angles), point).max())

    def snap(self, axis: _Axis) -> _Axis:
        """Prefer a coordinate axis and a line through the origin when they still pass."""
        a = axis.direction
        k = int(np.argmax(np.abs(a)))
        snapped_dir = np.zeros(3)
        snapped_dir[k] = 1.0
        dir_ok = np.degrees(np.arccos(min(1.0, abs(a[k])))) < _SNAP_DEG
        origin = np.zeros(3)
        line_dist = np.linalg.norm(_project_point(origin, axis.point, a))
        centre_ok = line_dist < _SNAP_CENTRE * self.sd.diameter
        options = []
        if dir_ok and centre_ok:
            options.append((snapped_dir, origin))
        if dir_ok:
            options.append((snapped_dir, _project_point(self.centroid, axis.point, snapped_dir)))
        if centre_ok:
            options.append((a, origin))
        limit = min(self.thr, axis.score + 0.2 * (self.thr - self.sd_noise))
        for d, p in options:
            s = self._axis_score(d, p, axis.order)
            if s <= limit:
                return _Axis(d, p, axis.order, s)
        return axis

    # -------- 2-fold axes in a plane

    def sweep_flips(self, normal: np.ndarray, point: np.ndarray, main_order: int = 1, n_angles: int = 240
                    ) -> _Axis | None:
        """Best 2-fold axis perpendicular to ``normal`` through ``point``, if one passes.

        With an ``n``-fold main axis the flips come in sets ``φ + kπ/n``: the sweep covers
        ``[0, π/n)`` and the refinement fits the whole set, which pins φ far better than one flip.
        """
        from scipy.optimize import minimize_scalar

        u, v = _perp_basis(normal)
        n = max(int(main_order), 1)
        period = np.pi / n
        phi = period * np.arange(n_angles) / n_angles

        def flips(x: float | np.ndarray) -> np.ndarray:
            ang = np.asarray(x, dtype=float)[..., None] + period * np.arange(n)
            axes = np.cos(ang)[..., None] * u + np.sin(ang)[..., None] * v
            return rotation_about(axes.reshape(-1, 3), np.pi)

        # Mean distances, not the quantile: smoother, so the minima sit where the axis is.
        R0 = flips(phi)[::n]  # the first flip of every set
        c0 = point - R0 @ point
        coarse = self.sd._rigid_dist(R0, c0, 300).mean(axis=1)
        prev, nxt = np.roll(coarse, 1), np.roll(coarse, -1)  # the sweep is periodic
        minima = np.flatnonzero((coarse <= prev) & (coarse <= nxt))
        step = period / n_angles
        for i in minima[np.argsort(coarse[minima])][:3]:
            res = minimize_scalar(lambda x: self.sd.mean(flips(x), point, 600),
                                  bounds=(phi[i] - 1.5 * step, phi[i] + 1.5 * step), method="bounded",
                                  options={"xatol": 1e-6})
            scores = self.sd.score(flips(res.x), point)
            if np.all(scores <= self.thr):
                a = flips(res.x)[0]
                axis = _axis_of(a[None])[0][0]
                return self.snap(_Axis(axis, point, 2, float(scores.max())))
        return None

    # -------- all three moments equal

    def sphere_search(self, point: np.ndarray, known: list[tuple[np.ndarray, int]], n_dirs: int = 800
                      ) -> list[_Axis]:
        """Axes of order 2..5 or continuous anywhere, for parts whose moments are all equal (then
        the principal axes are arbitrary). Directions near ``known`` axes are skipped."""
        i = np.arange(n_dirs) + 0.5
        z = i / n_dirs  # upper hemisphere: an axis and its negative are the same
        r = np.sqrt(1 - z * z)
        golden = np.pi * (3.0 - np.sqrt(5.0))
        dirs = np.stack([r * np.cos(golden * i), r * np.sin(golden * i), z], axis=1)
        if known:
            K = np.array([a for a, _ in known])
            # Distinct axes of a finite group are ≥ 20.9° apart (icosahedral 5- vs 3-fold) unless
            # they are flips the known axes already generate.
            dirs = dirs[np.max(np.abs(dirs @ K.T), axis=1) < np.cos(np.radians(12.0))]
        if len(dirs) == 0:
            return []
        angles = np.array([np.pi, 2 * np.pi / 3, np.pi / 2, 2 * np.pi / 5, 2 * np.pi * 0.3719])
        coarse = np.stack(
            [self.sd.score(rotation_about(dirs, np.full(len(dirs), ang)), point, 150) for ang in angles], axis=1
        )
        found: list[_Axis] = []
        for col, ang in enumerate(angles):
            order = np.argsort(coarse[:, col])
            picked: list[np.ndarray] = []
            for j in order:
                if coarse[j, col] > 3.0 * self.thr or len(picked) >= 3:
                    break
                if any(abs(float(dirs[j] @ p)) > np.cos(np.radians(12.0)) for p in picked):
                    continue
                picked.append(dirs[j])
                d, p = self.refine(dirs[j], point, np.array([ang]))
                if any(abs(float(d @ a.direction)) > np.cos(np.radians(2.0)) for a in found):
                    continue
                ax = self.classify(d, p)
                if ax is not None:
                    found.append(self.snap(ax))
        return found


def _mesh_of(obj: Any, units: str) -> tuple[trimesh.Trimesh, float]:
    """The mesh to analyse and millimetres per mesh unit."""
    from activepose.objects.model import ObjectModel, _checked_mesh

    if isinstance(obj, (str, Path)):
        obj = ObjectModel.from_file(obj)
    if isinstance(obj, ObjectModel):
        return obj.mesh, 1000.0
    if isinstance(obj, trimesh.Trimesh):
        obj = _checked_mesh(obj, "detect_symmetries: mesh")  # same errors as ObjectModel
        if units == "mm":
            return obj, 1.0
        if units == "m":
            return obj, 1000.0
        if units != "auto":
            raise ValueError(f"detect_symmetries: units must be 'mm', 'm' or 'auto', got {units!r}")
        return obj, (1.0 if float(np.max(obj.extents)) > 1.0 else 1000.0)
    raise TypeError(
        f"detect_symmetries expects an ObjectModel, a trimesh.Trimesh or a path, got {type(obj).__name__}"
    )


def detect_symmetries(
    obj: ObjectModel | trimesh.Trimesh | str | Path,
    tol: float = DEFAULT_TOL,
    *,
    max_order: int = 36,
    continuous_step_deg: float | None = None,
    n_query: int = 3000,
    n_ref: int | None = None,
    units: str = "auto",
    seed: int = 0,
) -> SymmetryReport:
    """Find the rotational symmetry group of a part numerically (see the module docstring).

    Args:
        obj: an ``ObjectModel`` (metres), a mesh (``units``: "mm", "m" or "auto" by extents) or a
            mesh file path.
        tol: accepted extra distance, as a fraction of the diameter, at the 95 % quantile.
        max_order: highest order tested directly (higher ones are found as lcms of divisors).
        continuous_step_deg: discretisation of continuous axes in ``rotations``; None: the
            model's own step (5° for a bare mesh), so that groups compare one-to-one.
        n_query / n_ref: query and reference sample sizes (``n_ref`` None: from the area).

    Returns:
        A :class:`SymmetryReport` in the mesh's units.
    """
    from activepose.objects.model import DEFAULT_CONTINUOUS_STEP_DEG, ObjectModel, mesh_diameter

    t0 = time.perf_counter()
    if not tol > 0 or max_order < 2 or n_query < 100:
        raise ValueError(f"detect_symmetries: need tol > 0, max_order >= 2, n_query >= 100 "
                         f"(got {tol}, {max_order}, {n_query})")
    if continuous_step_deg is None:
        continuous_step_deg = (obj.continuous_step_deg if isinstance(obj, ObjectModel)
                               else DEFAULT_CONTINUOUS_STEP_DEG)
    mesh, scale_to_mm = _mesh_of(obj, units)
    diameter = mesh_diameter(mesh.vertices)
    # Distances are clipped above 4·thr: no comparison looks higher (the largest is 3·thr).
    sd = _SurfaceDistance(mesh, diameter, n_ref, n_query, seed, cap=0.25)
    c, M = _surface_moments(mesh)
    noise = float(sd.score(np.eye(3)[None], c)[0])
    thr = noise + tol
    sd.cap = 4.0 * thr * diameter
    det = _Detector(sd, thr, noise, max_order, c)

    lam, V = np.linalg.eigh(M)
    all_equal = (lam[-1] - lam[0]) / max(lam[-1], 1e-300) < _DEGENERATE_GAP
    found: list[_Axis] = []
    # Coordinate axes go first (CAD files are aligned: exact, no refinement needed); a principal
    # axis parallel to an accepted one adds nothing.
    bbox_centre = np.asarray(mesh.bounds, dtype=float).mean(axis=0)
    candidates = [(np.eye(3)[k], bbox_centre) for k in range(3)] + [(V[:, k], c) for k in range(3)]
    for direction, point in candidates:
        if any(abs(float(direction @ a.direction)) > np.cos(np.radians(3.0)) for a in found):
            continue
        ax = det.probe(direction, point)
        if ax is not None:
            found.append(ax)
    if all_equal and not any(a.order == 0 for a in found):
        # (Besides a continuous axis there can only be flips, found below.)
        found.extend(det.sphere_search(c, _group_axes(found, diameter)))
    found = _dedupe_axes(found)

    # 2-fold axes perpendicular to an axis whose companion moments are equal: every n ≥ 3-fold
    # or continuous axis, and the distinct principal axis of a degenerate pair.
    planes: list[tuple[np.ndarray, np.ndarray, int]] = []
    for k in range(3):
        j0, j1 = [j for j in range(3) if j != k]
        if abs(lam[j1] - lam[j0]) / max(lam[j1], lam[j0], 1e-300) >= _DEGENERATE_GAP:
            continue
        main = next((a for a in found if abs(float(a.direction @ V[:, k])) > np.cos(np.radians(5.0))), None)
        if main is None:
            planes.append((V[:, k], c, 1))
    planes += [(a.direction, _project_point(c, a.point, a.direction), a.order)
               for a in found if a.order == 0 or a.order >= 2]
    done: list[np.ndarray] = []
    for normal, point, order in planes:
        if any(abs(float(normal @ d)) > np.cos(np.radians(2.0)) for d in done):
            continue
        done.append(normal)
        known = _group_axes(found, diameter)
        if any(abs(float(normal @ ax)) < np.sin(np.radians(1.0)) for ax, n in known if n == 2):
            continue  # the group already flips this axis; one flip and C_n give all the others
        if order == 0:
            u, _ = _perp_basis(normal)
            score = det._axis_score(u, point, 2)
            flip = det.snap(_Axis(u, point, 2, score)) if score <= thr else None
        else:
            flip = det.sweep_flips(normal, point, max(order, 1))
        if flip is not None:
            found.append(flip)
    found = _dedupe_axes(found)

    report = _assemble(found, sd, thr, diameter, scale_to_mm, continuous_step_deg, tol, noise, t0)
    _LOG.debug("symmetry detection: %s in %.2fs (noise %.4f, thr %.4f)", report.summary(), report.seconds, noise, thr)
    return report


_GROUP_ATOL = 2e-3  # refined axes carry ~1e-4 rad of error; products must still coincide


def _group_axes(found: list[_Axis], diameter: float) -> list[tuple[np.ndarray, int]]:
    """Axes ``[(axis, order)]`` of the group the discrete axes found so far generate, plus the
    continuous ones (order 0)."""
    disc = [a for a in found if a.order >= 2]
    out: list[tuple[np.ndarray, int]] = [(a.direction, 0) for a in found if a.order == 0]
    if not disc:
        return out
    R = np.stack([rotation_about(a.direction, 2 * np.pi / a.order) for a in disc])
    try:
        G, _ = close_group(R, np.zeros((len(R), 3)), length_scale=diameter, max_size=500, atol=_GROUP_ATOL)
    except ValueError:
        return out + [(a.direction, a.order) for a in disc]
    return out + _cyclic_axes(G)


def _dedupe_axes(axes: list[_Axis]) -> list[_Axis]:
    """One entry per axis line direction: continuous beats any order, higher order beats lower."""
    out: list[_Axis] = []
    for a in sorted(axes, key=lambda a: (a.order != 0, -a.order, a.score)):
        if any(abs(float(a.direction @ b.direction)) > np.cos(np.radians(2.0)) for b in out):
            continue
        out.append(a)
    return out


def _common_point(axes: list[_Axis]) -> np.ndarray:
    """Least-squares intersection of the axis lines; the one nearest the origin if underdetermined."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for a in axes:
        P = np.eye(3) - np.outer(a.direction, a.direction)
        A += P
        b += P @ a.point
    return np.linalg.pinv(A, rcond=1e-8) @ b


def _assemble(
    found: list[_Axis],
    sd: _SurfaceDistance,
    thr: float,
    diameter: float,
    scale_to_mm: float,
    step_deg: float,
    tol: float,
    noise: float,
    t0: float,
) -> SymmetryReport:
    continuous = [a for a in found if a.order == 0]
    if len(continuous) > 1:
        _LOG.warning("part is symmetric about %d continuous axes (sphere-like); keeping only the first",
                     len(continuous))
        continuous = continuous[:1]
        found = [a for a in found if a.order != 0 or a is continuous[0]]
    discrete = [a for a in found if a.order >= 2]
    if continuous:
        # With a continuous axis w only one flip ⟂ w is a generator: two flips compose to a
        # rotation about w, and a discrete rotation about w is part of the continuous set.
        w = continuous[0].direction
        flips = [a for a in discrete if a.order == 2 and abs(float(a.direction @ w)) < np.sin(np.radians(2.0))]
        discrete = flips[:1]
        found = continuous + discrete
    while True:
        centre = _common_point(found) if found else np.zeros(3)
        if np.linalg.norm(centre) < 1e-9 * diameter:
            centre = np.zeros(3)
        Rg = [rotation_about(a.direction, 2 * np.pi / a.order)[None] for a in discrete]
        Rg_arr = np.concatenate(Rg) if Rg else np.zeros((0, 3, 3))
        try:
            Rd, td = close_group(Rg_arr, centre - Rg_arr @ centre, length_scale=diameter, max_size=500,
                                 atol=_GROUP_ATOL)
            R, t = symmetry_group(Rd[1:], td[1:], [(a.direction, centre) for a in continuous], step_deg,
                                  diameter, atol=_GROUP_ATOL)
            break
        except ValueError:
            # Inconsistent axes (numerically close, not a group): drop the weakest and retry.
            worst = max(range(len(discrete)), key=lambda i: discrete[i].score)
            bad_axis = discrete.pop(worst)
            _LOG.info("symmetry axes do not form a finite group; dropping the %d-fold axis %s",
                         bad_axis.order, np.round(bad_axis.direction, 4))
            found = [a for a in found if a is not bad_axis]
    bad = sd.score_rigid(R, t) > 1.5 * thr
    if np.any(bad):
        _LOG.warning("%d of %d generated symmetries fail the surface test; tolerance may be too loose",
                     int(bad.sum()), len(R))
    return SymmetryReport(
        discrete=_cyclic_axes(Rd),
        continuous=[_canonical_sign(a.direction)[0] for a in continuous],
        rotations=R,
        translations=t,
        offset=centre,
        discrete_rotations=Rd,
        discrete_translations=td,
        continuous_step_deg=float(step_deg),
        diameter=float(diameter),
        scale_to_mm=float(scale_to_mm),
        tol=float(tol),
        noise=float(noise),
        seconds=time.perf_counter() - t0,
        axis_scores=[(a.direction, a.order, a.score) for a in found],
    )


def symmetry_errors(
    obj: ObjectModel | trimesh.Trimesh,
    rotations: np.ndarray | None = None,
    translations: np.ndarray | None = None,
    *,
    quantile: float = DEFAULT_QUANTILE,
    n_query: int = 3000,
    seed: int = 0,
) -> np.ndarray:
    """How far each symmetry moves the surface off itself: ``(S,)``, fraction of the diameter.

    ``rotations`` ``(S,3,3)`` / ``translations`` ``(S,3)`` default to an ``ObjectModel``'s own
    symmetries. The identity scores the sampling noise; a real symmetry scores about the same.
    """
    from activepose.objects.model import ObjectModel, mesh_diameter

    if isinstance(obj, ObjectModel):
        mesh = obj.mesh
        rotations = obj.symmetries if rotations is None else rotations
        if translations is None:
            translations = obj.symmetry_offsets if rotations is obj.symmetries else None
    else:
        mesh = obj
    if rotations is None:
        raise ValueError("symmetry_errors needs rotations for a bare mesh")
    R = np.asarray(rotations, dtype=float).reshape(-1, 3, 3)
    t = np.zeros((len(R), 3)) if translations is None else np.asarray(translations, dtype=float).reshape(-1, 3)
    sd = _SurfaceDistance(mesh, mesh_diameter(mesh.vertices), None, n_query, seed)
    return sd.score_rigid(R, t, q=quantile)


# ============================================================================ inspection and I/O


def inspect_model(path: str | Path, tol: float = DEFAULT_TOL, models_info: Any = None) -> dict[str, Any]:
    """Facts about a mesh file for humans and the ``activepose model`` command (millimetres).

    Keys: ``path, name, obj_id, n_vertices, n_faces, watertight, diameter_mm, extents_mm, centroid_mm``
    (the surface centroid in the object frame: MEC-Net's vote point with ``--vote-point centroid``),
    ``declared`` (summary of the models_info symmetries, or None when there is no entry),
    ``detected`` (summary, discrete ``[{axis, order}]``, continuous axes, n_rotations,
    ``models_info`` BOP keys, seconds) and ``agrees`` (detected group == declared, or None).
    """
    from activepose.objects.model import ObjectModel, find_models_info_entry

    path = Path(path)
    model = ObjectModel.from_file(path, models_info=models_info)
    entry, _ = find_models_info_entry(path, models_info)
    report = detect_symmetries(model, tol, continuous_step_deg=model.continuous_step_deg)
    declared = None
    agrees = None
    if entry is not None:
        declared = {
            "n_discrete": len(model.symmetries_discrete),
            "continuous_axes": [[float(v) for v in c["axis"]] for c in model.symmetries_continuous],
            "n_rotations": model.n_symmetries,
        }
        agrees = same_rotation_set(report.rotations, model.symmetries, tol_deg=2.0)
    mesh = model.mesh
    return {
        "path": str(path),
        "name": model.name,
        "obj_id": model.obj_id,
        "n_vertices": int(len(mesh.vertices)),
        "n_faces": int(len(mesh.faces)),
        "watertight": bool(mesh.is_watertight),
        "diameter_mm": model.diameter * 1e3,
        "extents_mm": [float(v) * 1e3 for v in model.extents],
        "centroid_mm": [float(v) * 1e3 for v in model.vote_point("centroid")],
        "declared": declared,
        "detected": {
            "summary": report.summary(),
            "discrete": [{"axis": [float(v) for v in a], "order": n} for a, n in report.discrete],
            "continuous": [[float(v) for v in a] for a in report.continuous],
            "n_rotations": int(len(report.rotations)),
            "models_info": report.to_models_info(),
            "seconds": report.seconds,
        },
        "agrees": agrees,
    }


def write_models_info(models: Mapping[int, ObjectModel | Mapping[str, Any]], path: str | Path) -> Path:
    """Write a BOP ``models_info.json`` (mm) atomically: temp file in the same folder, then rename.

    ``models``: object id → ``ObjectModel`` or a ready entry dict.
    """
    from activepose.io import atomic_write_text
    from activepose.objects.model import ObjectModel

    path = Path(path)
    table: dict[str, Any] = {}
    for key in sorted(models, key=int):
        value = models[key]
        if isinstance(value, ObjectModel):
            table[str(int(key))] = value.to_models_info_entry()
        elif isinstance(value, Mapping):
            table[str(int(key))] = dict(value)
        else:
            raise TypeError(f"{path}: entry {key} must be an ObjectModel or a dict, got {type(value).__name__}")
    return atomic_write_text(path, json.dumps(table, indent=2) + "\n")
