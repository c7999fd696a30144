"""Latency of one view through the live API, per stage, on held-out bins (issue: the robot cycle).

    python benchmarks/bench_latency.py                      # 16 bins at 640x480, 4 bins at 1280x1024, a
                                                            # 100-view session; benchmarks/results/latency.md
    python benchmarks/bench_latency.py --scenes 2 --hires 0 --live 0 --out /tmp/lat   # a quick look

Each bin is estimated through :class:`activepose.ActivePoseEstimator` as a robot program would: ``add_view`` then
``poses()`` after every view (the pose refinement, ``align``, is paid there). A view's time is both. Stages come
from ``ActivePoseEstimator.timings`` (front end, estimator) and the call of ``poses()``; per bin, the mean over its
views; the table gives the median over bins. ADD* (pooled over bins, parts visible > 0.75 in a view used) is there
to show that a faster path did not cost accuracy: compare it between runs of this file, on the same bins.

The live session adds ``--live`` views of one bin (one rendering of that many viewpoints) and records each view's
time and the process's resident memory after it.
"""

from __future__ import annotations

import argparse
import gc
import inspect
import json
import logging
import os
import platform
import subprocess
import time
from pathlib import Path

import numpy as np

import activepose
from activepose.cache import cache_dir
from activepose.config import from_dict
from activepose.data.bop import list_scenes, load_scene
from activepose.evaluate.metrics import evaluate_scene
from activepose.io import atomic_write_text
from activepose.nbv import scene_ground_truth
from activepose.objects import builtin_part
from activepose.pipeline import ActivePoseEstimator, PipelineConfig
from activepose.pipeline import frontend as frontend_module
from activepose.synth import SynthConfig, generate_dataset

ROOT = Path(__file__).resolve().parents[1]
log = logging.getLogger("bench_latency")
FRONT = ("undistort", "detect", "mecnet", "edges", "probe")
UPDATE = ("associate", "translation", "cameras", "create", "orientation")
STAGES = FRONT + UPDATE + ("align",)


def dataset(model, scenes: int, views: int, seed: int, width: int, height: int) -> Path:
    """Held-out bins (cached): ``scenes`` bins of ``views`` views at ``width`` x ``height``."""
    tag = "" if (width, height) == (640, 480) else f"_{width}x{height}"
    data = cache_dir("bench_parts") / f"{model.name}_{model.model_hash[:8]}_{views}_s{seed}_n{scenes}_p16{tag}"
    if not (data / "dataset_info.json").exists():
        generate_dataset(model, data, SynthConfig(scenes=scenes, views=views, parts=(16, 16), seed=seed,
                                                  width=width, height=height, candidates=max(views, 55)),
                         workers=2, overwrite=True, progress=False)
    return data


class OrientCalls:
    """Counts ``FrameMeasurement.orient`` calls (orientation ms per part and view = stage time / calls)."""

    def __init__(self):
        self.n = 0
        self._orig = frontend_module.FrameMeasurement.orient

    def __enter__(self):
        counter, orig = self, self._orig

        def orient(frame, *a, **k):
            counter.n += 1
            return orig(frame, *a, **k)

        frontend_module.FrameMeasurement.orient = orient
        return self

    def __exit__(self, *exc):
        frontend_module.FrameMeasurement.orient = self._orig


