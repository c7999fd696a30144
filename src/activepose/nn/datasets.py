"""Which part a training run is for: the part recorded in each dataset, and the label of a network
trained on several parts' datasets."""

from __future__ import annotations

import json
import os
from pathlib import Path

from activepose.errors import InputError
from activepose.io import read_json

__all__ = ["GENERIC_PART", "dataset_part", "as_datasets", "training_part"]


def dataset_part(dataset: str | os.PathLike) -> tuple[str | None, str | None]:
    """(part name, model hash) recorded by ``activepose synth`` in ``dataset_info.json``, or Nones."""
    p = Path(dataset) / "dataset_info.json"
    if not p.exists():
        return None, None
    info = read_json(p, "the dataset's record of its part")
    if not isinstance(info, dict):
        raise InputError(f"{p}: expected a JSON object, got {type(info).__name__}")
    name, key = info.get("model"), info.get("model_hash")
    for field, v in (("model", name), ("model_hash", key)):
        if v is not None and (not isinstance(v, str) or not v):
            raise InputError(f"{p}: {field} must be a non-empty string, got {json.dumps(v)[:60]}")
    return name, key


GENERIC_PART = "generic"
"""Part name of networks trained on several parts' datasets: loadable for any part."""


def as_datasets(dataset) -> list:
    """One dataset path or several, as a list."""
    return [dataset] if isinstance(dataset, (str, os.PathLike)) else list(dataset)


def training_part(datasets, part: str | None = None) -> tuple[str, str | None, list[str]]:
    """(part recorded in the checkpoint, model hash, parts trained on) for one dataset or several.

    One dataset: its recorded part (``part`` must agree with it). Several: :data:`GENERIC_PART` unless
    they all hold the same part; InputError names a dataset whose part is unknown or disagrees.
    """
    datasets = as_datasets(datasets)
    if not datasets:
        raise InputError("no training dataset given")
    found = [dataset_part(d) for d in datasets]
    for d, (name, _) in zip(datasets, found, strict=True):
        if name is None and (part is None or len(datasets) > 1):
            raise InputError(f"{d}: no dataset_info.json naming the part; "
                             + ("pass part=" if len(datasets) == 1 else "give datasets from `activepose synth`"))
        if len(datasets) == 1 and name is not None and part is not None and name != part:
            raise InputError(f"{d} holds part {name!r}, not {part!r}")
    if len(datasets) == 1:
        name, h = found[0]
        return part or name, h, [part or name]
    names = [n for n, _ in found]
    hashes = {h for _, h in found}
    if len(set(names)) == 1 and len(hashes) == 1:
        return names[0], found[0][1], names[:1]
    label = part or GENERIC_PART
    if label != GENERIC_PART:
        raise InputError(f"datasets hold parts {sorted(set(names))}; part= must be {GENERIC_PART!r} or left out")
    return label, None, sorted(set(names))
