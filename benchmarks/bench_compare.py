"""The paper's comparisons: our method against the CosyPose baselines and our ablations, on the same views.

    python benchmarks/bench_compare.py [--part zigzag] [--scenes 16] [--materials matte,metal,transparent]
        [--methods cosypose-line2d-multiscale,cosypose-line2d-depth,cosypose-pvnet] [--ablations edge,sequential,...]

Per material, held-out bins (seed 901, never a training seed) rendered with the sensors' depth beside the exact one
(``synth --sensors ensenso,realsense``); every method runs at 4 and 8 fixed views on the same images, the same
detections and MEC-Net maps and the known camera poses (``evaluate_dataset`` with ``methods`` and ``ablations``);
the RGB-D baseline reads the Ensenso-like sensor depth. One row per (material, method, views): ADD* and (5 mm, 10°)
with 95 % intervals over bins, the orientation time per object and view, and ours minus the method on the same bins
(bins resampled jointly). A material's records are kept under the cache as they finish (``evaluate_dataset``'s
resume), so an interrupted run goes on where it stopped. Writes ``<name>.md``, ``<name>.json``, ``<name>.csv`` and
``<name>.png`` to ``benchmarks/results`` atomically; ``python benchmarks/run.py compare`` runs it with
``benchmarks/manifests/compare.toml``'s arguments.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import time
import warnings
from pathlib import Path

from activepose.baselines import METHODS, OURS
from activepose.cache import cache_dir
from activepose.data.bop import list_scenes
from activepose.evaluate.report import plot_methods, write_csv
from activepose.io import atomic_write_text
from activepose.objects import builtin_part
from activepose.pipeline import ABLATIONS, EvaluationConfig, PipelineConfig, evaluate_dataset, load_frontend
from activepose.pipeline.evaluation_report import method_rows
from activepose.synth import SynthConfig, generate_dataset

ROOT = Path(__file__).resolve().parents[1]
log = logging.getLogger("bench_compare")
SEED = 901
VIEWS = 16  # per bin: the fixed 4 and 8 views are spread over them
BASELINES = tuple(m for m in METHODS if m != OURS)
# Our method with each switch off; then the paper's pipeline (no multi-view edge alignment) with its own two
# ablations, since the alignment re-fits every pose on MEC-Net's edges and hides what the per-frame switches change.
DEFAULT_ABLATIONS = ("edge", "sequential", "ray", "mixture", "align", "align+edge", "align+sequential")


def bins(model, material: str, scenes: int) -> Path:
    """Held-out bins of ``material`` with both sensors' depth (cached)."""
    data = cache_dir("bench_parts") / f"{model.name}_{model.model_hash[:8]}_{VIEWS}_s{SEED}_n{scenes}_{material}_depth"
    if not (data / "dataset_info.json").exists():
        cfg = SynthConfig(scenes=scenes, views=VIEWS, parts=(10, 20), seed=SEED, material=material,
                          sensors=("ensenso", "realsense"))
        generate_dataset(model, data, cfg, workers=2, overwrite=True, progress=False)
    return data


def measure(model, frontend, material: str, args) -> list[dict]:
    """Every method's rows on ``material``'s bins."""
    data = bins(model, material, args.scenes)
    ablations = args.ablations if material in args.ablations_on else ()
    cfg = EvaluationConfig(view_counts=(4, 8), policies=(), methods=args.methods, ablations=ablations,
                           depth_sensor="ensenso", pvnet_weights=args.pvnet_weights)
    t0 = time.perf_counter()
    res = evaluate_dataset(data, model, cfg, frontend, scenes=list_scenes(data)[: args.scenes], progress=True,
                           pipeline=PipelineConfig(threads=args.threads),
                           resume_dir=cache_dir("bench_compare") / f"{model.name}_{material}_{args.scenes}",
                           resume_key={"methods": list(args.methods), "ablations": list(ablations)})
    seconds = time.perf_counter() - t0
    rows = [{"material": material, **r} for r in method_rows(res, against_ours=True)]
    log.info("%s: %d rows in %.0f s", material, len(rows), seconds)
    for r in rows:
        r["seconds_material"] = seconds
    return rows


