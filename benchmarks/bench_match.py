"""Orientation from edge maps: accuracy on held-out synthetic bins, speed, multi-scale, ray correction.

    python benchmarks/bench_match.py [--scenes 2] [--views 8] [--seed 0] [--parts zigzag gear ...]

For every built-in part and every part of the shared models folder (skipped when absent):

* builds its template bank (timed, fresh, not from the cache);
* renders ``--scenes`` physics bins × ``--views`` views (``activepose.synth.render_scene``, a seed the
  matcher was never tuned on) and, for every instance with ``visib_fract > 0.9``, matches its
  ground-truth edge map (``edges & instance``) at its ground-truth translation: top-1 and top-5
  within 10° (symmetry-aware), and the time of re-crop + match per object on one core.

Then, in the same run, the two LINE-2D screening kernels on the same instances at the pipeline's wide search
(±16 px, ``FrontEndConfig.screen_radius``), the multi-scale variant on the same instances of
``--multiscale-part``, and the error with and without the viewing-ray correction for parts placed near the
image corners.
Writes benchmarks/results/match.md and match.json (atomically). Not run by CI.

``python benchmarks/run.py match`` runs it with the arguments of ``benchmarks/manifests/match.toml``.
"""

from __future__ import annotations

import os

# One core, one thread: set before numpy / numba load their thread pools.
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from activepose.data.bop import atomic_write_json  # noqa: E402
from activepose.geometry import so3  # noqa: E402
from activepose.match import MultiScaleBank, TemplateBank, estimate_orientation, line2d  # noqa: E402
from activepose.match.roi import crop_edge_roi  # noqa: E402
from activepose.objects import BUILTIN_PARTS, ObjectModel, builtin_part  # noqa: E402
from activepose.render import RenderItem, edge_maps, make_renderer  # noqa: E402
from activepose.synth import SynthConfig, render_scene  # noqa: E402

log = logging.getLogger("bench_match")
SHARED = Path(__file__).resolve().parents[2] / "shared" / "models"
VISIB = 0.9
TOL_DEG = 10.0


def sym_err_deg(R: np.ndarray, R_true: np.ndarray, symmetries: np.ndarray) -> float:
    return float(np.degrees(so3.angle_between(R[None], R_true[None] @ symmetries).min()))


def load_parts(names: list[str] | None) -> list[tuple[str, ObjectModel]]:
    parts = [(f"built-in: {n}", builtin_part(n)) for n in BUILTIN_PARTS]
    if SHARED.is_dir():
        ids = json.loads((SHARED / "names.json").read_text())
        for i, name in sorted(ids.items(), key=lambda kv: int(kv[0])):
            path = SHARED / f"obj_{int(i):06d}.ply"
            if path.exists():
                model = ObjectModel.from_file(path, models_info=SHARED / "models_info.json")
                parts.append((f"shared {i}: {name}", model))
    else:
        log.warning("%s not found: shared parts skipped", SHARED)
    if names:
        parts = [p for p in parts if any(n == p[1].name or n in p[0] for n in names)]
    return parts


def instances(model, cfg: SynthConfig):
    """(edge map, T_c_o, K) of every instance with visib_fract > VISIB in the held-out scenes."""
    for s in range(cfg.scenes):
        res = render_scene(model, cfg, s, None)
        for v, arr in enumerate(res["arrays"]):
            T_c_w = np.linalg.inv(res["T_w_c"][v])
            for i, info in enumerate(res["info"][str(v)]):
                if info["visib_fract"] > VISIB:
                    yield arr["edges"] & (arr["instance"] == i + 1), T_c_w @ res["T_w_o"][i], res["K"]


def evaluate(model, bank, cases, matcher) -> dict:
    top1, top5, ms = [], [], []
    for e, T, K in cases:
        t0 = time.perf_counter()
        res = matcher(e, T, K)
        ms.append(1e3 * (time.perf_counter() - t0))
        errs = [sym_err_deg(m.R_c_o, T[:3, :3], model.symmetries) for m in res] or [180.0]
        top1.append(errs[0])
        top5.append(min(errs))
    top1, top5 = np.array(top1), np.array(top5)
    return {"n": len(top1), "top1": float(np.mean(top1 < TOL_DEG)), "top5": float(np.mean(top5 < TOL_DEG)),
            "median_deg": float(np.median(top1)), "ms_median": float(np.median(ms)), "ms_mean": float(np.mean(ms)),
            "ms_p90": float(np.percentile(ms, 90))}