def run_bin(path: Path, model, frontend, views: list[int], pipeline: PipelineConfig) -> dict:
    """One bin through the live API: per-view stage seconds, orient calls, ADD* counts after the last view."""
    scene = load_scene(path)
    est = ActivePoseEstimator(model, predictor=frontend.predictor, bank=frontend.bank, config=pipeline)
    per_view, calls, rescue_calls = [], [], []
    for v in views:
        # the orientation stage's calls apart from those of the rescue in poses(): the stage's time is add_view's
        with OrientCalls() as c:
            t0 = time.perf_counter()
            est.add_view(scene.rgb(v), scene.T_w_c[v], scene.K[v])
            t1 = time.perf_counter()
        with OrientCalls() as r:
            poses = est.poses()
            t2 = time.perf_counter()
        st = {k: est.timings[-1].get(k, 0.0) for k in FRONT + UPDATE}
        st["align"] = t2 - t1
        st["view"] = t2 - t0
        per_view.append(st)
        calls.append(c.n)
        rescue_calls.append(r.n)
    T_gt, visib = scene_ground_truth(scene)
    T_est = np.stack([p.T_w_o for p in poses]) if poses else np.zeros((0, 4, 4))
    ev = evaluate_scene(T_est, T_gt, model.points, model.symmetries, model.diameter, visib=visib[views])
    counted = ev.gt_counted > 0
    searches = {k: sum(getattr(f, "searches", {}).get(k, 0) for f in est.frames) for k in ("near", "fallback")}
    return {"scene": path.name, "views": views, "per_view": per_view, "orient_calls": calls,
            "rescue_orient_calls": rescue_calls, "searches": searches,
            "add_ok": int((ev.add_ok & counted).sum()), "strict_ok": int((ev.strict_ok & counted).sum()),
            "trials": int(counted.sum()), "detections": [len(f) for f in est.frames]}


def summary(bins: list[dict]) -> dict:
    """Median over bins of each stage's mean ms per view; orientation ms per call; ADD* pooled."""
    stages = {}
    for k in (*STAGES, "view"):
        per_bin = [1000 * np.mean([v[k] for v in b["per_view"]]) for b in bins]
        stages[k] = float(np.median(per_bin))
    orient = [1000 * sum(v["orientation"] for v in b["per_view"]) / max(sum(b["orient_calls"]), 1) for b in bins]
    all_views = [1000 * v["view"] for b in bins for v in b["per_view"]]
    rescue = [c for b in bins for c in b.get("rescue_orient_calls", [])]
    trials = sum(b["trials"] for b in bins)
    return {"stages_ms": stages, "orientation_ms_per_call": float(np.median(orient)),
            "orient_calls_per_view": float(np.mean([c for b in bins for c in b["orient_calls"]])),
            "view_ms_p90": float(np.percentile(all_views, 90)), "view_ms_mean": float(np.mean(all_views)),
            "rescue_orient_calls_per_view": float(np.mean(rescue)) if rescue else float("nan"),
            "add": 100 * sum(b["add_ok"] for b in bins) / max(trials, 1),
            "strict": 100 * sum(b["strict_ok"] for b in bins) / max(trials, 1), "trials": trials,
            "detections_per_view": float(np.mean([d for b in bins for d in b["detections"]]))}


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def live_session(model, frontend, n_views: int, seed: int, pipeline: PipelineConfig) -> dict:
    """``n_views`` views of one bin added one by one: each view's seconds (add_view + poses) and RSS after it."""
    data = dataset(model, 1, n_views, seed, 640, 480)
    scene = load_scene(list_scenes(data)[0])
    est = ActivePoseEstimator(model, predictor=frontend.predictor, bank=frontend.bank, config=pipeline)
    seconds, rss = [], []
    gc.collect()
    rss0 = rss_mb()
    for v in range(n_views):
        t0 = time.perf_counter()
        est.add_view(scene.rgb(v), scene.T_w_c[v], scene.K[v])
        est.poses()
        seconds.append(time.perf_counter() - t0)
        rss.append(rss_mb())
    # The 10th and the 100th view as medians of their neighbourhoods: one view's time is noisy here.
    def around(i):
        return float(np.median(seconds[max(i - 5, 0):i + 5]))
    return {"views": n_views, "seconds": seconds, "rss_mb": rss, "rss0_mb": rss0,
            "t10_ms": 1000 * around(9), "tlast_ms": 1000 * around(n_views - 1),
            "rss_growth_mb": rss[-1] - rss[9] if n_views > 10 else float("nan")}


def demo_seconds() -> dict:
    """``activepose demo`` (its defaults) in this process: its estimation (``active``) seconds and views."""
    import tempfile

    from activepose.pipeline import DemoConfig, run_demo

    with tempfile.TemporaryDirectory() as tmp:
        res = run_demo(tmp, DemoConfig(), progress=False)
    return {"views": len(res.views), "active_s": res.seconds["active"], "total_s": res.seconds["total"],
            "timings_ms_per_view": res.timings}


