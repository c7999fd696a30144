"""Training of the PVNet baseline's network (:mod:`activepose.baselines.pvnet`) and its held-out measures.

The training is MEC-Net's, for the paper's fair comparison: the same crops of the same ``activepose synth``
datasets (:func:`~activepose.net.data.build_crop_set`, 10 % of the scenes held out by
:func:`~activepose.nn.train.split_scenes`), the same augmentation and sampler, the same loop
(:func:`~activepose.nn.train.fit`: wall-clock budget, cosine LR, checkpoints, resume), started from the shipped
MEC-Net's encoder and decoder. The targets are unit vectors from every mask pixel to each keypoint's image,
projected from the crop's pose (:func:`~activepose.net.data.project_to_crop` and
:func:`~activepose.net.data.field_targets`, which give MEC-Net's centre field too).

* :func:`train_pvnet`: a run folder with ``pvnet.pt`` (the checkpoint) and ``crop_cache/``;
* :func:`init_from_mecnet`: a PVNet network started from a MEC-Net state;
* :func:`evaluate_keypoint_crops`: per-keypoint pixel errors of the voted keypoints on held-out crops.

Single-view poses of held-out views against the ground truth ((5 mm, 10°), ADD*): ``benchmarks/bench_pvnet.py``
(it needs the pipeline's front-end measurement type, which the baselines do not import).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import torch

from activepose.errors import InputError
from activepose.net.checkpoint import mecnet_config_from_arch, shipped_weights
from activepose.net.data import (
    AugmentConfig,
    CropSet,
    CropSetConfig,
    build_crop_set,
    project_to_crop,
    to_input,
)
from activepose.net.mecnet import MECNetConfig
from activepose.net.train import _crop_sampler
from activepose.net.voting import VoteConfig
from activepose.nn.checkpoint import atomic_save, initial_state, load_file, network_arch, unpack_state
from activepose.nn.datasets import training_part
from activepose.nn.precision import bf16_is_native
from activepose.nn.train import TrainConfig, fit, split_scenes

from .pvnet import (
    PVNET_CHECKPOINT,
    PVNetNetwork,
    pvnet_arch,
    pvnet_keypoints,
    pvnet_loss,
    vote_keypoints,
)

__all__ = ["dataset_model", "evaluate_keypoint_crops", "init_from_mecnet", "train_pvnet"]

log = logging.getLogger(__name__)

CHECKPOINT_NAME = "pvnet.pt"
"""The training checkpoint's name in a run folder."""


def dataset_model(dataset: str | os.PathLike):
    """The part of an ``activepose synth`` dataset, from its ``models/obj_*.ply`` (one part, mm) and
    ``models_info.json``: an :class:`~activepose.objects.ObjectModel`."""
    from activepose.objects import ObjectModel

    plys = sorted((Path(dataset) / "models").glob("obj_*.ply"))
    if len(plys) != 1:
        raise InputError(f"{dataset}: PVNet trains on a dataset of one part, found {len(plys)} models/obj_*.ply")
    return ObjectModel.from_file(plys[0], units="mm")


def init_from_mecnet(net: PVNetNetwork, state: dict) -> list[str]:
    """Copy a MEC-Net ``state`` into ``net`` where it fits; returns the names not copied whole.

    Every tensor of the same name and shape (the encoder and the decoder) is copied; the 1×1 head's rows come
    from MEC-Net's matching ones: the mask logit from its mask's, each keypoint's field from its centre field
    (every keypoint lies on the part, so "point into the part" starts far closer than random)."""
    state = unpack_state(state)
    own = net.state_dict()
    partial = []
    for k, v in own.items():
        src = state.get(k)
        if src is not None and src.shape == v.shape:
            own[k] = src.clone()
        elif k in ("head.weight", "head.bias") and src is not None and src.shape[0] == 4 \
                and src.shape[1:] == v.shape[1:]:
            rows = [0] + [2, 3] * net.points  # mask, then (x, y) of the centre field for every keypoint
            own[k] = src[rows].clone()
            partial.append(k)
        else:
            partial.append(k)
    net.load_state_dict(own)
    return partial


