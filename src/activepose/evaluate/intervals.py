"""How sure an accuracy figure is: bootstrap intervals over scenes.

A pooled rate (successes over trials, summed over scenes) counts many trials per scene, but the
trials of one scene are not independent: parts hide one another, one bad view spoils the estimates
of several parts, one wrong association breaks two. So the unit resampled is the **scene** (a
cluster bootstrap), not the trial: on clustered outcomes an interval over trials is far too narrow
(it holds the true rate much less often than its nominal 95 %). Comparisons of two
runs on the same scenes (NBV against Random) resample the scenes jointly, so that what the two share
(a hard bin is hard for both) cancels.

Percentile intervals, ``n_boot`` resamples from a seeded generator: the same inputs give the same
interval. With few scenes (fewer than about 8) the percentile interval is too narrow; say how many
scenes an interval rests on (``RateInterval.scenes``) wherever it is shown.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from activepose.errors import InputError

__all__ = [
    "MIN_SCENES",
    "RateInterval",
    "bootstrap_rate",
    "bootstrap_difference",
    "bootstrap_mean_rate",
]


MIN_SCENES = 8
"""Fewest scenes on which an interval is taken to settle anything (:meth:`RateInterval.settles`)."""


@dataclass(frozen=True)
class RateInterval:
    """A pooled rate (or a difference of two) with its bootstrap interval; fractions, not percentages."""

    estimate: float
    """The pooled rate of the data themselves (NaN without trials)."""
    low: float
    """Lower end of the interval."""
    high: float
    """Upper end."""
    level: float
    """Coverage the interval aims at (0.95: the 2.5 and 97.5 percentiles of the resamples)."""
    scenes: int
    """Scenes resampled (with at least one trial)."""

    def excludes_zero(self) -> bool:
        """For a difference: the whole interval on one side of 0."""
        return bool(self.low > 0.0 or self.high < 0.0)

    def settles(self, min_scenes: int = MIN_SCENES) -> bool:
        """For a difference: it excludes 0 *and* rests on at least ``min_scenes`` scenes (with fewer, the
        percentile interval is too narrow to settle an order)."""
        return self.excludes_zero() and self.scenes >= min_scenes

    def format(self, signed: bool = False, bold_settled: bool = False) -> str:
        """``"93.1 [90.2, 95.6]"`` in percent (``signed``: ``"+2.1 [-0.4, +4.5]"``); ``"–"`` if undefined;
        ``bold_settled``: in markdown bold where :meth:`settles`."""
        if not np.isfinite(self.estimate):
            return "–"
        f = "{:+.1f}" if signed else "{:.1f}"
        text = f"{f.format(100 * self.estimate)} [{f.format(100 * self.low)}, {f.format(100 * self.high)}]"
        return f"**{text}**" if bold_settled and self.settles() else text


def _counts(successes, trials, name: str) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(successes, float)
    t = np.asarray(trials, float)
    if s.ndim != 1 or s.shape != t.shape:
        raise InputError(f"{name}: successes and trials must be 1-D of one length (one entry per scene), "
                         f"got shapes {s.shape} and {t.shape}")
    if not (np.all(np.isfinite(s)) and np.all(np.isfinite(t))):
        raise InputError(f"{name}: successes and trials must be finite")
    if np.any(t < 0) or np.any(s < 0) or np.any(s > t + 1e-9):
        raise InputError(f"{name}: need 0 <= successes <= trials in every scene")
    return s, t


def _check(level: float, n_boot: int) -> None:
    if not 0.0 < level < 1.0:
        raise InputError(f"level must be in (0, 1), got {level}")
    if int(n_boot) < 10:
        raise InputError(f"n_boot must be >= 10, got {n_boot}")


def _draws(n_scenes: int, n_boot: int, seed: int) -> np.ndarray:
    """``(n_boot, n_scenes)`` scene indices drawn with replacement: the one source of randomness here."""
    return np.random.default_rng(seed).integers(0, n_scenes, size=(int(n_boot), n_scenes))


def _rate_samples(successes, trials, n_boot: int, seed: int, name: str):
    """``(estimate, samples (n_boot,), scenes)`` of a pooled rate; scenes without trials dropped."""
    s, t = _counts(successes, trials, name)
    s, t = s[t > 0], t[t > 0]
    if len(t) == 0:
        return float("nan"), np.full(int(n_boot), np.nan), 0
    idx = _draws(len(t), n_boot, seed)
    return float(s.sum() / t.sum()), s[idx].sum(1) / t[idx].sum(1), len(t)


def _difference_samples(successes_a, trials_a, successes_b, trials_b, n_boot: int, seed: int, name: str):
    """The same for rate ``a`` − rate ``b``, scenes paired; scenes where either has no trials dropped."""
    sa, ta = _counts(successes_a, trials_a, f"{name} (a)")
    sb, tb = _counts(successes_b, trials_b, f"{name} (b)")
    if sa.shape != sb.shape:
        raise InputError(f"{name}: a and b must have one entry per scene each, got {sa.shape} and {sb.shape}")
    k = (ta > 0) & (tb > 0)
    sa, ta, sb, tb = sa[k], ta[k], sb[k], tb[k]
    if len(ta) == 0:
        return float("nan"), np.full(int(n_boot), np.nan), 0
    idx = _draws(len(ta), n_boot, seed)
    est = sa.sum() / ta.sum() - sb.sum() / tb.sum()
    return float(est), sa[idx].sum(1) / ta[idx].sum(1) - sb[idx].sum(1) / tb[idx].sum(1), len(ta)


def _rate_samples_reference(successes, trials, n_boot: int, seed: int) -> np.ndarray:
    """Slow, obviously correct :func:`_rate_samples` (one resample at a time, the same draws), for tests."""
    s, t = _counts(successes, trials, "reference")
    s, t = s[t > 0], t[t > 0]
    out = []
    for row in _draws(len(t), n_boot, seed):
        num = den = 0.0
        for i in row:
            num += s[i]
            den += t[i]
        out.append(num / den)
    return np.array(out)


def _interval(estimate: float, samples: np.ndarray, scenes: int, level: float) -> RateInterval:
    samples = samples[np.isfinite(samples)]
    if not np.isfinite(estimate) or len(samples) == 0:
        return RateInterval(float("nan"), float("nan"), float("nan"), level, scenes)
    a = 100.0 * (1.0 - level) / 2.0
    lo, hi = np.percentile(samples, [a, 100.0 - a])
    return RateInterval(float(estimate), float(lo), float(hi), level, scenes)


def bootstrap_rate(successes, trials, level: float = 0.95, n_boot: int = 2000, seed: int = 0) -> RateInterval:
    """Pooled rate ``Σ successes / Σ trials`` and its interval, resampling scenes.

    ``successes (S,)``, ``trials (S,)``: per scene (successes may be fractional, e.g. a rate times its
    trials). Scenes without trials are dropped.
    """
    _check(level, n_boot)
    return _interval(*_rate_samples(successes, trials, n_boot, seed, "bootstrap_rate"), level)


def bootstrap_difference(successes_a, trials_a, successes_b, trials_b, level: float = 0.95, n_boot: int = 2000,
                         seed: int = 0) -> RateInterval:
    """Pooled rate of ``a`` minus that of ``b`` on the same scenes (entry ``i`` of each: scene ``i``), paired.

    Scenes where either has no trials are dropped. ``excludes_zero()`` on the result: the order of
    the two is resolved at that level.
    """
    _check(level, n_boot)
    return _interval(*_difference_samples(successes_a, trials_a, successes_b, trials_b, n_boot, seed,
                                          "bootstrap_difference"), level)


def bootstrap_mean_rate(groups: Sequence[tuple], level: float = 0.95, n_boot: int = 2000,
                        seed: int = 0) -> RateInterval:
    """Mean over groups (parts) of each group's pooled rate, scenes resampled within each group.

    ``groups``: ``[(successes (S_g,), trials (S_g,)), ...]``, or 4-tuples ``(s_a, t_a, s_b, t_b)`` for the
    mean over groups of a paired difference ``a − b``. The scenes of different parts are different
    bins, so they are resampled independently. ``scenes`` of the result: the total over groups.
    """
    _check(level, n_boot)
    if len(groups) == 0:
        raise InputError("bootstrap_mean_rate: no groups")
    est, samples, scenes = [], [], 0
    for g, (grp, ss) in enumerate(zip(groups, np.random.SeedSequence(seed).spawn(len(groups)), strict=True)):
        sub, name = int(ss.generate_state(1)[0]), f"bootstrap_mean_rate (group {g})"
        if len(grp) == 2:
            e, samp, n = _rate_samples(*grp, n_boot, sub, name)
        elif len(grp) == 4:
            e, samp, n = _difference_samples(*grp, n_boot, sub, name)
        else:
            raise InputError(f"{name} must be (successes, trials) or (successes_a, trials_a, successes_b, "
                             f"trials_b), got {len(grp)} arrays")
        est.append(e)
        samples.append(samp)
        scenes += n
    if not np.all(np.isfinite(est)):
        return RateInterval(float("nan"), float("nan"), float("nan"), level, scenes)
    return _interval(float(np.mean(est)), np.mean(samples, axis=0), scenes, level)
