"""Every part, learned measurements: the built-in parts and the CAD parts of the shared models folder.

    python benchmarks/bench_parts.py [--weights W.pt] [--scenes 4] [--parts zigzag,gear,...] [--name parts]
                                     [--config pipeline.toml]

For each part: held-out bins (10–20 parts, random material, seed 901: not a training seed) rendered
from all 55 candidate views, every view run once through the learned front end and shared by:
ADD* and (5 mm, 10°) at 4 and 8 fixed views (paper Tables 2–4) and NBV / Random (2 draws per bin) /
Max-Distance at 2 initial + 2 chosen views (Table 6). ``--weights`` (default: what the pipeline loads
for the part — its own shipped weights, else the shipped generic ones). ``--config``: a PipelineConfig
TOML stating what differs from the defaults; the row's label lists those settings. The table says whether
the weights were trained on the part ("seen") or not ("unseen": a new part without any training).

Rows are kept per (part, label, seed, bins) in ``<name>.json`` and the table is rewritten after each part,
so an interrupted run keeps what it measured and a later run adds to it. Written atomically to
``benchmarks/results/<name>.md``. ``--with OTHER`` copies the rows of another results file (its parts among
``--parts``, each with the command that measured it) into this one, to be paired with the new rows on the
same bins ("Weights against weights"): with ``--rewrite``, without measuring.

The headline results are made by ``benchmarks/run.py`` from manifests, with this module's measuring code.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
from rich.logging import RichHandler

from activepose.cache import cache_dir
from activepose.config import ConfigError, load_config, to_dict
from activepose.evaluate import bootstrap_difference, bootstrap_mean_rate, bootstrap_rate
from activepose.io import atomic_write_text
from activepose.objects import BUILTIN_PARTS, ObjectModel, builtin_part
from activepose.pipeline import (
    EvaluationConfig,
    PipelineConfig,
    SceneRecord,
    evaluate_dataset,
    load_frontend,
    paired_counts,
    scene_counts,
)
from activepose.synth import SynthConfig, generate_dataset

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "models"
log = logging.getLogger("bench_parts")


def available_parts() -> dict[str, callable]:
    """Part name -> loader: the built-in parts, then the shared CAD parts that are present."""
    parts = {name: (lambda n=name: builtin_part(n)) for name in BUILTIN_PARTS}
    names = json.loads((SHARED / "names.json").read_text()) if (SHARED / "names.json").exists() else {}
    for ply in sorted(SHARED.glob("obj_*.ply")):
        name = names.get(str(int(ply.stem.split("_")[1])), ply.stem)
        parts[name] = lambda p=ply, n=name: ObjectModel.from_file(p, name=n)
    return parts


def bench_dataset(model, scenes: int, seed: int) -> Path:
    """The held-out bins of ``model`` (cached; generated on first use): ``scenes`` bins, 55 views, seed ``seed``."""
    data = cache_dir("bench_parts") / f"{model.name}_{model.model_hash[:8]}_55_s{seed}_n{scenes}"
    if not (data / "dataset_info.json").exists():
        generate_dataset(model, data, SynthConfig(scenes=scenes, views=55, parts=(10, 20), seed=seed),
                         workers=2, overwrite=True, progress=False)
    return data


# The 2 + 2 comparison of paper Table 6: two initial views, two chosen; Random drawn twice per bin.
INIT_VIEWS, MAX_VIEWS, RANDOM_DRAWS = 2, 4, 2
# Settings that leave the poses alone (thread counts): left out of a row's label.
_QUIET = {"threads", "match_threads", "callback_threads"}


def config_changes(got: dict, ref: dict, prefix: str = "") -> list[str]:
    """``key=value`` (dotted keys, TOML-like values) for each setting of ``got`` that differs from ``ref``, both
    :func:`activepose.config.to_dict` trees."""
    out = []
    for k, v in got.items():
        if isinstance(v, dict) and isinstance(ref.get(k), dict):
            out += config_changes(v, ref[k], f"{prefix}{k}.")
        elif v != ref.get(k) and k not in _QUIET:
            out.append(f"{prefix}{k}={json.dumps(v, ensure_ascii=False)}")
    return out


def run_label(base: str, pipeline: PipelineConfig) -> str:
    """A row's label: ``base`` (the weights file's name) and each setting that differs from the defaults."""
    return " ".join([base, *config_changes(to_dict(pipeline), to_dict(PipelineConfig()))])


def measure_part(model, weights, scenes: int, seed: int, pipeline: PipelineConfig,
                 policies: tuple[str, ...] = ("nbv", "random", "max-distance"), view_counts: tuple[int, ...] = (4, 8),
                 measurements: str = "learned") -> dict:
    """One row: ``model`` on its held-out bins (``scenes``, ``seed``) with ``pipeline``; ADD* and (5 mm, 10°) at
    ``view_counts`` fixed views and of each of ``policies`` at 2 + 2 views (NBV's measurement model:
    ``pipeline.information``, as live). ``weights``: a weights file (``None``: what the pipeline loads for the part).
    ``measurements="simulated"``: ground truth with the view-dependent noise model instead of the learned front end
    (no weights loaded)."""
    from activepose.net.checkpoint import default_weights
    from activepose.nn.checkpoint import load_file

    data = bench_dataset(model, scenes, seed)
    frontend, setup = None, 0.0
    if measurements == "learned":
        t0 = time.perf_counter()
        frontend = load_frontend(model, weights, pipeline)
        frontend.warmup()
        setup = time.perf_counter() - t0
    cfg = EvaluationConfig(view_counts=tuple(view_counts), policies=tuple(policies), init_views=INIT_VIEWS,
                           max_views=MAX_VIEWS, seeds=RANDOM_DRAWS, measurements=measurements)
    t0 = time.perf_counter()
    res = evaluate_dataset(data, model, cfg, frontend, pipeline=pipeline)
    wall = time.perf_counter() - t0
    if measurements == "learned":
        wpath = Path(weights if weights is not None else default_weights(model.name))
        w = load_file(wpath)
        base, seen = wpath.name, model.name in (w.get("parts") or [w["part"]])
    else:
        wpath, base, seen = None, measurements, False
    row = {"part": model.name, "weights": run_label(base, pipeline), "weights_file": str(wpath or ""),
           "seen": seen, "scenes": scenes, "seed": seed, "measurements": measurements,
           "resolution_px": res.information.resolution_px,  # the one in use (default: the front end's)
           "setup_s": round(setup, 1), "wall_s": round(wall, 1),
           "ms_per_view": 1000.0 * sum(v for k, v in res.timings.items() if k != "orientation")
           / max(res.views_measured, 1)
           + 1000.0 * sum(res.update_timings.values()) / max(res.views_updated, 1),
           "orientation_ms_per_view": 1000.0 * res.update_timings.get("orientation", 0.0) / max(res.views_updated, 1),
           "pipeline": to_dict(pipeline), "information": to_dict(res.information)}
    for n in cfg.view_counts:
        a, s, t = res.pooled("fixed", n)
        row[f"add_{n}"], row[f"strict_{n}"], row[f"n_{n}"] = a, s, t
        row[f"false_{n}"], row[f"false_confident_{n}"], row[f"estimates_{n}"], row[f"confident_{n}"] = \
            res.false_share("fixed", n)
        row[f"correct_confident_{n}"] = res.correct_share_confident("fixed", n)
    for p in cfg.policies:
        a, s, _ = res.pooled(p, MAX_VIEWS)
        row[f"add_{p}"], row[f"strict_{p}"] = a, s
    # per bin, for intervals over bins (activepose.evaluate.intervals) computed when the table is written
    row["records"] = [{"scene": r.scene, "mode": r.mode, "n_views": list(r.n_views), "add": list(r.add),
                       "strict": list(r.strict), "trials": list(r.trials), "views": list(r.views)}
                      for r in res.records]
    return row


def _pct(v) -> str:
    return "–" if v is None or v != v else f"{100 * v:.1f}"


def _false(r: dict) -> str:
    """False estimates (matched to no part) as a share of all, 4 and 8 views, and of the confident ones."""
    if "false_4" not in r:
        return "–"
    return (f"{_pct(r.get('false_4'))} / {_pct(r.get('false_8'))} "
            f"({_pct(r.get('false_confident_4'))} / {_pct(r.get('false_confident_8'))})")


def _correct(r: dict) -> str:
    """Confident estimates with ADD* correct, as a share of the confident ones, 4 and 8 views."""
    return f"{_pct(r.get('correct_confident_4'))} / {_pct(r.get('correct_confident_8'))}"


def table(rows: list[dict]) -> list[str]:
    """One line per row: fixed views, the 2 + 2 policies it has (ADD* / 5/10), false estimates, speed."""
    pols = [("nbv", "NBV"), ("nbv-occlusion", "NBV-occlusion"), ("random", "Random"),
            ("max-distance", "Max-Distance"), ("max-angle", "Max-Angle")]
    pols = [(p, h) for p, h in pols if any(f"add_{p}" in r for r in rows)]
    false = any("false_4" in r for r in rows)
    correct = any("correct_confident_4" in r for r in rows)
    cols = ["part", "weights", "trained on it", "trials (8 v)", "ADD* 4 v", "5/10 4 v", "ADD* 8 v", "5/10 8 v",
            *(f"2+2 {h} ADD* / 5/10" for _, h in pols), *(["false est. 4 v / 8 v (confident)"] if false else []),
            *(["confident with ADD* correct 4 v / 8 v"] if correct else []), "ms/view"]
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    seeds = len({r.get("seed") for r in rows}) > 1
    for r in rows:
        part = f"{r['part']} (seed {r.get('seed')})" if seeds else r["part"]
        cells = [part, r["weights"], "yes" if r["seen"] else "no", str(r.get("n_8", "–")),
                 *(_pct(r.get(k)) for k in ("add_4", "strict_4", "add_8", "strict_8")),
                 *(f"{_pct(r.get(f'add_{p}'))} / {_pct(r.get(f'strict_{p}'))}" for p, _ in pols),
                 *([_false(r)] if false else []), *([_correct(r)] if correct else []), f"{r['ms_per_view']:.0f}"]
        out.append("| " + " | ".join(cells) + " |")
    return out


_VERSUS = (("nbv-occlusion", "random"), ("nbv", "random"), ("max-distance", "random"),
           ("nbv-occlusion", "max-distance"), ("nbv", "max-distance"))


def _key(r: dict) -> tuple:
    """A row's identity: part, weights label and bins (rows of other seeds or bin counts are kept side by side)."""
    return r["part"], r["weights"], r.get("seed"), r.get("scenes")


