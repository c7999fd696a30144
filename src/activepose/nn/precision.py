"""Which float precision the networks run in on a device.

bf16 autocast is 2–3× faster than fp32 where the hardware computes bf16 (CUDA, or a CPU with
AVX512-BF16 or AMX). On an AVX2-only CPU torch emulates it and it is many times *slower* than fp32,
so training and inference ask first.
"""

from __future__ import annotations

import torch

__all__ = ["bf16_is_native"]


def bf16_is_native(device: str | torch.device) -> bool:
    """Whether bf16 autocast speeds ``device`` up (``"cpu"``, ``"cuda"``, ``"cuda:N"`` or a ``torch.device``): a
    CUDA device that supports bf16, or a CPU with AVX512-BF16 or AMX (elsewhere torch emulates bf16, far slower
    than fp32)."""
    if torch.device(device).type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    probes = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    return any(bool(getattr(torch.cpu, name, lambda: False)()) for name in probes)
