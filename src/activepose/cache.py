"""The on-disk cache of derived per-part files (convex decompositions, template banks)."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["cache_dir"]


def cache_dir(sub: str | None = None) -> Path:
    """``$ACTIVEPOSE_CACHE`` or ``~/.cache/activepose`` (created), or its subfolder ``sub``."""
    root = os.environ.get("ACTIVEPOSE_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "activepose")
    p = Path(root) / sub if sub else Path(root)
    p.mkdir(parents=True, exist_ok=True)
    return p