def _records(r: dict) -> list[SceneRecord]:
    return [SceneRecord(d["scene"], d["mode"], tuple(d["n_views"]), tuple(d["add"]), tuple(d["strict"]),
                        tuple(d["trials"])) for d in r.get("records", ())]


def pooled_records(rows: list[dict]) -> list[SceneRecord]:
    """The per-bin records of rows of one part measured on different seeds, as one benchmark: each scene
    named ``<seed>/<scene>``, so that bins of different seeds stay apart when resampled."""
    return [replace(x, scene=f"{r.get('seed', '?')}/{x.scene}") for r in rows for x in _records(r)]


def interval_table(rows: list[dict]) -> list[str]:
    """95 % intervals over bins of the rows that kept their per-bin records, and the policies' differences;
    then, per part and weights label measured on several seeds, the seeds' bins pooled; then, per weights
    label with several parts, the mean over those parts (bins resampled within each)."""
    rows = [r for r in rows if r.get("records")]
    if not rows:
        return []
    recs = {id(r): _records(r) for r in rows}
    fixed = sorted({n for r in rows for x in recs[id(r)] if x.mode == "fixed" for n in x.n_views})
    modes = {x.mode.split("#")[0] for r in rows for x in recs[id(r)]}
    pairs = [(a, b) for a, b in _VERSUS if a in modes and b in modes]
    cols = ["part", "weights", "bins (seed)", *(f"{m} {n} v" for n in fixed for m in ("ADD*", "5/10")),
            *(f"{a} − {b} 5/10 (ADD*)" for a, b in pairs)]
    head = "| " + " | ".join(cols) + " |"
    out = [head, "|" + "---|" * (head.count("|") - 1)]

    def diff(rs, a, b, metric):
        return bootstrap_difference(*paired_counts(rs, a, b, 4, metric))

    def cells(rs: list[SceneRecord]) -> str:
        got = [bootstrap_rate(*scene_counts(rs, "fixed", n, m)[1:]).format() for n in fixed for m in ("add", "strict")]
        got += [f"{diff(rs, a, b, 'strict').format(True, True)} ({diff(rs, a, b, 'add').format(True, True)})"
                for a, b in pairs]
        return " | ".join(got)

    for r in rows:
        rs = recs[id(r)]
        out.append(f"| {r['part']} | {r['weights']} | {len({x.scene for x in rs})} ({r.get('seed', '?')}) | "
                   f"{cells(rs)} |")
    by_part: dict[tuple, list[dict]] = {}
    for r in rows:
        by_part.setdefault((r["part"], r["weights"]), []).append(r)
    for (part, label), rg in by_part.items():
        seeds = sorted({r.get("seed") for r in rg}, key=str)
        if len(seeds) < 2 or len(seeds) < len(rg):
            continue
        rs = pooled_records(rg)
        out.append(f"| {part}, {len(seeds)} seeds pooled | {label} | {len({x.scene for x in rs})} "
                   f"({', '.join(map(str, seeds))}) | {cells(rs)} |")
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["weights"], r.get("seed")), []).append(r)
    for (label, seed), rg in groups.items():
        if len({r["part"] for r in rg}) < 2 or len({r["part"] for r in rg}) < len(rg):
            continue
        means = [bootstrap_mean_rate([scene_counts(recs[id(r)], "fixed", n, m)[1:] for r in rg]).format()
                 for n in fixed for m in ("add", "strict")]
        for a, b in pairs:
            d = [bootstrap_mean_rate([paired_counts(recs[id(r)], a, b, 4, m) for r in rg]) for m in ("strict", "add")]
            means.append(f"{d[0].format(True, True)} ({d[1].format(True, True)})")
        out.append(f"| mean of {len(rg)} parts | {label} | {sum(len({x.scene for x in recs[id(r)]}) for r in rg)} "
                   f"({seed}) | "
                   + " | ".join(means) + " |")
    return out


