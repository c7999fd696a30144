"""The surface test and the axis search behind :func:`~activepose.objects.symmetry.detect_symmetries`.

:class:`SurfaceDistance` scores a rigid map by a quantile of the distances from mapped surface samples to
the surface (fraction of the diameter); :class:`AxisSearch` probes, refines, snaps and classifies
candidate axes with it (continuous, or the order of the largest cyclic group that passes whole).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from activepose.objects.groups import axes_and_angles, rotation_about

__all__ = ["DEFAULT_QUANTILE", "SurfaceDistance", "Axis", "AxisSearch", "surface_moments", "perp_basis",
           "project_point"]

DEFAULT_QUANTILE = 0.95
"""Quantile of the distances that scores a map: small details (a thread, small holes) cannot hide a symmetry."""
# Fractions of a turn with no common structure: a part passing all of them is continuous.
_CONTINUOUS_FRACTIONS = np.array([0.0917, 0.2383, 0.3719, 0.4643, 0.6311, 0.7777, 0.9137])
_SNAP_DEG = 1.5
_SNAP_CENTRE = 0.01  # of the diameter


class SurfaceDistance:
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
class Axis:
    """A candidate symmetry axis found by the search."""

    direction: np.ndarray  # (3,) unit
    point: np.ndarray  # (3,) on the axis
    order: int  # 0: continuous
    score: float


def surface_moments(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """Area-weighted surface centroid ``(3,)`` and exact second moment ``(3,3)`` about it."""
    tri = np.asarray(mesh.triangles, dtype=float)
    A = np.asarray(mesh.area_faces, dtype=float)
    c = (A[:, None] * tri.mean(axis=1)).sum(axis=0) / A.sum()
    v = tri - c
    s = v.sum(axis=1)
    # ∫_T x xᵀ dA = A/12 (Σ v_i v_iᵀ + s sᵀ), s = Σ v_i
    M = np.einsum("f,fij->ij", A / 12.0, np.einsum("fki,fkj->fij", v, v) + np.einsum("fi,fj->fij", s, s))
    return c, M


def perp_basis(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing ``a`` to a right-handed frame, aligned with coordinate axes if possible."""
    a = a / np.linalg.norm(a)
    # The most perpendicular coordinate axis: exactly perpendicular ones give clean snapped flips.
    e = np.zeros(3)
    e[int(np.argmin(np.abs(a)))] = 1.0
    u = e - (e @ a) * a
    u /= np.linalg.norm(u)
    return u, np.cross(a, u)


def project_point(point: np.ndarray, line_point: np.ndarray, direction: np.ndarray) -> np.ndarray:
    d = point - line_point
    return line_point + (d @ direction) * direction


class AxisSearch:
    """The search state: the scorer, the acceptance threshold (fraction of the diameter, noise
    included), the sampling noise and the centroid every axis passes through."""

    def __init__(self, sd: SurfaceDistance, thr: float, noise: float, max_order: int, centroid: np.ndarray):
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

    def probe(self, direction: np.ndarray, point: np.ndarray) -> Axis | None:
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
                 ) -> Axis | None:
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
                return Axis(direction, point, 0, float(cont.max()))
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
                return Axis(direction, point, order, float(scores.max()))
        return None

    def refine(self, direction: np.ndarray, point: np.ndarray, angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nelder–Mead on the axis direction (2 dof) and position (2 dof) for rotations by ``angles``."""
        from scipy.optimize import minimize

        u, v = perp_basis(direction)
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
        return a, project_point(self.centroid, p, a)

    def axis_score(self, direction: np.ndarray, point: np.ndarray, order: int) -> float:
        """Worst score over the axis' group (continuous: the unrelated test angles)."""
        if order == 0:
            angles = 2 * np.pi * _CONTINUOUS_FRACTIONS
        else:
            angles = 2 * np.pi * np.arange(1, order) / order
        return float(self.sd.score(rotation_about(direction, angles), point).max())

    def snap(self, axis: Axis) -> Axis:
        """Prefer a coordinate axis and a line through the origin when they still pass."""
        a = axis.direction
        k = int(np.argmax(np.abs(a)))
        snapped_dir = np.zeros(3)
        snapped_dir[k] = 1.0
        dir_ok = np.degrees(np.arccos(min(1.0, abs(a[k])))) < _SNAP_DEG
        origin = np.zeros(3)
        line_dist = np.linalg.norm(project_point(origin, axis.point, a))
        centre_ok = line_dist < _SNAP_CENTRE * self.sd.diameter
        options = []
        if dir_ok and centre_ok:
            options.append((snapped_dir, origin))
        if dir_ok:
            options.append((snapped_dir, project_point(self.centroid, axis.point, snapped_dir)))
        if centre_ok:
            options.append((a, origin))
        limit = min(self.thr, axis.score + 0.2 * (self.thr - self.sd_noise))
        for d, p in options:
            s = self.axis_score(d, p, axis.order)
            if s <= limit:
                return Axis(d, p, axis.order, s)
        return axis

    # -------- 2-fold axes in a plane

    def sweep_flips(self, normal: np.ndarray, point: np.ndarray, main_order: int = 1, n_angles: int = 240
                    ) -> Axis | None:
        """Best 2-fold axis perpendicular to ``normal`` through ``point``, if one passes.

        With an ``n``-fold main axis the flips come in sets ``φ + kπ/n``: the sweep covers
        ``[0, π/n)`` and the refinement fits the whole set, which pins φ far better than one flip.
        """
        from scipy.optimize import minimize_scalar

        u, v = perp_basis(normal)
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
                axis = axes_and_angles(a[None])[0][0]
                return self.snap(Axis(axis, point, 2, float(scores.max())))
        return None

    # -------- all three moments equal

    def sphere_search(self, point: np.ndarray, known: list[tuple[np.ndarray, int]], n_dirs: int = 800
                      ) -> list[Axis]:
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
        found: list[Axis] = []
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
