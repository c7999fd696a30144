"""BOP ``models_info.json``: finding a mesh's entry, reading its symmetries into metres, writing a table.

BOP files are millimetres; symmetries are rows of 16 floats (row-major 4x4, translation in mm) in
``symmetries_discrete`` and ``{"axis", "offset"}`` dicts in ``symmetries_continuous``. The parsers here
also take 3x3 rotations and 4x4 transforms (in-memory symmetries), scaled by the caller's metres per unit.
"""

from __future__ import annotations

import json
import logging
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from activepose.errors import InputError
from activepose.geometry import so3
from activepose.io import atomic_write_text

if TYPE_CHECKING:
    from activepose.objects.model import ObjectModel

__all__ = [
    "find_models_info_entry",
    "read_models_info",
    "parse_bop_symmetries",
    "rigid_from_any",
    "as_rigid_array",
    "as_continuous",
    "obj_id_from_name",
    "name_from_names_json",
    "write_models_info",
]

_LOG = logging.getLogger(__name__)

_OBJ_ID_RE = re.compile(r"obj_(\d+)")
_ROT_ATOL = 1e-3  # printed files may carry only a few digits; mirrors and scales are far off


def obj_id_from_name(path: Path) -> int | None:
    m = _OBJ_ID_RE.search(path.stem)
    return int(m.group(1)) if m else None


def name_from_names_json(path: Path, obj_id: int | None) -> str | None:
    names = path.parent / "names.json"
    if obj_id is None or not names.is_file():
        return None
    try:
        table = json.loads(names.read_text())
    except (OSError, json.JSONDecodeError):
        _LOG.warning("%s: unreadable, ignoring names", names)
        return None
    value = table.get(str(obj_id)) if isinstance(table, dict) else None
    return str(value) if value is not None else None


def _looks_like_entry(d: Mapping[str, Any]) -> bool:
    keys = {"diameter", "symmetries_discrete", "symmetries_continuous", "min_x", "size_x"}
    return bool(keys & set(d.keys())) or len(d) == 0


def find_models_info_entry(
    mesh_path: Path, models_info: str | Path | Mapping[str, Any] | None
) -> tuple[dict[str, Any] | None, str]:
    """The BOP entry for ``mesh_path`` and a label naming where it came from (for messages).

    ``models_info``: a path, one entry, an ``{id: entry}`` mapping, or ``None`` (look beside the
    mesh; no file or no entry there means no entry, not an error).
    """
    obj_id = obj_id_from_name(mesh_path)
    if models_info is None:
        beside = mesh_path.parent / "models_info.json"
        if not beside.is_file() or obj_id is None:
            return None, ""
        table = read_models_info(beside)
        entry = table.get(str(obj_id))
        if entry is None:
            return None, ""
        return _checked_entry(entry, f"{beside} entry {obj_id}"), f"{beside} entry {obj_id}"
    if isinstance(models_info, Mapping):
        if _looks_like_entry(models_info):
            return _checked_entry(models_info, f"{mesh_path} (models_info dict)"), f"{mesh_path} models_info"
        return _entry_for(models_info, obj_id, mesh_path, "the given models_info mapping")
    info_path = Path(models_info)
    if not info_path.exists():
        raise FileNotFoundError(f"{info_path}: models_info file does not exist")
    return _entry_for(read_models_info(info_path), obj_id, mesh_path, str(info_path))


def _entry_for(
    table: Mapping[str, Any], obj_id: int | None, mesh_path: Path, label: str
) -> tuple[dict[str, Any], str]:
    if obj_id is None:
        raise InputError(
            f"{mesh_path}: cannot pick an entry from {label}: the file name has no obj_NNNNNN id"
        )
    entry = table.get(str(obj_id), table.get(obj_id) if isinstance(obj_id, int) else None)
    if entry is None:
        ids = ", ".join(sorted(map(str, table.keys()))[:20])
        raise InputError(f"{label}: no entry for object {obj_id} ({mesh_path.name}); ids: {ids}")
    where = f"{label} entry {obj_id}"
    return _checked_entry(entry, where), where


def read_models_info(path: Path) -> dict[str, Any]:
    try:
        table = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: invalid JSON ({exc})") from exc
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc})") from exc
    if not isinstance(table, dict):
        raise InputError(f"{path}: expected a JSON object mapping object ids to entries")
    return table


def _checked_entry(entry: Any, where: str) -> dict[str, Any]:
    if not isinstance(entry, Mapping):
        raise InputError(f"{where}: entry must be a JSON object, got {type(entry).__name__}")
    return dict(entry)


