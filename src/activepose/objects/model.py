"""``ObjectModel``: one rigid part — mesh, diameter, surface samples and its symmetry group.

Everything inside is in **metres** in the object frame. BOP files are millimetres; they are
converted here, at load time, and back in :meth:`ObjectModel.to_models_info_entry`.

Symmetries are held twice:

* ``symmetries_discrete`` ``(D, 4, 4)`` and ``symmetries_continuous`` (axis + offset) as
  declared, BOP style, so ``models_info.json`` can be written back unchanged in meaning
  (the discrete set is completed to its group, as BOP lists every element);
* ``symmetries`` ``(S, 3, 3)`` / ``symmetry_offsets`` ``(S, 3)``: the finite group the estimator
  and the metrics use — continuous symmetries discretised every ``continuous_step_deg``,
  products with the discrete ones, identity first. ``p ↦ R p + t`` maps the part onto itself.

The default continuous step is 5°: the closest discretised equivalent is then at most 2.5° away,
well inside the 10° of the 5 mm / 10° metric and the estimator's 30° gate, while a
continuous axis with a 2-fold flip stays at 144 elements. BOP's toolkit discretises more finely
(~1.1°), which only costs time here.
"""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import trimesh

from activepose.errors import InputError
from activepose.objects.groups import bop_matrix, declared_group
from activepose.objects.models_info import (
    as_continuous,
    as_rigid_array,
    find_models_info_entry,
    name_from_names_json,
    obj_id_from_name,
    parse_bop_symmetries,
)

__all__ = [
    "ObjectModel",
    "DEFAULT_CONTINUOUS_STEP_DEG",
    "DEFAULT_N_POINTS",
    "mesh_diameter",
    "sample_surface_points",
    "checked_mesh",
    "VOTE_POINTS",
    "vote_point",
]

_LOG = logging.getLogger(__name__)

DEFAULT_CONTINUOUS_STEP_DEG = 5.0
DEFAULT_N_POINTS = 1000
_POINTS_SEED = 0
_MM = 1e-3  # metres per millimetre
VOTE_POINTS = ("origin", "centroid")
"""Where MEC-Net's vector field points on a part (:func:`vote_point`): a choice recorded with the weights."""

Units = Literal["mm", "m", "in", "auto"]


