"""Training loop shared by MEC-Net and the detector: time budget, cosine LR, checkpoints, resume.

CPU-first: ``torch.set_num_threads``, channels_last and, where the hardware computes bf16 natively
(:func:`~activepose.nn.precision.bf16_is_native`), bf16 autocast; elsewhere fp32, as emulated bf16 is
many times slower. The learning rate follows a cosine over the *wall-time* budget (or over ``max_steps``
when given), so a run of N minutes ends annealed whatever the machine's speed; resuming carries the
elapsed time and step in the checkpoint.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from activepose.errors import InputError

from .checkpoint import FORMAT, MISSING_KEY_DEFAULTS, atomic_save, load_file
from .device import resolve_device
from .precision import bf16_is_native

__all__ = ["TrainConfig", "fit", "split_scenes"]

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
    """cpu, cuda (or cuda:N; an error where CUDA is not available) or auto (cuda where available, else cpu:
    :func:`~activepose.nn.device.resolve_device`)."""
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
        if self.device != "auto":  # auto is always valid; fit() resolves it, and logs the choice, once
            resolve_device(self.device)
        if self.batch < 1 or self.minutes <= 0:
            raise InputError("batch must be >= 1 and minutes > 0")
        if self.max_steps is not None and self.max_steps < 0:
            raise InputError(f"max_steps must be >= 0 or None, got {self.max_steps}")


def _lr_factor(cfg: TrainConfig, step: int, elapsed: float) -> float:
    warm = min(1.0, (step + 1) / max(cfg.warmup_steps, 1))
    by_steps = cfg.max_steps is not None
    frac = step / max(cfg.max_steps, 1) if by_steps else elapsed / (60.0 * cfg.minutes)
    return warm * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0))))




def fit(model: torch.nn.Module, sample: Callable[[torch.Generator], tuple], loss_fn: Callable, cfg: TrainConfig,
        checkpoint: str | os.PathLike, meta: dict, resume: bool = False) -> dict:
    """Train ``model`` on batches ``sample(gen) -> (inputs (B, 3, h, w) float, targets)``.

    ``loss_fn(model_output, targets) -> (loss, parts dict)``. ``meta`` (kind, part, arch, ...) goes
    into the checkpoint; with ``resume`` an existing checkpoint of the same kind/part/arch (and loss
    weights, vote point and box jitter, where ``meta`` has them) continues.
    Returns the progress dict (steps, elapsed_s, loss history).
    """
    torch.set_num_threads(cfg.threads)
    dev = resolve_device(cfg.device)
    bf16 = bf16_is_native(dev) if cfg.bf16 is None else cfg.bf16
    log.info("training on %s in %s", dev, "bf16 autocast" if bf16 else "fp32")
    checkpoint = Path(checkpoint)
    model.to(dev).to(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    progress = {"steps": 0, "elapsed_s": 0.0, "history": []}
    if resume and checkpoint.exists():
        ck = load_file(checkpoint)
        for k in ("kind", "part", "arch", "loss_weights", "vote_point", "box_jitter"):
            have = ck.get(k, MISSING_KEY_DEFAULTS.get(k))
            if k in meta and have != meta[k]:
                raise InputError(f"{checkpoint}: cannot resume, its {k} differs ({have} vs {meta[k]})")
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
