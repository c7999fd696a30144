"""Which torch device the networks run on: ``cpu`` (the default everywhere), ``cuda`` or ``auto``.

``cuda`` on a machine without CUDA is an error, not a quiet fallback to the CPU: a user who asks for the GPU
wants to know it is not there. ``auto`` is the one that falls back, and it logs which device it chose and why.
Torch is imported on the first call, not at import: the CLI's ``--help`` reads :data:`DEVICES`.
"""

from __future__ import annotations

import logging
import re
from typing import TYPE_CHECKING

from activepose.errors import InputError

if TYPE_CHECKING:
    import torch

__all__ = ["DEVICES", "resolve_device"]

log = logging.getLogger(__name__)

DEVICES = ("auto", "cpu", "cuda")
"""The device names of the CLI's ``--device`` and of the library's ``device`` arguments (the library also takes
``cuda:N``, the N-th GPU, and a ``torch.device``)."""

_CUDA = re.compile(r"cuda(?::(\d+))?")


def _no_cuda(torch) -> str:
    if torch.version.cuda is None:
        return f"torch {torch.__version__} is a CPU-only build"
    return f"torch {torch.__version__} is built for CUDA {torch.version.cuda} but finds no GPU"


def resolve_device(device: str | torch.device = "cpu", name: str = "device") -> torch.device:
    """The ``torch.device`` of a device name: ``"cpu"``; ``"cuda"`` or ``"cuda:N"`` where CUDA (and that GPU) is
    available; ``"auto"``: CUDA where available, else the CPU (logged at INFO either way).

    ``name``: the argument in error messages (``"--device"`` for the CLI). Raises
    :class:`~activepose.errors.InputError` for ``cuda`` without CUDA (suggesting ``cpu`` or ``auto``), a GPU index
    the machine does not have, and any other name.
    """
    import torch

    if isinstance(device, torch.device):
        text = str(device)
    elif isinstance(device, str):
        text = device.strip().lower()
    else:
        raise InputError(f"{name}: expected one of {', '.join(DEVICES)}, got {device!r}")
    if text == "cpu":
        return torch.device("cpu")
    if text == "auto":
        if torch.cuda.is_available():
            log.info("%s auto: cuda (CUDA is available)", name)
            return torch.device("cuda")
        log.info("%s auto: cpu (no CUDA: %s)", name, _no_cuda(torch))
        return torch.device("cpu")
    m = _CUDA.fullmatch(text)
    if m is None:
        raise InputError(f"{name} {device!r}: expected one of {', '.join(DEVICES)} (or cuda:N)")
    if not torch.cuda.is_available():
        raise InputError(f"{name} {text}: CUDA is not available on this machine ({_no_cuda(torch)}); "
                         f"use {name} cpu, or {name} auto to fall back to the CPU")
    if m.group(1) is not None:
        n, have = int(m.group(1)), torch.cuda.device_count()
        if n >= have:
            raise InputError(f"{name} {text}: this machine has {have} CUDA device{'s' * (have != 1)} "
                             f"(cuda:0 to cuda:{have - 1})")
        return torch.device("cuda", n)
    return torch.device("cuda")
