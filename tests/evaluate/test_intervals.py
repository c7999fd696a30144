"""Bootstrap intervals over scenes (activepose.evaluate.intervals)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from activepose.evaluate import bootstrap_difference, bootstrap_mean_rate, bootstrap_rate
from activepose.evaluate.intervals import _rate_samples, _rate_samples_reference


@st.composite
def scene_counts(draw, min_scenes=1, max_scenes=12):
    n = draw(st.integers(min_scenes, max_scenes))
    trials = np.array(draw(st.lists(st.integers(1, 40), min_size=n, max_size=n)), float)
    frac = np.array(draw(st.lists(st.floats(0, 1), min_size=n, max_size=n)))
    return np.round(frac * trials), trials


@settings(max_examples=40, deadline=None)
@given(scene_counts(), st.integers(0, 2**31 - 1))
def test_vectorised_resampling_equals_the_loop_over_resamples(counts, seed):
    s, t = counts
    _, fast, _ = _rate_samples(s, t, 50, seed, "test")
    np.testing.assert_allclose(fast, _rate_samples_reference(s, t, 50, seed), rtol=1e-12)


@settings(max_examples=60, deadline=None)
@given(scene_counts())
def test_the_interval_holds_the_pooled_rate_and_is_reproducible(counts):
    s, t = counts
    r = bootstrap_rate(s, t, n_boot=300)
    assert r.estimate == pytest.approx(s.sum() / t.sum())
    assert 0.0 <= r.low <= r.estimate + 1e-12 and r.estimate - 1e-12 <= r.high <= 1.0
    assert r.scenes == len(t)
    assert bootstrap_rate(s, t, n_boot=300) == r


@settings(max_examples=30, deadline=None)
@given(st.lists(st.integers(1, 50), min_size=2, max_size=10), st.integers(0, 10))
def test_scenes_that_agree_leave_no_doubt(trials, k):
    """Every scene at the same rate: each resample pools to that rate, whatever the trial counts."""
    t = np.array(trials, float) * 10
    s = t * (k / 10)
    r = bootstrap_rate(s, t, n_boot=200)
    assert r.low == pytest.approx(k / 10) and r.high == pytest.approx(k / 10)


def test_the_interval_covers_a_clustered_rate_where_a_per_trial_one_does_not():
    """Bins of 30 trials, each bin its own success rate (Beta, mean 0.9): what a hard bin does to all of its
    parts. Over 200 such 16-bin benchmarks the bins-resampled 95 % interval holds the mean rate close to 95 %
    of the time; the per-trial binomial interval, too narrow, far less often."""
    rng = np.random.default_rng(5)
    hit_boot = hit_naive = 0
    widths = []
    for _ in range(200):
        p = rng.beta(9.0, 1.0, size=16)
        t = np.full(16, 30.0)
        s = rng.binomial(30, p).astype(float)
        r = bootstrap_rate(s, t, n_boot=1000, seed=int(rng.integers(1 << 30)))
        hit_boot += r.low <= 0.9 <= r.high
        q = s.sum() / t.sum()
        half = 1.96 * np.sqrt(q * (1 - q) / t.sum())
        hit_naive += q - half <= 0.9 <= q + half
        widths.append((r.high - r.low) / max(2 * half, 1e-9))
    assert 0.86 <= hit_boot / 200 <= 0.99
    assert hit_naive / 200 < hit_boot / 200 - 0.1
    assert np.median(widths) > 1.4


def test_a_paired_difference_cancels_what_the_bins_share():
    """Two policies on the same 16 bins, bins of very different difficulty, ``a`` 3 points better in each:
    the paired interval excludes 0 and is far narrower than the two rates' own intervals."""
    rng = np.random.default_rng(2)
    t = rng.integers(20, 50, size=16).astype(float)
    p = rng.uniform(0.6, 0.95, size=16)
    sb = np.round(p * t)
    sa = np.minimum(sb + np.round(0.03 * t) + rng.integers(0, 2, size=16), t)
    d = bootstrap_difference(sa, t, sb, t)
    assert d.estimate == pytest.approx(sa.sum() / t.sum() - sb.sum() / t.sum())
    assert d.excludes_zero() and d.low > 0 and d.settles()
    few = bootstrap_difference(sa[:4], t[:4], sb[:4], t[:4])
    assert few.excludes_zero() and not few.settles()  # too few bins to settle anything
    assert d.format(True, True) == f"**{d.format(signed=True)}**" and "**" not in few.format(True, True)
    ra, rb = bootstrap_rate(sa, t), bootstrap_rate(sb, t)
    assert (d.high - d.low) < 0.5 * min(ra.high - ra.low, rb.high - rb.low)
    # the same rates, b's bins shuffled: nothing shared left to cancel, the interval widens to straddle 0
    u = bootstrap_difference(sa, t, sb[::-1], t[::-1])
    assert (u.high - u.low) > 2 * (d.high - d.low)
    assert "[+" in d.format(signed=True) and d.format().count("[") == 1


def test_the_mean_over_parts_of_rates_and_of_differences():
    a = (np.array([9.0, 8.0, 10.0]), np.array([10.0, 10.0, 10.0]))
    b = (np.array([5.0, 7.0]), np.array([10.0, 10.0]))
    m = bootstrap_mean_rate([a, b], n_boot=500)
    assert m.estimate == pytest.approx((27 / 30 + 12 / 20) / 2) and m.scenes == 5
    assert m.low < m.estimate < m.high
    same = bootstrap_mean_rate([a, a], n_boot=500)
    assert same.estimate == pytest.approx(0.9)
    diff = bootstrap_mean_rate([(*a, *a), (*b, *b)], n_boot=500)
    assert (diff.estimate, diff.low, diff.high) == (0.0, 0.0, 0.0)


def test_scenes_without_trials_drop_out_and_nothing_at_all_is_undefined():
    r = bootstrap_rate([3, 0], [4, 0], n_boot=100)
    assert r.scenes == 1 and r.estimate == 0.75
    none = bootstrap_rate([0, 0], [0, 0], n_boot=100)
    assert none.scenes == 0 and np.isnan(none.estimate) and none.format() == "–"
    assert np.isnan(bootstrap_mean_rate([([0], [0]), ([1], [2])], n_boot=100).estimate)


@pytest.mark.parametrize("args, message", [
    (([1, 2], [2]), "1-D of one length"),
    (([[1]], [[2]]), "1-D of one length"),
    (([3], [2]), "0 <= successes <= trials"),
    (([-1], [2]), "0 <= successes <= trials"),
    (([np.nan], [2]), "finite"),
])
def test_bad_counts_are_refused_with_their_shapes(args, message):
    with pytest.raises(ValueError, match=message):
        bootstrap_rate(*args)


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="level"):
        bootstrap_rate([1], [2], level=1.0)
    with pytest.raises(ValueError, match="n_boot"):
        bootstrap_rate([1], [2], n_boot=3)
    with pytest.raises(ValueError, match=r"one entry per scene each, got \(2,\) and \(1,\)"):
        bootstrap_difference([1, 1], [2, 2], [1], [2])
    with pytest.raises(ValueError, match="no groups"):
        bootstrap_mean_rate([])
    with pytest.raises(ValueError, match=r"\(group 0\) must be"):
        bootstrap_mean_rate([([1], [2], [1])])
