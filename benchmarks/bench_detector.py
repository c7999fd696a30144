"""The detector alone on the held-out bins of the robustness benchmark: recall of the parts more than 75 % visible
and the share of detections that are nothing, per kind of bin, for one or more weights files side by side.

    python benchmarks/bench_detector.py [--part zigzag] [--kinds default,tiny,dense] [--weights shipped,PT,...]
        [--scenes 8] [--every 7] [--thresholds 0.4,0.2] [--name detector]

The bins are ``bench_robust``'s (seed 901, cached; generated on first use), every ``--every``-th of their 55
views. A part counts as found when a detection's box overlaps its visible box by IoU ≥ 0.5 (and ≥ 0.7); a
detection is false when it overlaps no part more than 20 % visible by IoU ≥ 0.5. A minute a weights file and kind
on 2 cores: the quick check of a detector before the pipeline's rows (``bench_robust --weights``). Writes
``benchmarks/results/<name>.md`` and ``.json`` atomically. Not run by CI.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch
from bench_robust import bins

from activepose.data.bop import list_scenes, load_scene
from activepose.io import atomic_write_text
from activepose.net.predictor import FramePredictor
from activepose.objects import builtin_part

ROOT = Path(__file__).resolve().parents[1]


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(N, M)`` IoU of xyxy boxes ``a (N, 4)`` and ``b (M, 4)``."""
    lo, hi = np.maximum(a[:, None, :2], b[None, :, :2]), np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(hi - lo, 0, None), axis=-1)
    area = lambda z: np.prod(z[:, 2:] - z[:, :2], axis=-1)  # noqa: E731
    return inter / (area(a)[:, None] + area(b)[None] - inter)


def _boxes(gts, min_visib: float) -> np.ndarray:
    b = np.array([g["bbox_visib"] for g in gts if g["visib_fract"] > min_visib and g["bbox_visib"]], float)
    b = b.reshape(-1, 4)
    return np.c_[b[:, :2], b[:, :2] + b[:, 2:]]


def measure(detector, data: Path, scenes: int, every: int) -> dict:
    found5 = found7 = parts = dets = false = 0
    for path in list_scenes(data)[:scenes]:
        sc = load_scene(path)
        for i in range(0, len(sc.im_ids), every):
            gt, others = _boxes(sc.gt[i], 0.75), _boxes(sc.gt[i], 0.2)
            boxes, _ = detector.detect(sc.rgb(i))
            parts, dets = parts + len(gt), dets + len(boxes)
            if len(gt) and len(boxes):
                best = box_iou(gt, boxes).max(axis=1)
                found5, found7 = found5 + int((best >= 0.5).sum()), found7 + int((best >= 0.7).sum())
            if len(boxes):
                false += int((box_iou(boxes, others).max(axis=1) < 0.5).sum()) if len(others) else len(boxes)
    return {"parts": parts, "detections": dets, "recall_50": found5 / max(parts, 1),
            "recall_70": found7 / max(parts, 1), "false": false / max(dets, 1)}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--part", default="zigzag")
    p.add_argument("--kinds", default="default,tiny,dense")
    p.add_argument("--weights", default="shipped", help="comma-separated weights files; shipped: the shipped ones")
    p.add_argument("--scenes", type=int, default=8)
    p.add_argument("--every", type=int, default=7)
    p.add_argument("--thresholds", default="0.4", help="detector score cuts (0.4: the pipeline's)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--name", default="detector")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    model = builtin_part(args.part)
    rows, t0 = [], time.perf_counter()
    for w in args.weights.split(","):
        fp = FramePredictor.load(None if w == "shipped" else w, part=None, runtime="torch")
        for kind in args.kinds.split(","):
            data = bins(model, kind, args.scenes)
            for thr in (float(x) for x in args.thresholds.split(",")):
                fp.detector.threshold = thr
                rows.append({"weights": w, "kind": kind, "threshold": thr,
                             **measure(fp.detector, data, args.scenes, args.every)})
                print(json.dumps(rows[-1]))
    cmd = "python benchmarks/bench_detector.py " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k not in ("out", "name", "threads"))
    lines = [f"# The detector alone: {args.part}, held-out bins", "", f"`{cmd}` on {platform.machine()}, "
             f"{args.threads} threads; {time.perf_counter() - t0:.0f} s. Parts more than 75 % visible, every "
             f"{args.every}th view of {args.scenes} bins of each kind (`bench_robust`'s, seed 901).", "",
             "| weights | bins | score cut | parts | detections | found, IoU ≥ 0.5 | IoU ≥ 0.7 | false |",
             "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['weights']} | {r['kind']} | {r['threshold']:g} | {r['parts']} | {r['detections']} | "
              f"{100 * r['recall_50']:.1f} % | {100 * r['recall_70']:.1f} % | {100 * r['false']:.1f} % |" for r in rows]
    out = Path(args.out)
    atomic_write_text(out / f"{args.name}.md", "\n".join(lines) + "\n")
    atomic_write_text(out / f"{args.name}.json", json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
