"""Physical consistency of a bin's estimates: two rigid parts cannot share space.

A wrong pairing of identical parts ("ghost") or a second estimate of one part is placed where real parts
are, so most false estimates share volume with another estimate, while real parts share none.
:func:`suppress_interpenetrating` keeps, of two estimates that interpenetrate, the better one.

The part's volume is a voxel grid of the mesh's inside, built once per part (:class:`PartVolume`). The share
of estimate ``i``'s volume inside estimate ``j`` is the share of ``i``'s interior samples that fall in ``j``'s
grid (:func:`overlap_matrix`); :func:`overlap_matrix_reference` asks the mesh itself (ray parity, one point at a
time) and is kept to test the grid against.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass

import numpy as np
import trimesh

from activepose.errors import InputError

__all__ = [
    "MAX_OVERLAP",
    "PartVolume",
    "fit_rank",
    "overlap_matrix",
    "overlap_matrix_reference",
    "part_volume",
    "suppress_interpenetrating",
]

_LOG = logging.getLogger(__name__)

MAX_OVERLAP = 0.05
"""Share of an estimate's volume inside a better one above which it is taken for false. Correct estimates of
touching parts overlap by their pose errors (interlocked rings the most), which stays below this."""

_SEED = 0


@dataclass(frozen=True, eq=False)
class PartVolume:
    """The inside of a part as a voxel grid in its object frame."""

    occupancy: np.ndarray
    """``(X, Y, Z)`` bool: voxel centres inside the mesh."""
    origin_o: np.ndarray
    """``(3,)`` centre of voxel ``(0, 0, 0)`` in the object frame (m)."""
    pitch_m: float
    """Voxel edge (m)."""
    samples_o: np.ndarray
    """``(N, 3)`` interior voxel centres (object frame, m), at most ``max_samples`` of them: the points whose
    share inside another estimate is the overlap."""
    radius_m: float
    """Largest distance of an interior point from the object origin (m): estimates farther apart than twice
    this cannot overlap."""

    @classmethod
    def from_mesh(cls, mesh: trimesh.Trimesh, voxels_per_diameter: int = 40, max_samples: int = 2000,
                  where: str = "mesh") -> PartVolume:
        """Voxelise a mesh (object frame, m). The pitch is the smaller of the diameter over
        ``voxels_per_diameter`` and a sixth of the thinnest extent, so thin parts keep an inside.

        Inside is decided per column of voxels by the parity of the mesh crossings of one ray along the
        column (a few hundred ray casts, not one per voxel); the columns sit a fraction of a pitch off the
        grid's axes so that rays miss the mesh's edges and vertices, which lie on round coordinates. A closed
        mesh needs columns along z only. A mesh with holes (CAD exports often have them) is cast along x, y
        and z and a voxel is inside where two of the three agree: a ray through a hole flips one column of
        one axis."""
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
            raise InputError(f"{where}: need a non-empty triangle mesh")
        if voxels_per_diameter < 4 or max_samples < 1:
            raise InputError(f"{where}: need voxels_per_diameter >= 4 and max_samples >= 1, got "
                             f"{voxels_per_diameter} and {max_samples}")
        lo, hi = mesh.bounds
        ext = hi - lo
        diameter = float(np.linalg.norm(ext))
        pitch = min(diameter / voxels_per_diameter, float(ext.min()) / 6.0)
        if not pitch > 0:
            raise InputError(f"{where}: the mesh is flat (extents {ext.tolist()} m), so it has no inside")
        n = np.ceil(ext / pitch).astype(int) + 1
        origin = lo + 0.5 * (ext - pitch * (n - 1)) + np.array([0.1234, 0.2345, 0.3456]) * pitch
        if mesh.is_watertight:
            occ = _column_parity(mesh, origin, pitch, n, 2)
        else:
            occ = sum(_column_parity(mesh, origin, pitch, n, a).astype(np.uint8) for a in range(3)) >= 2
        idx = np.argwhere(occ)
        if len(idx) == 0:
            raise InputError(f"{where}: no voxel centre falls inside the mesh (pitch {pitch * 1e3:.2f} mm)")
        samples = origin + pitch * idx
        radius = float(np.linalg.norm(samples, axis=1).max())
        if len(samples) > max_samples:
            samples = samples[np.random.default_rng(_SEED).choice(len(samples), max_samples, replace=False)]
        return cls(occ, origin, float(pitch), samples, radius)

    def contains(self, p_o: np.ndarray) -> np.ndarray:
        """``(...,)`` bool: whether points ``p_o (..., 3)`` (object frame, m) fall in an inside voxel."""
        idx = np.rint((np.asarray(p_o, dtype=float) - self.origin_o) / self.pitch_m).astype(np.int64)
        ok = np.all((idx >= 0) & (idx < np.array(self.occupancy.shape)), axis=-1)
        out = np.zeros(ok.shape, dtype=bool)
        i = idx[ok]
        out[ok] = self.occupancy[i[:, 0], i[:, 1], i[:, 2]]
        return out


def _column_parity(mesh: trimesh.Trimesh, origin: np.ndarray, pitch: float, n: np.ndarray, axis: int) -> np.ndarray:
    """``(X, Y, Z)`` bool: voxel centres with an odd number of mesh crossings before them along ``axis``, one
    ray per column of voxels from below the mesh."""
    a, b = [k for k in range(3) if k != axis]
    ca, cb = np.meshgrid(origin[a] + pitch * np.arange(n[a]), origin[b] + pitch * np.arange(n[b]), indexing="ij")
    starts = np.zeros((ca.size, 3))
    starts[:, a], starts[:, b], starts[:, axis] = ca.ravel(), cb.ravel(), mesh.bounds[0, axis] - pitch
    direction = np.zeros((ca.size, 3))
    direction[:, axis] = 1.0
    loc, ray, _ = mesh.ray.intersects_location(starts, direction, multiple_hits=True)
    centres = origin[axis] + pitch * np.arange(n[axis])
    col = np.zeros((ca.size, n[axis]), dtype=bool)
    for r in np.unique(ray):
        col[r] = np.searchsorted(np.sort(loc[ray == r, axis]), centres) % 2 == 1
    # (a, b, axis) back to (x, y, z)
    return np.moveaxis(col.reshape(n[a], n[b], n[axis]), [0, 1, 2], [a, b, axis])


def part_volume(model) -> PartVolume | None:
    """The volume of ``model`` (:class:`~activepose.objects.ObjectModel`), or ``None``, with a warning, when it
    has none (no mesh, or one with no voxel inside): then nothing is suppressed for interpenetration. Kept for
    the last few models, as every session of an evaluation asks for it."""
    if getattr(model, "mesh", None) is None:
        return None
    return _cached_volume(model)


@functools.lru_cache(maxsize=8)
def _cached_volume(model) -> PartVolume | None:
    try:
        return PartVolume.from_mesh(model.mesh, where=f"{getattr(model, 'name', 'part')} mesh")
    except ValueError as e:
        _LOG.warning("%s; estimates are not checked for interpenetration", e)
        return None


def _check_poses(T_w_o) -> np.ndarray:
    T = np.asarray(T_w_o, dtype=float)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise InputError(f"T_w_o must have shape (E, 4, 4), got {T.shape}")
    if not np.isfinite(T).all():
        raise InputError("T_w_o holds NaN or infinite values")
    return T


def _near_pairs(T: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    d = np.linalg.norm(T[:, None, :3, 3] - T[None, :, :3, 3], axis=-1)
    i, j = np.nonzero(d < 2.0 * radius_m)
    keep = i != j
    return i[keep], j[keep]


def overlap_matrix(T_w_o: np.ndarray, volume: PartVolume) -> np.ndarray:
    """``(E, E)``: entry ``[i, j]`` is the share of estimate ``i``'s volume inside estimate ``j`` (0 on the
    diagonal and for pairs farther apart than twice the part's radius). ``T_w_o (E, 4, 4)``: poses of one part
    type. For identical parts the matrix is symmetric up to the grid's resolution."""
    T = _check_poses(T_w_o)
    out = np.zeros((len(T), len(T)))
    i, j = _near_pairs(T, volume.radius_m)
    if len(i) == 0:
        return out
    # p_j = R_jᵀ (R_i s + t_i − t_j): every pair's samples in one batch.
    R_ji = np.einsum("pki,pkj->pij", T[j, :3, :3], T[i, :3, :3])
    t_ji = np.einsum("pki,pk->pi", T[j, :3, :3], T[i, :3, 3] - T[j, :3, 3])
    p = np.einsum("pij,nj->pni", R_ji, volume.samples_o) + t_ji[:, None]
    out[i, j] = volume.contains(p).mean(axis=1)
    return out


