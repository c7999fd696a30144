"""ADD*, (5 mm, 10°) and scene evaluation: hand-computed cases and agreement with the BOP toolkit's
add / adi / re / te definitions (written out below)."""

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from activepose.evaluate import EvalConfig, add_star, evaluate_scene, match_estimates, within_5mm_10deg
from activepose.geometry import se3, so3
from activepose.objects import builtin_part

FAST = settings(max_examples=40, deadline=None)
I1 = np.eye(3)[None]


# -- the BOP toolkit's definitions (bop_toolkit_lib/pose_error.py), transcribed -------------------


def bop_transform(R, t, pts):
    return pts @ R.T + t


def bop_add(R_e, t_e, R_g, t_g, pts):
    """add: mean distance between corresponding model points."""
    return np.linalg.norm(bop_transform(R_e, t_e, pts) - bop_transform(R_g, t_g, pts), axis=1).mean()


def bop_adi(R_e, t_e, R_g, t_g, pts):
    """adi (ADD-S): for every ground-truth point, distance to the nearest estimated point, averaged."""
    d, _ = cKDTree(bop_transform(R_e, t_e, pts)).query(bop_transform(R_g, t_g, pts), k=1)
    return d.mean()


def bop_re(R_e, R_g):
    """re: rotation error in degrees, arccos((tr(R_e R_gᵀ) - 1) / 2)."""
    return np.degrees(np.arccos(np.clip(0.5 * (np.trace(R_e @ R_g.T) - 1.0), -1.0, 1.0)))


def bop_te(t_e, t_g):
    """te: translation error (same units as t)."""
    return np.linalg.norm(t_g - t_e)


def rz(deg):
    return so3.exp(np.array([0.0, 0.0, np.radians(deg)]))


CROSS = np.array([[0.03, 0, 0], [-0.03, 0, 0], [0, 0.01, 0], [0, -0.01, 0]])  # a, b = 30 mm, 10 mm


# -- hand-computed -------------------------------------------------------------------------------


def test_add_star_hand_computed():
    t = np.array([0.1, 0.2, 0.5])
    # pure translation error: every point moves 1 mm
    assert add_star(np.eye(3), t + [0.001, 0, 0], np.eye(3), t, CROSS, I1) == pytest.approx(0.001)
    # half-turn about z: (±a, 0, 0) → (∓a, 0, 0) moves 2a, (0, ±b, 0) moves 2b; mean = a + b
    assert add_star(rz(180), t, np.eye(3), t, CROSS, I1) == pytest.approx(0.04)
    # ... unless the half-turn is a symmetry
    assert add_star(rz(180), t, np.eye(3), t, CROSS, np.stack([np.eye(3), rz(180)])) == pytest.approx(0.0, abs=1e-15)
    # quarter-turn: every point at radius ρ moves ρ√2
    assert add_star(rz(90), t, np.eye(3), t, CROSS, I1) == pytest.approx(np.sqrt(2) * (0.03 + 0.01) / 2)


def test_within_5mm_10deg_hand_computed():
    t = np.array([0.0, 0.0, 0.5])
    R = so3.exp(np.array([0.3, -0.2, 0.5]))
    ax = np.array([0.0, 1.0, 0.0])
    assert within_5mm_10deg(R @ so3.exp(np.radians(9.9) * ax), t + [0.0049, 0, 0], R, t, I1)
    assert not within_5mm_10deg(R, t + [0.0051, 0, 0], R, t, I1)
    assert not within_5mm_10deg(R @ so3.exp(np.radians(10.1) * ax), t, R, t, I1)
    two = np.stack([np.eye(3), rz(180)])
    assert within_5mm_10deg(R @ rz(183), t, R, t, two)
    assert not within_5mm_10deg(R @ rz(183), t, R, t, I1)
    # the add_star argument list is accepted too
    assert within_5mm_10deg(R @ rz(183), t, R, t, CROSS, two)
    assert within_5mm_10deg(R, t, R, t)  # no symmetries given: identity only


def test_symmetry_with_offset_axis():
    """A half-turn about the axis x = c (BOP offset o = 2c x̂) maps the part onto itself."""
    c = 0.02
    pts = CROSS + [c, 0, 0]
    S = np.stack([np.eye(3), rz(180)])
    o = np.array([[0, 0, 0], [2 * c, 0, 0]])
    np.testing.assert_allclose(np.sort(pts @ S[1].T + o[1], axis=0), np.sort(pts, axis=0), atol=1e-15)
    R_g, t_g = so3.exp(np.array([0.1, 0.2, 0.3])), np.array([0.0, 0.1, 0.6])
    R_e, t_e = R_g @ S[1], t_g + R_g @ o[1]
    assert add_star(R_e, t_e, R_g, t_g, pts, S, o) == pytest.approx(0.0, abs=1e-15)
    assert within_5mm_10deg(R_e, t_e, R_g, t_g, S, offsets=o)
    assert not within_5mm_10deg(R_e, t_e, R_g, t_g, S)  # ignoring the offset puts the origin 40 mm off


