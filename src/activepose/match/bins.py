"""Quantisation of edge orientations and LINE-MOD's responses, shared by :mod:`.line2d`, :mod:`.scoring` and their
compiled kernels (:mod:`._compiled`)."""

from __future__ import annotations

__all__ = ["N_BINS", "RESPONSE_EXACT", "RESPONSE_NEIGHBOUR"]

N_BINS = 8
"""Orientation bins over [0, π); bin b is centred on b·π/8."""

RESPONSE_EXACT = 4
"""LINE-MOD's lookup: a feature's response where the query holds its bin (a score's unit: a sum over F features
divided by 4 F)."""

RESPONSE_NEIGHBOUR = 1
"""... and where the query holds a neighbouring bin."""
