"""Next-best-view on physics-made bins with simulated, view-dependent measurements.

    python benchmarks/bench_nbv.py [--scenes 10] [--seeds 2] [--max-views 8] [--part zigzag]

Each bin (20 parts, pybullet drop) is rendered from all 55 candidate views, which are the candidate
set; visible fractions come from the renderer. Measurements are drawn once per (bin, seed, view)
from ground truth with the simulator's view-dependent ``NoiseModel`` (σ grows with depth,
occlusion and foreshortening; outliers and missed detections grow with occlusion), so every policy
sees the same realisation of a view. Every policy starts from the same two views (the scene's
first two). Written atomically to benchmarks/results/nbv.md and nbv.png:

1. accuracy, (5 mm, 10°) and ADD*, against the number of views per policy (paper Figure 13);
2. the 2 initial + 2 chosen views table (paper Table 6);
3. predicted entropy (for the chosen view) and the entropy reached, per step;
4. Spearman rank correlation between the predicted entropy of every remaining candidate and the
   entropy actually reached by acquiring it, at the first decision;
5. candidate scoring time, 55 candidates × 20 parts.

Policies: ``nbv`` (the paper: constant measurement quality), ``nbv-occ`` (predicted information
weighted by visibility rendered from the current estimate), ``max-distance`` (farthest camera
centre), ``max-angle`` (farthest viewing direction), ``random``.

``python benchmarks/run.py nbv`` runs it with the arguments of ``benchmarks/manifests/nbv.toml``.
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
import time
import warnings
from pathlib import Path

import numpy as np
from rich.logging import RichHandler
from rich.progress import Progress
from scipy.stats import spearmanr

from activepose.estimate import NoiseModel, simulate_view
from activepose.io import atomic_write_bytes
from activepose.match import TemplateBank
from activepose.nbv import (
    ActiveConfig,
    ActiveSession,
    EdgePoints,
    NBVConfig,
    StoppingRule,
    VisibilityPredictor,
    make_policy,
)
from activepose.objects import builtin_part

ROOT = Path(__file__).resolve().parents[1]
log = logging.getLogger("bench_nbv")
POLICIES = ("nbv", "nbv-occ", "max-distance", "max-angle", "random")


def _atomic_write(path: Path, data: bytes) -> None:
    atomic_write_bytes(path, data)


def load_scenes(part: str, n: int, parts: int, seed: int) -> list[dict]:
    """Bins rendered from all 55 candidates (cached): poses, cameras, visible fractions."""
    from activepose.synth import SynthConfig, scene_geometry

    model = builtin_part(part)
    cfg = SynthConfig(views=55, candidates=55, parts=(parts, parts), seed=seed, renderer="auto")
    out = []
    with Progress(transient=True) as prog:
        task = prog.add_task("bins", total=n)
        for s in range(n):
            out.append(scene_geometry(model, cfg, s, cache="bench_nbv"))
            prog.advance(task)
    return out


def noise_dependence(model, scenes, noise: NoiseModel) -> dict:
    """Mean simulated centre σ (px) by visible fraction and by depth: the noise must depend on the view."""
    rng = np.random.default_rng(0)
    sig, vis, dep = [], [], []
    for sc in scenes:
        for v in range(len(sc["T_w_c"])):
            s = simulate_view(sc["T_w_o"], sc["T_w_c"][v], sc["K"], noise, rng, sc["visib"][v], model.symmetries)
            g = s.gt_index >= 0
            T_c_o = np.linalg.inv(sc["T_w_c"][v]) @ sc["T_w_o"][s.gt_index[g]]
            sig.append(s.sigma_px[g])
            vis.append(sc["visib"][v][s.gt_index[g]])
            dep.append(T_c_o[:, 2, 3])
    sig, vis, dep = np.concatenate(sig), np.concatenate(vis), np.concatenate(dep)
    vb = [(0.1, 0.5), (0.5, 0.75), (0.75, 0.95), (0.95, 1.01)]
    db = [(0.0, 0.5), (0.5, 0.6), (0.6, 0.7), (0.7, 2.0)]
    return {"by_visib": [(lo, hi, float(sig[(vis >= lo) & (vis < hi)].mean()), int(((vis >= lo) & (vis < hi)).sum()))
                         for lo, hi in vb],
            "by_depth": [(lo, hi, float(sig[(dep >= lo) & (dep < hi)].mean()), int(((dep >= lo) & (dep < hi)).sum()))
                         for lo, hi in db]}


def run(model, scenes, edges, noise, seeds: int, max_views: int, visibility) -> dict:
    res = {p: {"strict": [], "add": [], "pred": [], "ent": [], "n_obj": [], "vis_s": [], "cam": []} for p in POLICIES}
    rank = {"const": [], "occ": []}
    score_ms = []
    total = len(scenes) * seeds
    with Progress() as prog:
        task = prog.add_task("bins × seeds", total=total)
        for si, sc in enumerate(scenes):
            for seed in range(seeds):
                cfg = ActiveConfig(init_views=(0, 1), stop=StoppingRule(max_views))
                for name in POLICIES:
                    pol = make_policy("nbv" if name.startswith("nbv") else name, edges,
                                      NBVConfig(occlusion_aware=name == "nbv-occ"), seed=1000 * si + seed)
                    sess = ActiveSession.simulated(sc["T_w_c"], sc["K"], sc["T_w_o"], sc["visib"], model, pol, edges,
                                                   cfg, noise, seed=1000 * si + seed,
                                                   visibility=visibility if name == "nbv-occ" else None)
                    r = sess.run()
                    st = r.steps
                    res[name]["strict"].append([s.strict_rate for s in st])
                    res[name]["add"].append([s.add_rate for s in st])
                    res[name]["pred"].append([s.predicted_entropy for s in st])
                    res[name]["ent"].append([s.entropy for s in st])
                    res[name]["n_obj"].append([s.n_objects for s in st])
                    ch = list(r.views[len(cfg.init_views):])
                    c = sc["T_w_c"][ch, :3, 3]
                    res[name]["cam"].append((np.linalg.norm(c, axis=1).mean(),
                                             np.degrees(np.arccos(c[:, 2] / np.linalg.norm(c, axis=1))).mean(),
                                             sc["visib"][ch].mean(), (sc["visib"][ch] > 0.75).mean()))
                    t_vis = sum(s.seconds.get("visibility", 0.0) for s in st[1:])
                    res[name]["vis_s"].append(t_vis / max(len(st) - 1, 1))
                # prediction vs outcome at the first decision, every remaining candidate
                pol = make_policy("nbv", edges)
                sess = ActiveSession.simulated(sc["T_w_c"], sc["K"], sc["T_w_o"], sc["visib"], model, pol, edges,
                                               cfg, noise, seed=1000 * si + seed, visibility=visibility)
                for v in cfg.init_views:
                    sess._add(v)
                belief = sess.belief()
                dec, _ = sess.decision(belief)
                cands = dec.remaining
                t0 = time.perf_counter()
                pred = pol.predict(dec)
                score_ms.append((1e3 * (time.perf_counter() - t0), len(cands), len(belief), belief.w.shape[1]))
                vis = visibility.predict(_poses(belief), sess.candidates[cands], sess.K[cands])
                occ = make_policy("nbv", edges, NBVConfig(occlusion_aware=True))
                full_vis = np.zeros((len(sess.candidates), len(belief)))
                full_vis[cands] = vis
                pred_occ = occ.predict(type(dec)(dec.belief, dec.candidates, dec.K, dec.remaining, dec.visited,
                                                 full_vis))
                got, _ = sess.outcomes(cands)
                rank["const"].append(spearmanr(pred, got).statistic)
                rank["occ"].append(spearmanr(pred_occ, got).statistic)
                prog.advance(task)
    return {"res": res, "rank": rank, "score_ms": score_ms}


def _poses(belief):
    T = np.tile(np.eye(4), (len(belief), 1, 1))
    T[:, :3, :3] = belief.R[np.arange(len(belief)), np.argmax(belief.w, axis=1)]
    T[:, :3, 3] = belief.t
    return T


def time_scoring(model, scene, edges, noise, repeats: int = 30) -> dict:
    """ms to score all 55 candidates for the scene's parts (the belief after 2 views), median of repeats."""
    pol = make_policy("nbv", edges)
    sess = ActiveSession.simulated(scene["T_w_c"], scene["K"], scene["T_w_o"], scene["visib"], model, pol, edges,
                                   ActiveConfig(), noise, seed=0)
    for v in range(4):
        sess._add(v)
    belief = sess.belief()
    dec, _ = sess.decision(belief)
    all_dec = type(dec)(belief, dec.candidates, dec.K, np.arange(len(dec.candidates)), dec.visited, None)
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        pol.predict(all_dec)
        ts.append(time.perf_counter() - t0)
    return {"ms_median": 1e3 * float(np.median(ts)), "ms_p90": 1e3 * float(np.percentile(ts, 90)),
            "candidates": len(dec.candidates), "parts": len(belief), "components": int(belief.w.shape[1]),
            "points": int(edges.points.shape[1])}