def screen_kernels(bank, cases, radius: int, n: int = 40) -> dict:
    """ms per screening pass over the whole bank, ``gather`` against ``grid`` kernel (interleaved, same RoIs),
    whether they agree to the bit, and ms per object of ``estimate_orientation`` screened over ``radius``."""
    p = bank.match_params
    win = line2d.window_offsets(radius, p.screen_step)
    idx = np.arange(len(bank))
    maps = [bank.responses(crop_edge_roi(e, T[:3, 3], K, bank.z_r, bank.roi_size, bank.focal), p)[1]
            for e, T, K in cases[:n]]
    ms = {"gather": [], "grid": []}
    equal = True
    for screen in maps:
        got = {}
        for kernel in ms:
            t0 = time.perf_counter()
            got[kernel] = line2d.score_templates(screen, bank.offsets, bank.labels, bank.n_valid, idx, (0, 0), win,
                                                 max_features=p.screen_features, kernel=kernel)
            ms[kernel].append(1e3 * (time.perf_counter() - t0))
        equal &= bool(np.array_equal(got["gather"], got["grid"]))
    wide = bank.with_params(screen_radius=radius)
    per_object = []
    for e, T, K in cases[:n]:
        t0 = time.perf_counter()
        estimate_orientation(e, T[:3, 3], K, wide, top_k=5)
        per_object.append(1e3 * (time.perf_counter() - t0))
    med = {k: float(np.median(v)) for k, v in ms.items()}
    return {"radius": radius, "n": len(maps), "gather_ms": med["gather"], "grid_ms": med["grid"],
            "speedup": med["gather"] / med["grid"], "equal": equal, "estimate_ms": float(np.median(per_object))}


