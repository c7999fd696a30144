"""Quantisation of edge orientations, shared by :mod:`.line2d` and its compiled kernels (:mod:`._compiled`)."""

from __future__ import annotations

__all__ = ["N_BINS"]

N_BINS = 8
"""Orientation bins over [0, π); bin b is centred on b·π/8."""
