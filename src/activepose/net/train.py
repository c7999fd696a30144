"""Training loop shared by MEC-Net and the detector: time budget, cosine LR, checkpoints, resume.

CPU-first: ``torch.set_num_threads``, channels_last and, where the CPU computes bf16 natively
(AVX512-BF16 or AMX), bf16 autocast (2–3× faster than fp32 there; on an AVX2-only CPU it is emulated
and 12× *slower*: a MEC-Net step of 16 crops 5.1–6.5 s against 0.44–0.64 s in fp32, 2026-12-16).
The learning rate follows a cosine over the *wall-time* budget (or over ``max_steps`` when given),
so a run of N minutes ends annealed whatever the machine's speed; resuming carries the elapsed time
and step in the checkpoint.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from activepose.estimate.translation import CHI2_2DOF_95  # the 95 % ellipse

from .checkpoint import FORMAT, arch_dict, atomic_save, initial_state, load_file
from .data import (
    AugmentConfig,
    CropSet,
    CropSetConfig,
    as_datasets,
    augment_crops,
    build_crop_set,
    concat_crop_sets,
    dataset_part,
    field_targets,
    to_input,
    training_part,
)
from .mecnet import MECNet, MECNetConfig, mecnet_loss
from .precision import bf16_is_native
from .voting import VoteConfig, vote

__all__ = ["TrainConfig", "bf16_is_native", "fit", "train_mecnet", "calibrate_cov", "calibrate_checkpoint",
           "split_scenes", "evaluate_crops"]

log = logging.getLogger(__name__)



@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings common to both networks."""

    minutes: float = 30.0
    """Wall-time budget of the run (LR schedule and stop), resumes included."""
    max_steps: int | None = None
    """Stop after this many steps instead (the LR schedule then follows steps); for tests. 0: no step, the
    checkpoint holds the initial weights (e.g. to export a shipped network beside a newly trained one)."""
    batch: int = 32
    """Samples per step."""
    lr: float = 2e-3
    """Peak AdamW learning rate."""
    weight_decay: float = 1e-4
    """AdamW weight decay."""
    warmup_steps: int = 30
    """Linear warm-up steps."""
    device: str = "cpu"
    """cpu or cuda."""
    threads: int = 2
    """torch CPU threads (the machine is shared)."""
    bf16: bool | None = None
    """bf16 autocast; ``None``: where it is fast (:func:`bf16_is_native`)."""
    checkpoint_every_s: float = 120.0
    """Seconds between checkpoints (also written at the end)."""
    seed: int = 0
    """Seed of the batch sampling and augmentation."""
    progress: bool = True
    """Rich progress bar."""

    def __post_init__(self):
        if self.device not in ("cpu", "cuda"):
            raise ValueError(f"device must be cpu or cuda, got {self.device!r}")
        if self.device == "cuda" and not torch.cuda.is_available():
            raise ValueError("device cuda requested but this torch build has no CUDA device")
        if self.batch < 1 or self.minutes <= 0:
            raise ValueError("batch must be >= 1 and minutes > 0")
        if self.max_steps is not None and self.max_steps < 0:
            raise ValueError(f"max_steps must be >= 0 or None, got {self.max_steps}")


def _lr_factor(cfg: TrainConfig, step: int, elapsed: float) -> float:
    warm = min(1.0, (step + 1) / max(cfg.warmup_steps, 1))
    by_steps = cfg.max_steps is not None
    frac = step / max(cfg.max_steps, 1) if by_steps else elapsed / (60.0 * cfg.minutes)
    return warm * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0))))


# What a checkpoint written before a key existed had for it (so such checkpoints still resume).
_BEFORE_KEY = {"loss_weights": [1.0, 1.0, 1.0], "vote_point": "origin", "box_jitter": 0.06}