def plot(res: dict, views: np.ndarray, path: Path) -> None:
    """Accuracy vs number of views per policy, drawn with PIL (matplotlib is not a dependency)."""
    from io import BytesIO

    from PIL import Image, ImageDraw

    W, H, L, R_, T, B = 900, 420, 70, 170, 30, 50
    img = Image.new("RGB", (W, H), "white")
    d = ImageDraw.Draw(img)
    colours = {"nbv": (200, 30, 30), "nbv-occ": (230, 140, 0), "max-distance": (30, 90, 200),
               "max-angle": (40, 160, 60), "random": (90, 90, 90)}
    panels = [("(5 mm, 10°) %", "strict"), ("ADD* %", "add")]
    pw = (W - L - R_) // 2 - 20
    for k, (title, key) in enumerate(panels):
        x0 = L + k * (pw + 60)
        lo = min(np.nanmin(np.nanmean(np.array(res[p][key], float), axis=0)) for p in POLICIES)
        lo = max(0.0, np.floor(lo * 10) / 10)
        hi = 1.0

        def xy(v, a, x0=x0, lo=lo, hi=hi):
            return (x0 + (v - views[0]) / max(views[-1] - views[0], 1) * pw, T + (hi - a) / (hi - lo) * (H - T - B))

        d.rectangle([x0, T, x0 + pw, H - B], outline="black")
        d.text((x0 + pw / 2 - 40, 8), title, fill="black")
        for a in np.linspace(lo, hi, 6):
            y = xy(views[0], a)[1]
            d.line([x0 - 4, y, x0, y], fill="black")
            d.text((x0 - 36, y - 6), f"{100 * a:.0f}", fill="black")
        for v in views:
            x = xy(v, lo)[0]
            d.line([x, H - B, x, H - B + 4], fill="black")
            d.text((x - 3, H - B + 8), str(v), fill="black")
        d.text((x0 + pw / 2 - 40, H - 22), "number of views", fill="black")
        for p in POLICIES:
            m = np.nanmean(np.array(res[p][key], float), axis=0)
            pts = [xy(v, a) for v, a in zip(views, m, strict=True)]
            d.line(pts, fill=colours[p], width=3)
            for x, y in pts:
                d.ellipse([x - 3, y - 3, x + 3, y + 3], fill=colours[p])
    for i, p in enumerate(POLICIES):
        y = T + 20 + 22 * i
        d.line([W - R_ + 45, y, W - R_ + 70, y], fill=colours[p], width=3)
        d.text((W - R_ + 76, y - 6), p, fill="black")
    buf = BytesIO()
    img.save(buf, format="PNG")
    _atomic_write(path, buf.getvalue())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", type=int, default=10)
    ap.add_argument("--seeds", type=int, default=2, help="measurement realisations per bin")
    ap.add_argument("--parts", type=int, default=20)
    ap.add_argument("--max-views", type=int, default=8)
    ap.add_argument("--part", default="zigzag")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "nbv.md")
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(message)s", handlers=[RichHandler(show_path=False)])

    t_start = time.perf_counter()
    model = builtin_part(args.part)
    scenes = load_scenes(args.part, args.scenes, args.parts, args.seed)
    bank = TemplateBank.cached(model)
    edges = EdgePoints.from_bank(bank, 32, model.symmetries)
    noise = NoiseModel()  # view-dependent defaults
    dep = noise_dependence(model, scenes[:3], noise)
    visibility = VisibilityPredictor(model)
    timing = time_scoring(model, scenes[0], edges, noise)
    out = run(model, scenes, edges, noise, args.seeds, args.max_views, visibility)
    res, rank = out["res"], out["rank"]
    views = np.arange(2, args.max_views + 1)
    plot(res, views, args.out.with_suffix(".png"))

    def mean(p, key):
        with warnings.catch_warnings():  # step 0 has no prediction: an all-NaN column is expected
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.nanmean(np.array(res[p][key], float), axis=0)

    n_runs = len(res["nbv"]["strict"])
    lines = [
        "# Next-best-view, simulated measurements", "",
        f"`python benchmarks/bench_nbv.py --scenes {args.scenes} --seeds {args.seeds} --max-views {args.max_views} "
        f"--part {args.part}`; {platform.processor() or platform.machine()}, {os.cpu_count()} cores (shared), "
        f"{time.perf_counter() - t_start:.0f} s in all.", "",
        f"{args.scenes} physics bins × {args.parts} {args.part} parts, each rendered from all 55 candidate views "
        f"(the candidate set); {args.seeds} measurement realisations per bin → {n_runs} runs per policy. Simulated "
        "measurements with the view-dependent `NoiseModel()` defaults (σ 1.5 px / 5° at 0.6 m, fully visible, "
        "face-on; 20 % orientation outliers, more when occluded; detection ramps with visible fraction). Initial "
        "views: the scene's first two, the same for every policy. Accuracy counts (view, part) pairs with visible "
        "fraction > 0.75 in the views used (as BOP counts); rates are means over runs.", "",
        "## Does the simulated noise depend on the view?", "",
        "Mean centre σ (px) of the simulated detections (3 bins, all 55 views):", "",
        "| visible fraction | σ px | n |", "|---|---|---|",
        *[f"| {lo:.2f}–{min(hi, 1):.2f} | {s:.2f} | {n} |" for lo, hi, s, n in dep["by_visib"]], "",
        "| depth (m) | σ px | n |", "|---|---|---|",
        *[f"| {lo:.1f}–{hi:.1f} | {s:.2f} | {n} |" for lo, hi, s, n in dep["by_depth"]], "",
        "## Accuracy against the number of views (Figure 13)", "",
        f"![accuracy vs views]({args.out.with_suffix('.png').name})", "",
        "(5 mm, 10°) %:", "",
        "| policy | " + " | ".join(str(v) for v in views) + " |", "|---|" + "---|" * len(views),
        *[f"| {p} | " + " | ".join(f"{100 * a:.1f}" for a in mean(p, "strict")) + " |" for p in POLICIES], "",
        "ADD* (< 10 % diameter) %:", "",
        "| policy | " + " | ".join(str(v) for v in views) + " |", "|---|" + "---|" * len(views),
        *[f"| {p} | " + " | ".join(f"{100 * a:.1f}" for a in mean(p, "add")) + " |" for p in POLICIES], "",
        "## 2 initial + 2 chosen views (Table 6)", "",
        "| policy | ADD* % | (5 mm, 10°) % | Δ(5 mm, 10°) vs random, points (± s.e. over runs) |", "|---|---|---|---|",
    ]
    rnd = np.array(res["random"]["strict"], float)[:, 2]
    for p in POLICIES:
        s = np.array(res[p]["strict"], float)[:, 2]
        a = np.array(res[p]["add"], float)[:, 2]
        diff = 100 * (s - rnd)
        lines.append(f"| {p} | {100 * np.nanmean(a):.1f} | {100 * np.nanmean(s):.1f} | "
                     f"{np.nanmean(diff):+.1f} ± {np.nanstd(diff) / np.sqrt(len(diff)):.1f} |")
    occ = 100 * (np.array(res["nbv-occ"]["strict"], float) - np.array(res["nbv"]["strict"], float))
    lines += [
        "", "Occlusion-aware minus plain NBV, (5 mm, 10°) points, paired over runs (± s.e.): "
        + ", ".join(f"{v} views {np.nanmean(occ[:, i]):+.1f} ± {np.nanstd(occ[:, i]) / np.sqrt(len(occ)):.1f}"
                    for i, v in enumerate(views) if i > 0) + ".", "",
        "Where the chosen (non-initial) views are, per policy (means over runs; all 55 candidates: "
        f"{np.mean([np.linalg.norm(sc['T_w_c'][:, :3, 3], axis=1).mean() for sc in scenes]):.3f} m, "
        f"visible fraction {np.mean([sc['visib'].mean() for sc in scenes]):.3f}):", "",
        "| policy | camera distance to bin centre (m) | polar angle (°) | mean visible fraction | share > 0.75 |",
        "|---|---|---|---|---|",
        *[f"| {p} | " + " | ".join(f"{x:.3f}" if j != 1 else f"{x:.1f}" for j, x in
                                   enumerate(np.mean(res[p]["cam"], axis=0))) + " |" for p in POLICIES],
    ]
    lines += [
        "", "## Entropy per step", "",
        "Summed h_6D (nats) over the parts estimated: predicted for the chosen view before acquiring it, and "
        "reached after the update (the predicted value is over the parts known before the view; the reached "
        "one over all parts, which grows when new parts are found).", "",
        "| policy | " + " | ".join(f"{v} views pred / reached" for v in views[1:]) + " |",
        "|---|" + "---|" * (len(views) - 1),
        *[f"| {p} | " + " | ".join(f"{pr:.0f} / {en:.0f}" for pr, en in
                                   zip(mean(p, "pred")[1:], mean(p, "ent")[1:], strict=True)) + " |"
          for p in POLICIES], "",
        f"Entropy after the 2 initial views: {mean('nbv', 'ent')[0]:.0f} nats "
        f"({np.mean(np.array(res['nbv']['n_obj'])[:, 0]):.1f} parts found; "
        f"{np.mean(np.array(res['nbv']['n_obj'])[:, -1]):.1f} at {views[-1]} views with nbv).", "",
        "## Does the predicted entropy rank candidates like the entropy reached?", "",
        "At the first decision (after the 2 initial views) every remaining candidate is acquired in turn (on a "
        "copy of the estimator) and the summed h_6D over the parts known then is compared with its prediction: "
        "Spearman ρ per run.", "",
        "| prediction | mean ρ | min ρ | max ρ |", "|---|---|---|---|",
        f"| constant measurement quality (paper) | {np.mean(rank['const']):.3f} | {np.min(rank['const']):.3f} | "
        f"{np.max(rank['const']):.3f} |",
        f"| weighted by rendered visibility | {np.mean(rank['occ']):.3f} | {np.min(rank['occ']):.3f} | "
        f"{np.max(rank['occ']):.3f} |", "",
        "## Candidate scoring time", "",
        f"`NBVPolicy.predict`: {timing['candidates']} candidates × {timing['parts']} parts × up to "
        f"{timing['components']} mixture components × {timing['points']} edge points: "
        f"**{timing['ms_median']:.1f} ms** median, {timing['ms_p90']:.1f} ms p90 (target ≤ 50 ms). In the loop "
        f"(remaining candidates, belief after 2 views): {np.median([m for m, *_ in out['score_ms']]):.1f} ms median. "
        f"Visibility rendering (nbv-occ, 160×120, all remaining candidates): "
        f"{1e3 * np.mean(res['nbv-occ']['vis_s']):.0f} ms per step.", "",
    ]
    _atomic_write(args.out, "\n".join(lines).encode())
    visibility.release()
    print("\n".join(lines))


if __name__ == "__main__":
    main()
