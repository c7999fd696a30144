"""Parts: ``ObjectModel`` (mesh, diameter, samples, symmetry group), built-in parametric parts,
numerical symmetry detection and BOP ``models_info.json`` I/O. Everything in metres."""

from activepose.objects.builtin import BUILTIN_PARTS, DEFAULT_PART, builtin_part, describe_parts
from activepose.objects.inspection import describe_inspection, inspect_model
from activepose.objects.model import VOTE_POINTS, ObjectModel, vote_point
from activepose.objects.models_info import write_models_info
from activepose.objects.symmetry import SymmetryReport, detect_symmetries

__all__ = [
    "ObjectModel",
    "builtin_part",
    "describe_parts",
    "BUILTIN_PARTS",
    "DEFAULT_PART",
    "detect_symmetries",
    "SymmetryReport",
    "inspect_model",
    "describe_inspection",
    "write_models_info",
    "VOTE_POINTS",
    "vote_point",
]
