"""MEC-Net training on crops of BOP scenes (the loop is :func:`activepose.nn.train.fit`) and the Σ_u
calibration of its voted centres on held-out scenes."""

from __future__ import annotations

import logging
import os
from dataclasses import replace

import numpy as np
import torch

from activepose.errors import InputError
from activepose.estimate.translation import CHI2_2DOF_95  # the 95 % ellipse

from ..nn.checkpoint import MISSING_KEY_DEFAULTS, arch_dict, atomic_save, initial_state, load_file
from ..nn.datasets import as_datasets, dataset_part, training_part
from ..nn.precision import bf16_is_native
from ..nn.train import TrainConfig, fit, split_scenes
from .checkpoint import build_network, mecnet_config_from_arch
from .data import (
    AugmentConfig,
    CropSet,
    CropSetConfig,
    augment_crops,
    build_crop_set,
    concat_crop_sets,
    field_targets,
    to_input,
)
from .mecnet import MECNet, MECNetConfig, mecnet_loss, narrow_decoder_state
from .voting import VoteConfig, vote

__all__ = ["train_mecnet", "calibrate_cov", "calibrate_checkpoint", "evaluate_crops"]

log = logging.getLogger(__name__)



def _crop_sampler(cs: CropSet, batch: int, aug: AugmentConfig, S: int, points: np.ndarray | None = None):
    """``sample(gen) -> (inputs (B, 3, S, S), (mask, edge, field))`` of augmented training crops; the field points
    at ``cs.center``, or at each of ``points (N, P, 2)`` (crop pixels, one row per crop: ``(B, 2P, S, S)``)."""
    rgb_all = torch.from_numpy(cs.rgb)
    mask_all = torch.from_numpy(cs.mask)
    edge_all = torch.from_numpy(cs.edge)
    center_all = torch.from_numpy(np.asarray(cs.center if points is None else points, np.float32))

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


def _narrowed(state: dict, arch: dict, cfg: MECNetConfig) -> dict | None:
    """``state`` of a MEC-Net of ``arch`` narrowed to ``cfg``'s decoder width, where that is the only difference."""
    src = mecnet_config_from_arch(arch)
    if src.decoder_width <= cfg.decoder_width or replace(src, decoder_width=cfg.decoder_width) != cfg:
        return None
    log.info("MEC-Net: decoder narrowed from width %d to %d (channels of the largest batch-norm scale kept)",
             src.decoder_width, cfg.decoder_width)
    return narrow_decoder_state(state, src, cfg.decoder_width)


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
        raise InputError(f"loss_weights must be three finite numbers >= 0, not all 0, got {loss_weights}")
    cfg, net_cfg = cfg or TrainConfig(), net_cfg or MECNetConfig()
    crops, aug = crops or CropSetConfig(crop=net_cfg.crop), aug or AugmentConfig()
    if vote_point is not None:
        crops = replace(crops, vote_point=vote_point)
    datasets = as_datasets(dataset)
    part, model_hash, parts = training_part(datasets, part)
    if crops.crop != net_cfg.crop:
        raise InputError(f"crop size of the data ({crops.crop}) and of the network ({net_cfg.crop}) differ")
    train_sets, val_sets = [], []
    for d in datasets:
        tr, va = split_scenes(len(list_scenes(d)))
        train_sets.append(build_crop_set(d, crops, tr, cache=cache, progress=cfg.progress))
        val_sets.append(build_crop_set(d, crops, va, cache=cache, progress=cfg.progress) if va else train_sets[-1])
    train_set, val_set = concat_crop_sets(train_sets), concat_crop_sets(val_sets)
    log.info("MEC-Net: %d training crops, %d held-out crops (%s)", len(train_set), len(val_set), ", ".join(parts))
    torch.manual_seed(cfg.seed)  # the initial weights: the same seed trains the same network
    model = MECNet(net_cfg)
    meta = {"kind": "mecnet", "part": part, "model_hash": model_hash, "parts": parts, "arch": arch_dict(net_cfg),
            "edge_dense_radius_px": float(crops.dense_radius_px), "loss_weights": list(lw),
            "vote_point": crops.vote_point, "box_jitter": float(crops.box_jitter)}
    if init is not None:
        model.load_state_dict(initial_state(init, "mecnet", meta["arch"], fresh=model.state_dict(),
                                            adapt=lambda st, a: _narrowed(st, a, net_cfg)))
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

    ck = load_file(checkpoint)
    if ck.get("kind") != "mecnet":
        raise InputError(f"{checkpoint}: not a MEC-Net checkpoint")
    trained_on = ck.get("parts") or [ck["part"]]
    datasets = as_datasets(dataset)
    if not datasets:
        raise InputError("no dataset given to calibrate on")
    for d in datasets:
        ds_part, _ = dataset_part(d)
        if ds_part is not None and ds_part not in trained_on:
            raise InputError(f"{d} holds part {ds_part!r}, the checkpoint {checkpoint} was trained on "
                             f"{', '.join(trained_on)}")
    model = build_network("mecnet", ck["arch"], ck["state"], str(checkpoint))
    crops = CropSetConfig(crop=model.cfg.crop, vote_point=ck.get("vote_point", MISSING_KEY_DEFAULTS["vote_point"]),
                          box_jitter=ck.get("box_jitter", MISSING_KEY_DEFAULTS["box_jitter"]))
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