def _versus(label: str, first: str) -> str:
    """``label − first``, with the flags both share written once."""
    (a, _, flags_a), (b, _, flags_b) = label.partition(" "), first.partition(" ")
    if flags_a == flags_b:
        return f"{a} − {b}" + (f" ({flags_a})" if flags_a else "")
    return f"{label} − {first}"


def weights_table(rows: list[dict], mode: str = "fixed") -> list[str]:
    """One weights label against another on the same bins, in fixed views or a 2 + 2 policy's runs (``mode``,
    at its last view): per part, each label against the first one measured (the first row of that part in
    the file), on the seeds both were measured on, those seeds' bins pooled and paired
    (``bootstrap_difference``); then, for a pair of labels that several parts have, the mean over those parts
    of the difference (bins resampled within each part, ``bootstrap_mean_rate``). Empty when no part has two
    labels measured in ``mode`` on one seed."""
    def ours(x: SceneRecord) -> bool:
        return x.mode.split("#")[0] == mode

    rows = [r for r in rows if any(ours(x) for x in _records(r))]
    counts_at = sorted({n for r in rows for x in _records(r) if ours(x) for n in x.n_views})
    counts_at = counts_at if mode == "fixed" else counts_at[-1:]
    out = []
    # (label, first label, seeds) -> per part, its bins and its paired counts at each (views, metric)
    pairs: dict[tuple, list[tuple[int, dict]]] = {}
    for part in dict.fromkeys(r["part"] for r in rows):
        rp = [r for r in rows if r["part"] == part]
        labels = list(dict.fromkeys(r["weights"] for r in rp))
        for label in labels[1:]:
            seeds = sorted({r.get("seed") for r in rp if r["weights"] == label}
                           & {r.get("seed") for r in rp if r["weights"] == labels[0]}, key=str)
            if not seeds:
                continue
            recs = []
            for tag, lab in (("new", label), ("old", labels[0])):
                got = pooled_records([r for r in rp if r["weights"] == lab and r.get("seed") in seeds])
                # a policy's seeded draws (random#0, random#1) keep their suffix: scene_counts sums them per bin
                recs += [replace(x, mode=tag + x.mode[len(mode):]) for x in got if ours(x)]
            counts = {(n, m): paired_counts(recs, "new", "old", n, m) for n in counts_at for m in ("add", "strict")}
            cells = []
            for s_new, t_new, s_old, t_old in counts.values():
                d = bootstrap_difference(s_new, t_new, s_old, t_old)  # the pooled rates need no resampling
                cells.append(f"{100 * s_old.sum() / t_old.sum():.1f} → {100 * s_new.sum() / t_new.sum():.1f}, "
                             f"{d.format(True, True)}")
            bins = len({x.scene for x in recs if x.mode.startswith("new")})
            pairs.setdefault((label, labels[0], tuple(seeds)), []).append((bins, counts))
            out.append(f"| {part} | {_versus(label, labels[0])} | {bins} ({', '.join(map(str, seeds))}) | "
                       + " | ".join(cells) + " |")
    for (label, first, seeds), per_part in pairs.items():
        if len(per_part) < 2:
            continue
        cells = []
        for key in per_part[0][1]:
            counts = [c[key] for _, c in per_part]
            rate = [100 * np.mean([c[i].sum() / c[i + 1].sum() for c in counts]) for i in (2, 0)]
            cells.append(f"{rate[0]:.1f} → {rate[1]:.1f}, {bootstrap_mean_rate(counts).format(True, True)}")
        bins = sum(b for b, _ in per_part)
        out.append(f"| mean of {len(per_part)} parts | {_versus(label, first)} | {bins} "
                   f"({', '.join(map(str, seeds))}) | " + " | ".join(cells) + " |")
    if not out:
        return []
    head = "| part | weights | bins (seeds) | " + " | ".join(f"{m} {n} v" for n in counts_at for m in ("ADD*", "5/10"))
    head += " |"
    return [head, "|" + "---|" * (head.count("|") - 1), *out]