# The paper's published figures (its Tables 2, 3 and 8: ROBI's real Ensenso and RealSense test sets, all seven
# parts; its ablation table on ROBI and T-ROBI). Their data, not ours: shown beside our rows, never compared as if
# measured on the same bins.
PAPER_ROBI = {  # method -> (ADD* 4, 5/10 4, ADD* 8, 5/10 8), "ALL" rows
    "Ensenso": {"CosyPose + PVNet (RGB)": (34.7, 32.3, 48.5, 44.5), "CosyPose + LINE2D (RGB)": (34.3, 32.4, 51.5, 51.3),
                "CosyPose + LINE2D (RGB-D)": (73.4, 67.6, 83.7, 78.2), "MV-3D-KP (RGB-D)": (91.8, 88.2, 94.6, 92.0),
                "the paper's method (RGB)": (86.4, 73.8, 90.9, 80.0)},
    "RealSense": {"CosyPose + PVNet (RGB)": (24.8, 24.2, 40.2, 39.2),
                  "CosyPose + LINE2D (RGB)": (33.6, 31.9, 53.1, 52.9),
                  "CosyPose + LINE2D (RGB-D)": (64.9, 60.1, 78.0, 75.1), "MV-3D-KP (RGB-D)": (86.7, 74.3, 89.2, 79.6),
                  "the paper's method (RGB)": (82.9, 64.1, 90.1, 76.8)},
}
PAPER_ABLATION = [  # (edge map, sequential) -> ADD* 4, ADD* 8, 5/10 4, 5/10 8, orientation ms per object
    ("mask", "simultaneous", 70.3, 78.4, 48.3, 55.4, 157.2), ("mask", "sequential", 73.3, 79.7, 48.5, 55.8, 34.1),
    ("edge", "simultaneous", 85.4, 90.1, 71.9, 78.6, 197.7), ("edge", "sequential", 86.5, 91.2, 72.1, 79.3, 48.5),
]


def paper_section() -> list[str]:
    out = ["## The paper's published figures (its data: ROBI's real images, not these bins)", "",
           "Copied from the paper's Tables 2–3 (all seven ROBI parts) and its ablation table (ROBI and T-ROBI), for "
           "the direction of each comparison; they are not measured here and compare with the rows above only in "
           "direction.", "",
           "| ROBI test set | method | ADD* 4 v | 5/10 4 v | ADD* 8 v | 5/10 8 v |", "|---|---|---|---|---|---|"]
    for sensor, rows in PAPER_ROBI.items():
        out += [f"| {sensor} | {m} | " + " | ".join(f"{x:.1f}" for x in v) + " |" for m, v in rows.items()]
    out += ["", "| LINE-2D input | process | ADD* 4 v | ADD* 8 v | 5/10 4 v | 5/10 8 v | orientation ms/object |",
            "|---|---|---|---|---|---|---|"]
    out += [f"| {e} | {q} | " + " | ".join(f"{x:.1f}" for x in v) + " |" for e, q, *v in PAPER_ABLATION]
    return out + [""]


def _pct(x: float) -> str:
    return "–" if x != x else f"{100 * x:.1f}"


def _band(r: dict, key: str, signed: bool = False) -> str:
    if key not in r or r[key] != r[key]:
        return "–"
    f = "{:+.1f}" if signed else "{:.1f}"
    return f"{f.format(100 * r[key])} [{f.format(100 * r[key + '_low'])}, {f.format(100 * r[key + '_high'])}]"


