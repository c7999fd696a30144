"""Facts about a part's mesh file for humans and the ``activepose model inspect`` command: size, centroid,
the symmetry group detected from the mesh and whether it agrees with the declared one."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from activepose.objects.groups import same_rotation_set
from activepose.objects.model import ObjectModel
from activepose.objects.models_info import find_models_info_entry
from activepose.objects.symmetry import DEFAULT_TOL, detect_symmetries

__all__ = ["inspect_model", "describe_inspection"]

CENTROID_ADVICE = 0.05
"""Centroid farther than this fraction of the diameter from the origin: advise ``--vote-point centroid``
(the origin's image then moves against the silhouette with the part's orientation)."""


def inspect_model(path: str | Path, tol: float = DEFAULT_TOL, models_info: Any = None) -> dict[str, Any]:
    """Facts about a mesh file for humans and the ``activepose model`` command (millimetres).

    Keys: ``path, name, obj_id, n_vertices, n_faces, watertight, diameter_mm, extents_mm, centroid_mm``
    (the surface centroid in the object frame: MEC-Net's vote point with ``--vote-point centroid``),
    ``declared`` (summary of the models_info symmetries, or None when there is no entry),
    ``detected`` (summary, discrete ``[{axis, order}]``, continuous axes, n_rotations,
    ``models_info`` BOP keys, seconds) and ``agrees`` (detected group == declared, or None).
    """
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


def describe_inspection(report: dict[str, Any]) -> str:
    """:func:`inspect_model`'s report as lines of text with rich markup (``Console().print`` renders them)."""
    ext = " × ".join(f"{v:.2f}" for v in report["extents_mm"])
    c = report["centroid_mm"]
    off = float(sum(v * v for v in c) ** 0.5)
    det = report["detected"]
    lines = [
        f"[bold]{report['name']}[/bold]  ({report['path']})",
        f"  diameter      {report['diameter_mm']:.3f} mm",
        f"  extents       {ext} mm",
        f"  mesh          {report['n_vertices']} vertices, {report['n_faces']} faces, "
        f"{'watertight' if report['watertight'] else 'not watertight'}",
        f"  centroid      {c[0]:.2f}, {c[1]:.2f}, {c[2]:.2f} mm ({off:.1f} mm from the origin)",
    ]
    if off > CENTROID_ADVICE * report["diameter_mm"]:
        lines.append("  vote point    --vote-point centroid advised for training")
    lines.append(f"  symmetry      {det['summary']}  ({det['n_rotations']} rotations, detected from the mesh)")
    if report.get("declared") is not None and report.get("agrees") is not None:
        verdict = "[green]agrees[/green]" if report["agrees"] else "[red]disagrees[/red]"
        lines.append(f"  models_info   {verdict} with the declared symmetries")
    return "\n".join(lines)
