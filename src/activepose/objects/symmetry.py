"""Numerical detection of the rotational symmetry group of a part from its mesh.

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
   The default tolerance lies between what declared symmetries of CAD parts score and what the
   closest non-symmetries (a hex nut's flip, 10° about its axis) score.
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

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from activepose.errors import InputError
from activepose.objects.axis_search import (
    DEFAULT_QUANTILE,
    Axis,
    AxisSearch,
    SurfaceDistance,
    perp_basis,
    project_point,
    surface_moments,
)
from activepose.objects.groups import (
    bop_matrix,
    canonical_sign,
    close_group,
    cyclic_axes,
    group_summary,
    rotation_about,
    symmetry_group,
)
from activepose.objects.model import DEFAULT_CONTINUOUS_STEP_DEG, ObjectModel, checked_mesh, mesh_diameter

__all__ = ["SymmetryReport", "DEFAULT_TOL", "detect_symmetries", "symmetry_errors"]

_LOG = logging.getLogger(__name__)

DEFAULT_TOL = 0.02
"""Accepted extra distance at the 95 % quantile, as a fraction of the diameter."""
_DEGENERATE_GAP = 0.05  # relative eigenvalue gap under which two moments count as equal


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
        return group_summary(self.discrete, self.continuous)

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


def _mesh_of(obj: Any, units: str) -> tuple[trimesh.Trimesh, float]:
    """The mesh to analyse and millimetres per mesh unit."""
    if isinstance(obj, (str, Path)):
        obj = ObjectModel.from_file(obj)
    if isinstance(obj, ObjectModel):
        return obj.mesh, 1000.0
    if isinstance(obj, trimesh.Trimesh):
        obj = checked_mesh(obj, "detect_symmetries: mesh")  # same errors as ObjectModel
        if units == "mm":
            return obj, 1.0
        if units == "m":
            return obj, 1000.0
        if units != "auto":
            raise InputError(f"detect_symmetries: units must be 'mm', 'm' or 'auto', got {units!r}")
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
    t0 = time.perf_counter()
    if not tol > 0 or max_order < 2 or n_query < 100:
        raise InputError(f"detect_symmetries: need tol > 0, max_order >= 2, n_query >= 100 "
                         f"(got {tol}, {max_order}, {n_query})")
    if continuous_step_deg is None:
        continuous_step_deg = (obj.continuous_step_deg if isinstance(obj, ObjectModel)
                               else DEFAULT_CONTINUOUS_STEP_DEG)
    mesh, scale_to_mm = _mesh_of(obj, units)
    diameter = mesh_diameter(mesh.vertices)
    # Distances are clipped above 4·thr: no comparison looks higher (the largest is 3·thr).
    sd = SurfaceDistance(mesh, diameter, n_ref, n_query, seed, cap=0.25)
    c, M = surface_moments(mesh)
    noise = float(sd.score(np.eye(3)[None], c)[0])
    thr = noise + tol
    sd.cap = 4.0 * thr * diameter
    det = AxisSearch(sd, thr, noise, max_order, c)

    lam, V = np.linalg.eigh(M)
    all_equal = (lam[-1] - lam[0]) / max(lam[-1], 1e-300) < _DEGENERATE_GAP
    found: list[Axis] = []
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
    planes += [(a.direction, project_point(c, a.point, a.direction), a.order)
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
            u, _ = perp_basis(normal)
            score = det.axis_score(u, point, 2)
            flip = det.snap(Axis(u, point, 2, score)) if score <= thr else None
        else:
            flip = det.sweep_flips(normal, point, max(order, 1))
        if flip is not None:
            found.append(flip)
    found = _dedupe_axes(found)

    report = _assemble(found, sd, thr, diameter, scale_to_mm, continuous_step_deg, tol, noise, t0)
    _LOG.debug("symmetry detection: %s in %.2fs (noise %.4f, thr %.4f)", report.summary(), report.seconds, noise, thr)
    return report


_GROUP_ATOL = 2e-3  # refined axes carry ~1e-4 rad of error; products must still coincide


def _group_axes(found: list[Axis], diameter: float) -> list[tuple[np.ndarray, int]]:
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
    return out + cyclic_axes(G)


def _dedupe_axes(axes: list[Axis]) -> list[Axis]:
    """One entry per axis line direction: continuous beats any order, higher order beats lower."""
    out: list[Axis] = []
    for a in sorted(axes, key=lambda a: (a.order != 0, -a.order, a.score)):
        if any(abs(float(a.direction @ b.direction)) > np.cos(np.radians(2.0)) for b in out):
            continue
        out.append(a)
    return out


def _common_point(axes: list[Axis]) -> np.ndarray:
    """Least-squares intersection of the axis lines; the one nearest the origin if underdetermined."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for a in axes:
        P = np.eye(3) - np.outer(a.direction, a.direction)
        A += P
        b += P @ a.point
    return np.linalg.pinv(A, rcond=1e-8) @ b


def _assemble(
    found: list[Axis],
    sd: SurfaceDistance,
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
        discrete=cyclic_axes(Rd),
        continuous=[canonical_sign(a.direction)[0] for a in continuous],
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
    if isinstance(obj, ObjectModel):
        mesh = obj.mesh
        rotations = obj.symmetries if rotations is None else rotations
        if translations is None:
            translations = obj.symmetry_offsets if rotations is obj.symmetries else None
    else:
        mesh = obj
    if rotations is None:
        raise InputError("symmetry_errors needs rotations for a bare mesh")
    R = np.asarray(rotations, dtype=float).reshape(-1, 3, 3)
    t = np.zeros((len(R), 3)) if translations is None else np.asarray(translations, dtype=float).reshape(-1, 3)
    sd = SurfaceDistance(mesh, mesh_diameter(mesh.vertices), None, n_query, seed)
    return sd.score_rigid(R, t, q=quantile)