def fit(model: torch.nn.Module, sample: Callable[[torch.Generator], tuple], loss_fn: Callable, cfg: TrainConfig,
        checkpoint: str | os.PathLike, meta: dict, resume: bool = False) -> dict:
    """Train ``model`` on batches ``sample(gen) -> (inputs (B, 3, h, w) float, targets)``.

    ``loss_fn(model_output, targets) -> (loss, parts dict)``. ``meta`` (kind, part, arch, ...) goes
    into the checkpoint; with ``resume`` an existing checkpoint of the same kind/part/arch (and loss
    weights, vote point and box jitter, where ``meta`` has them) continues.
    Returns the progress dict (steps, elapsed_s, loss history).
    """
    torch.set_num_threads(cfg.threads)
    dev = torch.device(cfg.device)
    bf16 = bf16_is_native(cfg.device) if cfg.bf16 is None else cfg.bf16
    log.info("training on %s in %s", cfg.device, "bf16 autocast" if bf16 else "fp32")
    checkpoint = Path(checkpoint)
    model.to(dev).to(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    progress = {"steps": 0, "elapsed_s": 0.0, "history": []}
    if resume and checkpoint.exists():
        ck = load_file(checkpoint)
        for k in ("kind", "part", "arch", "loss_weights", "vote_point", "box_jitter"):
            have = ck.get(k, _BEFORE_KEY.get(k))
            if k in meta and have != meta[k]:
                raise ValueError(f"{checkpoint}: cannot resume, its {k} differs ({have} vs {meta[k]})")
        model.load_state_dict(ck["state"])
        opt.load_state_dict(ck["optimizer"])
        gen.set_state(ck["rng"])
        progress = ck["progress"]
        log.info("resumed %s at step %d (%.1f min done)", checkpoint, progress["steps"], progress["elapsed_s"] / 60)

    def save():
        atomic_save({"format": FORMAT, **meta, "state": model.state_dict(), "optimizer": opt.state_dict(),
                     "rng": gen.get_state(), "progress": progress, "train_config": asdict(cfg)}, checkpoint)

    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    budget = 60.0 * cfg.minutes
    by_steps = cfg.max_steps is not None  # 0 is a budget too: no step at all
    total = cfg.max_steps if by_steps else budget
    done = lambda: progress["steps"] >= cfg.max_steps if by_steps else progress["elapsed_s"] >= budget  # noqa: E731
    t_last_ck = time.perf_counter()
    run_avg = None
    model.train()
    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[info]}"),
                  TimeRemainingColumn(), disable=not cfg.progress) as bar:
        task = bar.add_task(f"train {meta.get('kind')}", total=total, info="")
        while not done():
            t0 = time.perf_counter()
            x, targets = sample(gen)
            x = x.to(dev).contiguous(memory_format=torch.channels_last)
            targets = _to_device(targets, dev)
            for g in opt.param_groups:
                g["lr"] = cfg.lr * _lr_factor(cfg, progress["steps"], progress["elapsed_s"])
            with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16):
                out = model(x)
            loss, parts = loss_fn(out, targets)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"loss became {float(loss)} at step {progress['steps']}")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            progress["steps"] += 1
            progress["elapsed_s"] += time.perf_counter() - t0
            lv = loss.item()
            run_avg = lv if run_avg is None else 0.95 * run_avg + 0.05 * lv
            if progress["steps"] % 10 == 0 or progress["steps"] <= 2:
                progress["history"].append({"step": progress["steps"], "elapsed_s": progress["elapsed_s"],
                                            "loss": lv, **parts})
            bar.update(task, completed=progress["steps"] if by_steps else progress["elapsed_s"],
                       info=f"step {progress['steps']} loss {run_avg:.3f}")
            if progress["steps"] % 100 == 0:
                log.info("step %d  %.1f min  loss %.4f  %s", progress["steps"], progress["elapsed_s"] / 60, run_avg,
                         " ".join(f"{k} {v:.3f}" for k, v in parts.items()))
            if time.perf_counter() - t_last_ck > cfg.checkpoint_every_s:
                save()
                t_last_ck = time.perf_counter()
    model.eval()
    save()
    return progress