# -- agreement with BOP ---------------------------------------------------------------------------


@FAST
@given(st.integers(0, 2**32 - 1), st.floats(0.0, 0.02), st.floats(0.0, 40.0))
def test_agrees_with_bop_definitions(seed, t_err, r_err_deg):
    # on a threshold itself the two sides round differently (5 mm as 0.005 m against 5.0 mm)
    assume(abs(t_err - 0.005) > 1e-9 and abs(r_err_deg - 10.0) > 1e-6)
    rng = np.random.default_rng(seed)
    model = builtin_part("gear")  # 12-fold
    S = model.symmetries
    # adi <= ADD* needs a point set the symmetries map onto itself; a surface sample is not exactly
    pts = (model.points[::50] @ np.swapaxes(S, -1, -2)).reshape(-1, 3)
    R_g, t_g = so3.random_rotation(rng), rng.uniform(-0.1, 0.1, 3)
    k = rng.integers(len(S))
    d = rng.normal(size=3)
    R_e = so3.exp(np.radians(r_err_deg) * d / np.linalg.norm(d)) @ R_g @ S[k]
    v = rng.normal(size=3)
    t_e = t_g + t_err * v / np.linalg.norm(v)

    # no symmetry: ADD* is BOP's add
    assert add_star(R_e, t_e, R_g, t_g, pts, I1) == pytest.approx(bop_add(R_e, t_e, R_g, t_g, pts), rel=1e-12)
    # with symmetries: the minimum of add over the symmetric ground truths, and never below adi
    adds = [bop_add(R_e, t_e, R_g @ Sk, t_g, pts) for Sk in S]
    a_star = add_star(R_e, t_e, R_g, t_g, pts, S)
    assert a_star == pytest.approx(min(adds), rel=1e-12)
    assert a_star >= bop_adi(R_e, t_e, R_g, t_g, pts) - 1e-12
    # (5 mm, 10°) is re/te against the symmetric ground truths
    expect = any(bop_re(R_e, R_g @ Sk) < 10.0 and bop_te(t_e, t_g) * 1000 < 5.0 for Sk in S)
    assert within_5mm_10deg(R_e, t_e, R_g, t_g, S) == expect


def test_exact_symmetric_equivalent_scores_zero():
    model = builtin_part("gear")
    R_g, t_g = so3.exp(np.array([0.4, 0.1, -0.2])), np.array([0.0, 0.0, 0.5])
    R_e = R_g @ model.symmetries[3]
    assert add_star(R_e, t_g, R_g, t_g, model.points, model) == pytest.approx(0.0, abs=1e-12)
    assert bop_add(R_e, t_g, R_g, t_g, model.points) > 0.01  # plain ADD would call it wrong
    assert bop_adi(R_e, t_g, R_g, t_g, model.points) < 0.002


def test_batched_shapes():
    rng = np.random.default_rng(1)
    R_e, R_g = so3.random_rotation(rng, 4), so3.random_rotation(rng, 3)
    t_e, t_g = rng.normal(size=(4, 3)), rng.normal(size=(3, 3))
    out = add_star(R_e[:, None], t_e[:, None], R_g[None], t_g[None], CROSS, I1)
    assert out.shape == (4, 3)
    assert out[2, 1] == pytest.approx(bop_add(R_e[2], t_e[2], R_g[1], t_g[1], CROSS))
    ok = within_5mm_10deg(R_e[:, None], t_e[:, None], R_g[None], t_g[None], I1)
    assert ok.shape == (4, 3) and ok.dtype == bool


# -- scenes ----------------------------------------------------------------------------------------