def corner_errors(model, bank, K, W, H, n: int, seed: int) -> dict:
    """Median error and top-1 rate with/without the ray correction, parts near the four corners."""
    r = make_renderer("auto", W, H, near=0.05, far=3.0)
    rng = np.random.default_rng(seed)
    out = {k: [] for k in ("homography+ray", "homography, no ray", "scale+ray", "scale, no ray", "re-ranked")}
    angles = []
    try:
        r.add_mesh("p", model.mesh)
        m = 0.12 * np.array([W, H])
        corners = np.array([[m[0], m[1]], [W - m[0], m[1]], [m[0], H - m[1]], [W - m[0], H - m[1]]])
        for i in range(n):
            R = so3.random_rotation(rng)
            uv, z = corners[i % 4], rng.uniform(0.45, 0.6)
            t = np.array([(uv[0] - K[0, 2]) * z / K[0, 0], (uv[1] - K[1, 2]) * z / K[1, 1], z])
            angles.append(np.degrees(np.arccos(t[2] / np.linalg.norm(t))))
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, t
            o = r.render(K, [RenderItem("p", T, 1)])
            e = edge_maps(o.depth, o.normals, o.instance)
            # LINE-2D alone for the four warp / correction variants (the correction's own effect), then the
            # default pipeline (homography + R_ray + chamfer re-ranking).
            for key, kw in (("homography+ray", {"rerank": None}),
                            ("homography, no ray", {"ray_correction": False, "rerank": None}),
                            ("scale+ray", {"warp": "scale", "rerank": None}),
                            ("scale, no ray", {"warp": "scale", "ray_correction": False, "rerank": None}),
                            ("re-ranked", {})):
                res = estimate_orientation(e, t, K, bank, top_k=1, **kw)
                out[key].append(sym_err_deg(res[0].R_c_o, R, model.symmetries) if res else 180.0)
    finally:
        r.release()
    return {"ray_deg": float(np.mean(angles)),
            **{k: {"median_deg": float(np.median(v)), "top1": float(np.mean(np.array(v) < TOL_DEG))}
               for k, v in out.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0, help="synthetic scenes' seed (the matcher was tuned on 123)")
    ap.add_argument("--width", type=int, default=640, help="image width (height 3/4 of it, 60° field of view)")
    ap.add_argument("--parts", nargs="*", help="subset of parts (names), default: all")
    ap.add_argument("--multiscale-part", default="zigzag", help="part of the multi-scale timing ('' for none)")
    ap.add_argument("--corner-parts", nargs="*", default=["zigzag", "din_clip", "fandisk"])
    ap.add_argument("--corner-n", type=int, default=40)
    ap.add_argument("--screen-radius", type=int, default=16, help="screening radius of the kernel timing (0: none)")
    ap.add_argument("--core", type=int, default=0, help="CPU the benchmark is pinned to")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "match.md"))
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {args.core})

    cfg = SynthConfig(scenes=args.scenes, views=args.views, parts=(10, 20), seed=args.seed, width=args.width,
                      height=args.width * 3 // 4)
    K_img = cfg.intrinsics()
    results, corner, multi, kernels = {}, {}, None, {}
    t_all = time.perf_counter()
    for label, model in load_parts(args.parts):
        t0 = time.perf_counter()
        bank = TemplateBank.build(model)
        build_s = time.perf_counter() - t0
        cases = list(instances(model, cfg))
        if not cases:
            log.warning("%s: no instance with visib_fract > %.1f", label, VISIB)
            continue
        e0, T0, K0 = cases[0]
        estimate_orientation(e0, T0[:3, 3], K0, bank)  # JIT warm-up, not timed
        seq = evaluate(model, bank, cases, lambda e, T, K, b=bank: estimate_orientation(e, T[:3, 3], K, b, top_k=5))
        # LINE-2D's own ranking (no chamfer refinement / re-ranking), on the same instances: the "before".
        l2d = evaluate(model, bank, cases,
                       lambda e, T, K, b=bank: estimate_orientation(e, T[:3, 3], K, b, top_k=5, rerank=None))
        results[label] = {"part": model.name, "templates": len(bank), "views": int(bank.meta["n_views_kept"]),
                          "symmetries": int(len(model.symmetries)), "build_s": build_s, **seq,
                          "line2d_only": l2d}
        print(f"{label:28s} n={seq['n']:4d} top1 {seq['top1']:.3f} top5 {seq['top5']:.3f} "
              f"median {seq['median_deg']:.1f}° {seq['ms_median']:.2f} ms  build {build_s:.1f} s | LINE-2D only "
              f"top1 {l2d['top1']:.3f} top5 {l2d['top5']:.3f} {l2d['ms_median']:.2f} ms", flush=True)
        if args.screen_radius > 0:
            kernels[label] = k = screen_kernels(bank, cases, args.screen_radius)
            print(f"  screening ±{args.screen_radius} px: gather {k['gather_ms']:.2f} ms, grid {k['grid_ms']:.2f} ms "
                  f"({k['speedup']:.1f}×, equal: {k['equal']}); estimate_orientation {k['estimate_ms']:.2f} ms",
                  flush=True)
        if model.name == args.multiscale_part:
            t0 = time.perf_counter()
            ms_bank = MultiScaleBank.build(model, K_img)
            ms_build = time.perf_counter() - t0

            def ms_match(e, T, K, b=ms_bank):
                uv = K[:2, :2] @ T[:2, 3] / T[2, 3] + K[:2, 2]
                return b.match(e, uv, K, top_k=5)

            ms_match(*cases[0])
            # Interleaved in the same run, so load changes on the shared machine hit both alike.
            seq2 = evaluate(model, bank, cases, lambda e, T, K, b=bank: estimate_orientation(e, T[:3, 3], K, b))
            seq2_l2d = evaluate(model, bank, cases,
                                lambda e, T, K, b=bank: estimate_orientation(e, T[:3, 3], K, b, rerank=None))
            mres = evaluate(model, ms_bank, cases, ms_match)
            multi = {"part": label, "templates": len(ms_bank), "distances": ms_bank.distances.tolist(),
                     "roi": ms_bank.roi_size, "build_s": ms_build, "sequential": seq2, "sequential_line2d": seq2_l2d,
                     "multiscale": mres, "ratio": mres["ms_median"] / seq2["ms_median"],
                     "ratio_line2d": mres["ms_median"] / seq2_l2d["ms_median"]}
            print(f"  multi-scale: {mres['ms_median']:.2f} ms vs {seq2['ms_median']:.2f} ms "
                  f"({multi['ratio']:.1f}×), top1 {mres['top1']:.3f}", flush=True)
        if model.name in args.corner_parts:
            corner[label] = corner_errors(model, bank, K_img, cfg.width, cfg.height, args.corner_n, args.seed)
            c = corner[label]
            print(f"  corners ({c['ray_deg']:.0f}° off-axis): median {c['homography+ray']['median_deg']:.1f}° "
                  f"with ray, {c['homography, no ray']['median_deg']:.1f}° without", flush=True)

    pooled_n = sum(r["n"] for r in results.values())
    pooled1 = sum(r["top1"] * r["n"] for r in results.values()) / max(pooled_n, 1)
    pooled5 = sum(r["top5"] * r["n"] for r in results.values()) / max(pooled_n, 1)
    l2d1 = sum(r["line2d_only"]["top1"] * r["n"] for r in results.values()) / max(pooled_n, 1)
    l2d5 = sum(r["line2d_only"]["top5"] * r["n"] for r in results.values()) / max(pooled_n, 1)
    ms_all = [r["ms_median"] for r in results.values()]
    lines = [f"# Orientation from edge maps ({platform.processor() or platform.machine()}, pinned to one core, "
             f"{time.strftime('%Y-%m-%d')})", "",
             f"`python benchmarks/bench_match.py --scenes {args.scenes} --views {args.views} --seed {args.seed} "
             f"--width {args.width}` — "
             f"{time.perf_counter() - t_all:.0f} s in all.", "",
             f"Ground-truth edge maps (`edges & instance`) of held-out synthetic bins ({args.scenes} scenes × "
             f"{args.views} views of {cfg.width}×{cfg.height}, 10-20 parts each, seed {args.seed}; the matcher's "
             f"parameters were chosen on seed 123), instances with `visib_fract > {VISIB}`, matched at the "
             "ground-truth translation (canonical re-crop, LINE-2D top 16, viewing-ray correction, then chamfer "
             "refinement + re-ranking at image resolution: `activepose.match.refine`). Hit: symmetry-aware "
             "angle < 10°. Default bank: 642 views × 36 rolls before symmetry pruning, 64 features + 192 dense "
             "edge points per view, z_r = 0.6 m, l_r = 128 px. ms: re-crop + match + re-rank per object (median), "
             "one core. *LINE-2D only*: the same run without the re-ranking stage (`rerank=None`).", "",
             "| part | instances | top-1 < 10° | top-5 < 10° | median error | ms / object | LINE-2D only: top-1 | "
             "top-5 | ms | templates (views) | bank build s |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for label, r in results.items():
        o = r["line2d_only"]
        lines.append(f"| {label} | {r['n']} | {100 * r['top1']:.1f} % | {100 * r['top5']:.1f} % | "
                     f"{r['median_deg']:.1f}° | {r['ms_median']:.2f} | {100 * o['top1']:.1f} % | "
                     f"{100 * o['top5']:.1f} % | {o['ms_median']:.2f} | {r['templates']} ({r['views']}) | "
                     f"{r['build_s']:.1f} |")
    lines += ["", f"**All parts pooled: top-1 {100 * pooled1:.1f} % (target ≥ 90 %), top-5 {100 * pooled5:.1f} % "
              f"over {pooled_n} instances (LINE-2D only: {100 * l2d1:.1f} %, {100 * l2d5:.1f} %); per-object time "
              f"{min(ms_all):.2f}-{max(ms_all):.2f} ms (median per part; target ≤ 5 ms).**" if results
              else "no results", ""]
    if kernels:
        lines += [f"## Screening over ±{args.screen_radius} px: the gather and grid kernels, same run", "",
                  "The pipeline screens a bank over ±16 px (`FrontEndConfig.screen_radius`, less with "
                  "`screen_sigmas` where the translation is sure), in steps of 4 px: every template's first "
                  "32 features at 81 shifts. `line2d.score_templates(kernel=...)`: *gather* reads each feature's "
                  "shifts one by one; *grid* first lays the response maps out so that they are one contiguous run "
                  "(`_compiled.grid_layout`; layout included in its time). Timed interleaved on the same RoIs "
                  "(ground-truth translation, as above), one core; *equal*: the two score arrays agree to the "
                  "bit. Last column: `estimate_orientation` per object with that screening (`auto` kernel).", "",
                  "| part | templates | RoIs | gather ms | grid ms | speed-up | equal | ms / object |",
                  "|---|---|---|---|---|---|---|---|"]
        for label, k in kernels.items():
            lines.append(f"| {label} | {results[label]['templates']} | {k['n']} | {k['gather_ms']:.2f} | "
                         f"{k['grid_ms']:.2f} | {k['speedup']:.1f}× | {'yes' if k['equal'] else '**no**'} | "
                         f"{k['estimate_ms']:.2f} |")
        lines.append("")
    if multi:
        s, m, sl = multi["sequential"], multi["multiscale"], multi["sequential_line2d"]
        lines += ["## Sequential (canonical re-crop) vs simultaneous (multi-scale), same run", "",
                  f"{multi['part']}: {multi['templates']} multi-scale templates at {len(multi['distances'])} distances "
                  f"{min(multi['distances']):.2f}-{max(multi['distances']):.2f} m on a {multi['roi']}² raw crop "
                  f"(built in {multi['build_s']:.1f} s); the two timed one after the other on the same instances "
                  "(the re-crop with and without re-ranking too). Multi-scale matching got faster than in earlier "
                  "runs (16.5 ms) from the rewritten greedy NMS in `TemplateBank._top_k`, which its 9 × 256 "
                  "candidates exercise most.", "",
                  "| variant | ms / object (median) | mean | p90 | top-1 < 10° | top-5 < 10° |",
                  "|---|---|---|---|---|---|",
                  f"| canonical re-crop (sequential) | {s['ms_median']:.2f} | {s['ms_mean']:.2f} | {s['ms_p90']:.2f} | "
                  f"{100 * s['top1']:.1f} % | {100 * s['top5']:.1f} % |",
                  f"| canonical re-crop, LINE-2D only | {sl['ms_median']:.2f} | {sl['ms_mean']:.2f} | "
                  f"{sl['ms_p90']:.2f} | {100 * sl['top1']:.1f} % | {100 * sl['top5']:.1f} % |",
                  f"| multi-scale (simultaneous) | {m['ms_median']:.2f} | {m['ms_mean']:.2f} | {m['ms_p90']:.2f} | "
                  f"{100 * m['top1']:.1f} % | {100 * m['top5']:.1f} % |", "",
                  f"Multi-scale (LINE-2D only, no re-ranking) is **{multi['ratio']:.1f}×** slower than the canonical "
                  f"re-crop with re-ranking and {multi['ratio_line2d']:.1f}× slower than it without (target ≥ 4×; "
                  "paper 197.7 / 48.5 ms = 4.1×).", ""]
    if corner:
        lines += ["## Viewing-ray correction near the image corners", "",
                  f"{args.corner_n} random orientations per part, centres at 12 % of the image size from the four "
                  "corners, z 0.45-0.6 m; top-1 error (median) and top-1 < 10°. LINE-2D alone in the first four "
                  "columns (the correction's own effect); the last is the default pipeline with re-ranking.", "",
                  "| part | ray angle | homography + R_ray | homography, no R_ray | scale crop + R_ray | "
                  "scale crop, no R_ray | homography + R_ray + re-rank |", "|---|---|---|---|---|---|---|"]
        for label, c in corner.items():
            cells = [f"{c[k]['median_deg']:.1f}° ({100 * c[k]['top1']:.0f} %)" for k in
                     ("homography+ray", "homography, no ray", "scale+ray", "scale, no ray", "re-ranked")]
            lines.append(f"| {label} | {c['ray_deg']:.0f}° | " + " | ".join(cells) + " |")
        lines.append("")
    text = "\n".join(lines)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(text)
    tmp.replace(out)
    atomic_write_json(out.with_suffix(".json"), {"parts": results, "multiscale": multi, "corners": corner,
                                                 "screen_kernels": kernels,
                                                 "pooled_top1": pooled1, "pooled_top5": pooled5, "args": vars(args)})
    print(text)


if __name__ == "__main__":
    main()
