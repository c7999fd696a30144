"""What each policy's score says about the third view, against what the third view really gives.

    python benchmarks/bench_nbv_oracle.py [--parts fandisk] [--scenes 16] [--bins 8] [--config pipeline.toml]

For each held-out bin of ``bench_parts.py`` (learned measurements): the two initial views, then *every*
remaining candidate tried as the third view on a copy of the estimator (``ActiveSession.estimator_with``).
Per candidate: the real ADD* rate over the three views' trials, how many of the first two views' trials
it turned right or wrong, and its accuracy on its own trials. Against that, each policy's score of the
candidate: NBV's predicted entropy (the paper's constant σ), NBV-occlusion's (visibility rendered from the
estimate), both with σ depth-scaled (``InformationConfig.reference_depth_m`` 0.6), and Max-Distance's.
Reported: the Spearman ρ of each score with the real accuracy (per bin, mean), the pooled accuracy of each
policy's pick, Random's expectation (the mean over candidates) and the oracle's best. Written atomically to
``benchmarks/results/<name>.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
from rich.logging import RichHandler
from scipy.stats import spearmanr

from activepose.config import ConfigError, load_config
from activepose.data.bop import list_scenes, load_scene
from activepose.io import atomic_write_text
from activepose.nbv import (
    ActiveConfig,
    ActiveSession,
    EdgePoints,
    InformationConfig,
    NBVConfig,
    StoppingRule,
    VisibilityConfig,
    VisibilityPredictor,
    learned_acquire,
    make_policy,
    scene_ground_truth,
)
from activepose.nbv.visibility import scene_image_size
from activepose.pipeline import PipelineConfig, load_frontend
from activepose.synth import recorded_bin

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_parts import ROOT, available_parts, bench_dataset  # noqa: E402

log = logging.getLogger("bench_nbv_oracle")
SCORES = {  # name -> (policy, reference depth of its σ)
    "nbv": ("nbv", None),
    "nbv-occlusion": ("nbv-occlusion", None),
    "nbv (σ ∝ 1/z)": ("nbv", 0.6),
    "nbv-occlusion (σ ∝ 1/z)": ("nbv-occlusion", 0.6),
    "max-distance": ("max-distance", None),
}


def oracle_bin(session: ActiveSession, visib: np.ndarray, T_w_c: np.ndarray, edges, frontend) -> list[dict]:
    """Every remaining candidate of a session holding its two initial views: real outcome and scores (each
    NBV variant with the front end's resolution, as the library's defaults have it)."""
    dec, _ = session.decision(session.belief())
    scores = {}
    for name, (pol, zref) in SCORES.items():
        cfg = NBVConfig(information=frontend.information(InformationConfig(reference_depth_m=zref)))
        # the past views weighed as the predictions are
        d = replace(dec, belief=session.belief(information=cfg.information))
        scores[name] = make_policy(pol, edges, cfg).choose(d).scores
    init = list(session.views)
    ok0 = visib[init] > 0.75
    ev0 = session.evaluation()
    c0 = int((ok0 * ev0.add_ok[None]).sum())
    rows = []
    for v in dec.remaining:
        est, _got = session.estimator_with(int(v))
        ev = session.evaluation_of(est, init + [int(v)])
        ok_new = visib[v] > 0.75
        rows.append({"view": int(v), "c_init_before": c0, "n_init": int(ok0.sum()),
                     "c_init": int((ok0 * ev.add_ok[None]).sum()), "c_new": int((ok_new & ev.add_ok).sum()),
                     "n_new": int(ok_new.sum()), "depth_m": float(np.linalg.norm(T_w_c[v, :3, 3])),
                     **{f"score {k}": float(s[v]) for k, s in scores.items()}})
    return rows


def _pooled(picks: list[dict], rho: float) -> dict:
    """The figures of one candidate picked per bin, pooled over the bins' trials."""
    return {"rho": rho,
            "add": sum(r["c_init"] + r["c_new"] for r in picks) / sum(r["n_init"] + r["n_new"] for r in picks),
            "init_gain": sum(r["c_init"] - r["c_init_before"] for r in picks),
            "new_add": sum(r["c_new"] for r in picks) / max(sum(r["n_new"] for r in picks), 1),
            "depth_m": float(np.mean([r["depth_m"] for r in picks]))}