def overlap_matrix_reference(T_w_o: np.ndarray, mesh: trimesh.Trimesh, samples_o: np.ndarray) -> np.ndarray:
    """:func:`overlap_matrix` asked of the mesh: each pair's samples, one pair at a time, tested with
    ``mesh.contains`` (exact, slow). Pairs are not skipped by distance."""
    T = _check_poses(T_w_o)
    out = np.zeros((len(T), len(T)))
    for a in range(len(T)):
        p_w = samples_o @ T[a, :3, :3].T + T[a, :3, 3]
        for b in range(len(T)):
            if a != b:
                p_b = (p_w - T[b, :3, 3]) @ T[b, :3, :3]
                out[a, b] = mesh.contains(p_b).mean()
    return out


def fit_rank(cost: np.ndarray, support: np.ndarray) -> np.ndarray:
    """``(E,)`` ranks (0 best) for :func:`suppress_interpenetrating`: lower alignment ``cost (E,)`` first, no
    cost (NaN) last, then higher ``support (E,)``. Of a ghost and the part it sits in, the part fits its views'
    edges better; support ranks worse."""
    cost = np.asarray(cost, dtype=float)
    order = np.lexsort((-np.asarray(support, dtype=float), np.where(np.isfinite(cost), cost, np.inf)))
    rank = np.empty(len(cost))
    rank[order] = np.arange(len(cost))
    return rank


def suppress_interpenetrating(T_w_o: np.ndarray, rank: np.ndarray, volume: PartVolume,
                              max_overlap: float = MAX_OVERLAP) -> np.ndarray:
    """``(E,)`` bool: estimates kept when, best first (``rank (E,)``, lower is better), one is dropped if it
    and an estimate already kept share more than ``max_overlap`` of either's volume. Dropped estimates do
    not suppress others."""
    T = _check_poses(T_w_o)
    rank = np.asarray(rank, dtype=float)
    if rank.shape != (len(T),):
        raise InputError(f"rank must have shape ({len(T)},), got {rank.shape}")
    if not 0.0 <= max_overlap <= 1.0:  # also refuses NaN
        raise InputError(f"max_overlap must be in [0, 1], got {max_overlap}")
    ov = overlap_matrix(T, volume)
    clash = np.maximum(ov, ov.T) > max_overlap
    keep = np.zeros(len(T), dtype=bool)
    for e in np.argsort(rank, kind="stable"):
        keep[e] = not (clash[e] & keep).any()
    return keep
