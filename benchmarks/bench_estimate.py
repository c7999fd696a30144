"""Multi-view estimation core on physics-made bins with simulated measurements: accuracy, NEES, speed.

    python benchmarks/bench_estimate.py [--scenes 50] [--nees-trials 1000] [--part zigzag]

Three figures, written atomically to benchmarks/results/estimate.md:

1. accuracy: 20-part bins (pybullet drop, visible fractions from the renderer), 8 views, centre
   noise σ = 1.5 px, orientation noise 5° (per axis of the rotation vector), 20 % orientation
   outliers → share of ground-truth parts within (5 mm, 10°), counting (view, part) pairs with
   visible fraction > 0.75 as BOP does (target ≥ 99 %); also per part, ADD*, detection rate and
   false positives, and the same bins with the view-dependent noise model;
2. calibration: mean NEES of the translation over ``--nees-trials`` single-part fits (target
   [2.5, 3.5]) and over every part the scene estimator found;
3. speed: milliseconds per (object, view) update of ``SceneEstimator.add_view``: translation +
   orientation (target ≤ 0.2 ms), and every stage including association and object creation.

Scenes are rendered once and cached under the activepose cache folder. Not run by CI.

``python benchmarks/run.py estimate`` runs it with the arguments of ``benchmarks/manifests/estimate.toml``.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import numpy as np

from activepose.estimate import (
    SIMULATED_SCENE,
    NoiseModel,
    SceneConfig,
    SceneEstimator,
    fit_translation,
    simulate_views,
)
from activepose.estimate.simulate import confusion_axes
from activepose.evaluate import EvalConfig, evaluate_scene
from activepose.io import atomic_write_text
from activepose.objects import builtin_part

ROOT = Path(__file__).resolve().parents[1]


def _atomic_write(path: Path, text: str) -> None:
    atomic_write_text(path, text)


def load_scenes(part: str, n: int, views: int, parts: int, seed: int) -> list[dict]:
    """Physics bins with camera poses and per-view visible fractions; rendered once, then cached."""
    from activepose.synth import SynthConfig, scene_geometry

    model = builtin_part(part)
    cfg = SynthConfig(views=views, parts=(parts, parts), seed=seed, renderer="auto")
    return [scene_geometry(model, cfg, s, cache="bench_estimate") for s in range(n)]


def run_accuracy(model, scenes, noise: NoiseModel, config: SceneConfig, seed: int, checkpoints=(2, 4)) -> dict:
    rng = np.random.default_rng(seed)
    early = {k: [0, 0.0] for k in checkpoints}  # views -> [trials, correct] (5 mm, 10°) per view
    axes = confusion_axes(model.points, model.symmetries)
    per_view = dict(trials=0, strict=0.0, add=0.0, det=0.0)
    per_obj = dict(trials=0, strict=0.0, add=0.0, det=0.0)
    n_false = n_est = n_false_supported = 0
    t_core, t_all, n_updates = 0.0, 0.0, 0
    nees = []
    for sc in scenes:
        sims = simulate_views(sc["T_w_o"], sc["T_w_c"], sc["K"], noise, rng, sc["visib"], model.symmetries, axes)
        est = SceneEstimator(model, config)
        for v, s in enumerate(sims):
            rep = est.add_view(s.measurements, sc["T_w_c"][v], sc["K"])
            t_core += rep.seconds["translation"] + rep.seconds["orientation"]
            t_all += rep.seconds["total"]
            n_updates += rep.observations
            if v + 1 in early:
                objs = est.objects()
                T = np.stack([o.T_w_o for o in objs]) if objs else np.zeros((0, 4, 4))
                ev = evaluate_scene(T, sc["T_w_o"], model.points, model, model.diameter, sc["visib"][: v + 1])
                early[v + 1][0] += ev.n_trials
                early[v + 1][1] += ev.strict_rate * ev.n_trials
        objs = est.objects()
        T = np.stack([o.T_w_o for o in objs]) if objs else np.zeros((0, 4, 4))
        for acc, pv in ((per_view, True), (per_obj, False)):
            ev = evaluate_scene(T, sc["T_w_o"], model.points, model, model.diameter, sc["visib"],
                                config=EvalConfig(per_view=pv))
            acc["trials"] += ev.n_trials
            acc["strict"] += ev.strict_rate * ev.n_trials
            acc["add"] += ev.add_rate * ev.n_trials
            acc["det"] += ev.detection_rate * ev.n_trials
        n_est += ev.n_estimates
        n_false += ev.n_false
        matched = set(ev.match[ev.match >= 0].tolist())
        n_false_supported += sum(1 for i, o in enumerate(objs) if i not in matched and o.support >= 0.75)
        for g, i in enumerate(ev.match):
            if i >= 0:
                e = objs[i].t_w_o - sc["T_w_o"][g, :3, 3]
                nees.append(float(e @ np.linalg.solve(objs[i].cov_t, e)))
    res = {}
    for name, acc in (("view", per_view), ("obj", per_obj)):
        n = max(acc["trials"], 1)
        res[name] = {k: acc[k] / n for k in ("strict", "add", "det")} | {"trials": acc["trials"]}
    res.update(n_est=n_est, n_false=n_false, n_false_supported=n_false_supported,
               ms_core=1e3 * t_core / max(n_updates, 1), ms_all=1e3 * t_all / max(n_updates, 1),
               n_updates=n_updates, nees=np.array(nees),
               early={k: c / max(n, 1) for k, (n, c) in early.items()})
    return res


def run_timing(model, scenes, noise: NoiseModel, config: SceneConfig, seed: int, repeats: int = 3):
    """ms per (object, view) update, core and all stages, for each of ``repeats`` passes over the same
    measurements (simulated beforehand, so only ``add_view`` is timed)."""
    rng = np.random.default_rng(seed)
    axes = confusion_axes(model.points, model.symmetries)
    sims = [simulate_views(sc["T_w_o"], sc["T_w_c"], sc["K"], noise, rng, sc["visib"], model.symmetries, axes)
            for sc in scenes]
    out = []
    for _ in range(repeats):
        t_core = t_all = 0.0
        n = 0
        for sc, views in zip(scenes, sims, strict=True):
            est = SceneEstimator(model, config)
            for v, s in enumerate(views):
                rep = est.add_view(s.measurements, sc["T_w_c"][v], sc["K"])
                t_core += rep.seconds["translation"] + rep.seconds["orientation"]
                t_all += rep.seconds["total"]
                n += rep.observations
        out.append((1e3 * t_core / n, 1e3 * t_all / n, n))
    return out


def run_nees(scenes, noise: NoiseModel, trials: int, seed: int, gate: float | None = None) -> np.ndarray:
    """Single-part fits: a random part of a random bin, the views that detect it, simulated centres."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < trials:
        sc = scenes[int(rng.integers(len(scenes)))]
        g = int(rng.integers(len(sc["T_w_o"])))
        sims = simulate_views(sc["T_w_o"][g : g + 1], sc["T_w_c"], sc["K"], noise, rng, sc["visib"][:, g : g + 1])
        views = [v for v, s in enumerate(sims) if len(s.measurements)]
        if len(views) < 2:
            continue
        u = np.concatenate([sims[v].measurements.u for v in views])
        cov = np.concatenate([sims[v].measurements.cov_u for v in views])
        try:
            res = fit_translation(u, cov, sc["T_w_c"][views], sc["K"], *(() if gate is None else (gate,)))
        except ValueError:
            continue
        e = res.t_w_o - sc["T_w_o"][g, :3, 3]
        out.append(float(e @ np.linalg.solve(res.cov, e)))
    return np.array(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=50, help="bins for the accuracy figures (default 50)")
    ap.add_argument("--part", default="zigzag")
    ap.add_argument("--sym-part", default="gear", help="a symmetric part, run on --sym-scenes bins")
    ap.add_argument("--sym-scenes", type=int, default=10)
    ap.add_argument("--nees-trials", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "estimate.md")
    args = ap.parse_args()

    t0 = time.perf_counter()
    model = builtin_part(args.part)
    scenes = load_scenes(args.part, args.scenes, 8, 20, args.seed)
    t_render = time.perf_counter() - t0
    config = SIMULATED_SCENE  # the synthetic bin as workspace, the paper's orientation information
    const = NoiseModel.constant(sigma_px=1.5, rot_sigma_deg=5.0, outlier_rate=0.2)
    varied = NoiseModel(sigma_px=1.5, rot_sigma_deg=5.0, outlier_rate=0.2)

    runs = [(f"{args.part}, σ 1.5 px, 5°, 20 % outliers (acceptance)", model, scenes, const)]
    runs.append((f"{args.part}, view-dependent noise (NoiseModel defaults)", model, scenes, varied))
    if args.sym_scenes > 0:
        sym = builtin_part(args.sym_part)
        runs.append((f"{args.sym_part} ({sym.n_symmetries}-element symmetry group), as acceptance", sym,
                     load_scenes(args.sym_part, args.sym_scenes, 8, 20, args.seed), const))
    results = []
    for label, m, sc, noise in runs:
        t1 = time.perf_counter()
        r = run_accuracy(m, sc, noise, config, args.seed + 1)
        results.append((label, len(sc), r, time.perf_counter() - t1))
        print(label, r["view"], r["obj"])

    aniso = NoiseModel.constant(sigma_px=1.5, anisotropy=1.5)
    nees = run_nees(scenes, aniso, args.nees_trials, args.seed + 2)
    nees_ungated = run_nees(scenes, aniso, args.nees_trials, args.seed + 2, gate=np.inf)
    nees_var = run_nees(scenes, varied, args.nees_trials, args.seed + 3)
    scene_nees = results[0][2]["nees"]
    timing = run_timing(model, scenes, const, config, args.seed + 1)
    core = sorted(t[0] for t in timing)
    every = sorted(t[1] for t in timing)

    acc = results[0][2]
    lines = [
        f"# Estimation core ({platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"{time.strftime('%Y-%m-%d')})",
        "",
        f"`python benchmarks/bench_estimate.py --scenes {args.scenes} --nees-trials {args.nees_trials} "
        f"--part {args.part} --seed {args.seed}`; bins rendered once and cached ({t_render:.0f} s this run).",
        "Measurements from `activepose.estimate.simulate`: detection ramps with the visible fraction "
        "(0 below 0.1, 1 above 0.4), orientation σ per axis of the rotation vector, outliers a mix of random "
        "rotations, principal-axis half-turns and in-plane half-turns. The estimator is "
        "`SceneEstimator` with the bin (plus margin) as workspace.",
        "",
        "## Acceptance",
        "",
        "| figure | measured | target |",
        "|---|---|---|",
        f"| (5 mm, 10°), {args.scenes} bins × 20 parts × 8 views, (view, part) pairs with visib > 0.75 | "
        f"**{100 * acc['view']['strict']:.2f} %** of {acc['view']['trials']} | ≥ 99 % |",
        f"| mean NEES of the translation, {len(nees)} single-part fits (σ 1.5 px, anisotropic Σ_u up to 1.5:1) | "
        f"**{nees.mean():.3f}** (95 % CI ± {1.96 * nees.std(ddof=1) / np.sqrt(len(nees)):.3f}) | [2.5, 3.5] |",
        f"| ms per (object, view) update, translation + orientation | **{core[0]:.3f} ms** (min of "
        f"{len(timing)} passes over {timing[0][2]} updates; median {core[len(core) // 2]:.3f}) | ≤ 0.2 ms |",
        "",
        "## Accuracy",
        "",
        "| run | bins | (5 mm, 10°) per view | after 2 views | after 4 views | ADD* per view | detected per view | "
        "(5 mm, 10°) per part | ADD* per part | estimates | false positives (support ≥ 0.75) | ms/update core | "
        "ms/update all | s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, n, r, dt in results:
        lines.append(
            f"| {label} | {n} | {100 * r['view']['strict']:.2f} % | {100 * r['early'][2]:.2f} % | "
            f"{100 * r['early'][4]:.2f} % | {100 * r['view']['add']:.2f} % | "
            f"{100 * r['view']['det']:.2f} % | {100 * r['obj']['strict']:.2f} % | {100 * r['obj']['add']:.2f} % | "
            f"{r['n_est']} | {r['n_false']} ({r['n_false_supported']}) | {r['ms_core']:.3f} | {r['ms_all']:.3f} | "
            f"{dt:.1f} |"
        )
    lines += [
        "",
        "*Per view*: every (view, part) pair with visible fraction > 0.75 is a trial (BOP counts per image); "
        "*after k views*: the same, with the estimates and views of the first k views only; "
        "*per part*: each part visible > 0.75 in at least one view counts once. Matching is one-to-one "
        "(Hungarian on ADD*). *Support* = detections / views in which the object projects into the image: "
        "a ranking score, false positives are mostly wrong pairings that later views do not confirm.",
        "",
        "## Calibration",
        "",
        "| NEES sample | n | mean | median | share above χ²(3) 99 % (11.34) |",
        "|---|---|---|---|---|",
    ]
    for label, x in (("single-part fits, constant σ (acceptance)", nees),
                     ("the same fits without the χ² gate", nees_ungated),
                     ("single-part fits, view-dependent noise", nees_var),
                     ("every matched part of the acceptance run (association and gating included)", scene_nees)):
        lines.append(f"| {label} | {len(x)} | {x.mean():.3f} | {np.median(x):.3f} | {100 * np.mean(x > 11.34):.2f} % |")
    lines += [
        "",
        "χ²(3): mean 3, median 2.37, 1 % above 11.34. The translation covariance is (JᵀΣ_u⁻¹J)⁻¹ at the "
        "estimate (first order: the depth error of short baselines is slightly skewed). The 99 % gate drops "
        "about 1 % of honest views per test, so a few fits lose information; compare the gated and "
        "ungated rows.",
        "",
        "## Speed",
        "",
        f"Core: min {core[0]:.3f}, median {core[len(core) // 2]:.3f} ms; all stages: min {every[0]:.3f}, median "
        f"{every[len(every) // 2]:.3f} ms per update ({len(timing)} passes over the acceptance bins; the "
        "per-run columns above come from the accuracy passes and vary with the load of this shared machine).",
        "",
        "Time of `SceneEstimator.add_view` (perf_counter, this machine shared with other jobs) divided by the "
        "number of (object, view) observations it added: the matched detections, plus every observation of "
        "each object created. *Core* is the translation refinement (batched Gauss-Newton and χ² deletion "
        "tests) plus the orientation update (max-mixture assignment and per-component Gauss-Newton, "
        "reassignment); *all* adds association, object creation and the dissolution of weakly supported objects "
        "whose detections other objects explain.",
        "",
    ]
    text = "\n".join(lines) + "\n"
    _atomic_write(args.out, text)
    print(text)


if __name__ == "__main__":
    main()
