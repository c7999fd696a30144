"""Checkpoints and shipped weights: what a file holds, and the checks made when loading one.

A training checkpoint holds one network (``kind`` "mecnet" or "detector"), its architecture as a
plain dict, the part it was trained for, optimiser state and progress. A *weights* file (what ships in
``activepose/net/weights/``: ``<part>.pt`` for one part, or files trained on several parts: ``builtin.pt``,
the six built-in parts, ``generic.pt``, for any other part; :func:`default_weights` picks) holds both
networks packed (int8 convolutions, see :func:`pack_state`), gzipped, their architectures, the part(s)
and the Σ_u calibration, and nothing to resume training with.
"""

from __future__ import annotations

import gzip
import io
import os
import re
import tempfile
from dataclasses import asdict
from pathlib import Path

import torch

from .mecnet import MECNet, MECNetConfig
from .resnet import ResNetConfig

__all__ = ["FORMAT", "atomic_save", "load_file", "mecnet_from_arch", "detector_from_arch", "export_weights",
           "build_network", "shipped_weights", "arch_dict",
           "pack_state", "unpack_state", "initial_state", "default_weights"]

FORMAT = "activepose-net/1"


def atomic_save(obj, path: str | os.PathLike, compress: bool = False) -> None:
    """``torch.save`` through a temporary file and an atomic rename (an interrupted save keeps the old file).

    ``compress``: gzip the file (shipped weights: the int8 tensors shrink by ~13 %, which keeps two
    weights files in the package under 10 MB); :func:`load_file` reads both forms.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    os.close(fd)
    try:
        if compress:
            buf = io.BytesIO()
            torch.save(obj, buf)
            # mtime=0: the same weights give the same bytes.
            Path(tmp).write_bytes(gzip.compress(buf.getvalue(), compresslevel=9, mtime=0))
        else:
            torch.save(obj, tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_file(path: str | os.PathLike) -> dict:
    """Read a checkpoint or weights file of this project; ValueError if it is something else."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such weights file")
    try:
        with open(path, "rb") as f:
            gz = f.read(2) == b"\x1f\x8b"
        src = io.BytesIO(gzip.decompress(path.read_bytes())) if gz else path
        obj = torch.load(src, map_location="cpu", weights_only=True)
    except Exception as e:  # a truncated or foreign file: say so, not a pickle traceback
        raise ValueError(f"{path}: not a readable torch file ({type(e).__name__}: {e})") from None
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise ValueError(f"{path}: not an activepose network file (format {FORMAT!r} expected)")
    return obj


def _resnet(d: dict) -> ResNetConfig:
    return ResNetConfig(width=int(d["width"]), layers=tuple(int(v) for v in d["layers"]))


def mecnet_from_arch(arch: dict) -> MECNet:
    return MECNet(MECNetConfig(encoder=_resnet(arch["encoder"]), decoder_width=int(arch["decoder_width"]),
                               crop=int(arch["crop"]), full_res=bool(arch.get("full_res", False))))


def detector_from_arch(arch: dict):
    from ..detect.centernet import CenterNet, CenterNetConfig

    return CenterNet(CenterNetConfig(encoder=_resnet(arch["encoder"]), head_width=int(arch["head_width"]),
                                     image_size=tuple(int(v) for v in arch["image_size"]),
                                     input_scale=float(arch["input_scale"])))


def build_network(kind: str, arch: dict, state: dict, source: str = "checkpoint"):
    """Network of ``kind`` from its architecture dict and state; ValueError on any mismatch."""
    try:
        net = {"mecnet": mecnet_from_arch, "detector": detector_from_arch}[kind](arch)
    except KeyError as e:
        raise ValueError(f"{source}: bad {kind} architecture entry (missing {e})") from None
    state = unpack_state(state)
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as e:
        first = str(e).splitlines()[0]
        raise ValueError(f"{source}: {kind} weights do not fit the architecture they declare ({first})") from None
    return net.eval()


def initial_state(path: str | os.PathLike, kind: str, arch: dict, fresh: dict | None = None) -> dict:
    """State of the ``kind`` network in a weights file or training checkpoint, to start training from
    (fine-tuning); ValueError if it holds no such network or its architecture differs from ``arch``.

    ``fresh``: the state of the network being trained (its ``state_dict()``). With it, an ``arch`` whose
    encoder has more blocks per stage than the file's (and is otherwise the same) is allowed: the file's
    blocks fill their places and each added block keeps ``fresh``'s, which a new :class:`~.resnet.ResNetEncoder`
    initialises as the identity, so the deeper network starts as the file's network to the bit.
    """
    ck = load_file(path)
    if ck.get("kind") == "weights":
        if kind not in ck:
            raise ValueError(f"{path}: no {kind} network in this weights file")
        net_arch, state = ck[kind]["arch"], unpack_state(ck[kind]["state"])
    elif ck.get("kind") == kind:
        net_arch, state = ck["arch"], ck["state"]
    else:
        raise ValueError(f"{path}: a {ck.get('kind')} checkpoint, not a {kind} network or weights file")
    # The input scale resamples the images, not the weights: a detector may be fine-tuned at another one.
    def weights_arch(a, layers=None):
        a = {k: v for k, v in a.items() if k != "input_scale"}
        if layers is not None:
            a["encoder"] = {**a["encoder"], "layers": tuple(layers)}
        return a

    src_layers = [int(n) for n in net_arch.get("encoder", {}).get("layers", ())]
    dst_layers = [int(n) for n in arch.get("encoder", {}).get("layers", ())]
    if weights_arch(net_arch) == weights_arch(arch):
        return state
    deeper = (fresh is not None and len(src_layers) == len(dst_layers) == 4
              and all(d >= s for s, d in zip(src_layers, dst_layers, strict=True))
              and weights_arch(net_arch, dst_layers) == weights_arch(arch, dst_layers))
    if not deeper:
        raise ValueError(f"{path}: its {kind} architecture {net_arch} differs from the one trained {arch}"
                         + ("" if fresh is None else " (only a deeper encoder, the rest equal, can start from it)"))
    added = {k for k in fresh if k not in state}
    for k in added:
        m = re.search(r"(?:^|\.)stages\.(\d+)\.(\d+)\.", k)
        if m is None or int(m.group(2)) < src_layers[int(m.group(1))]:
            raise ValueError(f"{path}: {k} of the deeper {kind} is not in an added block")
    return {**state, **{k: fresh[k] for k in added}}