METHOD = (
    "Per part: held-out bins of 10–20 parts (never a training seed), 55 candidate views each; trials are (view, "
    "part) pairs with the part visible > 75 % in that view. Fixed views spread over the view list; 2 + 2: the "
    "first two views, then each policy's two (Random: mean of 2 draws per bin, seeds 1000 · bin + s). "
    "Accuracies in %; \"trained on it: no\" means the weights never saw the part. False est.: estimates matched "
    "to no part of the bin, % of all estimates (in brackets: of those `activepose.estimate.confident` keeps, the "
    "live API's `poses(confident=True)`). Confident with ADD* correct: the share of the confident estimates "
    "matched to a part with ADD* below 10 % of its diameter. ms/view: every stage (front end and estimator). "
    "A row's label is its weights file and each setting that differs from the defaults (`key=value`).")

INTERVALS = (
    "95 % intervals over bins (`activepose.evaluate.bootstrap_rate`; bins resampled, not trials, since the "
    "parts of one bin fail together); the 2 + 2 policies' differences in points, (5 mm, 10°) and in brackets "
    "ADD*, bins resampled jointly (`bootstrap_difference`), bold where the interval excludes 0 on at least 8 "
    "bins (`RateInterval.settles`). \"N seeds pooled\": the bins of one part's rows of several seeds as one "
    "benchmark. \"mean of N parts\": the mean over the parts of one label (`bootstrap_mean_rate`).")