def parse_bop_symmetries(
    entry: Mapping[str, Any], scale: float, where: str
) -> tuple[np.ndarray, list[dict[str, np.ndarray]]]:
    """BOP symmetries (mm rows of 16 floats, axis/offset dicts) → metres."""
    raw_disc = entry.get("symmetries_discrete", []) or []
    if not isinstance(raw_disc, Sequence) or isinstance(raw_disc, str):
        raise InputError(f"{where}: symmetries_discrete must be a list")
    disc = np.zeros((len(raw_disc), 4, 4))
    for i, row in enumerate(raw_disc):
        disc[i] = rigid_from_any(row, scale, f"{where}: symmetries_discrete[{i}]")
    raw_cont = entry.get("symmetries_continuous", []) or []
    if not isinstance(raw_cont, Sequence) or isinstance(raw_cont, str):
        raise InputError(f"{where}: symmetries_continuous must be a list")
    cont = [_continuous_from_any(c, scale, f"{where}: symmetries_continuous[{i}]") for i, c in enumerate(raw_cont)]
    return disc, cont


def rigid_from_any(value: Any, scale: float, where: str) -> np.ndarray:
    """A ``(4, 4)`` rigid transform in metres from a 3x3, 4x4 or 16-float BOP row."""
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{where}: not numeric ({exc})") from exc
    if a.size == 16:
        a = a.reshape(4, 4)
    elif a.size == 9:
        a = np.block([[a.reshape(3, 3), np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]])
    else:
        raise InputError(f"{where}: expected 9 or 16 numbers (3x3 or 4x4), got {a.size}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{where}: contains NaN or infinite values")
    R = a[:3, :3]
    if not bool(so3.is_rotation(R, atol=_ROT_ATOL)):
        raise InputError(
            f"{where}: not a rotation (det={np.linalg.det(R):.6f}, "
            f"|RᵀR - I|max={np.abs(R.T @ R - np.eye(3)).max():.2e})"
        )
    out = np.eye(4)
    out[:3, :3] = so3.project_to_so3(R)  # drop the rounding of printed files
    out[:3, 3] = a[:3, 3] * scale
    return out


def _continuous_from_any(value: Any, scale: float, where: str) -> dict[str, np.ndarray]:
    if not isinstance(value, Mapping) or "axis" not in value:
        raise InputError(f"{where}: expected {{'axis': [x, y, z], 'offset': [x, y, z]}}")
    try:
        axis = np.asarray(value["axis"], dtype=float).reshape(3)
        offset = np.asarray(value.get("offset", [0.0, 0.0, 0.0]), dtype=float).reshape(3) * scale
    except (TypeError, ValueError) as exc:
        raise InputError(f"{where}: axis and offset must be 3 numbers ({exc})") from exc
    norm = float(np.linalg.norm(axis))
    if not np.isfinite(norm) or norm < 1e-9 or not np.all(np.isfinite(offset)):
        raise InputError(f"{where}: axis must be a finite non-zero vector, got {value['axis']}")
    return {"axis": axis / norm, "offset": offset}


def as_rigid_array(values: Sequence[Any] | np.ndarray | None, scale: float, where: str) -> np.ndarray:
    if values is None:
        return np.zeros((0, 4, 4))
    if isinstance(values, np.ndarray) and values.ndim == 2 and values.shape in ((3, 3), (4, 4)):
        values = [values]  # one matrix, not a list of rows
    rigid = [rigid_from_any(v, scale, f"{where}: symmetries_discrete[{i}]") for i, v in enumerate(values)]
    return np.stack(rigid) if rigid else np.zeros((0, 4, 4))


def as_continuous(values: Sequence[Mapping[str, Any]] | None, scale: float, where: str) -> list[dict]:
    if values is None:
        return []
    if isinstance(values, Mapping):
        values = [values]
    return [_continuous_from_any(v, scale, f"{where}: symmetries_continuous[{i}]") for i, v in enumerate(values)]


def write_models_info(models: Mapping[int, ObjectModel | Mapping[str, Any]], path: str | Path) -> Path:
    """Write a BOP ``models_info.json`` (mm) atomically: temp file in the same folder, then rename.

    ``models``: object id → ``ObjectModel`` (anything with ``to_models_info_entry()``) or a ready entry dict.
    """
    path = Path(path)
    table: dict[str, Any] = {}
    for key in sorted(models, key=int):
        value = models[key]
        if hasattr(value, "to_models_info_entry"):
            table[str(int(key))] = value.to_models_info_entry()
        elif isinstance(value, Mapping):
            table[str(int(key))] = dict(value)
        else:
            raise TypeError(f"{path}: entry {key} must be an ObjectModel or a dict, got {type(value).__name__}")
    return atomic_write_text(path, json.dumps(table, indent=2) + "\n")