def export_weights(detector_ckpt: str | os.PathLike, mecnet_ckpt: str | os.PathLike, out: str | os.PathLike) -> dict:
    """Write a shipped weights file from two training checkpoints (packed, gzipped).

    The detector must have been trained on every part MEC-Net was (the same ones, or more: a detector
    of several parts serves a MEC-Net fine-tuned on some of them); the file is then for MEC-Net's part(s).
    """
    from .data import GENERIC_PART

    det, mec = load_file(detector_ckpt), load_file(mecnet_ckpt)
    if det.get("kind") != "detector" or mec.get("kind") != "mecnet":
        raise ValueError("export_weights needs a detector checkpoint and a mecnet checkpoint")
    det_parts, mec_parts = det.get("parts", [det["part"]]), mec.get("parts", [mec["part"]])
    same = det["part"] == mec["part"] and det.get("model_hash") == mec.get("model_hash") and det_parts == mec_parts
    if not same and not (det["part"] == GENERIC_PART and set(mec_parts) <= set(det_parts)):
        raise ValueError(f"checkpoints were trained on different parts: detector {det['part']} {det_parts}, "
                         f"MEC-Net {mec['part']} {mec_parts} (the detector must have seen every part MEC-Net saw)")
    if "cov_scale" not in mec:  # exported as 1.0 it would make every Σ_u ~100x over-confident
        raise ValueError(f"{mecnet_ckpt}: MEC-Net checkpoint without a Σ_u calibration (its training stopped "
                         "before calibrating): run `activepose train --net calibrate` with the same --data "
                         "and --out first")
    w = {"format": FORMAT, "kind": "weights", "part": mec["part"], "model_hash": mec.get("model_hash"),
         "parts": list(mec_parts),
         "detector": {"arch": det["arch"], "state": pack_state(det["state"])},
         "mecnet": {"arch": mec["arch"], "state": pack_state(mec["state"]),
                    "cov_scale": float(mec["cov_scale"]),
                    "edge_dense_radius_px": float(mec.get("edge_dense_radius_px", 0.0)),
                    "vote_point": str(mec.get("vote_point", "origin"))},
         "train": {"detector": _summary(det), "mecnet": _summary(mec)}}
    atomic_save(w, out, compress=True)
    return w


def _summary(ck: dict) -> dict:
    """What a weights file keeps of a checkpoint's training record (not the loss history)."""
    prog = ck.get("progress", {})
    last = prog.get("history", [{}])[-1] if prog.get("history") else {}
    return {k: v for k, v in {"steps": prog.get("steps"), "elapsed_s": prog.get("elapsed_s"),
                              "held_out": prog.get("held_out"), "last": last, "init": ck.get("init")}.items()
            if v is not None}


def pack_state(state: dict, min_numel: int = 4096) -> dict:
    """Compact state for shipping: conv/linear weights as int8 with one float16 scale per output
    channel (symmetric), the rest float16. Two networks fit in ~6 MB instead of ~11 MB in float16;
    per-channel int8 weights change the outputs far less than the training noise (the benchmark
    runs on the unpacked shipped weights)."""
    out = {}
    for k, v in state.items():
        if v.is_floating_point() and v.ndim >= 2 and v.numel() >= min_numel:
            flat = v.float().reshape(v.shape[0], -1)
            scale = (flat.abs().amax(1) / 127.0).clamp(min=1e-12)
            out[k + ".__q8"] = (flat / scale[:, None]).round().clamp(-127, 127).to(torch.int8).reshape(v.shape)
            out[k + ".__scale"] = scale.half()
        else:
            out[k] = v.half() if v.is_floating_point() else v
    return out


def unpack_state(state: dict) -> dict:
    """Inverse of :func:`pack_state` (float32 tensors); plain state dicts pass through."""
    out = {}
    for k, v in state.items():
        if k.endswith(".__scale"):
            continue
        if k.endswith(".__q8"):
            base = k[: -len(".__q8")]
            sc = state[base + ".__scale"].float()
            out[base] = v.float() * sc.reshape((-1,) + (1,) * (v.ndim - 1))
        else:
            out[k] = v.float() if v.is_floating_point() else v
    return out


def shipped_weights(part: str) -> Path:
    """Path of the weights shipped in the package for a built-in part (may not exist)."""
    return Path(__file__).parent / "weights" / f"{part}.pt"


def _shipped_parts() -> dict[Path, tuple[str, ...]]:
    """Each shipped weights file but ``generic.pt`` and ``<part>.pt`` files -> the parts it was trained on."""
    from .data import GENERIC_PART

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
    from .data import GENERIC_PART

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


def arch_dict(cfg) -> dict:
    """Plain dict of a frozen architecture config (stored in checkpoints, no pickled classes)."""
    return asdict(cfg)
