"""Symmetry detection against the declared truth: every shared CAD part and every built-in part.

    python benchmarks/bench_symmetry.py [--tol 0.02] [--models ../shared/models]

Prints a markdown table (part, truth, detected, match?, seconds) and writes it atomically to
benchmarks/results/symmetry.md. Truth: the models_info.json beside the shared parts, the declared
groups of the built-in parts. Match: the two rotation groups agree one-to-one within 2° (continuous
axes discretised alike). Not run by CI.

``python benchmarks/run.py symmetry`` runs it with the arguments of ``benchmarks/manifests/symmetry.toml``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

from activepose.io import atomic_write_text
from activepose.objects import BUILTIN_PARTS, ObjectModel, builtin_part, detect_symmetries
from activepose.objects.groups import describe_symmetries, same_rotation_set

ROOT = Path(__file__).resolve().parents[1]


def _models(shared: Path) -> list[tuple[str, ObjectModel]]:
    out = []
    info = shared / "models_info.json"
    if info.is_file():
        for key in sorted(json.loads(info.read_text()), key=int):
            model = ObjectModel.from_file(shared / f"obj_{int(key):06d}.ply")
            out.append((f"shared {int(key)}: {model.name}", model))
    out += [(f"built-in: {name}", builtin_part(name)) for name in BUILTIN_PARTS]
    return out


def _atomic_write(path: Path, text: str) -> None:
    atomic_write_text(path, text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tol", type=float, default=0.02, help="fraction of the diameter (default 0.02)")
    ap.add_argument("--models", type=Path, default=(ROOT / ".." / "shared" / "models").resolve())
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "symmetry.md")
    args = ap.parse_args()

    rows, n_ok, total = [], 0, 0.0
    for label, model in _models(args.models):
        t0 = time.perf_counter()
        report = detect_symmetries(model, args.tol, continuous_step_deg=model.continuous_step_deg)
        dt = time.perf_counter() - t0
        ok = same_rotation_set(report.rotations, model.symmetries, tol_deg=2.0)
        n_ok += ok
        total += dt
        rows.append(f"| {label} | {describe_symmetries(model)} | {report.summary()} | "
                    f"{'yes' if ok else '**no**'} | {dt:.2f} |")
    lines = [
        f"# Symmetry detection ({platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"{time.strftime('%Y-%m-%d')})",
        "",
        f"`python benchmarks/bench_symmetry.py --tol {args.tol}` — tolerance {100 * args.tol:.1f} % of the "
        "diameter at the 95 % distance quantile; continuous axes discretised every 5°.",
        "",
        "| part | truth | detected | match? | seconds |",
        "|---|---|---|---|---|",
        *rows,
        "",
        f"{n_ok}/{len(rows)} match, {total:.1f} s in all.",
    ]
    text = "\n".join(lines) + "\n"
    _atomic_write(args.out, text)
    print(text)


if __name__ == "__main__":
    main()