def run_baseline(args) -> dict:
    """This file's measurements (640x480 bins only) on the activepose of ``args.baseline``, in a subprocess: a
    checkout's ``src`` folder, or a git revision (checked out into a temporary worktree, removed after)."""
    import sys
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        src = Path(args.baseline)
        if not src.is_dir():
            tree = Path(tmp) / "tree"
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree), args.baseline],
                           check=True, capture_output=True)
            src = tree / "src"
        try:
            cmd = [sys.executable, __file__, "--part", args.part, "--scenes", str(args.scenes), "--views",
                   str(args.views), "--hires", "0", "--live", "0", "--no-demo", "--seed", str(args.seed),
                   "--label", "before", "--out", str(Path(tmp) / "base")]
            if args.threads:
                cmd += ["--threads", str(args.threads)]
            subprocess.run(cmd, check=True, env=dict(os.environ, PYTHONPATH=str(src.resolve())))
            return json.loads((Path(tmp) / "base.json").read_text())
        finally:
            if not Path(args.baseline).is_dir():
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(Path(tmp) / "tree")],
                               capture_output=True)


def table(rows: list[tuple[str, dict]]) -> list[str]:
    head = ["run", "bins", "view ms", "mean", "p90", *STAGES, "orient ms/part", "rescue orients", "ADD*",
            "(5 mm, 10°)", "trials"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label, r in rows:
        s = r["stages_ms"]
        out.append("| " + " | ".join([label, str(r["bins"]), f"**{s['view']:.0f}**",
                                      f"{r.get('view_ms_mean', float('nan')):.0f}", f"{r['view_ms_p90']:.0f}",
                                      *(f"{s[k]:.0f}" for k in STAGES), f"{r['orientation_ms_per_call']:.1f}",
                                      f"{r.get('rescue_orient_calls_per_view', float('nan')):.1f}",
                                      f"{r['add']:.1f}", f"{r['strict']:.1f}", str(r["trials"])]) + " |")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--part", default="zigzag")
    ap.add_argument("--scenes", type=int, default=16, help="held-out bins at 640x480")
    ap.add_argument("--views", type=int, default=4, help="views per bin (evenly spread over its 55)")
    ap.add_argument("--hires", type=int, default=4, help="bins at 1280x1024 (ROBI's size); 0: none")
    ap.add_argument("--live", type=int, default=100, help="views of the live session; 0: none")
    ap.add_argument("--demo", action=argparse.BooleanOptionalAction, default=True, help="time activepose demo")
    ap.add_argument("--seed", type=int, default=901)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--runtime", default="auto", help="networks' CPU runtime: auto, torch, openvino")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=JSON",
                    help="a PipelineConfig setting, dotted, e.g. scene.orientation.local_deg='\"none\"'")
    ap.add_argument("--baseline", metavar="REV|SRC", help="also measure the activepose of a git revision (or of "
                    "another checkout's src folder), first, in a subprocess: its rows join the table")
    ap.add_argument("--label", default="main")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "latency"),
                    help="writes OUT.md and OUT.json")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from activepose.pipeline import load_frontend

    baseline = run_baseline(args) if args.baseline else None
    model = builtin_part(args.part)
    tree: dict = {"threads": args.threads if args.threads else "none"}
    for item in args.set:
        key, _, value = item.partition("=")
        *path, last = key.split(".")
        node = tree
        for k in path:
            node = node.setdefault(k, {})
        node[last] = json.loads(value)
    pipeline = from_dict(PipelineConfig, tree, "--set")
    t0 = time.perf_counter()
    # An older checkout has no runtime choice (it ran torch): so that this file measures it too, for a before row.
    kw = {"runtime": args.runtime} if "runtime" in inspect.signature(load_frontend).parameters else {}
    frontend = load_frontend(model, None, pipeline, **kw)
    warm = frontend.warmup()
    setup = time.perf_counter() - t0
    views = [int(round(i * 55 / args.views)) for i in range(args.views)]
    result = {"part": args.part, "label": args.label, "runtime": getattr(frontend.predictor, "runtime", "torch"),
              "setup_s": setup, "warmup_s": warm, "views": views, "settings": args.set,
              "machine": f"{platform.machine()}, {os.cpu_count()} cores",
              "commit": subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=Path(activepose.__file__).parent,
                                       capture_output=True,
                                       text=True).stdout.strip()}
    rows = []
    for name, n, (W, H) in (("640x480", args.scenes, (640, 480)), ("1280x1024", args.hires, (1280, 1024))):
        if n <= 0:
            continue
        data = dataset(model, n, 55, args.seed, W, H)
        bins = []
        for i, path in enumerate(list_scenes(data)[:n]):
            bins.append(run_bin(path, model, frontend, views, pipeline))
            log.info("%s bin %d: %.0f ms per view", name, i, 1000 * np.mean([v["view"] for v in bins[-1]["per_view"]]))
        s = summary(bins)
        s["bins"] = len(bins)
        result[name] = {"summary": s, "bins": bins}
        rows.append((f"{args.label}, {name}, {args.views} views", s))
    if args.live > 0:
        result["live"] = live_session(model, frontend, args.live, args.seed + 1000, pipeline)
        log.info("live: 10th view %.0f ms, last %.0f ms, RSS +%.0f MB", result["live"]["t10_ms"],
                 result["live"]["tlast_ms"], result["live"]["rss_growth_mb"])
    if args.demo:
        result["demo"] = demo_seconds()
        log.info("demo: %.1f s of estimation, %d views", result["demo"]["active_s"] or float("nan"),
                 result["demo"]["views"])
    out = Path(args.out)
    if args.baseline:
        result["baseline"] = baseline
        rows = [(f"{baseline['label']} ({baseline['commit']}), {name}, {args.views} views", baseline[name]["summary"])
                for name in ("640x480", "1280x1024") if name in baseline] + rows
    atomic_write_text(out.with_suffix(".json"), json.dumps(result, indent=1))
    lines = [f"# Latency of one view ({result['machine']}, torch threads {args.threads or 'default'})", "",
             f"`python benchmarks/bench_latency.py --part {args.part} --scenes {args.scenes} --views {args.views} "
             f"--hires {args.hires} --live {args.live}` at {result['commit']}; ms, median over bins of each bin's "
             "mean per view (mean: over every view of every bin); a view is `add_view` + `poses()` on held-out "
             f"16-part bins (views {views} of 55); orient ms/part: the orientation stage's time over its calls, "
             "rescue orients: the calls of `poses()`'s rescue per view (its time is in align). Set-up (weights, "
             f"templates, warm-up): {setup:.1f} s.", ""]
    lines += table(rows)
    if args.baseline:
        lines += ["", "The baseline's rows are 640x480 only: its built-in detector took no other image size."]
        for name in ("640x480", "1280x1024"):
            if name in baseline and name in result:
                b, a = baseline[name]["summary"], result[name]["summary"]
                lines += ["", f"{name}, same run: a view {b['stages_ms']['view'] / a['stages_ms']['view']:.2f}× faster "
                          f"than {baseline['commit']}; by stage: " + ", ".join(
                              f"{k} {b['stages_ms'][k] / a['stages_ms'][k]:.1f}×" for k in STAGES
                              if b["stages_ms"][k] > 1 and a["stages_ms"][k] > 0) + "."]
    if "live" in result:
        lv = result["live"]
        lines += ["", f"Live session of {lv['views']} views: view 10 {lv['t10_ms']:.0f} ms, view {lv['views']} "
                  f"{lv['tlast_ms']:.0f} ms (ratio {lv['tlast_ms'] / lv['t10_ms']:.2f}; medians of 10 views around "
                  f"each), resident memory +{lv['rss_growth_mb']:.0f} MB from view 10 to the last."]
    if "demo" in result:
        d = result["demo"]
        lines += ["", f"`activepose demo`: {d['active_s']:.1f} s of estimation for {d['views']} views "
                  f"({d['total_s']:.1f} s in all, rendering and set-up included)."]
    atomic_write_text(out.with_suffix(".md"), "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
