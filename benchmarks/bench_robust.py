"""Robustness: the shipped weights and defaults under the conditions of a real cell.

    python benchmarks/bench_robust.py [--parts zigzag] [--scenes 8] [--conditions clean,cam2,...] [--name robust]

One row per (part, condition): ADD* and (5 mm, 10°) at 4 and 8 fixed views with 95 % intervals over bins, the
difference to the clean row at 8 views (paired on the same bins where the bins are the same), estimates per part
and false estimates among the confident ones at 8 views. The conditions (``CONDITIONS``):

* bins of another renderer (pybullet's TinyRenderer) and dense piles (30–40 parts in several layers), the same
  physics seeds as the clean bins;
* camera poses off as a hand-eye calibration's error moves them (one camera-frame error per bin, shared by every
  view; scored in the world frame), with the stated poses taken as exact and with ``--camera-sigma`` given;
* the focal length off by 1 %; lens distortion k1 = −0.1 with and without the coefficients given;
* image degradations: noise σ = 8/255, motion blur 5 px, JPEG quality 50, grey images.

Held-out bins (seed 901, as ``bench_parts``; not a training seed); the conditions draw with seed 7001. Rows are
kept per (part, condition, bins) in ``<name>.rows.json`` and the table rewritten after each row, so an
interrupted run keeps what it measured. Written atomically to ``benchmarks/results/<name>.md``.
``python benchmarks/run.py robust`` runs it with the arguments of ``benchmarks/manifests/robust.toml``.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

from activepose.cache import cache_dir
from activepose.data.bop import list_scenes
from activepose.estimate import EXACT_CAMERAS, CameraConfig
from activepose.evaluate import bootstrap_difference, bootstrap_rate
from activepose.evaluate.conditions import Condition, conditioned_loader
from activepose.io import atomic_write_text
from activepose.objects import builtin_part
from activepose.pipeline import EvaluationConfig, PipelineConfig, evaluate_dataset, load_frontend, scene_counts
from activepose.synth import SynthConfig, generate_dataset
from activepose.synth.degrade import Degradation

ROOT = Path(__file__).resolve().parents[1]
log = logging.getLogger("bench_robust")
SEED = 901
HE = "hand-eye"

# name -> (bins, image/camera condition, the estimator's camera settings, what the row shows)
CONDITIONS: dict[str, tuple[str, Condition, CameraConfig | None, str]] = {
    "clean": ("default", Condition(), None, "the bins as rendered"),
    "tiny": ("tiny", Condition(), None, "bins rendered by pybullet's TinyRenderer"),
    "dense": ("dense", Condition(), None, "dense piles, 30-40 parts in layers"),
    "cam1": ("default", Condition("cam1", 1.0, 0.1, HE), EXACT_CAMERAS,
             "hand-eye error 1 mm / 0.1° per axis, poses taken as exact"),
    "cam1-fix": ("default", Condition("cam1-fix", 1.0, 0.1, HE), None, "the same, corrected (the default)"),
    "cam2": ("default", Condition("cam2", 2.0, 0.3, HE), EXACT_CAMERAS,
             "hand-eye error 2 mm / 0.3° per axis, poses taken as exact"),
    "cam2-fix-default": ("default", Condition("cam2-fix-default", 2.0, 0.3, HE), None,
                         "the same, corrected with the default σ (1 mm / 0.1°)"),
    "cam2-fix": ("default", Condition("cam2-fix", 2.0, 0.3, HE), CameraConfig(sigma_mm=2.0, sigma_deg=0.3),
                 "the same, --camera-sigma 2,0.3"),
    "roll-clean": ("rolled", Condition(), None, "views rolled about their axis (±180°), clean"),
    "roll-cam2": ("rolled", Condition("roll-cam2", 2.0, 0.3, HE), EXACT_CAMERAS,
                  "rolled views, hand-eye error 2 mm / 0.3°, poses taken as exact"),
    "roll-cam2-fix": ("rolled", Condition("roll-cam2-fix", 2.0, 0.3, HE), CameraConfig(sigma_mm=2.0, sigma_deg=0.3),
                      "rolled views, the same error, --camera-sigma 2,0.3"),
    "offc-clean": ("offcentre", Condition(), None, "cameras aimed up to ±0.1 m off the bin centre, clean"),
    "offc-dist": ("offcentre", Condition("offc-dist", dist=(-0.1, 0, 0, 0, 0), dist_given=False), None,
                  "aimed off-centre, lens distortion k1 = -0.1, not given"),
    "offc-dist-given": ("offcentre", Condition("offc-dist-given", dist=(-0.1, 0, 0, 0, 0)), None,
                        "aimed off-centre, the same distortion, given"),
    "focal1": ("default", Condition("focal1", focal_scale=1.01), None, "fx, fy stated 1 % too long"),
    "dist": ("default", Condition("dist", dist=(-0.1, 0, 0, 0, 0), dist_given=False), None,
             "lens distortion k1 = -0.1, not given"),
    "dist-given": ("default", Condition("dist-given", dist=(-0.1, 0, 0, 0, 0)), None, "the same, given"),
    "noise8": ("default", Condition("noise8", degradation=Degradation(noise_sigma=8.0)), None, "noise σ = 8/255"),
    "blur5": ("default", Condition("blur5", degradation=Degradation(motion_blur_px=5.0, motion_angle_deg=30.0)),
              None, "motion blur 5 px"),
    "jpeg50": ("default", Condition("jpeg50", degradation=Degradation(jpeg_quality=50)), None, "JPEG quality 50"),
    "grey": ("default", Condition("grey", degradation=Degradation(monochrome=True)), None, "grey images"),
}


def bins(model, kind: str, scenes: int) -> Path:
    """The held-out bins of ``model`` of one kind (cached; generated on first use), 55 views each."""
    extra = {"default": {}, "tiny": {"renderer": "tiny"}, "dense": {"pile": "dense"}, "rolled": {"roll_deg": 180.0},
             "offcentre": {"aim_offset_m": 0.1}}[kind]
    tag = "" if kind == "default" else f"_{kind}"
    n = 16 if kind == "default" else scenes  # the default bins are bench_parts' own
    data = cache_dir("bench_parts") / f"{model.name}_{model.model_hash[:8]}_55_s{SEED}_n{n}{tag}"
    if not (data / "dataset_info.json").exists():
        cfg = SynthConfig(scenes=n, views=55, parts=(10, 20), seed=SEED, **extra)
        generate_dataset(model, data, cfg, workers=2, overwrite=True, progress=False)
    return data


def measure(part: str, name: str, scenes: int, threads: int, frontends: dict, weights: str | None = None) -> dict:
    kind, cond, cam, what = CONDITIONS[name]
    model = builtin_part(part)
    data = bins(model, kind, scenes)
    base = PipelineConfig(threads=threads)
    cfg = base if cam is None else replace(base, scene=replace(base.scene, camera=cam))
    if part not in frontends:
        frontends[part] = load_frontend(model, weights, base)
    t0 = time.perf_counter()
    res = evaluate_dataset(data, model, EvaluationConfig(view_counts=(4, 8), policies=()), frontends[part],
                           scenes=list_scenes(data)[:scenes], loader=conditioned_loader(cond), progress=False,
                           pipeline=cfg)
    rec = [r for r in res.records if r.mode == "fixed"]
    per = {}
    for n in (4, 8):
        for metric in ("add", "strict"):
            sc, s, t = scene_counts(rec, "fixed", n, metric)
            per[f"{metric}_{n}"] = {"scenes": sc, "s": s.tolist(), "t": t.tolist()}
    k = -1  # the 8-view step
    return {"part": part, "condition": name, "what": what, "bins": kind, "scenes": scenes, "per_scene": per,
            "estimates_8": int(sum(r.estimates[k] for r in rec)), "false_8": int(sum(r.false[k] for r in rec)),
            "confident_8": int(sum(r.confident[k] for r in rec)),
            "false_confident_8": int(sum(r.false_confident[k] for r in rec)),
            "seconds": time.perf_counter() - t0, "views_measured": res.views_measured}


def _rate(row, key):
    p = row["per_scene"][key]
    return bootstrap_rate(np.array(p["s"]), np.array(p["t"]))


def _fmt(ri) -> str:
    return f"{100 * ri.estimate:.1f} [{100 * ri.low:.1f}, {100 * ri.high:.1f}]"


def table(rows: list[dict]) -> str:
    head = ("| part | condition | ADD* 4 | (5 mm, 10°) 4 | ADD* 8 | (5 mm, 10°) 8 | ADD* 8 − clean | "
            "false of all 8 | false of confident 8 |")
    out = [head, "|" + "---|" * 9]
    clean = {r["part"]: r for r in rows if r["condition"] == "clean"}
    # Bins of another kind with a clean row of their own ("roll-clean") are compared with it, paired.
    own = {(r["part"], r["bins"]): r for r in rows if r["bins"] != "default" and r["condition"].endswith("-clean")}
    for r in rows:
        c = own.get((r["part"], r["bins"]), clean.get(r["part"]))
        diff = "—"
        if c is not None and r is not c:
            a, b = r["per_scene"]["add_8"], c["per_scene"]["add_8"]
            if r["bins"] == c["bins"] and a["scenes"] == b["scenes"]:
                diff = _fmt(bootstrap_difference(*(np.array(x[k]) for x in (a, b) for k in ("s", "t"))))
            else:  # other bins: the difference of the pooled rates, unpaired
                diff = f"{100 * (_rate(r, 'add_8').estimate - _rate(c, 'add_8').estimate):+.1f}"
        fc = r["false_confident_8"] / max(r["confident_8"], 1)
        fa = f"{100 * r['false_8'] / max(r['estimates_8'], 1):.1f} %" if "false_8" in r else "—"
        rates = " | ".join(_fmt(_rate(r, k)) for k in ("add_4", "strict_4", "add_8", "strict_8"))
        out.append(f"| {r['part']} | {r['condition']}: {r['what']} | {rates} | {diff} | {fa} | {100 * fc:.1f} % |")
    return "\n".join(out)


def write(rows: list[dict], name: str, args) -> None:
    res = Path(args.out)
    shown = dict(vars(args), conditions=",".join(c for c in CONDITIONS if any(r["condition"] == c for r in rows)),
                 parts=",".join(sorted({r["part"] for r in rows})))  # every row's, whichever run measured it
    cmd = "python benchmarks/bench_robust.py " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in shown.items() if v is not None and k not in ("rewrite", "out"))
    weights = f"weights {args.weights}" if args.weights else "shipped weights"
    text = "\n".join([
        f"# Robustness: {', '.join(sorted({r['part'] for r in rows}))}",
        "",
        f"`{cmd}` on {platform.processor() or platform.machine()}, {args.threads} threads. Held-out bins (seed "
        f"{SEED}), the first {args.scenes} of each kind; {weights}, default settings. Rates over the "
        "(view, part) trials of parts more than 75 % visible; 95 % intervals resample bins. \"ADD* 8 − clean\" "
        "is paired on the same bins (rolled and off-centre views: against their own clean row); for TinyRenderer and "
        "dense bins it is the plain difference.",
        "",
        table(rows),
        "",
        "Seconds per row: " + ", ".join(f"{r['condition']} {r['seconds']:.0f}" for r in rows) + ".",
        "",
    ])
    atomic_write_text(res / f"{name}.md", text)
    atomic_write_text(res / f"{name}.rows.json", json.dumps(rows, indent=1))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--parts", default="zigzag")
    p.add_argument("--scenes", type=int, default=8)
    p.add_argument("--conditions", default=",".join(CONDITIONS))
    p.add_argument("--name", default="robust")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"), help="folder of <name>.md and .json")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--weights", help="weights file (default: the shipped ones); use another --name")
    p.add_argument("--rewrite", action="store_true", help="rewrite the table from the JSON, measure nothing")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.getLogger("activepose").setLevel(logging.ERROR)
    warnings.filterwarnings("ignore")
    store = Path(args.out) / f"{args.name}.rows.json"
    rows = json.loads(store.read_text()) if store.exists() else []
    names = [c for c in args.conditions.split(",") if c]
    unknown = [c for c in names if c not in CONDITIONS]
    if unknown:
        raise SystemExit(f"unknown conditions {unknown}; choose from {', '.join(CONDITIONS)}")
    frontends: dict = {}
    if not args.rewrite:
        for part in args.parts.split(","):
            for name in names:
                if any(r["part"] == part and r["condition"] == name and r["scenes"] == args.scenes for r in rows):
                    continue
                row = measure(part, name, args.scenes, args.threads, frontends, args.weights)
                rows = [r for r in rows if not (r["part"] == part and r["condition"] == name)] + [row]
                order = {c: i for i, c in enumerate(CONDITIONS)}
                rows.sort(key=lambda r: (r["part"], order.get(r["condition"], 99)))
                write(rows, args.name, args)
                log.info("%s %s: ADD* 8 %s (%.0f s)", part, name, _fmt(_rate(row, "add_8")), row["seconds"])
    write(rows, args.name, args)


if __name__ == "__main__":
    main()
