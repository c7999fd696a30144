"""Learned per-frame measurements on held-out synthetic bins: detector, MEC-Net, voting, timings.

    python benchmarks/bench_net.py [--weights PT] [--data DIR] [--scenes 20]

``--data``: a held-out BOP dataset from ``activepose synth`` (default: generated once into the cache,
zigzag, 20 scenes × 8 views, seed 900; the shipped weights were trained on seed 100). Writes
benchmarks/results/net.md (atomically). Not run by CI.

Counting (paper Table 1): ground-truth instances with visib_fract > 0.75 are the targets.
Detection rate = targets matched one-to-one (greedy by score) by a detection with IoU above the
threshold; false rate = detections matched to no instance at all (any visibility) at that threshold.
Mask IoU, edge F-score (2 px), centre error and Σ_u calibration are over targets with a detection at
IoU > 0.5 (full pipeline), and separately on ground-truth boxes (MEC-Net alone), in image pixels.

``python benchmarks/run.py net`` runs it with the arguments of ``benchmarks/manifests/net.toml``.
"""

from __future__ import annotations

import argparse
import logging
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.ndimage import distance_transform_edt

from activepose.cache import cache_dir
from activepose.data import list_scenes, load_scene

CHI2_95 = 5.991464547107979


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of boxes ``a (N, 4)`` and ``b (M, 4)`` xyxy -> (N, M)."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    x0 = np.maximum(a[:, None, 0], b[None, :, 0])
    y0 = np.maximum(a[:, None, 1], b[None, :, 1])
    x1 = np.minimum(a[:, None, 2], b[None, :, 2])
    y1 = np.minimum(a[:, None, 3], b[None, :, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area = lambda z: (z[:, 2] - z[:, 0]) * (z[:, 3] - z[:, 1])  # noqa: E731
    return inter / (area(a)[:, None] + area(b)[None] - inter)


def greedy_match(iou: np.ndarray, thr: float) -> dict[int, int]:
    """Detections (rows, sorted by score) to ground truths (columns), one-to-one: {det: gt}."""
    taken, out = set(), {}
    for d in range(iou.shape[0]):
        order = np.argsort(-iou[d])
        for g in order:
            if iou[d, g] <= thr:
                break
            if g not in taken:
                taken.add(g)
                out[d] = int(g)
                break
    return out


def edge_f(pred: np.ndarray, gt: np.ndarray, tol: float = 2.0) -> float:
    """F-score of boolean edge maps with a pixel tolerance."""
    if not gt.any() and not pred.any():
        return 1.0
    if not gt.any() or not pred.any():
        return 0.0
    dg = distance_transform_edt(~gt)
    dp = distance_transform_edt(~pred)
    p = float((dg[pred] <= tol).mean())
    r = float((dp[gt] <= tol).mean())
    return 0.0 if p + r == 0 else 2 * p * r / (p + r)


def measure(det, gt: dict, sc, i: int, point_o: np.ndarray) -> dict:
    """Per-instance figures of one detection against one ground-truth instance; the centre error is
    against the image of ``point_o (3,)`` m (object frame), the point the weights' MEC-Net votes for."""
    gid = gt["gt_id"]
    x0, y0, w, h = gt["bbox_visib"]
    pad = 8
    sl = (slice(max(y0 - pad, 0), y0 + h + pad), slice(max(x0 - pad, 0), x0 + w + pad))
    m_gt = sc.mask_visib(i, gid)
    pm = det.mask > 0.5
    iou = float((pm & m_gt).sum() / max((pm | m_gt).sum(), 1))
    f = edge_f((det.edge > 0.5)[sl], sc.edge(i, gid)[sl])
    T = gt["T_c_o"]
    p_c = T[:3, :3] @ point_o + T[:3, 3]
    c = sc.K[i][:2] @ p_c / p_c[2]
    e = det.center - c
    d2 = float(e @ np.linalg.solve(det.cov, e))
    return {"mask_iou": iou, "edge_f": f, "err": float(np.linalg.norm(e)), "d2": d2,
            "sigma": float(np.sqrt(np.trace(det.cov) / 2))}


def summarise(rows: list[dict]) -> dict:
    if not rows:
        return {}
    a = {k: np.array([r[k] for r in rows]) for k in rows[0]}
    return {"n": len(rows), "mask_iou": a["mask_iou"].mean(), "edge_f": a["edge_f"].mean(),
            "err_med": np.median(a["err"]), "err_p90": np.quantile(a["err"], 0.9),
            "inside95": float((a["d2"] <= CHI2_95).mean()), "sigma_med": np.median(a["sigma"])}


def ensure_test_data(path: Path, scenes: int) -> Path:
    if path.exists():
        return path
    from activepose.objects import builtin_part
    from activepose.synth import SynthConfig, generate_dataset

    generate_dataset(builtin_part("zigzag"), path, SynthConfig(scenes=scenes, views=8, seed=900), workers=2)
    return path


def crop_timing(pred, n: int = 32, repeats: int = 5) -> float:
    """ms per 128² crop for MEC-Net + voting on a batch of ``n`` (no pasting back), in the predictor's precision."""
    import torch

    from activepose.net.voting import vote

    S = pred.mecnet.cfg.crop
    x = torch.randn(n, 3, S, S).contiguous(memory_format=torch.channels_last)
    ts = []
    with torch.no_grad():
        for _ in range(repeats + 1):
            t0 = time.perf_counter()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=pred.bf16):
                o = pred.mecnet(x)
            vote(torch.sigmoid(o.mask), o.field, pred.vote_cfg)
            ts.append(time.perf_counter() - t0)
    return 1000 * float(np.median(ts[1:])) / n


def _lineage(tr: dict) -> str:
    """The weights file keeps only each network's last training run: say what that run started from."""
    inits = {k: v["init"] for k, v in tr.items() if isinstance(v, dict) and v.get("init")}
    if not inits:
        return ""
    return "; these are the last runs only: " + ", ".join(f"{k} from {v}" for k, v in inits.items())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--weights", default=None, help="weights file (default: the shipped zigzag weights)")
    ap.add_argument("--data", default=str(cache_dir("net") / "zigzag_test"))
    ap.add_argument("--scenes", type=int, default=20, help="scenes used (and generated when --data is absent)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--flip", action="store_true", help="detector averaged with its mirror image (test-time flip)")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "net.md"))
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    import torch
    from rich.progress import track

    from activepose.net import FramePredictor
    from activepose.net.checkpoint import default_weights
    from activepose.net.data import dataset_vote_point
    from activepose.nn.checkpoint import load_file

    torch.set_num_threads(args.threads)
    weights = Path(args.weights) if args.weights else default_weights("zigzag")
    pred = FramePredictor.load(weights, flip=args.flip)
    info = load_file(weights)
    data = ensure_test_data(Path(args.data), args.scenes)
    scenes = list_scenes(data)[: args.scenes]
    points: dict[int, np.ndarray] = {}  # obj_id -> vote point (m), read once per part

    def point(gt: dict) -> np.ndarray:
        k = int(gt["obj_id"])
        if k not in points:
            points[k] = dataset_vote_point(data, k, pred.vote_point)
        return points[k]

    thrs = (0.7, 0.8)
    n_targets = 0
    counts = {k: {"dets": 0, **{f"hit{t}": 0 for t in thrs}, **{f"false{t}": 0 for t in thrs}}
              for k in ("raw", "refined")}
    rows_pipe, rows_gt, t_det, t_crop = [], [], [], []
    for path in track(scenes, description="benchmark"):
        sc = load_scene(path)
        for i in range(len(sc.im_ids)):
            im = sc.rgb(i)
            gts = [g for g in sc.gt[i] if g["bbox_visib"] and g["bbox_visib"][2] > 0]
            gbox = np.array([g["bbox_visib"] for g in gts], float).reshape(-1, 4)
            gbox[:, 2:] += gbox[:, :2]
            target = np.array([g["visib_fract"] > 0.75 for g in gts], bool)
            n_targets += int(target.sum())
            t0 = time.perf_counter()
            boxes, scores = pred.detector.detect(im)
            t_det.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            dets = pred.predict_boxes(im, boxes, scores)
            if len(boxes):
                t_crop.append((time.perf_counter() - t0) / len(boxes))
            dboxes = np.array([d.box for d in dets]).reshape(-1, 4)
            for name, b in (("raw", boxes), ("refined", dboxes)):
                iou = iou_matrix(b, gbox)
                c = counts[name]
                c["dets"] += len(b)
                for t in thrs:
                    c[f"false{t}"] += len(b) - len(greedy_match(iou, t))  # any visibility counts as real
                    c[f"hit{t}"] += len(greedy_match(iou[:, target], t))
            # Per-instance figures: final detections matched to targets at IoU > 0.5.
            for d, g in greedy_match(iou_matrix(dboxes, gbox), 0.5).items():
                if target[g]:
                    rows_pipe.append(measure(dets[d], gts[g], sc, i, point(gts[g])))
            # MEC-Net alone, on ground-truth boxes of the targets (no refinement).
            tidx = np.flatnonzero(target)
            gdets = pred.predict_boxes(im, gbox[tidx], refine=False)
            by_box = {tuple(d.box): d for d in gdets}
            for g in tidx:
                d = by_box.get(tuple(gbox[g]))
                if d is not None:
                    rows_gt.append(measure(d, gts[g], sc, i, point(gts[g])))
    sp, sg = summarise(rows_pipe), summarise(rows_gt)
    ms_crop = crop_timing(pred)
    tr = info.get("train", {})
    t_train = sum(tr.get(k, {}).get("elapsed_s", 0.0) for k in ("detector", "mecnet"))

    def fmt(s, k, f="{:.3f}"):
        return f.format(s[k]) if s else "–"

    lines = [
        f"# Learned per-frame measurements ({platform.processor() or platform.machine()}, "
        f"{args.threads} threads, {time.strftime('%Y-%m-%d')})", "",
        f"`python benchmarks/bench_net.py --data {args.data} --scenes {args.scenes}"
        f"{' --flip' if args.flip else ''}` — weights `{weights.name}` "
        f"(part {info['part']}; centre errors against the image of its vote point, the {pred.vote_point}), "
        f"{len(scenes)} held-out scenes × 8 views, {n_targets} target instances "
        f"(visib_fract > 0.75), {counts['raw']['dets']} detections (score ≥ {pred.detector.threshold}).", "",
        "## Detection (paper Table 1 format)", "",
        "| Dataset | Detection (%) IoU > 0.7 | False (%) IoU > 0.7 | Detection (%) IoU > 0.8 | False (%) IoU > 0.8 |",
        "|---|---|---|---|---|",
    ]
    for name, label in (("raw", "detector boxes"), ("refined", "boxes refined from the MEC-Net mask")):
        c = counts[name]
        lines.append(f"| synthetic `{data.name}`, {label} | " + " | ".join(
            f"{100 * c[f'hit{t}'] / max(n_targets, 1):.1f} | {100 * c[f'false{t}'] / max(c['dets'], 1):.1f}"
            for t in thrs) + " |")
    lines += [
        "", "## MEC-Net and voting (image pixels)", "",
        "| boxes | instances | mask IoU | edge F (2 px) | centre err median px | p90 px | inside 95 % ellipse "
        "| median σ px |", "|---|---|---|---|---|---|---|---|",
    ]
    for name, s in (("detector (full pipeline)", sp), ("ground truth (MEC-Net alone)", sg)):
        lines.append(f"| {name} | {s.get('n', 0)} | {fmt(s, 'mask_iou')} | {fmt(s, 'edge_f')} | "
                     f"{fmt(s, 'err_med', '{:.2f}')} | {fmt(s, 'err_p90', '{:.2f}')} | {fmt(s, 'inside95')} | "
                     f"{fmt(s, 'sigma_med', '{:.2f}')} |")
    lines += [
        "", "Target for the Σ_u calibration: 0.90–0.98 inside the 95 % ellipse (Σ_u scale "
        f"{pred.cov_scale:.3f}, fitted on the training set's held-out scenes, not on these).", "",
        "## Speed (CPU)", "",
        "| what | ms |", "|---|---|",
        f"| detector, per 640×480 frame (median of {len(t_det)}) | {1000 * np.median(t_det):.1f} |",
        f"| MEC-Net + voting, per 128² crop, batch of 32 ({'bf16' if pred.bf16 else 'fp32'}) | {ms_crop:.2f} |",
        f"| FramePredictor per detection: 2 MEC-Net passes (refinement), voting, pasting back (median) | "
        f"{1000 * np.median(t_crop) if t_crop else float('nan'):.2f} |",
        "", "## Training (from the weights file)", "",
        f"detector {tr.get('detector', {}).get('steps', 0)} steps in "
        f"{tr.get('detector', {}).get('elapsed_s', 0) / 60:.1f} min, MEC-Net {tr.get('mecnet', {}).get('steps', 0)} "
        f"steps in {tr.get('mecnet', {}).get('elapsed_s', 0) / 60:.1f} min: {t_train / 60:.1f} min of optimisation "
        "(2 threads; data building and calibration excluded)"
        + _lineage(tr) + ".", "",
    ]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
    with os.fdopen(fd, "w") as f:
        f.write("\n".join(lines))
    os.replace(tmp, out)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
