"""Synthetic data speed: ms per 640×480 view including physics, and settle time for 10/20/40 parts.

    python benchmarks/bench_synth.py [--part zigzag] [--scenes 4] [--views 8] [--workers 1 2]

Writes benchmarks/results/synth.md (atomically). Not run by CI.

``python benchmarks/run.py synth`` runs it with the arguments of ``benchmarks/manifests/synth.toml``.
"""

from __future__ import annotations

import argparse
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from activepose.data.bop import atomic_write_json
from activepose.objects import BUILTIN_PARTS, builtin_part
from activepose.synth import BinSpec, SynthConfig, convex_decomposition, drop_parts, generate_dataset


def settle_times(part: str, counts=(10, 20, 40), repeats: int = 3) -> dict[int, tuple[float, int]]:
    model = builtin_part(part)
    convex_decomposition(model.mesh)
    out = {}
    for n in counts:
        ts, kept = [], []
        for r in range(repeats):
            t0 = time.perf_counter()
            T = drop_parts(model.mesh, n, BinSpec(), seed=r)
            ts.append(time.perf_counter() - t0)
            kept.append(len(T))
        out[n] = (float(np.median(ts)), int(min(kept)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--part", default="zigzag")
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--parts", type=int, default=20)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "synth.md"))
    args = ap.parse_args()

    lines = [f"# Synthetic data speed ({platform.processor() or platform.machine()}, "
             f"{time.strftime('%Y-%m-%d')})", "",
             f"`python benchmarks/bench_synth.py --part {args.part} --scenes {args.scenes} "
             f"--views {args.views} --parts {args.parts}`", "",
             "## Per view, 640×480, physics amortised, all BOP files written", "",
             "| workers | scenes | views | wall s | ms per view | physics s (sum) | render+write s (sum) |",
             "|---|---|---|---|---|---|---|"]
    model = builtin_part(args.part)
    convex_decomposition(model.mesh)  # cached once, not part of per-view cost
    rows = {}
    for w in args.workers:
        tmp = Path(tempfile.mkdtemp())
        cfg = SynthConfig(scenes=args.scenes, views=args.views, parts=(args.parts, args.parts), seed=0)
        s = generate_dataset(model, tmp / "ds", cfg, workers=w, progress=False)
        shutil.rmtree(tmp)
        rows[w] = s
        lines.append(f"| {w} | {s['scenes']} | {s['views']} | {s['wall_s']:.2f} | {1000 * s['s_per_view']:.0f} "
                     f"| {s['physics_s']:.2f} | {s['render_s']:.2f} |")
    lines += ["", "## Seconds to drop and settle N parts (median of 3, V-HACD cached)", "",
              "| part | 10 | 20 | 40 |", "|---|---|---|---|"]
    for part in BUILTIN_PARTS:
        st = settle_times(part)
        lines.append(f"| {part} | " + " | ".join(f"{t:.2f} s ({k} kept)" for t, k in st.values()) + " |")
    text = "\n".join(lines) + "\n"
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_file = out.with_name(f".{out.name}.tmp")
    tmp_file.write_text(text)
    tmp_file.replace(out)
    atomic_write_json(out.with_suffix(".json"), {str(k): v for k, v in rows.items()})
    print(text)


if __name__ == "__main__":
    main()
