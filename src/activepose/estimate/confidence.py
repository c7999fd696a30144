"""Which estimates to trust: a filter against false estimates (wrong pairings of identical parts, "ghosts").

Four signals an estimate carries. *Support*, views with the part over views that should have seen it: a wrong
pairing is seen only where it was made. *Fit*, the multi-view edge alignment's cost, relative to the bin's
other estimates: a wrong pairing's pose fits its views' edges worse than the bin's typical part (the cost's
scale differs between parts, the ratio to the bin's median much less). *Room*, given the part's volume: a ghost
is placed where real parts are, so it shares space with a better-fitting estimate
(:mod:`~activepose.estimate.collision`). *Spread*, the translation's 1-σ relative to the bin's other estimates:
a wrong pairing's rays meet badly, or it rests on fewer or closer views than the parts around it.
"""

from __future__ import annotations

import numpy as np

from activepose.errors import InputError

from .collision import MAX_OVERLAP, PartVolume, fit_rank, suppress_interpenetrating

__all__ = ["MIN_SUPPORT", "MAX_FIT_RATIO", "MAX_SIGMA_RATIO", "confident"]

MIN_SUPPORT = 0.5
"""Support below which an estimate is most often a wrong pairing."""
MAX_FIT_RATIO = 1.3
"""Alignment cost, over the median of the bin's estimates, above which an estimate is most often false."""
MAX_SIGMA_RATIO = 2.0
"""Translation 1-σ (the largest axis of ``cov_t``), over the median of the bin's estimates, above which an
estimate is more often wrong than the bin's others."""


def confident(objects, min_support: float | None = MIN_SUPPORT, max_fit_ratio: float | None = MAX_FIT_RATIO,
              volume: PartVolume | None = None, max_overlap: float = MAX_OVERLAP,
              max_sigma_ratio: float | None = MAX_SIGMA_RATIO) -> np.ndarray:
    """``(E,)`` bool for ``objects`` (:class:`~activepose.estimate.ObjectEstimate` or anything with ``support``
    and ``alignment_cost``, ``cov_t`` unless ``max_sigma_ratio`` is ``None``, ``T_w_o`` when ``volume`` is
    given): ``support >= min_support``, ``alignment_cost <= max_fit_ratio ×`` the median cost of ``objects``
    and the translation's largest 1-σ ``<= max_sigma_ratio ×`` its median over ``objects``. ``None`` turns a
    test off; estimates without a cost (not refined) pass the fit test, and every estimate passes a ratio test
    when fewer than three have the value (no median to speak of).

    With the part's ``volume``, also no more than ``max_overlap`` of the volume shared with an estimate that
    fits better (lower cost; no cost ranks last; then higher support): :func:`~activepose.estimate.collision.
    suppress_interpenetrating` over all ``objects``, confident or not, as each takes up room."""
    if min_support is not None and not 0.0 <= min_support <= 1.0:  # also refuses NaN
        raise InputError(f"min_support must be in [0, 1], got {min_support}")
    if max_fit_ratio is not None and not max_fit_ratio > 0.0:
        raise InputError(f"max_fit_ratio must be > 0, got {max_fit_ratio}")
    if max_sigma_ratio is not None and not max_sigma_ratio > 0.0:
        raise InputError(f"max_sigma_ratio must be > 0, got {max_sigma_ratio}")
    if not 0.0 <= max_overlap <= 1.0:
        raise InputError(f"max_overlap must be in [0, 1], got {max_overlap}")
    objects = list(objects)
    keep = np.ones(len(objects), dtype=bool)
    if min_support is not None:
        keep &= np.array([o.support >= min_support for o in objects], dtype=bool)
    if max_fit_ratio is not None:
        keep &= _within_ratio(np.array([o.alignment_cost for o in objects], dtype=float), max_fit_ratio)
    if max_sigma_ratio is not None and objects:
        cov = np.stack([np.asarray(o.cov_t, dtype=float).reshape(3, 3) for o in objects])
        bad = ~np.isfinite(cov).all(axis=(1, 2))
        cov[bad] = np.eye(3)
        sigma = np.sqrt(np.linalg.eigvalsh(cov)[:, -1].clip(min=0.0))
        sigma[bad] = np.nan
        keep &= _within_ratio(sigma, max_sigma_ratio)
    if volume is not None and len(objects) > 1:
        rank = fit_rank([o.alignment_cost for o in objects], [o.support for o in objects])
        keep &= suppress_interpenetrating(np.stack([o.T_w_o for o in objects]), rank, volume, max_overlap)
    return keep


def _within_ratio(x: np.ndarray, ratio: float) -> np.ndarray:
    """``x <= ratio ×`` the median of the finite ``x``; a non-finite ``x`` passes, and so does every one when
    fewer than three are finite."""
    has = np.isfinite(x)
    if has.sum() < 3:
        return np.ones(len(x), dtype=bool)
    return ~has | (x <= ratio * np.median(x[has]))
