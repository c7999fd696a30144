"""The confidence filter: support, the alignment cost and the translation's σ relative to the bin's median,
and room."""

from types import SimpleNamespace

import numpy as np
import pytest
import trimesh
from hypothesis import given
from hypothesis import strategies as st

from activepose.estimate import PartVolume, confident


def _objs(supports, costs, sigmas_mm=None):
    sigmas_mm = np.ones(len(supports)) if sigmas_mm is None else sigmas_mm
    return [SimpleNamespace(support=s, alignment_cost=c, cov_t=np.diag([0.1, 1.0, 0.3]) * (1e-3 * g) ** 2)
            for s, c, g in zip(supports, costs, sigmas_mm, strict=True)]


def test_support_and_fit_ratio_each_drop_an_estimate():
    objs = _objs([1.0, 1.0, 0.4, 1.0, 1.0], [0.5, 0.6, 0.55, 0.8, float("nan")])
    # median cost 0.575: 0.8 is 1.39 × it; the NaN one has no cost and passes the fit test
    assert confident(objs).tolist() == [True, True, False, False, True]
    assert confident(objs, max_fit_ratio=1.5).tolist() == [True, True, False, True, True]
    assert confident(objs, min_support=None).tolist() == [True, True, True, False, True]
    assert confident(objs, None, None).all()


def test_the_spread_test_drops_a_translation_far_less_certain_than_the_bins():
    objs = _objs([1.0] * 6, [0.5] * 6, [1.0, 1.2, 0.9, 2.6, 2.05, 1.1])  # median σ 1.15 mm: 2.6 is 2.26 × it
    assert confident(objs).tolist() == [True, True, True, False, True, True]
    assert confident(objs, max_sigma_ratio=2.5).all()
    assert confident(objs, max_sigma_ratio=None).all()
    # a covariance that is not finite (no fit yet) passes, as does everything with fewer than three to compare
    objs[0].cov_t = np.full((3, 3), np.nan)  # median now 1.2 mm: 2.6 is 2.17 × it
    assert confident(objs).tolist() == [True, True, True, False, True, True]
    assert confident(objs[3:]).all()


def test_too_few_costs_for_a_median_leave_the_fit_test_out():
    assert confident(_objs([1.0, 1.0], [0.2, 5.0])).all()
    assert confident([]).shape == (0,)


def test_of_two_estimates_sharing_space_the_better_fitting_stays():
    """Given the part's volume: a ghost half inside a real part goes if it fits worse, whatever its support;
    an estimate without a cost ranks below those with one; estimates apart are not touched."""
    vol = PartVolume.from_mesh(trimesh.creation.box(extents=(0.04, 0.02, 0.01)))
    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, :3, 3] = [[0, 0, 0], [0.02, 0, 0], [0.5, 0, 0], [0.51, 0, 0], [1.0, 0, 0]]
    objs = _objs([0.8, 1.0, 1.0, 1.0, 1.0], [0.5, 0.6, float("nan"), 0.55, 0.5])
    for o, t in zip(objs, T, strict=True):
        o.T_w_o = t
    assert confident(objs).tolist() == [True, True, True, True, True]
    assert confident(objs, volume=vol).tolist() == [True, False, False, True, True]
    assert confident(objs, volume=vol, max_overlap=0.8).all()  # they share half the volume


@pytest.mark.parametrize("kw", [{"min_support": 1.5}, {"min_support": float("nan")}, {"max_fit_ratio": 0.0},
                                {"max_fit_ratio": float("nan")}, {"max_overlap": 1.5},
                                {"max_sigma_ratio": 0.0}, {"max_sigma_ratio": float("nan")}])
def test_bad_thresholds_are_refused(kw):
    with pytest.raises(ValueError, match="min_support|max_fit_ratio|max_overlap|max_sigma_ratio"):
        confident(_objs([1.0], [0.5]), **kw)


@given(st.lists(st.tuples(st.floats(0, 1), st.floats(0.01, 3)), min_size=3, max_size=30), st.floats(1.0, 3.0))
def test_the_fit_test_is_scale_free_and_keeps_the_median(pairs, ratio):
    """Costs of another part (all scaled) give the same verdicts; an estimate at the median always passes."""
    s, c = (np.array(x) for x in zip(*pairs, strict=True))
    a = confident(_objs(s, c), None, ratio)
    b = confident(_objs(s, 8.0 * c), None, ratio)  # a power of two: the same comparisons, exactly
    assert (a == b).all()
    assert a[np.argsort(c)[(len(c) - 1) // 2]]


@given(st.lists(st.floats(0.05, 20.0), min_size=3, max_size=30), st.floats(1.0, 3.0))
def test_the_spread_test_is_scale_free_and_keeps_the_median(sigmas_mm, ratio):
    """A larger part's or a farther bin's σ (all scaled) give the same verdicts; the median always passes."""
    g = np.array(sigmas_mm)
    n = len(g)
    a = confident(_objs(np.ones(n), np.ones(n), g), None, None, max_sigma_ratio=ratio)
    b = confident(_objs(np.ones(n), np.ones(n), 4.0 * g), None, None, max_sigma_ratio=ratio)
    assert (a == b).all()
    assert a[np.argsort(g)[(n - 1) // 2]]