def _to_device(obj, device: torch.device):
    """``obj`` with every tensor in it (nested tuples, lists, dicts) moved to ``device``; others unchanged."""
    if isinstance(obj, torch.Tensor):
        return obj.to(device, non_blocking=True)
    if isinstance(obj, (tuple, list)):
        return type(obj)(_to_device(o, device) for o in obj)
    if isinstance(obj, dict):
        return {k: _to_device(v, device) for k, v in obj.items()}
    return obj


def split_scenes(n: int, val_share: float = 0.1) -> tuple[list[int], list[int]]:
    """Held-out split by scene (instances of one bin never straddle train and val): last share is val."""
    n_val = max(1, int(round(n * val_share))) if n > 1 else 0
    return list(range(n - n_val)), list(range(n - n_val, n))


def _crop_sampler(cs: CropSet, batch: int, aug: AugmentConfig, S: int):
    rgb_all = torch.from_numpy(cs.rgb)
    mask_all = torch.from_numpy(cs.mask)
    edge_all = torch.from_numpy(cs.edge)
    center_all = torch.from_numpy(cs.center)

    def sample(gen: torch.Generator):
        idx = torch.randint(len(cs), (batch,), generator=gen)
        don = torch.randint(len(cs), (batch,), generator=gen)
        rgb = rgb_all[idx].permute(0, 3, 1, 2).float() / 255.0
        mask, edge = mask_all[idx].float(), edge_all[idx].float()
        d_rgb = rgb_all[don].permute(0, 3, 1, 2).float() / 255.0
        rgb, mask, edge = augment_crops(rgb, mask, edge, (d_rgb, mask_all[don].float()), aug, gen)
        return to_input(rgb), (mask, edge, field_targets(center_all[idx], S))

    return sample


def _run_crops(model: MECNet, cs: CropSet, batch: int = 64):
    """Network outputs (sigmoid mask, sigmoid edge, field) over a crop set, eval mode, as float32 CPU tensors.

    Runs where the model is (training on CUDA leaves it there), in bf16 only where that device computes
    it natively, as :class:`~activepose.net.predictor.FramePredictor` does."""
    model.eval()
    dev = next(model.parameters()).device
    outs = []
    with torch.no_grad(), torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16_is_native(dev.type)):
        for i in range(0, len(cs), batch):
            x = to_input(torch.from_numpy(cs.rgb[i:i + batch])).to(dev).contiguous(memory_format=torch.channels_last)
            o = model(x)
            outs.append(tuple(t.float().cpu() for t in (torch.sigmoid(o.mask), torch.sigmoid(o.edge), o.field)))
    return [torch.cat(t) for t in zip(*outs, strict=True)]


CALIBRATION_CHUNK = 256
"""Crops per pass of the network and the voting when calibrating or evaluating: voting holds
(crops, hypotheses, pixels) arrays (about 2 MB per crop), so the held-out crops of several parts
(6638 crops: over 20 GB at once) go through in chunks."""


def _chunks(cs: CropSet, chunk: int):
    for i in range(0, len(cs), chunk):
        yield cs.subset(slice(i, i + chunk))


