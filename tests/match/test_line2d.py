"""LINE-2D primitives: orientations of edge lines, spreading, responses, and fast vs reference scoring."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from activepose.match import line2d


def _line(deg_normal: float, size: int = 64, width: float = 0.7) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size]
    th = np.radians(deg_normal)
    d = (xx - size / 2) * np.cos(th) + (yy - size / 2) * np.sin(th)
    return (np.abs(d) < width).astype(np.float32)


@pytest.mark.parametrize("deg", [0.0, 22.5, 45.0, 90.0, 112.5, 157.5])
def test_orientation_of_a_straight_edge_is_its_normal(deg):
    labels, angle, _ = line2d.edge_orientations(_line(deg))
    on = labels >= 0
    assert on.sum() > 40
    # The bin of the normal (mod π), for nearly every pixel of the line.
    expected = int(round(deg / 22.5)) % 8
    assert np.mean(labels[on] == expected) > 0.9
    diff = np.abs((np.median(angle[on]) - np.radians(deg) + np.pi / 2) % np.pi - np.pi / 2)
    assert np.degrees(diff) < 3.0


def test_empty_and_bad_edge_maps():
    labels, _, _ = line2d.edge_orientations(np.zeros((32, 32)))
    assert (labels < 0).all()
    with pytest.raises(ValueError, match="2-D"):
        line2d.edge_orientations(np.zeros((4, 4, 3)))
    with pytest.raises(ValueError, match="NaN"):
        line2d.edge_orientations(np.full((8, 8), np.nan))


def test_spread_covers_a_centred_block():
    lab = np.full((15, 15), -1, np.int8)
    lab[7, 7] = 3
    bits = line2d.spread_orientations(lab, 5)
    assert (bits[5:10, 5:10] == 1 << 3).all()
    assert bits.sum() == 25 * (1 << 3)


def test_response_lookup_exact_neighbour_and_wraparound():
    bits = np.array([[1 << 0, 1 << 7, 1 << 3, 0]], np.uint8)
    r = line2d.response_maps(bits)
    assert r.shape == (8, 1, 4)
    assert r[0, 0].tolist() == [4, 1, 0, 0]  # bin 7 neighbours bin 0 (orientations wrap at π)
    assert r[7, 0].tolist() == [1, 4, 0, 0]
    assert r[3, 0].tolist() == [0, 0, 4, 0]
    assert r[2, 0, 2] == 1 and r[4, 0, 2] == 1


def test_select_features_are_spread_and_prefix_spread():
    e = np.zeros((64, 64))
    e[10:54, 10] = e[10:54, 53] = e[10, 10:54] = e[53, 10:54] = 1
    labels, _, coh = line2d.edge_orientations(e)
    xy = line2d.select_features(labels, coh, 16)
    assert len(xy) == 16 and (labels[xy[:, 1], xy[:, 0]] >= 0).all()
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1) + np.eye(16) * 1e9
    assert d.min() >= 5  # 16 points on a 176-px loop: well apart
    d4 = d[:4, :4]
    assert d4.min() > 20  # the first four already span the square


def _random_case(rng, N=40, F=24, H=48, W=40):
    responses = rng.integers(0, 5, (8, H, W)).astype(np.uint8)
    xy = np.stack([rng.integers(0, W, (N, F)), rng.integers(0, H, (N, F))], axis=-1).astype(np.int16)
    labels = rng.integers(0, 8, (N, F)).astype(np.uint8)
    n_valid = rng.integers(0, F + 1, N).astype(np.int32)
    return responses, xy, labels, n_valid


def test_fast_scoring_equals_reference_including_shifts_past_the_border():
    rng = np.random.default_rng(0)
    responses, xy, labels, n_valid = _random_case(rng)
    idx = rng.integers(0, len(xy), 30)
    base = rng.integers(-6, 7, (30, 2))
    win = line2d.window_offsets(5, 2)
    fast = line2d.score_templates(responses, xy, labels, n_valid, idx, base, win)
    ref = line2d.score_templates_reference(responses, xy, labels, n_valid, idx, base, win)
    assert fast.shape == (30, len(win))
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-6)
    assert fast.max() <= 1.0 and fast.min() >= 0.0
    # A prefix of the features (the screening pass) agrees as well.
    np.testing.assert_allclose(
        line2d.score_templates(responses, xy, labels, n_valid, idx, base, win, max_features=7),
        line2d.score_templates_reference(responses, xy, labels, n_valid, idx, base, win, max_features=7), atol=1e-6)


@pytest.mark.parametrize(("radius", "step"), [(0, 1), (4, 2), (5, 2), (8, 4), (16, 4), (6, 3), (3, 1)])
def test_grid_kernel_equals_reference_including_windows_past_the_layout(radius, step):
    rng = np.random.default_rng(radius * 10 + step)
    responses, xy, labels, n_valid = _random_case(rng)
    idx = rng.integers(0, len(xy), 30)
    base = rng.integers(-60, 61, (30, 2))  # many windows partly or wholly outside the maps and their padding
    base[:10] = rng.integers(-3, 4, (10, 2))
    win = line2d.window_offsets(radius, step)
    assert line2d.window_grid(win) == ((step, radius // step) if radius >= step else (1, 0))
    ref = line2d.score_templates_reference(responses, xy, labels, n_valid, idx, base, win)
    for kernel in ("grid", "gather", "auto"):
        got = line2d.score_templates(responses, xy, labels, n_valid, idx, base, win, kernel=kernel)
        np.testing.assert_array_equal(got, ref)
    np.testing.assert_array_equal(
        line2d.score_templates(responses, xy, labels, n_valid, idx, base, win, max_features=7, kernel="grid"),
        line2d.score_templates_reference(responses, xy, labels, n_valid, idx, base, win, max_features=7))


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 5), st.integers(0, 4), st.integers(3, 30), st.integers(3, 30))
def test_grid_kernel_property(seed, step, k, H, W):
    rng = np.random.default_rng(seed)
    responses, xy, labels, n_valid = _random_case(rng, N=6, F=9, H=H, W=W)
    base = rng.integers(-2 * step * k - 3, 2 * step * k + 4, (6, 2))
    win = line2d.window_offsets(k * step, step)
    np.testing.assert_array_equal(
        line2d.score_templates(responses, xy, labels, n_valid, np.arange(6), base, win, kernel="grid"),
        line2d.score_templates_reference(responses, xy, labels, n_valid, np.arange(6), base, win))


@pytest.mark.parametrize(("radius", "step", "kernel"), [(16, 4, "grid"), (16, 4, "gather"), (4, 2, "auto"),
                                                      (0, 1, "grid")])
def test_best_scores_are_the_max_and_first_argmax_of_the_scores(radius, step, kernel):
    rng = np.random.default_rng(7)
    responses, xy, labels, n_valid = _random_case(rng)
    responses = np.minimum(responses, 1)  # few distinct values: many ties, where the first shift must win
    base = rng.integers(-20, 21, (40, 2))
    win = line2d.window_offsets(radius, step)
    ref = line2d.score_templates_reference(responses, xy, labels, n_valid, np.arange(40), base, win)
    best, arg = line2d.best_scores(responses, xy, labels, n_valid, np.arange(40), base, win, kernel=kernel)
    np.testing.assert_array_equal(arg, np.argmax(ref, axis=1))
    np.testing.assert_array_equal(best, ref.max(axis=1))
    assert best.dtype == np.float32
    b2, a2 = line2d.best_scores_reference(responses, xy, labels, n_valid, np.arange(40), base, win)
    np.testing.assert_array_equal(b2, best)
    np.testing.assert_array_equal(a2, arg)


def test_window_grid_rejects_other_windows():
    assert line2d.window_grid(np.array([[0, 0], [1, 0]])) is None
    assert line2d.window_grid(line2d.window_offsets(4, 2)[::-1]) is None
    assert line2d.window_grid(np.zeros((9, 2), int)) is None
    with pytest.raises(ValueError, match="window_offsets"):
        line2d.score_templates(np.zeros((8, 4, 4), np.uint8), np.zeros((1, 1, 2), np.int16), np.zeros((1, 1), np.uint8),
                               [1], [0], (0, 0), [[0, 0], [1, 0]], kernel="grid")
    with pytest.raises(ValueError, match="kernel must be"):
        line2d.score_templates(np.zeros((8, 4, 4), np.uint8), np.zeros((1, 1, 2), np.int16), np.zeros((1, 1), np.uint8),
                               [1], [0], (0, 0), [[0, 0]], kernel="fast")


def test_window_offsets_are_shared_and_read_only():
    """Every orientation call asks for the same two windows: one array each, which no caller may change."""
    a, b = line2d.window_offsets(8, 4), line2d.window_offsets(8.0, 4)
    assert a is b and not a.flags.writeable
    with pytest.raises(ValueError):
        a[0, 0] = 1
    assert line2d.window_grid(a.astype(float)) == (4, 2)
    assert line2d.window_grid(a + 0.5) is None  # the same shape, not whole pixels: not a grid


def test_screening_gather_equals_scoring_at_zero_shift():
    rng = np.random.default_rng(1)
    responses, xy, labels, n_valid = _random_case(rng)
    flat = line2d.flat_feature_index(xy, labels, *responses.shape[1:])
    for max_f in (None, 5):
        ref = line2d.score_templates_reference(responses, xy, labels, n_valid, np.arange(len(xy)), (0, 0),
                                               [[0, 0]], max_features=max_f)[:, 0]
        for backend in ("numba", "reference"):
            got = line2d.screen_templates(responses, flat, n_valid, max_f, backend=backend)
            np.testing.assert_allclose(got, ref, atol=1e-6)
    with pytest.raises(ValueError, match="another RoI size"):
        line2d.screen_templates(responses[:, :10], flat, n_valid)


def test_a_template_matches_its_own_edge_map_perfectly():
    e = _line(30.0, 64) + _line(120.0, 64)
    labels, _, coh = line2d.edge_orientations(e)
    xy = line2d.select_features(labels, coh, 32)
    lab = labels[xy[:, 1], xy[:, 0]]
    resp = line2d.response_maps(line2d.spread_orientations(labels, 3))
    win = line2d.window_offsets(4, 1)
    s = line2d.score_templates(resp, xy[None].astype(np.int16), lab[None].astype(np.uint8), [len(xy)], [0],
                               (0, 0), win)[0]
    assert s[np.flatnonzero((win == 0).all(1))[0]] == pytest.approx(1.0)
    assert s.max() == pytest.approx(1.0)


def test_kernels_are_cacheable_module_globals_and_import_is_numba_free():
    # numba's disk cache keys a closure by its pickled free variables, which differ per process for a
    # jitted callee: a kernel defined inside a function would recompile in every new process.
    import importlib
    import subprocess
    import sys

    from activepose.match import _compiled, _refine_kernels, refine, roi, scoring

    kernels = [*line2d._preprocess_kernels(), *scoring._kernels(), refine._dt_kernel(), refine._reverse_kernel(),
               refine._refine_kernel(), roi._warp_kernel()]
    for k in kernels:
        module = importlib.import_module(k.py_func.__module__)
        assert k.py_func.__closure__ is None and getattr(module, k.py_func.__name__) is k
        assert module.__name__ in (_compiled.__name__, _refine_kernels.__name__)
    code = "import sys, activepose.match; sys.exit('numba' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 5), st.integers(0, 4), st.integers(3, 30), st.integers(3, 30),
       st.integers(-6, 6), st.integers(-6, 6), st.integers(1, 9))
def test_screening_from_precomputed_runs_equals_the_reference(seed, step, k, H, W, sx, sy, max_f):
    """The screening of a bank at one shift from grid_runs (some templates reach past the layout: the general
    kernel takes those) gives the reference's best scores and first best shifts, also for responses whose sums
    would pass a byte (the word kernel's sums; not LINE-2D's maps, at most 4)."""
    rng = np.random.default_rng(seed)
    responses, xy, labels, n_valid = _random_case(rng, N=12, F=9, H=H, W=W)
    responses = np.minimum(responses, 1 + (seed % 4)) * (60 if seed % 5 == 0 else 1)  # ties too
    win = line2d.window_offsets(k * step, step)
    shift = np.array([sx, sy])
    run, inside = line2d.grid_runs(xy, labels, n_valid, H, W, win, shift, max_f)
    idx = rng.permutation(12)[: rng.integers(1, 13)]
    best, arg = line2d.best_scores_grid(responses, run, inside, xy, labels, n_valid, idx, shift, win, max_f)
    b_ref, a_ref = line2d.best_scores_reference(responses, xy, labels, n_valid, idx, shift, win, max_features=max_f)
    np.testing.assert_array_equal(best, b_ref)
    np.testing.assert_array_equal(arg, a_ref)


def test_grid_runs_mark_templates_that_leave_the_layout():
    xy = np.array([[[0, 0], [5, 5]], [[200, 5], [5, 5]]], np.int16)
    labels = np.zeros((2, 2), np.uint8)
    win = line2d.window_offsets(4, 4)
    _, inside = line2d.grid_runs(xy, labels, np.array([2, 2]), 16, 16, win)
    assert inside.tolist() == [True, False]
    # a feature past n_valid does not count
    _, inside = line2d.grid_runs(xy, labels, np.array([2, 1]), 16, 16, win)
    assert inside.tolist() == [True, False]
    _, inside = line2d.grid_runs(xy[:, ::-1], labels, np.array([2, 1]), 16, 16, win)
    assert inside.tolist() == [True, True]


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 40), st.integers(1, 40), st.integers(1, 11), st.floats(0.0, 1.0))
def test_compiled_spread_responses_are_the_reference_maps(seed, H, W, T, density):
    rng = np.random.default_rng(seed)
    labels = np.where(rng.random((H, W)) < density, rng.integers(0, 8, (H, W)), -1).astype(np.int8)
    np.testing.assert_array_equal(line2d.spread_responses(labels, T),
                                  line2d.response_maps(line2d.spread_orientations(labels, T)))