def _keypoint_targets(cs: CropSet, keypoints_o: np.ndarray, S: int) -> np.ndarray:
    """``(N, P, 2)`` float32 crop pixels of the keypoints in every crop of ``cs``."""
    return project_to_crop(keypoints_o, cs.T_c_o, cs.K, cs.window, S).astype(np.float32)


def train_pvnet(dataset: str | os.PathLike, run_dir: str | os.PathLike, minutes: float = 20.0,
                max_steps: int | None = None, resume: bool = False, init: str | os.PathLike | None = "builtin",
                n_keypoints: int = 8, batch: int = 32, threads: int = 1, device: str = "cpu", seed: int = 0,
                loss_weights: tuple[float, float] = (1.0, 1.0), aug: AugmentConfig | None = None,
                progress: bool = True) -> dict:
    """Train PVNet on the crops of one ``activepose synth`` dataset (one part); returns the progress dict with
    the held-out keypoint errors (:func:`evaluate_keypoint_crops`) under ``held_out``.

    ``run_dir``: gets ``pvnet.pt`` (checkpoint, resumable) and ``crop_cache/``. ``minutes`` / ``max_steps``: the
    budget (:class:`~activepose.nn.train.TrainConfig`; the cosine LR follows it). ``resume``: continue the run's
    checkpoint (same part, keypoints, architecture and loss weights). ``init``: a MEC-Net weights file or
    checkpoint, or a shipped weights name (``"builtin"``), whose encoder and decoder start the network
    (:func:`init_from_mecnet`; its architecture is used); ``None``: random. ``n_keypoints``: farthest-point
    keypoints besides the centre. ``batch``, ``threads``, ``device``, ``seed``: as ``TrainConfig``'s (MEC-Net's
    batch; 1 thread by default, the machine is shared). ``loss_weights``: ``(mask, field)``.
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    ck_path = run_dir / CHECKPOINT_NAME
    lw = tuple(float(x) for x in loss_weights)
    if len(lw) != 2 or not all(np.isfinite(x) and x >= 0 for x in lw) or not any(lw):
        raise InputError(f"loss_weights must be two finite numbers >= 0, not both 0, got {loss_weights}")
    cfg = TrainConfig(minutes=minutes, max_steps=max_steps, batch=batch, threads=threads, device=device, seed=seed,
                      progress=progress)
    torch.set_num_threads(threads)
    part, model_hash, _ = training_part([dataset])
    model = dataset_model(dataset)
    if model.is_symmetric:
        log.warning("%s is symmetric: PVNet's keypoints are ambiguous under its symmetries", model.name)
    keypoints = pvnet_keypoints(model, n_keypoints)
    mec_state, net_cfg = None, MECNetConfig()
    resuming = resume and ck_path.exists()
    if resuming:  # the run's own architecture (its start's), checked again by fit()
        have = load_file(ck_path)
        if have.get("kind") != PVNET_CHECKPOINT or not isinstance(have.get("arch"), dict):
            raise InputError(f"{ck_path}: cannot resume, not a PVNet training checkpoint")
        net_cfg = mecnet_config_from_arch(have["arch"])
        kp_have = np.asarray(have.get("keypoints_o", []), float)
        if kp_have.shape != keypoints.shape or not np.allclose(kp_have, keypoints, atol=1e-9):
            raise InputError(f"{ck_path}: cannot resume, its keypoints differ from this part's")
    elif init is not None:
        path = Path(init)
        if not path.exists():
            if not shipped_weights(str(init)).exists():
                raise InputError(f"init {init}: no such weights file, nor shipped weights of that name")
            path = shipped_weights(str(init))
        ck = load_file(path)
        arch = network_arch(ck, "mecnet")
        if arch is None:
            raise InputError(f"{path}: no MEC-Net network to start from")
        net_cfg = mecnet_config_from_arch(arch)
        mec_state = initial_state(path, "mecnet", arch)
        init = str(path)
    arch = pvnet_arch(net_cfg, len(keypoints))
    crops = CropSetConfig(crop=net_cfg.crop)
    from activepose.data.bop import list_scenes

    tr, va = split_scenes(len(list_scenes(dataset)))
    cache = run_dir / "crop_cache"
    train_set = build_crop_set(dataset, crops, tr, cache=cache, progress=progress)
    val_set = build_crop_set(dataset, crops, va, cache=cache, progress=progress) if va else train_set
    log.info("PVNet: %d training crops, %d held-out crops of %s, %d keypoints", len(train_set), len(val_set), part,
             len(keypoints))
    torch.manual_seed(seed)
    net = PVNetNetwork(net_cfg, len(keypoints))
    meta = {"kind": PVNET_CHECKPOINT, "part": part, "model_hash": model_hash, "parts": [part], "arch": arch,
            "keypoints_o": keypoints.tolist(), "loss_weights": list(lw), "box_jitter": float(crops.box_jitter)}
    if resuming and have.get("init"):
        meta["init"] = have["init"]  # fit() writes meta anew: keep the record of the run's start
    if mec_state is not None:
        partial = init_from_mecnet(net, mec_state)
        meta["init"] = init
        log.info("PVNet started from %s (%s from its matching rows)", init, ", ".join(partial))
    S = net_cfg.crop
    sample = _crop_sampler(train_set, cfg.batch, aug or AugmentConfig(), S,
                           points=_keypoint_targets(train_set, keypoints, S))

    def loss_fn(out, t):
        mask, _edge, field = t
        return pvnet_loss(out, mask, field, weights=lw)

    torch.manual_seed(seed)
    prog = fit(net, sample, loss_fn, cfg, ck_path, meta, resume=resume)
    prog["held_out"] = evaluate_keypoint_crops(net, keypoints, val_set)
    log.info("PVNet held-out: mask IoU %.3f, keypoint error median %.2f px", prog["held_out"]["mask_iou"],
             prog["held_out"]["median_px"])
    ck = load_file(ck_path)
    ck["progress"] = prog
    atomic_save(ck, ck_path)
    return prog


def evaluate_keypoint_crops(net: PVNetNetwork, keypoints_o: np.ndarray, cs: CropSet, vote_cfg: VoteConfig | None = None,
                            chunk: int = 16, seed: int = 0) -> dict:
    """Voted keypoints of the crops ``cs`` against their true images, in image pixels: ``median_px`` (all
    keypoints), ``keypoint_median_px`` / ``keypoint_mean_px`` (per keypoint, centre last), ``p90_px``,
    ``valid_share`` (keypoints voted at all), ``mask_iou`` (mean), ``crops``."""
    net.eval()
    dev = next(net.parameters()).device
    S = net.cfg.crop
    target = _keypoint_targets(cs, keypoints_o, S)
    gen = torch.Generator(device=dev).manual_seed(seed)
    errs, valid, iou = [], [], []
    with torch.no_grad(), torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bf16_is_native(dev.type)):
        for i in range(0, len(cs), chunk):
            x = to_input(torch.from_numpy(cs.rgb[i:i + chunk])).to(dev).contiguous(memory_format=torch.channels_last)
            o = net(x)
            prob = torch.sigmoid(o.mask.float())
            uv, _, ok = vote_keypoints(prob, o.field.float(), vote_cfg or VoteConfig(), gen)
            scale = cs.window[i:i + chunk, 2].astype(np.float64) / S  # image pixels per crop pixel
            errs.append(np.linalg.norm(uv - target[i:i + chunk], axis=-1) * scale[:, None])
            valid.append(ok)
            pm = prob.cpu().numpy() > 0.5
            m = cs.mask[i:i + chunk]
            iou.append((pm & m).sum((1, 2)) / np.maximum((pm | m).sum((1, 2)), 1))
    e, ok = np.concatenate(errs), np.concatenate(valid)
    e_ok = np.where(ok, e, np.nan)
    return {"crops": int(len(cs)), "mask_iou": float(np.mean(np.concatenate(iou))),
            "median_px": float(np.nanmedian(e_ok)), "p90_px": float(np.nanquantile(e_ok, 0.9)),
            "keypoint_median_px": np.nanmedian(e_ok, axis=0).round(3).tolist(),
            "keypoint_mean_px": np.nanmean(e_ok, axis=0).round(3).tolist(),
            "valid_share": float(ok.mean())}