def _held_out_pass(model: MECNet, cs: CropSet, vote_cfg: VoteConfig | None, seed: int, chunk: int,
                   vote_too: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """One pass of the network over ``cs``, ``chunk`` crops at a time: (Mahalanobis² of the voted centres'
    errors under Σ_u, valid crops only; mask IoU per crop)."""
    vote_cfg = vote_cfg or VoteConfig()
    gen = torch.Generator().manual_seed(seed)
    d2, iou = [np.zeros(0)], [np.zeros(0)]
    for part in _chunks(cs, chunk):
        prob, _, fld = _run_crops(model, part)
        pm = prob.numpy() > 0.5
        iou.append((pm & part.mask).sum((1, 2)) / np.maximum((pm | part.mask).sum((1, 2)), 1))
        if vote_too:
            res = vote(prob, fld, vote_cfg, generator=gen)
            ok = res.valid.numpy()
            e = (res.center.numpy() - part.center)[ok]
            d2.append(np.einsum("ni,nij,nj->n", e, np.linalg.inv(res.cov.numpy()[ok].astype(np.float64)), e))
    return np.concatenate(d2), np.concatenate(iou)


def _cov_scale(d2: np.ndarray) -> float:
    if len(d2) < 10:
        log.warning("too few valid held-out crops (%d) to calibrate Σ_u; scale 1", len(d2))
        return 1.0
    return float(np.quantile(d2, 0.95) / CHI2_2DOF_95)


def calibrate_cov(model: MECNet, val: CropSet, vote_cfg: VoteConfig | None = None, seed: int = 0,
                  chunk: int = CALIBRATION_CHUNK) -> float:
    """Scale of Σ_u that puts 95 % of the held-out centre errors inside the 95 % ellipse.

    The hypotheses' spread measures the field's consistency, not the error's size; one scalar
    fitted on held-out scenes maps it to a calibrated covariance (checked on other scenes by the benchmark).
    ``chunk`` crops at a time (memory; the result does not depend on it beyond the voting's random draws).
    """
    return _cov_scale(_held_out_pass(model, val, vote_cfg, seed, chunk)[0])


def evaluate_crops(model: MECNet, cs: CropSet, chunk: int = CALIBRATION_CHUNK) -> dict:
    """Mean mask IoU and loss-free summary of a crop set (used for held-out logging)."""
    return {"mask_iou": float(np.mean(_held_out_pass(model, cs, None, 0, chunk, vote_too=False)[1]))}


def _calibrate_and_evaluate(model: MECNet, val: CropSet, vote_cfg: VoteConfig | None = None) -> tuple[float, dict]:
    """:func:`calibrate_cov` and :func:`evaluate_crops` from one pass of the network over the held-out crops."""
    d2, iou = _held_out_pass(model, val, vote_cfg, 0, CALIBRATION_CHUNK)
    return _cov_scale(d2), {"mask_iou": float(np.mean(iou))}


def train_mecnet(dataset, checkpoint: str | os.PathLike, cfg: TrainConfig | None = None,
                 net_cfg: MECNetConfig | None = None, crops: CropSetConfig | None = None,
                 aug: AugmentConfig | None = None,
                 part: str | None = None, resume: bool = False, cache: str | os.PathLike | None = None,
                 init: str | os.PathLike | None = None,
                 loss_weights: tuple[float, float, float] = (1.0, 1.0, 1.0), vote_point: str | None = None) -> dict:
    """Train MEC-Net on the crops of one BOP dataset or several (10 % of each one's scenes held out);
    calibrate Σ_u on the held-out crops.

    Several datasets of different parts give a network for any part (``part`` "generic"). ``init``: a
    weights file or MEC-Net checkpoint to start from (fine-tuning); ignored when resuming.
    ``loss_weights``: ``(mask, edge, field)`` weights of :func:`~.mecnet.mecnet_loss` (recorded in the
    checkpoint); the field's term is the smallest (~0.01 against ~0.05–0.1) and the voted centre rests on it.
    ``vote_point``: where the vector field points (``"origin"`` / ``"centroid"``, see
    :func:`~activepose.objects.model.vote_point`; default ``crops.vote_point``), recorded in the checkpoint
    and the weights so the estimator knows which point of the part the voted centres are images of.
    ``crops.box_jitter`` (how far off the training boxes are) is recorded in the checkpoint too.
    """
    from ..data.bop import list_scenes

    lw = tuple(float(x) for x in loss_weights)
    if len(lw) != 3 or not all(np.isfinite(x) and x >= 0 for x in lw) or not any(lw):
        raise ValueError(f"loss_weights must be three finite numbers >= 0, not all 0, got {loss_weights}")
    cfg, net_cfg = cfg or TrainConfig(), net_cfg or MECNetConfig()
    crops, aug = crops or CropSetConfig(crop=net_cfg.crop), aug or AugmentConfig()
    if vote_point is not None:
        crops = replace(crops, vote_point=vote_point)
    datasets = as_datasets(dataset)
    part, model_hash, parts = training_part(datasets, part)
    if crops.crop != net_cfg.crop:
        raise ValueError(f"crop size of the data ({crops.crop}) and of the network ({net_cfg.crop}) differ")
    train_sets, val_sets = [], []
    for d in datasets:
        tr, va = split_scenes(len(list_scenes(d)))
        train_sets.append(build_crop_set(d, crops, tr, cache=cache, progress=cfg.progress))
        val_sets.append(build_crop_set(d, crops, va, cache=cache, progress=cfg.progress) if va else train_sets[-1])
    train_set, val_set = concat_crop_sets(train_sets), concat_crop_sets(val_sets)
    log.info("MEC-Net: %d training crops, %d held-out crops (%s)", len(train_set), len(val_set), ", ".join(parts))
    model = MECNet(net_cfg)
    meta = {"kind": "mecnet", "part": part, "model_hash": model_hash, "parts": parts, "arch": arch_dict(net_cfg),
            "edge_dense_radius_px": float(crops.dense_radius_px), "loss_weights": list(lw),
            "vote_point": crops.vote_point, "box_jitter": float(crops.box_jitter)}
    if init is not None:
        model.load_state_dict(initial_state(init, "mecnet", meta["arch"], fresh=model.state_dict()))
        meta["init"] = str(init)
    sample = _crop_sampler(train_set, cfg.batch, aug, net_cfg.crop)

    def loss_fn(out, t):
        return mecnet_loss(out, *t, weights=lw)

    torch.manual_seed(cfg.seed)
    progress = fit(model, sample, loss_fn, cfg, checkpoint, meta, resume=resume)
    scale, held = _calibrate_and_evaluate(model, val_set)
    progress["held_out"] = held
    log.info("MEC-Net held-out mask IoU %.3f, Σ_u scale %.2f", held["mask_iou"], scale)
    ck = load_file(checkpoint)
    ck["cov_scale"] = scale
    ck["progress"] = progress
    atomic_save(ck, checkpoint)
    return progress


def calibrate_checkpoint(dataset, checkpoint: str | os.PathLike,
                         vote_cfg: VoteConfig | None = None, cache: str | os.PathLike | None = None,
                         progress: bool = True) -> float:
    """Refit the Σ_u scale of a MEC-Net checkpoint on the held-out scenes of its dataset, or of the
    several datasets it was trained on (e.g. after the voting changed, or when training stopped before
    calibrating), and store it in the checkpoint. Returns the scale."""
    from ..data.bop import list_scenes
    from .checkpoint import build_network

    ck = load_file(checkpoint)
    if ck.get("kind") != "mecnet":
        raise ValueError(f"{checkpoint}: not a MEC-Net checkpoint")
    trained_on = ck.get("parts") or [ck["part"]]
    datasets = as_datasets(dataset)
    if not datasets:
        raise ValueError("no dataset given to calibrate on")
    for d in datasets:
        ds_part, _ = dataset_part(d)
        if ds_part is not None and ds_part not in trained_on:
            raise ValueError(f"{d} holds part {ds_part!r}, the checkpoint {checkpoint} was trained on "
                             f"{', '.join(trained_on)}")
    model = build_network("mecnet", ck["arch"], ck["state"], str(checkpoint))
    crops = CropSetConfig(crop=model.cfg.crop, vote_point=ck.get("vote_point", _BEFORE_KEY["vote_point"]),
                          box_jitter=ck.get("box_jitter", _BEFORE_KEY["box_jitter"]))
    vals = []
    for d in datasets:
        _, va = split_scenes(len(list_scenes(d)))
        vals.append(build_crop_set(d, crops, va or None, cache=cache, progress=progress))
    val = concat_crop_sets(vals)
    scale, held = _calibrate_and_evaluate(model, val, vote_cfg)
    ck["cov_scale"] = scale
    if isinstance(ck.get("progress"), dict) and "held_out" not in ck["progress"]:
        ck["progress"]["held_out"] = held  # a run stopped before its summary
    atomic_save(ck, checkpoint)
    log.info("Σ_u scale %.3f from %d held-out crops -> %s", scale, len(val), checkpoint)
    return scale