@dataclass(frozen=True, eq=False, repr=False)
class ObjectModel:
    """A rigid part in metres. Build with :meth:`from_file` or :meth:`from_trimesh`.

    Attributes:
        name: human-readable name.
        mesh: triangle mesh, metres, object frame. Treat as read-only (it keys caches).
        diameter: largest vertex-to-vertex distance (m), exact over the convex hull.
        points: ``(N, 3)`` evenly spread surface samples (m), deterministic.
        symmetries: ``(S, 3, 3)`` symmetry rotations, identity first.
        symmetry_offsets: ``(S, 3)`` translations (m): ``p ↦ R p + t``; zero when the axes
            pass through the origin (the BOP convention).
        symmetries_discrete: ``(D, 4, 4)`` declared discrete symmetries (translation in m),
            identity excluded, completed to a group.
        symmetries_continuous: declared continuous symmetries, each
            ``{"axis": (3,) unit, "offset": (3,) m}`` (a point on the axis).
        continuous_step_deg: discretisation step of the continuous symmetries.
        obj_id: BOP object id, when known.
        source: file the mesh came from, when any.
        model_hash: sha1 of the geometry and the symmetry group; keys template caches.
    """

    name: str
    mesh: trimesh.Trimesh
    diameter: float
    points: np.ndarray
    symmetries: np.ndarray
    symmetry_offsets: np.ndarray
    symmetries_discrete: np.ndarray
    symmetries_continuous: tuple[dict[str, np.ndarray], ...]
    continuous_step_deg: float
    obj_id: int | None
    source: Path | None
    model_hash: str

    # ------------------------------------------------------------------ constructors

    @classmethod
    def from_file(
        cls,
        path: str | Path,
        models_info: str | Path | Mapping[str, Any] | None = None,
        name: str | None = None,
        units: Units = "auto",
        continuous_step_deg: float = DEFAULT_CONTINUOUS_STEP_DEG,
        n_points: int = DEFAULT_N_POINTS,
    ) -> ObjectModel:
        """Load a PLY/STL/OBJ mesh and its BOP symmetry entry.

        Args:
            path: mesh file. A BOP name ``obj_NNNNNN.ply`` gives the object id.
            models_info: a BOP ``models_info.json`` path (entry looked up by the id in the file
                name), one entry as a dict, or a whole ``{id: entry}`` mapping. ``None``: use the
                ``models_info.json`` beside the file if it has an entry for this id, else no
                symmetry.
            name: defaults to ``names.json`` beside the file (id → name) or the file stem.
            units: units of the file (``"mm"``, ``"m"``, ``"in"``). ``"auto"``: millimetres when a
                models_info entry with a diameter is used (BOP is mm); otherwise millimetres when the
                largest extent exceeds 1.0 (no bin-picking part is a metre long), else metres; a part
                that is then not 3 mm to 1 m across is refused (state the units).
            continuous_step_deg: discretisation step of continuous symmetries.
            n_points: number of surface samples in ``points``.

        Raises:
            FileNotFoundError: the mesh or the models_info file does not exist.
            InputError: unreadable/empty/degenerate mesh, missing entry, bad symmetry.
        """
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"{path}: mesh file does not exist")
        if not path.is_file():
            raise InputError(f"{path}: not a regular file")
        if path.stat().st_size == 0:
            raise InputError(f"{path}: mesh file is empty")
        try:
            # unprocessed first: trimesh's processing drops NaN vertices and the faces on them without a word
            loaded = trimesh.load(str(path), force="mesh", process=False)
        except Exception as exc:  # trimesh raises many types for corrupt files
            raise InputError(f"{path}: cannot read mesh ({type(exc).__name__}: {exc})") from exc
        if not isinstance(loaded, trimesh.Trimesh):
            raise InputError(f"{path}: file holds no triangle mesh (got {type(loaded).__name__})")
        raw_v, raw_f = np.asarray(loaded.vertices), np.asarray(loaded.faces)
        if not np.all(np.isfinite(raw_v)):
            bad = int(np.flatnonzero(~np.isfinite(raw_v).all(axis=1))[0])
            raise InputError(f"{path}: vertex {bad} has NaN or infinite coordinates {raw_v[bad].tolist()}")
        if raw_f.size and (raw_f.min() < 0 or raw_f.max() >= len(raw_v)):
            raise InputError(f"{path}: a face names vertex {int(raw_f.max())}, the file has {len(raw_v)} vertices")
        loaded.process()

        entry, entry_where = find_models_info_entry(path, models_info)
        obj_id = obj_id_from_name(path)
        scale = _resolve_scale(units, loaded, entry, str(path))
        ext = np.asarray(loaded.extents, dtype=float) * scale if len(loaded.vertices) else np.zeros(3)
        size = float(np.linalg.norm(ext))
        if units == "auto" and np.isfinite(size) and not 0.003 <= size <= 1.0:
            raise InputError(f"{path}: read as {'millimetres' if scale == _MM else 'metres'}, the part is "
                             f"{size:.3g} m across, not a bin-picking part's 3 mm to 1 m: state the file's units "
                             "(units='mm', 'm' or 'in'; CLI --units)")
        bodies = int(loaded.body_count) if len(loaded.faces) else 0
        if bodies > 1:
            _LOG.warning("%s: the mesh holds %d separate bodies; they are taken as one rigid part", path, bodies)
        if name is None:
            name = name_from_names_json(path, obj_id) or path.stem

        disc, cont = (np.zeros((0, 4, 4)), [])
        if entry is not None:
            disc, cont = parse_bop_symmetries(entry, scale, entry_where)
        model = cls._build(
            mesh=loaded,
            scale=scale,
            name=name,
            discrete=disc,
            continuous=cont,
            step_deg=continuous_step_deg,
            obj_id=obj_id,
            source=path,
            n_points=n_points,
            where=str(path),
        )
        if not loaded.is_watertight and len(loaded.faces):
            _LOG.warning("%s: the mesh is not closed (%d edges with one face): silhouettes and collision checks "
                         "take it as it is; close its holes in the CAD export", path, _open_edges(loaded))
        if entry is not None and "diameter" in entry and scale == _MM:
            declared = float(entry["diameter"]) * _MM
            if abs(declared - model.diameter) > 0.05 * model.diameter:
                _LOG.warning(
                    "%s: models_info diameter %.3f mm differs from the mesh's %.3f mm (units?)",
                    path, declared / _MM, model.diameter / _MM,
                )
        return model

    @classmethod
    def from_trimesh(
        cls,
        mesh: trimesh.Trimesh,
        name: str,
        symmetries_discrete: Sequence[Any] | np.ndarray | None = None,
        symmetries_continuous: Sequence[Mapping[str, Any]] | None = None,
        units: Units = "m",
        continuous_step_deg: float = DEFAULT_CONTINUOUS_STEP_DEG,
        obj_id: int | None = None,
        source: str | Path | None = None,
        n_points: int = DEFAULT_N_POINTS,
    ) -> ObjectModel:
        """Wrap an in-memory mesh (copied).

        Args:
            mesh: triangle mesh in ``units``.
            symmetries_discrete: rotations ``(3, 3)``, rigid transforms ``(4, 4)`` or BOP rows of
                16 floats; translations in ``units``. The identity may be omitted.
            symmetries_continuous: ``{"axis": (3,), "offset": (3,) in units}``; offset optional.
            units: ``"m"``, ``"mm"`` or ``"auto"`` (mm when the largest extent exceeds 1.0).
        """
        if not isinstance(mesh, trimesh.Trimesh):
            raise InputError(f"{name}: expected a trimesh.Trimesh, got {type(mesh).__name__}")
        scale = _resolve_scale(units, mesh, None, name)
        disc = as_rigid_array(symmetries_discrete, scale, name)
        cont = as_continuous(symmetries_continuous, scale, name)
        return cls._build(
            mesh=mesh,
            scale=scale,
            name=name,
            discrete=disc,
            continuous=cont,
            step_deg=continuous_step_deg,
            obj_id=obj_id,
            source=Path(source) if source is not None else None,
            n_points=n_points,
            where=name,
        )

    def with_symmetries(
        self,
        symmetries_discrete: Sequence[Any] | np.ndarray | None = None,
        symmetries_continuous: Sequence[Mapping[str, Any]] | None = None,
        continuous_step_deg: float | None = None,
    ) -> ObjectModel:
        """Same geometry with other symmetries (metres), e.g. from :func:`detect_symmetries`."""
        where = str(self.source) if self.source else self.name
        disc = as_rigid_array(symmetries_discrete, 1.0, where)
        cont = as_continuous(symmetries_continuous, 1.0, where)
        step = self.continuous_step_deg if continuous_step_deg is None else continuous_step_deg
        R, t, disc_full = declared_group(disc, cont, step, self.diameter, where)
        return replace(
            self,
            symmetries=R,
            symmetry_offsets=t,
            symmetries_discrete=disc_full,
            symmetries_continuous=tuple(cont),
            continuous_step_deg=float(step),
            model_hash=_model_hash(self.mesh, R, t),
        )

    @classmethod
    def _build(
        cls,
        *,
        mesh: trimesh.Trimesh,
        scale: float,
        name: str,
        discrete: np.ndarray,
        continuous: list[dict[str, np.ndarray]],
        step_deg: float,
        obj_id: int | None,
        source: Path | None,
        n_points: int,
        where: str,
    ) -> ObjectModel:
        mesh = checked_mesh(mesh, where)
        if scale != 1.0:
            mesh.apply_scale(scale)
        if n_points < 1:
            raise InputError(f"{where}: n_points must be positive, got {n_points}")
        diameter = mesh_diameter(mesh.vertices)
        R, t, disc_full = declared_group(discrete, continuous, step_deg, diameter, where)
        points = sample_surface_points(mesh, n_points, seed=_POINTS_SEED)
        for arr in (points, R, t, disc_full):
            arr.setflags(write=False)
        return cls(
            name=str(name),
            mesh=mesh,
            diameter=float(diameter),
            points=points,
            symmetries=R,
            symmetry_offsets=t,
            symmetries_discrete=disc_full,
            symmetries_continuous=tuple(continuous),
            continuous_step_deg=float(step_deg),
            obj_id=obj_id,
            source=source,
            model_hash=_model_hash(mesh, R, t),
        )

    # ------------------------------------------------------------------ views

    @property
    def bounds(self) -> np.ndarray:
        """``(2, 3)`` axis-aligned bounds (m): min row, max row."""
        return np.asarray(self.mesh.bounds, dtype=float)

    @property
    def extents(self) -> np.ndarray:
        """``(3,)`` bounding-box size (m)."""
        return np.asarray(self.mesh.extents, dtype=float)

    @property
    def n_symmetries(self) -> int:
        return int(len(self.symmetries))

    @property
    def is_symmetric(self) -> bool:
        return self.n_symmetries > 1

    @property
    def symmetry_transforms(self) -> np.ndarray:
        """``(S, 4, 4)`` rigid symmetry transforms (m)."""
        T = np.tile(np.eye(4), (self.n_symmetries, 1, 1))
        T[:, :3, :3] = self.symmetries
        T[:, :3, 3] = self.symmetry_offsets
        return T

    def vote_point(self, mode: str) -> np.ndarray:
        """``(3,)`` m, object frame: the point whose projection MEC-Net votes for (:func:`vote_point`)."""
        return vote_point(self.mesh, mode)

    def to_models_info_entry(self) -> dict[str, Any]:
        """BOP ``models_info.json`` entry in millimetres."""
        lo, size = self.bounds[0] / _MM, self.extents / _MM
        entry: dict[str, Any] = {
            "diameter": float(self.diameter / _MM),
            "min_x": float(lo[0]),
            "min_y": float(lo[1]),
            "min_z": float(lo[2]),
            "size_x": float(size[0]),
            "size_y": float(size[1]),
            "size_z": float(size[2]),
        }
        if len(self.symmetries_discrete):
            entry["symmetries_discrete"] = [
                bop_matrix(T[:3, :3], T[:3, 3], 1.0 / _MM) for T in self.symmetries_discrete
            ]
        if self.symmetries_continuous:
            entry["symmetries_continuous"] = [
                {
                    "axis": [float(v) for v in c["axis"]],
                    "offset": [float(v) for v in np.asarray(c["offset"]) / _MM],
                }
                for c in self.symmetries_continuous
            ]
        return entry

    def __repr__(self) -> str:
        ext = ", ".join(f"{e * 1e3:.1f}" for e in self.extents)
        return (
            f"ObjectModel(name={self.name!r}, obj_id={self.obj_id}, faces={len(self.mesh.faces)}, "
            f"extents_mm=({ext}), diameter_mm={self.diameter * 1e3:.2f}, symmetries={self.n_symmetries})"
        )


