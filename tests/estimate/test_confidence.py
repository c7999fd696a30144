"""The confidence filter: support, and the alignment cost relative to the bin's median."""

from types import SimpleNamespace

import numpy as np
import pytest
import trimesh
from hypothesis import given
from hypothesis import strategies as st

from activepose.estimate import PartVolume, confident


def _objs(supports, costs):
    return [SimpleNamespace(support=s, alignment_cost=c) for s, c in zip(supports, costs, strict=True)]


def test_support_and_fit_ratio_each_drop_an_estimate():
    objs = _objs([1.0, 1.0, 0.4, 1.0, 1.0], [0.5, 0.6, 0.55, 0.8, float("nan")])
    # median cost 0.575: 0.8 is 1.39 × it; the NaN one has no cost and passes the fit test
    assert confident(objs).tolist() == [True, True, False, False, True]
    assert confident(objs, max_fit_ratio=1.5).tolist() == [True, True, False, True, True]
    assert confident(objs, min_support=None).tolist() == [True, True, True, False, True]
    assert confident(objs, None, None).all()


def test_too_few_costs_for_a_median_leave_the_fit_test_out():
    assert confident(_objs([1.0, 1.0], [0.2, 5.0])).all()
    assert confident([]).shape == (0,)


def test_of_two_estimates_sharing_space_the_better_fitting_stays():
    """Given the part's volume: a ghost half inside a real part goes if it fits worse, whatever its support;
    an estimate without a cost ranks below those with one; estimates apart are not touched."""
    vol = PartVolume.from_mesh(trimesh.creation.box(extents=(0.04, 0.02, 0.01)))
    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, :3, 3] = [[0, 0, 0], [0.02, 0, 0], [0.5, 0, 0], [0.51, 0, 0], [1.0, 0, 0]]
    objs = [SimpleNamespace(support=s, alignment_cost=c, T_w_o=t)
            for s, c, t in zip([0.8, 1.0, 1.0, 1.0, 1.0], [0.5, 0.6, float("nan"), 0.55, 0.5], T, strict=True)]
    assert confident(objs).tolist() == [True, True, True, True, True]
    assert confident(objs, volume=vol).tolist() == [True, False, False, True, True]
    assert confident(objs, volume=vol, max_overlap=0.8).all()  # they share half the volume


@pytest.mark.parametrize("kw", [{"min_support": 1.5}, {"min_support": float("nan")}, {"max_fit_ratio": 0.0},
                                {"max_fit_ratio": float("nan")}, {"max_overlap": 1.5}])
def test_bad_thresholds_are_refused(kw):
    with pytest.raises(ValueError, match="min_support|max_fit_ratio|max_overlap"):
        confident(_objs([1.0], [0.5]), **kw)


@given(st.lists(st.tuples(st.floats(0, 1), st.floats(0.01, 3)), min_size=3, max_size=30), st.floats(1.0, 3.0))
def test_the_fit_test_is_scale_free_and_keeps_the_median(pairs, ratio):
    """Costs of another part (all scaled) give the same verdicts; an estimate at the median always passes."""
    s, c = (np.array(x) for x in zip(*pairs, strict=True))
    a = confident(_objs(s, c), None, ratio)
    b = confident(_objs(s, 8.0 * c), None, ratio)  # a power of two: the same comparisons, exactly
    assert (a == b).all()
    assert a[np.argsort(c)[(len(c) - 1) // 2]]
