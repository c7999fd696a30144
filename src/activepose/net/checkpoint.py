"""Weights files: both networks of a part in one file, exported from two training checkpoints
(:mod:`activepose.nn.checkpoint`), rebuilt with checks, and the file a part loads by default.

A *weights* file (what ships in
``activepose/net/weights/``: ``<part>.pt`` for one part, or files trained on several parts: ``builtin.pt``,
the six built-in parts, ``generic.pt``, for any other part; :func:`default_weights` picks) holds both
networks packed (int8 convolutions, see :func:`~activepose.nn.checkpoint.pack_state`), gzipped, their
architectures, the part(s) and the Σ_u calibration, and nothing to resume training with.
"""

from __future__ import annotations

import os
from pathlib import Path

from activepose.errors import InputError

from ..detect.centernet import CenterNet, CenterNetConfig
from ..nn.checkpoint import FORMAT, atomic_save, load_file, pack_state, unpack_state
from ..nn.datasets import GENERIC_PART
from ..nn.resnet import ResNetConfig
from .mecnet import MECNet, MECNetConfig

__all__ = ["mecnet_config_from_arch", "mecnet_from_arch", "detector_from_arch", "export_weights", "build_network",
           "load_checked_state", "shipped_weights", "default_weights"]


def _resnet(d: dict) -> ResNetConfig:
    return ResNetConfig(width=int(d["width"]), layers=tuple(int(v) for v in d["layers"]))


def mecnet_config_from_arch(arch: dict) -> MECNetConfig:
    """The :class:`MECNetConfig` of an architecture dict (:func:`~activepose.nn.checkpoint.arch_dict`)."""
    return MECNetConfig(encoder=_resnet(arch["encoder"]), decoder_width=int(arch["decoder_width"]),
                        crop=int(arch["crop"]), full_res=bool(arch.get("full_res", False)))


def mecnet_from_arch(arch: dict) -> MECNet:
    return MECNet(mecnet_config_from_arch(arch))


def detector_from_arch(arch: dict) -> CenterNet:
    return CenterNet(CenterNetConfig(encoder=_resnet(arch["encoder"]), head_width=int(arch["head_width"]),
                                     image_size=tuple(int(v) for v in arch["image_size"]),
                                     input_scale=float(arch["input_scale"])))


def build_network(kind: str, arch: dict, state: dict, source: str = "checkpoint"):
    """Network of ``kind`` from its architecture dict and state; InputError on any mismatch, a tensor of another
    dtype or a NaN or infinite weight."""
    try:
        net = {"mecnet": mecnet_from_arch, "detector": detector_from_arch}[kind](arch)
    except KeyError as e:
        raise InputError(f"{source}: bad {kind} architecture entry (missing {e})") from None
    except (TypeError, ValueError, AttributeError) as e:
        raise InputError(f"{source}: bad {kind} architecture entry ({e})") from None
    return load_checked_state(net, kind, state, source)


def load_checked_state(net, kind: str, state: dict, source: str = "checkpoint"):
    """``net`` (a freshly built ``torch.nn.Module``) in eval mode with ``state`` (packed or plain) loaded, strictly;
    InputError naming ``source`` on a tensor of another dtype, a packed tensor that does not unpack, a NaN or
    infinite weight or a state that does not fit the network."""
    import torch

    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise InputError(f"{source}: the {kind} state is not a table of tensors")
    for k, v in state.items():
        if (k.endswith(".__scale") and not v.is_floating_point()) or (k.endswith(".__q8") and v.dtype != torch.int8):
            raise InputError(f"{source}: {kind} tensor {k} is {v.dtype}, packed weights are int8 with float scales")
    try:
        state = unpack_state(state)
    except (KeyError, RuntimeError, TypeError) as e:
        raise InputError(f"{source}: {kind} weights are damaged (a packed tensor does not unpack: {e})") from None
    own = net.state_dict()
    for k, v in state.items():
        if k in own and own[k].is_floating_point() != v.is_floating_point():
            raise InputError(f"{source}: {kind} tensor {k} is {v.dtype}, the network's is {own[k].dtype}")
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise InputError(f"{source}: {kind} tensor {k} holds NaN or infinite weights")
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as e:
        first = str(e).splitlines()[0]
        raise InputError(f"{source}: {kind} weights do not fit the architecture they declare ({first})") from None
    return net.eval()