def test_evaluate_scene_matching_visibility_and_rates():
    model = builtin_part("zigzag")
    d = model.diameter
    R = [so3.exp(np.array([0.1 * i, 0.2, -0.1])) for i in range(4)]
    t = [np.array([0.1 * i, 0.0, 0.02]) for i in range(4)]
    T_gt = np.stack([se3.make_T(R[i], t[i]) for i in range(4)])
    est = [
        se3.make_T(R[0], t[0] + [0.001, 0, 0]),                        # gt 0: correct on both metrics
        se3.make_T(R[1], t[1] + [0.0052, 0, 0]),                       # gt 1: ADD* 5.2 < 5.5 mm, but > 5 mm
        se3.make_T(R[2], t[2] + [0.0005, 0, 0]),                       # gt 2: correct
        se3.make_T(R[2], t[2] + [0.003, 0, 0]),                        # gt 2 again: a false positive
        se3.make_T(np.eye(3), np.array([0.5, 0.5, 0.5])),               # nowhere: a false positive
    ]
    visib = np.array([[1.0, 0.9, 0.8, 0.2],
                      [1.0, 0.5, 0.9, 0.1]])                           # gt 3 never visible enough
    ev = evaluate_scene(np.stack(est), T_gt, model.points, model, d, visib)
    assert ev.match.tolist() == [0, 1, 2, -1]
    assert ev.gt_counted.tolist() == [2, 1, 2, 0]
    assert ev.n_trials == 5 and ev.n_false == 2 and ev.n_estimates == 5
    assert ev.false_est.tolist() == [False, False, False, True, True]  # which two: the copy and the stray
    assert ev.add_ok[:3].all() and ev.strict_ok.tolist() == [True, False, True, False]
    assert ev.add_rate == 1.0
    assert ev.strict_rate == pytest.approx(4 / 5)
    assert ev.detection_rate == 1.0
    per_obj = evaluate_scene(np.stack(est), T_gt, model.points, model, d, visib, config=EvalConfig(per_view=False))
    assert per_obj.gt_counted.tolist() == [1, 1, 1, 0]
    assert per_obj.strict_rate == pytest.approx(2 / 3)
    # an undetected but visible ground truth lowers the detection rate
    ev2 = evaluate_scene(np.stack(est[:2]), T_gt, model.points, model, d, visib)
    assert ev2.detection_rate == pytest.approx(3 / 5) and ev2.add_rate == pytest.approx(3 / 5)


def test_matching_is_one_to_one_and_global():
    """Greedy nearest matching would give gt 0 to estimate 0 and leave gt 1 unmatched; the global
    assignment matches both."""
    pts = CROSS
    R_gt = np.stack([np.eye(3)] * 2)
    t_gt = np.array([[0.0, 0, 0], [0.012, 0, 0]])
    R_e = R_gt.copy()
    t_e = np.array([[0.005, 0, 0], [-0.004, 0, 0]])
    match, err = match_estimates(R_e, t_e, R_gt, t_gt, pts, I1, diameter=0.01)
    assert match.tolist() == [1, 0]
    assert np.isfinite(err).sum() >= 3


def test_matching_does_not_move_a_right_match_to_a_neighbour():
    """Ground truth 1 has no estimate of its own, only estimate 0 (ground truth 0's, exact) 8 mm away
    and estimate 1 is 8 mm from ground truth 0 the other side: matching both ground truths would pair
    each with a wrong estimate (16 mm in all) where leaving ground truth 1 unmatched keeps the right
    pair (cap 10 mm)."""
    R = np.stack([np.eye(3)] * 2)
    t_gt = np.array([[0.0, 0, 0], [0.008, 0, 0]])
    t_e = np.array([[0.0, 0, 0], [-0.008, 0, 0]])
    match, err = match_estimates(R, t_e, R, t_gt, CROSS, I1, diameter=0.01)
    assert match.tolist() == [0, -1]
    ev = evaluate_scene(se3.make_T(R, t_e), se3.make_T(R, t_gt), CROSS, I1, 0.01)
    assert ev.add_ok.tolist() == [True, False] and ev.n_false == 1 and ev.false_est.tolist() == [False, True]



@pytest.mark.parametrize(
    "args, message",
    [
        ((np.diag([1.0, 1, -1]), np.zeros(3), np.eye(3), np.zeros(3), CROSS, I1), "not a rotation"),
        ((np.eye(3), np.array([np.nan, 0, 0]), np.eye(3), np.zeros(3), CROSS, I1), "NaN"),
        ((np.eye(3), np.zeros(2), np.eye(3), np.zeros(3), CROSS, I1), r"shape \(\.\.\., 3\)"),
        ((np.eye(3), np.zeros(3), np.eye(3), np.zeros(3), CROSS[:, :2], I1), r"points must have shape"),
        ((np.eye(3), np.zeros(3), np.eye(3), np.zeros(3), CROSS, 2 * I1), "not a rotation"),
    ],
)
def test_bad_input(args, message):
    with pytest.raises(ValueError, match=message):
        add_star(*args)


def test_evaluate_scene_bad_visibility_shape():
    model = builtin_part("zigzag")
    with pytest.raises(ValueError, match="visib"):
        evaluate_scene(np.eye(4)[None], np.eye(4)[None], model.points, model, model.diameter, np.ones((2, 3)))
