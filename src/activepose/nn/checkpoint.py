"""Network files of this project: the format tag, atomic saves, reading with checks, int8 packing for
shipping, and the state a training run starts from (fine-tuning).

A training checkpoint holds one network (``kind`` "mecnet" or "detector"), its architecture as a plain
dict, the part it was trained for, optimiser state and progress. Architectures are stored as dicts and
states as tensors, so files load with ``torch.load(weights_only=True)``: no pickled classes.
"""

from __future__ import annotations

import gzip
import io
import os
import re
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path

import torch

from activepose.errors import InputError

from ..io import atomic_path

__all__ = ["FORMAT", "MISSING_KEY_DEFAULTS", "atomic_save", "load_file", "arch_dict", "network_arch", "pack_state",
           "unpack_state", "initial_state"]

FORMAT = "activepose-net/1"

MISSING_KEY_DEFAULTS = {"loss_weights": [1.0, 1.0, 1.0], "vote_point": "origin", "box_jitter": 0.06}
"""What a checkpoint written before a key existed had for it (so such checkpoints still resume)."""


def atomic_save(obj, path: str | os.PathLike, compress: bool = False) -> None:
    """``torch.save`` through a temporary file and an atomic rename (an interrupted save keeps the old file).

    ``compress``: gzip the file (shipped weights: keeps the package small); :func:`load_file` reads both
    forms.
    """
    with atomic_path(path) as tmp:
        if compress:
            buf = io.BytesIO()
            torch.save(obj, buf)
            # mtime=0: the same weights give the same bytes.
            tmp.write_bytes(gzip.compress(buf.getvalue(), compresslevel=9, mtime=0))
        else:
            torch.save(obj, tmp)


def load_file(path: str | os.PathLike) -> dict:
    """Read a checkpoint or weights file of this project; InputError if it is something else."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such weights file")
    try:
        with open(path, "rb") as f:
            gz = f.read(2) == b"\x1f\x8b"
        src = io.BytesIO(gzip.decompress(path.read_bytes())) if gz else path
        obj = torch.load(src, map_location="cpu", weights_only=True)
    except Exception as e:  # a truncated or foreign file: say so, not a pickle traceback
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        raise InputError(f"{path}: not a readable torch file ({type(e).__name__}: {first})") from None
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise InputError(f"{path}: not an activepose network file (format {FORMAT!r} expected)")
    return obj


def initial_state(path: str | os.PathLike, kind: str, arch: dict, fresh: dict | None = None,
                  adapt: Callable[[dict, dict], dict | None] | None = None) -> dict:
    """State of the ``kind`` network in a weights file or training checkpoint, to start training from
    (fine-tuning); InputError if it holds no such network or its architecture differs from ``arch``.

    ``fresh``: the state of the network being trained (its ``state_dict()``). With it, an ``arch`` whose
    encoder has more blocks per stage than the file's (and is otherwise the same) is allowed: the file's
    blocks fill their places and each added block keeps ``fresh``'s, which a new
    :class:`~activepose.nn.resnet.ResNetEncoder` initialises as the identity, so the deeper network starts as
    the file's network to the bit.

    ``adapt(state, file_arch)``: the state for ``arch`` made from the file's of another architecture, or
    ``None`` where it cannot be (e.g. MEC-Net's decoder narrowed, :func:`~activepose.net.mecnet.narrow_decoder_state`).
    """
    ck = load_file(path)
    if ck.get("kind") == "weights":
        if kind not in ck:
            raise InputError(f"{path}: no {kind} network in this weights file")
        net_arch, state = ck[kind]["arch"], unpack_state(ck[kind]["state"])
    elif ck.get("kind") == kind:
        net_arch, state = ck["arch"], ck["state"]
    else:
        raise InputError(f"{path}: a {ck.get('kind')} checkpoint, not a {kind} network or weights file")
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
    adapted = None if adapt is None else adapt(state, net_arch)
    if adapted is not None:
        return adapted
    deeper = (fresh is not None and len(src_layers) == len(dst_layers) == 4
              and all(d >= s for s, d in zip(src_layers, dst_layers, strict=True))
              and weights_arch(net_arch, dst_layers) == weights_arch(arch, dst_layers))
    if not deeper:
        raise InputError(f"{path}: its {kind} architecture {net_arch} differs from the one trained {arch}"
                         + ("" if fresh is None else " (only a deeper encoder, the rest equal, can start from it)"))
    added = {k for k in fresh if k not in state}
    for k in added:
        m = re.search(r"(?:^|\.)stages\.(\d+)\.(\d+)\.", k)
        if m is None or int(m.group(2)) < src_layers[int(m.group(1))]:
            raise InputError(f"{path}: {k} of the deeper {kind} is not in an added block")
    return {**state, **{k: fresh[k] for k in added}}


def network_arch(ck: dict, kind: str) -> dict | None:
    """The architecture dict of the ``kind`` network in a loaded weights file or training checkpoint (``None``: it
    holds no such network)."""
    arch = ck.get(kind, {}).get("arch") if ck.get("kind") == "weights" else ck.get("arch") if ck.get("kind") == kind \
        else None
    return arch if isinstance(arch, dict) else None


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


def arch_dict(cfg) -> dict:
    """Plain dict of a frozen architecture config (stored in checkpoints, no pickled classes)."""
    return asdict(cfg)