def export_weights(detector_ckpt: str | os.PathLike, mecnet_ckpt: str | os.PathLike, out: str | os.PathLike) -> dict:
    """Write a shipped weights file from two training checkpoints (packed, gzipped).

    ``detector_ckpt`` may be a weights file: its detector is kept (MEC-Net alone was fine-tuned). The detector
    must have been trained on every part MEC-Net was (the same ones, or more: a detector of several parts serves
    a MEC-Net fine-tuned on some of them); the file is then for MEC-Net's part(s).
    """
    det, mec = load_file(detector_ckpt), load_file(mecnet_ckpt)
    det_summary = None
    if det.get("kind") == "weights" and "detector" in det:
        det_summary = det.get("train", {}).get("detector", {})
        det = {"kind": "detector", "part": det["part"], "parts": det.get("parts", [det["part"]]),
               "model_hash": det.get("model_hash"), "arch": det["detector"]["arch"],
               "state": unpack_state(det["detector"]["state"])}
    if det.get("kind") != "detector" or mec.get("kind") != "mecnet":
        raise InputError("export_weights needs a detector checkpoint and a mecnet checkpoint")
    det_parts, mec_parts = det.get("parts", [det["part"]]), mec.get("parts", [mec["part"]])
    same = det["part"] == mec["part"] and det.get("model_hash") == mec.get("model_hash") and det_parts == mec_parts
    if not same and not (det["part"] == GENERIC_PART and set(mec_parts) <= set(det_parts)):
        raise InputError(f"checkpoints were trained on different parts: detector {det['part']} {det_parts}, "
                         f"MEC-Net {mec['part']} {mec_parts} (the detector must have seen every part MEC-Net saw)")
    if "cov_scale" not in mec:  # exported as 1.0 it would make every Σ_u ~100x over-confident
        raise InputError(f"{mecnet_ckpt}: MEC-Net checkpoint without a Σ_u calibration (its training stopped "
                         "before calibrating): run `activepose train --net calibrate` with the same --data "
                         "and --out first")
    w = {"format": FORMAT, "kind": "weights", "part": mec["part"], "model_hash": mec.get("model_hash"),
         "parts": list(mec_parts),
         "detector": {"arch": det["arch"], "state": pack_state(det["state"])},
         "mecnet": {"arch": mec["arch"], "state": pack_state(mec["state"]),
                    "cov_scale": float(mec["cov_scale"]),
                    "edge_dense_radius_px": float(mec.get("edge_dense_radius_px", 0.0)),
                    "vote_point": str(mec.get("vote_point", "origin"))},
         "train": {"detector": _summary(det) if det_summary is None else det_summary, "mecnet": _summary(mec)}}
    atomic_save(w, out, compress=True)
    return w


def _summary(ck: dict) -> dict:
    """What a weights file keeps of a checkpoint's training record (not the loss history)."""
    prog = ck.get("progress", {})
    last = prog.get("history", [{}])[-1] if prog.get("history") else {}
    return {k: v for k, v in {"steps": prog.get("steps"), "elapsed_s": prog.get("elapsed_s"),
                              "held_out": prog.get("held_out"), "last": last, "init": ck.get("init")}.items()
            if v is not None}


def shipped_weights(part: str) -> Path:
    """Path of the weights shipped in the package for a built-in part (may not exist)."""
    return Path(__file__).parent / "weights" / f"{part}.pt"


def _shipped_parts() -> dict[Path, tuple[str, ...]]:
    """Each shipped weights file but ``generic.pt`` and ``<part>.pt`` files -> the parts it was trained on."""
    out = {}
    for path in sorted((Path(__file__).parent / "weights").glob("*.pt")):
        if path.stem == GENERIC_PART:
            continue
        w = load_file(path)
        if w.get("part") == GENERIC_PART:
            out[path] = tuple(w.get("parts") or ())
    return out


_SHIPPED_PARTS: dict | None = None


def default_weights(part: str) -> Path:
    """The weights loaded for ``part`` when none are given: its own shipped ones (``<part>.pt``), else a
    shipped file trained on several parts that include it (``builtin.pt``: the six built-in parts),
    else the shipped generic ones (``generic.pt``: broader, for parts no network saw), else the path its
    own would have (which does not exist)."""
    global _SHIPPED_PARTS
    own = shipped_weights(part)
    if own.exists():
        return own
    if _SHIPPED_PARTS is None:
        _SHIPPED_PARTS = _shipped_parts()
    for path, parts in _SHIPPED_PARTS.items():
        if part in parts and path.exists():
            return path
    generic = shipped_weights(GENERIC_PART)
    return generic if generic.exists() else own


