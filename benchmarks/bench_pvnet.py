"""PVNet's single-view poses on held-out views of one part's dataset, with an oracle detector.

    python benchmarks/bench_pvnet.py --weights PT --data DATASET [--scenes 36 37 ...] [--max-views N]
        [--min-visib 0.5] [--threads 1] [--out FILE.json]

``--weights``: a PVNet weights file (``activepose.baselines.pvnet.export_pvnet_weights``) or training checkpoint
(``train_pvnet``'s ``pvnet.pt``); ``--data``: the ``activepose synth`` dataset of its part (one part). The
detections are the ground truth's visible boxes of the instances at least ``--min-visib`` visible (score 1), so
the numbers measure the keypoints and PnP alone. ``--scenes``: indices into the dataset's scene list (default the
held-out ones of ``activepose.nn.train.split_scenes``, as ``train_pvnet`` holds them out).

Prints the result as JSON and, with ``--out``, writes it there atomically: ``views``, ``instances``, ``posed``
(share given a pose), ``within_5mm_10deg`` and ``add_01d`` (ADD* < 0.1 diameter) over all those instances,
``median_add_mm``, ``median_t_mm``, ``median_r_deg`` over the posed ones. docs/training.md ("PVNet baseline")
quotes it. Not run by CI.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from activepose.errors import InputError


def evaluate_views(estimator, dataset: str | os.PathLike, scenes: list[int] | None = None,
                   min_visib: float = 0.5, max_views: int | None = None) -> dict:
    """Single-view poses of ``estimator`` (a :class:`~activepose.baselines.pvnet.PVNet` with its part model) on
    views of ``dataset`` (``scenes``: indices into its scene list; default the held-out ones), the ground truth's
    visible boxes of the instances at least ``min_visib`` visible as the detections; the dict of the module's
    docstring."""
    from activepose.baselines import ViewInput
    from activepose.data.bop import list_scenes, load_scene
    from activepose.estimate import Measurements
    from activepose.evaluate.metrics import add_star, symmetric_errors, within_5mm_10deg
    from activepose.geometry.camera import project
    from activepose.nn.train import split_scenes
    from activepose.pipeline.frontend import FrameMeasurement

    model = estimator.model
    if model is None:
        raise InputError("evaluate_views needs the estimator's part model (PVNet(weights, model))")
    all_scenes = list_scenes(dataset)
    ids = split_scenes(len(all_scenes))[1] if scenes is None else list(scenes)
    bad = [s for s in ids if not 0 <= s < len(all_scenes)]
    if bad:
        raise InputError(f"{dataset}: scene indices {bad} out of range (it has {len(all_scenes)} scenes)")
    rows, views = [], 0
    for sid in ids:
        sc = load_scene(all_scenes[sid])
        for i in range(len(sc.im_ids)):
            if max_views is not None and views >= max_views:
                break
            gts = [g for g in sc.gt[i] if g["visib_fract"] >= min_visib and g["bbox_visib"]
                   and g["bbox_visib"][2] > 1 and g["bbox_visib"][3] > 1]
            if not gts:
                continue
            image = sc.rgb(i)
            H, W = image.shape[:2]
            boxes = np.array([[x, y, x + w, y + h] for x, y, w, h in (g["bbox_visib"] for g in gts)], float)
            u = np.array([project(sc.K[i], g["T_c_o"][:3, 3]) for g in gts])
            frame = FrameMeasurement(Measurements(u, np.tile(np.eye(2), (len(gts), 1, 1))), boxes, np.ones(len(gts)),
                                     np.ones(len(gts)), (H, W), sc.K[i], {})
            cands = {c.det: c for c in estimator.candidates(ViewInput(sc.T_w_c[i], sc.K[i], frame, image=image),
                                                              views)}
            views += 1
            for d, g in enumerate(gts):
                c = cands.get(d)
                if c is None:
                    rows.append((False, False, np.inf, np.inf, np.inf))
                    continue
                R, t, Rg, tg = c.T_c_o[:3, :3], c.T_c_o[:3, 3], g["T_c_o"][:3, :3], g["T_c_o"][:3, 3]
                sym, off = model.symmetries, model.symmetry_offsets
                re, te = symmetric_errors(R, t, Rg, tg, sym, off)
                k = int(np.argmin(te))  # the equivalent nearest in translation (the only one for an asymmetric part)
                rows.append((True, within_5mm_10deg(R, t, Rg, tg, sym, offsets=off),
                             add_star(R, t, Rg, tg, model.points, sym, off), float(te[k]), float(np.degrees(re[k]))))
    if not rows:
        raise InputError(f"{dataset}: no instance at least {min_visib} visible in scenes {ids}")
    posed, ok5 = (np.array([r[j] for r in rows], bool) for j in (0, 1))
    add, te, re = (np.array([r[j] for r in rows], float) for j in (2, 3, 4))
    return {"views": views, "instances": int(len(rows)), "posed": float(posed.mean()),
            "within_5mm_10deg": float(ok5.mean()), "add_01d": float(np.mean(add < 0.1 * model.diameter)),
            "median_add_mm": float(np.median(add[posed]) * 1e3) if posed.any() else float("nan"),
            "median_t_mm": float(np.median(te[posed]) * 1e3) if posed.any() else float("nan"),
            "median_r_deg": float(np.median(re[posed])) if posed.any() else float("nan")}


def dataset_part(dataset: str | os.PathLike):
    """The dataset's part as ``activepose evaluate`` reads it: the built-in part ``activepose synth`` recorded, else
    its one ``models/obj_*.ply`` (whose name and model hash the weights of a built-in part would not match)."""
    from activepose.baselines.pvnet_train import dataset_model
    from activepose.net import dataset_part as recorded_part
    from activepose.objects import BUILTIN_PARTS, builtin_part

    name, _ = recorded_part(dataset)
    return builtin_part(name) if name in BUILTIN_PARTS else dataset_model(dataset)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", required=True, type=Path, help="PVNet weights file or training checkpoint")
    p.add_argument("--data", required=True, type=Path, help="the part's `activepose synth` dataset")
    p.add_argument("--scenes", type=int, nargs="+", help="scene indices (default: the held-out ones)")
    p.add_argument("--max-views", type=int, help="stop after this many views")
    p.add_argument("--min-visib", type=float, default=0.5, help="least visible share of a detected instance")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--device", default="cpu", help="where the network runs (cpu, cuda, auto)")
    p.add_argument("--out", type=Path, help="write the result here too (JSON, atomically)")
    args = p.parse_args(argv)
    if args.max_views is not None and args.max_views < 1:
        raise SystemExit("--max-views must be at least 1")

    import torch

    from activepose.baselines.pvnet import PVNet
    from activepose.io import atomic_write_json

    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    estimator = PVNet(args.weights, dataset_part(args.data), device=args.device)
    result = evaluate_views(estimator, args.data, args.scenes, args.min_visib, args.max_views)
    result = {**result, "weights": str(args.weights), "data": str(args.data), "scenes": args.scenes,
              "min_visib": args.min_visib, "seconds": round(time.perf_counter() - t0, 1),
              "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "threads": args.threads,
                          "device": str(estimator.device)}}
    text = json.dumps(result, indent=1)
    print(text)
    if args.out is not None:
        atomic_write_json(args.out, result)


if __name__ == "__main__":
    main()