def report(rows: list[dict], how: str, title: str = "Every part, learned measurements") -> str:
    """The markdown of a results file: ``how`` it was run, the table, the intervals, the commands of the rows."""
    ci = interval_table(rows)
    wt = weights_table(rows)
    policies = dict.fromkeys(x.mode.split("#")[0] for r in rows for x in _records(r) if x.mode != "fixed")
    wp = {m: t for m in policies if (t := weights_table(rows, m))}
    lines = [
        f"# {title}", "", how, "", METHOD, "", *table(rows), "",
        *(["### How sure these figures are", "", INTERVALS, "", *ci, ""] if ci else []),
        *(["### Weights against weights, fixed views", "",
           "Each label of a part against the first one in this file, on the bins both were measured on "
           "(seeds pooled): the pooled rates, then the difference in points [95 %], bins resampled jointly, bold "
           "where it excludes 0 on at least 8 bins.", "", *wt, ""] if wt else []),
        *[line for m, t in wp.items() for line in (f"### Weights against weights, 2 + 2 {m}", "",
                                                    "The same for the runs of that policy, at their last view.",
                                                    "", *t, "")],
        "Runs that made these rows:",
        "",
        *[f"- `{c}`" for c in dict.fromkeys(r.get("command", "?") for r in rows)],
        "",
    ]
    return "\n".join(lines)


def machine(threads: int | None) -> str:
    """This machine in words: node, cores, torch threads."""
    return f"{platform.node() or 'this machine'} ({os.cpu_count()} cores), {threads or 'default'} torch threads"


def _merge(rows: list[dict], new: list[dict], parts: list[str]) -> list[dict]:
    """``rows`` with ``new`` in, each replacing the row of its key, sorted as the tables list them (weights,
    then ``parts``' order)."""
    keys = {_key(r) for r in new}
    order = {n: i for i, n in enumerate(parts)}
    return sorted([r for r in rows if _key(r) not in keys] + new,
                  key=lambda r: (r["weights"], order.get(r["part"], 99)))