def summarise(rows: list[dict]) -> dict:
    acc = lambda r: (r["c_init"] + r["c_new"]) / max(r["n_init"] + r["n_new"], 1)  # noqa: E731
    out = {}
    bins = sorted({r["bin"] for r in rows})
    for name in SCORES:
        picks, rhos = [], []
        for b in bins:
            rb = [r for r in rows if r["bin"] == b]
            s = np.array([r[f"score {name}"] for r in rb])
            a = np.array([acc(r) for r in rb])
            picks.append(rb[int(np.nanargmin(s))])
            if np.nanstd(s) > 0 and np.std(a) > 0:
                rhos.append(-spearmanr(s, a, nan_policy="omit").statistic)  # lower score = better choice
        out[name] = _pooled(picks, float(np.mean(rhos)) if rhos else float("nan"))
    per_bin = [[r for r in rows if r["bin"] == b] for b in bins]
    out["random (expected)"] = {"rho": 0.0, "add": float(np.mean([np.mean([acc(r) for r in rb]) for rb in per_bin])),
                                "init_gain": float(np.sum([np.mean([r["c_init"] - r["c_init_before"] for r in rb])
                                                           for rb in per_bin])),
                                "new_add": sum(r["c_new"] for r in rows) / max(sum(r["n_new"] for r in rows), 1),
                                "depth_m": float(np.mean([r["depth_m"] for r in rows]))}
    best = [max(rb, key=acc) for rb in per_bin]
    out["oracle (best third view)"] = _pooled(best, 1.0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--parts", default="fandisk", help="comma-separated part names")
    ap.add_argument("--scenes", type=int, default=16, help="the bench_parts dataset (its bin count)")
    ap.add_argument("--bins", type=int, default=8, help="how many of its bins to try every candidate in")
    ap.add_argument("--seed", type=int, default=901)
    ap.add_argument("--weights", help="weights file (default: what the pipeline loads for the part)")
    ap.add_argument("--config", type=Path, help="PipelineConfig TOML (what differs from the defaults)")
    ap.add_argument("--name", default="nbv_oracle")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s", handlers=[RichHandler(show_path=False)])
    warnings.filterwarnings("ignore", category=UserWarning)
    parts = available_parts()
    base = PipelineConfig(threads=2)
    try:  # a bad file stops here, before any work
        pcfg = load_config(PipelineConfig, args.config, base=base) if args.config else base
    except ConfigError as e:
        raise SystemExit(f"error: {e}") from None
    results = {}
    for name in args.parts.split(","):
        model = parts[name]()
        data = bench_dataset(model, args.scenes, args.seed)
        frontend = load_frontend(model, args.weights, pcfg)
        frontend.warmup()
        edges = EdgePoints.from_bank(frontend.bank, 32, model.symmetries)
        aligner = frontend.pose_aligner(model)
        bin_spec = recorded_bin(data) or False
        rows = []
        t0 = time.perf_counter()
        for k, path in enumerate(list_scenes(data)[: args.bins]):
            scene = load_scene(path)
            gt = scene_ground_truth(scene)
            W, H = scene_image_size(scene)
            vis = VisibilityPredictor(model, VisibilityConfig(width=W, height=H, bin=bin_spec))
            cfg = ActiveConfig(init_views=(0, 1), stop=StoppingRule(2), scene=pcfg.scene)
            s = ActiveSession(scene.T_w_c, scene.K, learned_acquire(scene, frontend), model,
                              make_policy("nbv-occlusion", edges), edges, cfg, vis, gt, aligner, frontend.center_o)
            s.run()
            rows += [{"bin": k, **r} for r in oracle_bin(s, gt[1], scene.T_w_c, edges, frontend)]
            vis.release()
            log.info("%s: bin %d done (%.0f s)", name, k, time.perf_counter() - t0)
        results[name] = {"summary": summarise(rows), "rows": rows, "seconds": time.perf_counter() - t0}
    cmd = " ".join(["python benchmarks/bench_nbv_oracle.py", *sys.argv[1:]])
    out = Path(args.out)
    atomic_write_text(out / f"{args.name}.json", json.dumps({"command": cmd, "results": results}, indent=1))
    lines = ["# The third view: each policy's score against the real outcome (`benchmarks/bench_nbv_oracle.py`)", "",
             f"`{cmd}`, {time.strftime('%Y-%m-%d %H:%M')}. Two initial views, then every remaining candidate tried as "
             "the third; ADD* over the three views' trials (part visible > 75 % in that view). ρ: Spearman rank "
             "correlation of the policy's score with the real ADD* rate, mean over bins (0: no better than chance). "
             "Turned right − wrong: the first two views' trials the third view changed. Its own trials: ADD* on the "
             "third view's trials.", ""]
    for name, res in results.items():
        lines += [f"## {name} ({args.bins} bins, {len(res['rows'])} candidates tried, {res['seconds']:.0f} s)", "",
                  "| policy | ρ with the real outcome | ADD* after its pick | first two views' trials turned right − "
                  "wrong | ADD* on its own trials | camera distance (m) |", "|---|---|---|---|---|---|"]
        for pol, v in res["summary"].items():
            lines.append(f"| {pol} | {v['rho']:+.2f} | {100 * v['add']:.1f} | {v['init_gain']:+.0f} | "
                         f"{100 * v['new_add']:.1f} | {v['depth_m']:.2f} |")
        lines.append("")
    atomic_write_text(out / f"{args.name}.md", "\n".join(lines))
    log.info("written %s", out / f"{args.name}.md")


if __name__ == "__main__":
    main()