def table(rows: list[dict]) -> str:
    out = ["| material | method | views | bins | ADD* % [95 %] | 5mm/10° % [95 %] | ours − it, ADD* (points) | "
           "ours − it, 5mm/10° | estimates | orientation ms/object |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ms = "–" if r["orientation_ms"] != r["orientation_ms"] else f"{r['orientation_ms']:.1f}"
        out.append(f"| {r['material']} | {r['method']} | {r['views']} | {r['bins']} | {_band(r, 'add')} | "
                   f"{_band(r, 'strict')} | {_band(r, 'ours_minus_add', True)} | "
                   f"{_band(r, 'ours_minus_strict', True)} | {r['estimates']} | {ms} |")
    return "\n".join(out)


def write(rows: list[dict], args) -> None:
    res = Path(args.out)
    cmd = (f"python benchmarks/bench_compare.py --part {args.part} --scenes {args.scenes} --materials "
           f"{','.join(args.materials)} --methods {','.join(args.methods)} --ablations {','.join(args.ablations)} "
           f"--ablations-on {','.join(args.ablations_on)}")
    seconds = {r["material"]: r["seconds_material"] for r in rows}
    text = "\n".join([
        f"# Methods compared: {args.part}",
        "",
        f"`{cmd}` on {platform.processor() or platform.machine()}, {args.threads} threads. Held-out bins (seed "
        f"{SEED}, 10–20 parts, {VIEWS} views each; 4 and 8 fixed views spread over them), shipped weights, default "
        "settings. Every method on the same images, detections and MEC-Net maps with the known camera poses; the "
        "RGB-D baseline reads Ensenso-like sensor depth (`synth --sensors`, docs/design.md). Rates over the (view, "
        "part) trials of parts more than 75 % visible; 95 % intervals resample bins; \"ours − it\" is paired on the "
        "same bins. Orientation ms/object: per object and view, the median over bins (ours: LINE-2D at the canonical "
        "scale with what it needs, inside the estimator; a baseline: its single-view estimate).",
        "",
        table(rows),
        "",
        "![](compare.png)" if args.name == "compare" else f"![]({args.name}.png)",
        "",
        "Seconds per material: " + ", ".join(f"{m} {s:.0f}" for m, s in seconds.items()) + ".",
        "",
        *paper_section(),
    ])
    atomic_write_text(res / f"{args.name}.md", text)
    atomic_write_text(res / f"{args.name}.json", json.dumps({"rows": rows, "command": cmd}, indent=1))
    write_csv(res / f"{args.name}.csv", rows)
    plot_rows = [dict(r, method=f"{r['material']}: {r['method']}") for r in rows]
    plot_methods(plot_rows, res / f"{args.name}.png", title=f"{args.part}: methods on the same views",
                 figsize=(max(9.0, 0.45 * len(plot_rows)), 4.2))


def _names(text: str, known, what: str) -> tuple[str, ...]:
    got = tuple(x for x in text.split(",") if x)
    unknown = [x for x in got if x not in known]
    if unknown:
        raise SystemExit(f"unknown {what} {unknown}; choose from {', '.join(known)}")
    return got


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--part", default="zigzag")
    p.add_argument("--scenes", type=int, default=16)
    p.add_argument("--materials", default="matte,metal,transparent")
    p.add_argument("--methods", default=",".join(m for m in BASELINES if m != "cosypose-pvnet"),
                   help="baselines (cosypose-pvnet needs --pvnet-weights: none are shipped)")
    p.add_argument("--pvnet-weights", default=None, help="cosypose-pvnet's weights file (docs/training.md)")
    p.add_argument("--ablations", default=",".join(DEFAULT_ABLATIONS))
    p.add_argument("--ablations-on", default="metal", help="materials whose bins the ablations run on (they cost "
                   "a run of ours each)")
    p.add_argument("--name", default="compare")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rewrite", action="store_true", help="rewrite the table from the JSON, measure nothing")
    args = p.parse_args(argv)
    args.materials = _names(args.materials, ("matte", "metal", "transparent"), "materials")
    args.ablations_on = _names(args.ablations_on, ("matte", "metal", "transparent"), "materials")
    args.methods = _names(args.methods, BASELINES, "methods")
    args.ablations = tuple(a for a in args.ablations.split(",") if a)
    unknown = [a for a in args.ablations if not all(x in ABLATIONS for x in a.split("+"))]
    if unknown:
        raise SystemExit(f"unknown ablations {unknown}; choose from {', '.join(ABLATIONS)} (joined by + to combine)")
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("activepose").setLevel(logging.ERROR)
    warnings.filterwarnings("ignore")
    store = Path(args.out) / f"{args.name}.json"
    rows = json.loads(store.read_text())["rows"] if store.exists() else []
    if not args.rewrite:
        model = builtin_part(args.part)
        frontend = load_frontend(model, config=PipelineConfig(threads=args.threads))
        for material in args.materials:
            rows = [r for r in rows if r["material"] != material] + measure(model, frontend, material, args)
            write(rows, args)
    write(rows, args)


if __name__ == "__main__":
    main()
