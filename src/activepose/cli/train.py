"""``activepose train``: the detector and MEC-Net on synthetic datasets, CPU first, with checkpoints."""

from __future__ import annotations

import argparse
import logging
from dataclasses import replace
from pathlib import Path

from activepose.errors import InputError

from ._common import add_device, add_quiet, float_list, index, positive_float, positive_int, resolve_device

HELP = "train the detector and MEC-Net on a synthetic dataset (CPU-first)"
USAGE = "activepose train --data DIR [DIR ...] --out RUN [--init PT] [--export PT]\n       [options]"

log = logging.getLogger("activepose")


def _four_blocks(text: str) -> tuple[int, ...]:
    try:
        got = tuple(int(x) for x in text.split(","))
    except ValueError:
        got = ()
    if len(got) != 4 or min(got) < 1:
        raise argparse.ArgumentTypeError(f"expected four block counts >= 1 (e.g. 2,2,2,2), got {text!r}")
    return got


def _three_floats(text: str) -> tuple[float, float, float]:
    got = float_list(text)
    if len(got) != 3:
        raise argparse.ArgumentTypeError(f"expected three comma-separated numbers, got {text!r}")
    return got


def _box_jitter(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not 0.0 <= v <= 0.5:
        raise argparse.ArgumentTypeError(f"expected a share of the box size in [0, 0.5], got {text!r}")
    return v


def _crop(text: str) -> int:
    v = positive_int(text)
    if v % 32:
        raise argparse.ArgumentTypeError(f"expected a multiple of 32 (the detector's stride), got {text!r}")
    return v


def _decoder_width(path) -> int | None:
    """MEC-Net's decoder width in a weights file or MEC-Net checkpoint (None: no path, or no MEC-Net in it)."""
    from activepose.nn.checkpoint import load_file, network_arch

    if path is None or not Path(path).exists():
        return None
    arch = network_arch(load_file(path), "mecnet")  # a file that is not a network: load_file's InputError names it
    return None if arch is None else int(arch["decoder_width"])


def _kind(path) -> str | None:
    from activepose.nn.checkpoint import load_file

    return load_file(path).get("kind")


def add_arguments(p) -> None:
    from activepose.objects import VOTE_POINTS

    p.add_argument("--data", required=True, nargs="+", metavar="DIR",
                   help="datasets of `activepose synth`, 10%% of scenes held out (several parts: \"generic\")")
    p.add_argument("--out", required=True, metavar="RUN", help="folder for checkpoints and caches")
    p.add_argument("--part", metavar="NAME", help="part name (default: the dataset's)")
    p.add_argument("--net", choices=["both", "detector", "mecnet", "calibrate"], default="both", metavar="NET",
                   help="both (default), detector, mecnet; calibrate: refit MEC-Net's Σ_u")
    p.add_argument("--init", metavar="PT", help="fine-tune from a weights file or shipped ones (generic)")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoints in RUN")
    p.add_argument("--export", metavar="PT", help="write a weights file of both networks")
    p.add_argument("--detector-minutes", type=positive_float, default=20.0, metavar="MIN",
                   help="time budget (default 20)")
    p.add_argument("--mecnet-minutes", type=positive_float, default=35.0, metavar="MIN",
                   help="time budget (default 35)")
    p.add_argument("--detector-batch", type=positive_int, default=16, metavar="N", help="batch size (default 16)")
    p.add_argument("--mecnet-batch", type=positive_int, default=32, metavar="N", help="batch size (default 32)")
    p.add_argument("--detector-crop", type=_crop, metavar="PX", help="random windows, not frames (multiple of 32)")
    p.add_argument("--detector-scale", type=positive_float, default=0.5, metavar="S",
                   help="image scale it sees (default 0.5)")
    p.add_argument("--detector-width", type=positive_int, default=32, metavar="W",
                   help="ResNet width (default 32; --init's)")
    p.add_argument("--detector-layers", type=_four_blocks, default=(1, 1, 1, 1), metavar="A,B,C,D",
                   help="ResNet blocks per stage (default 1,1,1,1)")
    p.add_argument("--width", type=positive_int, default=32, metavar="W", help="MEC-Net's ResNet-18 width (default 32)")
    p.add_argument("--decoder-width", type=positive_int, metavar="W",
                   help="MEC-Net's decoder width (default --init's)")
    p.add_argument("--vote-point", choices=VOTE_POINTS, default="origin", metavar="P",
                   help=f"MEC-Net's vote point: {' or '.join(VOTE_POINTS)} (default origin)")
    p.add_argument("--mecnet-loss-weights", type=_three_floats, default=(1.0, 1.0, 1.0), metavar="M,E,F",
                   help="mask, edge, field loss weights (default 1,1,1)")
    p.add_argument("--box-jitter", type=_box_jitter, metavar="F",
                   help="box side offset std / box size")
    p.add_argument("--lr", type=positive_float, metavar="LR", help="peak AdamW learning rate")
    p.add_argument("--checkpoint-every", type=positive_float, default=120.0, metavar="S",
                   help="seconds between checkpoints (default 120)")
    p.add_argument("--max-steps", type=index, metavar="N", help="stop after N steps (0: --init as a checkpoint)")
    add_device(p)
    p.add_argument("--threads", type=positive_int, default=2, metavar="N", help="torch CPU threads (default 2)")
    p.add_argument("--seed", type=index, default=0, help="seed of the data order and the initial weights")
    add_quiet(p)


def run(args) -> int:
    # torch is imported here, not at the top: `activepose --help` must not need it.
    from activepose.detect import CenterNetConfig, train_detector
    from activepose.net import (
        CropSetConfig,
        MECNetConfig,
        ResNetConfig,
        TrainConfig,
        calibrate_checkpoint,
        export_weights,
        shipped_weights,
        train_mecnet,
    )

    device = resolve_device(args)  # --device cuda without CUDA: stop before RUN is made
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    common = dict(device=str(device), threads=args.threads, seed=args.seed, progress=not args.quiet,
                  max_steps=args.max_steps, checkpoint_every_s=args.checkpoint_every,
                  **({} if args.lr is None else {"lr": args.lr}))
    det_ck, mec_ck = out / "detector.pt", out / "mecnet.pt"
    data = args.data[0] if len(args.data) == 1 else args.data
    init = args.init
    if init and not Path(init).exists():
        if not shipped_weights(init).exists():
            raise InputError(f"--init {init}: no such weights file, nor shipped weights of that name")
        init = shipped_weights(init)
    if args.resume:  # a resume that finds nothing would silently start over
        wanted = {"detector": [det_ck], "mecnet": [mec_ck], "both": [det_ck, mec_ck]}.get(args.net, [])
        if wanted and not any(p.exists() for p in wanted):
            raise InputError(f"--resume: {out} holds no checkpoint to resume ({', '.join(p.name for p in wanted)}); "
                             "leave out --resume to start a run")
    if args.net in ("detector", "both"):
        cfg = TrainConfig(minutes=args.detector_minutes, batch=args.detector_batch, **common)
        det_cfg = CenterNetConfig(encoder=ResNetConfig(width=args.detector_width, layers=args.detector_layers),
                                  input_scale=args.detector_scale)
        got = train_detector(data, det_ck, cfg, det_cfg, part=args.part, resume=args.resume, init=init,
                             crop=args.detector_crop)
        log.info("detector: %d steps in %.1f min -> %s", got["steps"], got["elapsed_s"] / 60, det_ck)
    if args.net in ("mecnet", "both"):
        cfg = TrainConfig(minutes=args.mecnet_minutes, batch=args.mecnet_batch, **common)
        width = args.decoder_width or _decoder_width(mec_ck if args.resume else init) or 32
        net_cfg = MECNetConfig(encoder=ResNetConfig(width=args.width), decoder_width=width)
        crops = CropSetConfig(crop=net_cfg.crop)
        if args.box_jitter is not None:
            crops = replace(crops, box_jitter=args.box_jitter)
        got = train_mecnet(data, mec_ck, cfg, net_cfg, crops=crops, part=args.part, resume=args.resume,
                           cache=out / "crop_cache", init=init, loss_weights=args.mecnet_loss_weights,
                           vote_point=args.vote_point)
        log.info("MEC-Net: %d steps in %.1f min -> %s", got["steps"], got["elapsed_s"] / 60, mec_ck)
    if args.net == "calibrate":
        calibrate_checkpoint(args.data, mec_ck, cache=out / "crop_cache", progress=not args.quiet)
    if args.export:
        det_src = det_ck
        if not det_ck.exists() and args.net == "mecnet" and init is not None and _kind(init) == "weights":
            det_src = init  # MEC-Net alone fine-tuned from a weights file: its detector goes with it
            log.info("no %s: the detector of %s is exported", det_ck, init)
        export_weights(det_src, mec_ck, args.export)
        log.info("wrote weights %s (%.1f MB)", args.export, Path(args.export).stat().st_size / 1e6)
    return 0