# ---------------------------------------------------------------------- geometry helpers


def vote_point(mesh: trimesh.Trimesh, mode: str) -> np.ndarray:
    """``(3,)`` the point of the part (mesh units, object frame) whose image MEC-Net votes for.

    ``"origin"``: the object frame's origin (the paper's choice; the default of weights files that do
    not say); ``"centroid"``: the area-weighted centroid of the surface. A CAD origin may sit anywhere
    (a bounding-box centre in empty space, a corner); where it is far from the centroid its image
    moves against the silhouette with the part's orientation, which the network must then read from
    shading. The centroid's image stays near the silhouette's centre, and every symmetry of the part
    maps it onto itself.
    """
    if mode == "origin":
        return np.zeros(3)
    if mode == "centroid":
        return np.asarray(mesh.centroid, dtype=float).copy()
    raise InputError(f"vote point must be one of {VOTE_POINTS}, got {mode!r}")


def mesh_diameter(vertices: np.ndarray) -> float:
    """Largest distance between two vertices ``(V, 3)``: exact, searched over the convex hull only."""
    from scipy.spatial import ConvexHull, QhullError

    v = np.asarray(vertices, dtype=float)
    try:
        hv = v[ConvexHull(v).vertices]
    except (QhullError, ValueError):  # flat or tiny input: every vertex is a candidate
        hv = v
    best = 0.0
    chunk = max(1, 4_000_000 // max(len(hv), 1))  # bound the (chunk, H) distance block
    for i in range(0, len(hv), chunk):
        d2 = np.sum((hv[i : i + chunk, None, :] - hv[None, :, :]) ** 2, axis=-1)
        best = max(best, float(d2.max()))
    return float(np.sqrt(best))


def sample_surface_points(mesh: trimesh.Trimesh, n: int, seed: int = _POINTS_SEED) -> np.ndarray:
    """``(n, 3)`` evenly spread surface points, deterministic for a given ``seed``.

    Same rejection scheme as ``trimesh.sample.sample_surface_even`` (oversample, drop points
    closer than a radius), but the radius shrinks until ``n`` points survive: its default radius
    returns far fewer on thin-walled parts. Falls back to plain area-weighted
    sampling if even that fails.
    """
    from trimesh.points import remove_close

    radius = float(np.sqrt(mesh.area / (3.0 * n)))
    pts, _ = trimesh.sample.sample_surface(mesh, 4 * n, seed=seed)
    for _ in range(6):
        kept, _mask = remove_close(pts, radius)
        if len(kept) >= n:
            return np.ascontiguousarray(kept[:n], dtype=float)
        radius *= 0.7
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.ascontiguousarray(pts, dtype=float)


def _open_edges(mesh: trimesh.Trimesh) -> int:
    """Edges of ``mesh`` with a single face (a closed mesh has none)."""
    e = np.sort(mesh.edges, axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    return int((counts == 1).sum())


def checked_mesh(mesh: trimesh.Trimesh, where: str) -> trimesh.Trimesh:
    """Copy of ``mesh`` after rejecting what no renderer or metric can use."""
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise InputError(f"{where}: mesh has no faces")
    v = np.asarray(mesh.vertices)
    if not np.all(np.isfinite(v)):
        raise InputError(f"{where}: mesh has NaN or infinite vertex coordinates")
    mesh = mesh.copy()
    ext = np.asarray(mesh.extents, dtype=float)
    if not np.isfinite(mesh.area) or mesh.area <= 0.0:
        raise InputError(f"{where}: degenerate mesh (zero surface area)")
    if ext.min() <= 1e-9 * ext.max():
        raise InputError(f"{where}: degenerate mesh (flat: zero extent along axis {int(ext.argmin())})")
    if mesh.is_watertight and abs(mesh.volume) <= 1e-9 * float(np.prod(ext)):
        raise InputError(f"{where}: degenerate mesh (closed but zero volume)")
    return mesh


def _model_hash(mesh: trimesh.Trimesh, R: np.ndarray, t: np.ndarray) -> str:
    h = hashlib.sha1(b"activepose.ObjectModel/v1")
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    # Rounded so that float noise in equivalent symmetry sets does not change the key.
    h.update(np.round(np.ascontiguousarray(R, dtype=np.float64), 9).tobytes())
    h.update(np.round(np.ascontiguousarray(t, dtype=np.float64), 9).tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------------- units


def _resolve_scale(units: str, mesh: trimesh.Trimesh, entry: Mapping[str, Any] | None, where: str) -> float:
    """Metres per file unit."""
    if units == "m":
        return 1.0
    if units == "mm":
        return _MM
    if units == "in":
        return 0.0254
    if units != "auto":
        raise InputError(f"{where}: units must be 'mm', 'm', 'in' or 'auto', got {units!r}")
    if entry is not None and "diameter" in entry:
        return _MM
    ext = np.asarray(mesh.extents, dtype=float) if len(mesh.vertices) else np.zeros(3)
    return _MM if np.all(np.isfinite(ext)) and ext.max() > 1.0 else 1.0