def _borrowed(out: Path, others: list[str], parts: set[str]) -> list[dict]:
    """The rows of ``parts`` in the results files ``others`` (stems in ``out`` or paths to JSON files)."""
    got = []
    for other in others:
        path = Path(other) if other.endswith(".json") else out / f"{other}.json"
        if not path.is_file():
            raise SystemExit(f"--with {other}: {path} not found")
        try:
            rows = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise SystemExit(f"--with {other}: {path} is not valid JSON ({exc})") from None
        if not isinstance(rows, list) or not all(isinstance(r, dict) and "part" in r and "weights" in r for r in rows):
            raise SystemExit(f"--with {other}: {path} does not hold bench_parts rows")
        mine = [r for r in rows if r["part"] in parts]
        if not mine:
            raise SystemExit(f"--with {other}: {path} has no rows of {', '.join(sorted(parts))}")
        got += mine
    return got


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--seed", type=int, default=901)
    ap.add_argument("--parts", help="comma-separated part names (default: all)")
    ap.add_argument("--weights", help="weights file (default: what the pipeline loads for each part)")
    ap.add_argument("--config", type=Path,
                    help="PipelineConfig TOML (what differs from the defaults, as `activepose estimate --config`)")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (the poses are the same for any count)")
    ap.add_argument("--name", default="parts", help="result file stem")
    ap.add_argument("--view-counts", default="4,8", help="fixed view counts (comma-separated; empty: none)")
    ap.add_argument("--policies", default="nbv,random,max-distance",
                    help="2 + 2 policies (default nbv,random,max-distance; also nbv-occlusion, max-angle)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    ap.add_argument("--rewrite", action="store_true",
                    help="rewrite <name>.md from <name>.json (new table layout, intervals) without measuring")
    ap.add_argument("--with", dest="with_", action="append", default=[], metavar="OTHER",
                    help="copy the rows of OTHER.json (a results stem in --out, or a path) of the chosen parts into "
                    "this file, to compare with on the same bins (repeatable; with --rewrite: without measuring)")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s", handlers=[RichHandler(show_path=False)])
    warnings.filterwarnings("ignore", category=UserWarning)

    parts = available_parts()
    chosen = list(parts) if not args.parts else [p.strip() for p in args.parts.split(",")]
    unknown = [p for p in chosen if p not in parts]
    if unknown:
        raise SystemExit(f"unknown parts {unknown}; available: {', '.join(parts)}")
    base = PipelineConfig(threads=args.threads)
    try:  # checked before any work
        pipeline = load_config(PipelineConfig, args.config, base=base) if args.config else base
    except ConfigError as e:
        raise SystemExit(f"error: {e}") from None
    out = Path(args.out)
    store = out / f"{args.name}.json"
    rows = json.loads(store.read_text()) if store.exists() else []
    if args.with_:
        rows = _merge(rows, _borrowed(out, args.with_, set(chosen)), list(parts))
        atomic_write_text(store, json.dumps(rows, indent=1))
    if args.rewrite:
        if not rows:
            raise SystemExit(f"--rewrite: {store} has no rows")
        how = (f"Rewritten from `{args.name}.json` without measuring (`--rewrite`), {time.strftime('%Y-%m-%d %H:%M')}; "
               "the runs of the rows are listed at the end.")
        atomic_write_text(out / f"{args.name}.md", report(rows, how))
        return
    command = " ".join(["python benchmarks/bench_parts.py", *sys.argv[1:]])
    how = f"Last run: `{command}` on {machine(args.threads)}, {time.strftime('%Y-%m-%d %H:%M')}."
    for name in chosen:
        t0 = time.perf_counter()
        row = measure_part(parts[name](), args.weights, args.scenes, args.seed, pipeline,
                           tuple(p for p in args.policies.split(",") if p),
                           tuple(int(n) for n in args.view_counts.split(",") if n))
        row["command"] = command
        rows = _merge(rows, [row], list(parts))
        atomic_write_text(store, json.dumps(rows, indent=1))
        atomic_write_text(out / f"{args.name}.md", report(rows, how))
        log.info("%s: 8 views ADD* %s %%, 2 + 2 NBV %s %% (%.0f s)", name, _pct(row.get("add_8")),
                 _pct(row.get("add_nbv")), time.perf_counter() - t0)


if __name__ == "__main__":
    main()
