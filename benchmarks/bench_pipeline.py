"""End to end on held-out synthetic bins with the learned measurements.

    python benchmarks/bench_pipeline.py [--scenes 8] [--seed 901] [--max-views 8] [--weights W.pt]

Bins of the default part (10–20 parts, random material, seed 901: not a training seed), rendered from
all 55 candidate views. Each view is run once through the learned front end (detector + MEC-Net;
LINE-2D per detection when the estimator asks) and shared by every run below:

1. fixed views: ADD* and (5 mm, 10°) at 4 and 8 views spread over the view list (paper Tables 2–4);
2. active: NBV, Random (2 seeds), Max-Distance from the same 2 initial views up to ``--max-views``
   (paper Table 6 at 2 + 2, Figure 13 as curves);
3. time per view and stage (detector, MEC-Net, association, translation, creation, orientation incl.
   LINE-2D), and per view per part;
4. on the first ``--rank-scenes`` bins: after the 2 initial views, Spearman rank correlation between
   the entropy NBV predicts for every remaining candidate and the entropy actually reached by
   acquiring it (every candidate through the front end), and whether the NBV runs' entropy fell at
   every step.

Trials are (view, part) pairs with the part visible > 75 % in that view, pooled over bins.
Written atomically to benchmarks/results/pipeline.md (+ pipeline_*.png).

``python benchmarks/run.py pipeline`` runs it with the arguments of ``benchmarks/manifests/pipeline.toml``.
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
import time
import warnings
from pathlib import Path

from rich.logging import RichHandler

from activepose.cache import cache_dir
from activepose.io import atomic_write_text
from activepose.objects import DEFAULT_PART, builtin_part
from activepose.pipeline import EvaluationConfig, PipelineConfig, evaluate_dataset, load_frontend, write_report
from activepose.synth import SynthConfig, generate_dataset

ROOT = Path(__file__).resolve().parents[1]
log = logging.getLogger("bench_pipeline")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=8)
    ap.add_argument("--seed", type=int, default=901)
    ap.add_argument("--max-views", type=int, default=8)
    ap.add_argument("--part", default=DEFAULT_PART)
    ap.add_argument("--weights", help="weights file (default: the shipped ones)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--distance-range", default="0.4,0.8",
                    help="camera distances of the candidate views (m), e.g. 0.6,0.6 for a sphere as on a robot")
    ap.add_argument("--name", default="pipeline", help="result file stem")
    ap.add_argument("--rank-scenes", type=int, default=4, help="bins of the rank-correlation check (0: none)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s", handlers=[RichHandler(show_path=False)])
    warnings.filterwarnings("ignore", category=UserWarning)

    model = builtin_part(args.part)
    dr = tuple(float(x) for x in args.distance_range.split(","))
    tag = "" if dr == (0.4, 0.8) else f"_d{dr[0]:g}-{dr[1]:g}"
    data = cache_dir("bench_pipeline") / f"{args.part}_55_s{args.seed}_n{args.scenes}{tag}"
    if not (data / "dataset_info.json").exists():
        t0 = time.perf_counter()
        generate_dataset(model, data, SynthConfig(scenes=args.scenes, views=55, parts=(10, 20), seed=args.seed,
                                                  distance_range=dr), workers=2, overwrite=True)
        log.info("dataset %s: %.0f s", data, time.perf_counter() - t0)
    pcfg = PipelineConfig(threads=args.threads)
    frontend = load_frontend(model, args.weights, pcfg)
    log.info("warm-up %.1f s", frontend.warmup())
    cfg = EvaluationConfig(view_counts=(4, 8), policies=("nbv", "random", "max-distance"), init_views=2,
                           max_views=args.max_views, seeds=2, measurements="learned")
    t0 = time.perf_counter()
    result = evaluate_dataset(data, model, cfg, frontend)
    wall = time.perf_counter() - t0

    rank_lines = _rank_check(data, model, frontend, pcfg, args.rank_scenes, result) if args.rank_scenes else []

    out = Path(args.out)
    tmp = out / f"{args.name}_report"
    paths = write_report(result, tmp)
    for k in ("curve_strict", "curve_add"):
        if k in paths:
            Path(paths[k]).replace(out / f"{args.name}_{Path(paths[k]).name}")
    body = Path(paths["report"]).read_text()
    body = body.replace("](accuracy_vs_views.png)", f"]({args.name}_accuracy_vs_views.png)")
    body = body.replace("](add_vs_views.png)", f"]({args.name}_add_vs_views.png)")
    fixed = [r for r in result.records if r.mode == "fixed"]
    parts_per_view = sum(r.trials[0] for r in fixed if r.n_views == (8,)) / max(
        sum(8 for r in fixed if r.n_views == (8,)), 1)
    per_view_ms = {k: 1000.0 * v / max(result.views_measured, 1) for k, v in result.timings.items()
                   if k != "orientation"}
    per_view_ms.update({k: 1000.0 * v / max(result.views_updated, 1) for k, v in result.update_timings.items()})
    lines = [
        "# End to end, learned measurements (`benchmarks/bench_pipeline.py`)",
        "",
        f"`python benchmarks/bench_pipeline.py --scenes {args.scenes} --seed {args.seed} --max-views "
        f"{args.max_views} --distance-range {args.distance_range}` on {platform.node() or 'this machine'} "
        f"({os.cpu_count()} cores), "
        f"{time.strftime('%Y-%m-%d %H:%M')}; weights {args.weights or 'shipped'}; detector threshold "
        f"{pcfg.detector_threshold}; {args.threads} torch threads. Wall time of the evaluation {wall:.0f} s, "
        f"{result.views_measured} views through the front end.",
        "",
        body,
        f"Every stage, per view: {sum(per_view_ms.values()):.0f} ms; per view and well-visible part "
        f"({parts_per_view:.1f} per view in the 8-view runs): "
        f"{sum(per_view_ms.values()) / max(parts_per_view, 1e-9):.1f} ms.",
        "",
        *rank_lines,
    ]
    atomic_write_text(out / f"{args.name}.md", "\n".join(lines))
    for p in tmp.iterdir():
        p.unlink()
    tmp.rmdir()
    log.info("wrote %s", out / f"{args.name}.md")


def _rank_check(data, model, frontend, pcfg, n_scenes, result) -> list[str]:
    """Spearman ρ between predicted and reached entropy over all remaining candidates, learned measurements."""
    import numpy as np
    from scipy.stats import spearmanr

    from activepose.data.bop import list_scenes, load_scene
    from activepose.nbv import (
        ActiveConfig,
        ActiveSession,
        EdgePoints,
        StoppingRule,
        learned_acquire,
        make_policy,
        scene_ground_truth,
    )

    edges = EdgePoints.from_bank(frontend.bank, pcfg.edge_points, model.symmetries)
    rhos = []
    t0 = time.perf_counter()
    for path in list_scenes(data)[:n_scenes]:
        scene = load_scene(path)
        cfg = ActiveConfig(init_views=(0, 1), stop=StoppingRule(8), scene=pcfg.scene)
        sess = ActiveSession(scene.T_w_c, scene.K, learned_acquire(scene, frontend), model,
                             make_policy("nbv", edges), edges, cfg, None, scene_ground_truth(scene),
                             center_o=frontend.center_o)
        for v in cfg.init_views:
            sess._add(v)
        belief = sess.belief()
        cands = np.setdiff1d(np.arange(len(scene.im_ids)), sess.views)
        pred = np.array([sess.predicted(belief, int(v)) for v in cands])
        got, _ = sess.outcomes(cands)
        rhos.append(spearmanr(pred, got).statistic)
        log.info("%s: Spearman ρ %.2f over %d candidates", path.name, rhos[-1], len(cands))
    falls = [all(b < a for a, b in zip(r.entropy[:-1], r.entropy[1:], strict=False))
             for r in result.records if r.mode == "nbv"]
    return [
        "## Predicted against reached entropy (learned measurements)",
        "",
        f"After the 2 initial views, over every remaining candidate (each acquired through the front end): "
        f"Spearman ρ {np.mean(rhos):.2f} (per bin: {', '.join(f'{r:.2f}' for r in rhos)}; {len(rhos)} bins, "
        f"{time.perf_counter() - t0:.0f} s). The summed entropy of the NBV runs fell at every step in "
        f"{sum(falls)} of {len(falls)} bins (it sums over the parts known at each step, so a newly found "
        "part can add to it).",
        "",
    ]


if __name__ == "__main__":
    main()
