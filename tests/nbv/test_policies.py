"""Policies behind one interface, stopping rules, and bad input that must never crash the loop."""

import numpy as np
import pytest

from activepose.geometry import camera, candidate_views, look_at, so3
from activepose.nbv import (
    Decision,
    EdgePoints,
    InformationConfig,
    MaxDistancePolicy,
    NBVConfig,
    NBVPolicy,
    RandomPolicy,
    SceneBelief,
    StoppingRule,
    current_entropy,
    make_policy,
    predict_entropy,
    scene_objective,
)

K = camera.intrinsics(550.0, 550.0, 319.5, 239.5)


def _setup(M=6, N=20, seed=0):
    rng = np.random.default_rng(seed)
    cfg = InformationConfig()
    t = rng.uniform(-0.08, 0.08, size=(M, 3)) * [1, 1, 0.2]
    R = so3.random_rotation(rng, M)[:, None]
    # translation well known across x, poorly along the first camera's depth: NBV has something to fix
    belief = SceneBelief(np.arange(M), t, np.tile(np.diag([1e6, 1e6, 1e3]), (M, 1, 1)) + cfg.prior_t, R,
                         np.ones((M, 1)), np.tile(np.eye(3) * 10.0, (M, 1, 1, 1)) + cfg.prior_R)
    edges = EdgePoints(np.eye(3), rng.uniform(-0.02, 0.02, size=(3, 16, 3)))
    cands = candidate_views(N)
    return belief, edges, cands, np.broadcast_to(K, (N, 3, 3))


def _decision(belief, cands, Ks, visited_idx=(0,), visib=None):
    remaining = np.setdiff1d(np.arange(len(cands)), visited_idx)
    return Decision(belief, cands, Ks, remaining, cands[list(visited_idx)], visib)


def test_nbv_picks_the_least_predicted_entropy_among_the_remaining():
    belief, edges, cands, Ks = _setup()
    pol = NBVPolicy(edges)
    dec = _decision(belief, cands, Ks, (0, 3))
    c = pol.choose(dec)
    pe = predict_entropy(belief, cands, Ks, edges)
    obj = scene_objective(pe.h_6d, belief.ids)
    obj[[0, 3]] = np.inf
    assert c.index == int(np.argmin(obj))
    assert np.isnan(c.scores[[0, 3]]).all()
    np.testing.assert_allclose(c.scores[dec.remaining], obj[dec.remaining])


def test_target_part_objective():
    belief, edges, cands, Ks = _setup()
    pol = NBVPolicy(edges, NBVConfig(target=2))
    c = pol.choose(_decision(belief, cands, Ks))
    pe = predict_entropy(belief, cands, Ks, edges)
    h = pe.h_6d[:, 2].copy()
    h[0] = np.inf
    assert c.index == int(np.argmin(h))


def test_random_and_max_distance_share_the_interface():
    belief, edges, cands, Ks = _setup()
    dec = _decision(belief, cands, Ks, (0, 1))
    seen = {RandomPolicy(s).choose(dec).index for s in range(30)}
    assert seen <= set(dec.remaining.tolist()) and len(seen) > 5
    c = MaxDistancePolicy().choose(dec)
    d = np.linalg.norm(cands[:, None, :3, 3] - cands[[0, 1]][None, :, :3, 3], axis=-1).min(axis=1)
    d[[0, 1]] = -1
    assert c.index == int(np.argmax(d))
    for name in ("nbv", "random", "max-distance"):
        assert make_policy(name, edges).choose(dec).index in dec.remaining
    with pytest.raises(ValueError, match="unknown policy"):
        make_policy("greedy", edges)
    with pytest.raises(ValueError, match="edge points"):
        make_policy("nbv")


def test_empty_candidate_set_gives_no_choice_not_a_crash():
    belief, edges, cands, Ks = _setup(N=4)
    dec = _decision(belief, cands, Ks, (0, 1, 2, 3))
    for pol in (NBVPolicy(edges), RandomPolicy(), MaxDistancePolicy()):
        c = pol.choose(dec)
        assert c.index is None and "no candidate" in c.reason


def test_candidates_that_see_no_part_fall_back_to_max_distance():
    belief, edges, _, _ = _setup()
    away = look_at(np.array([[0.3, 0, 0.5], [-0.3, 0, 0.5], [0, 0.4, 0.5]]), np.array([0, 0, 2.0]))
    Ks = np.broadcast_to(K, (3, 3, 3))
    c = NBVPolicy(edges).choose(_decision(belief, away, Ks, (0,)))
    assert c.index == MaxDistancePolicy().choose(_decision(belief, away, Ks, (0,))).index
    assert "fallback" in c.reason
    # no part estimated at all: a safe choice too
    c = NBVPolicy(edges).choose(_decision(SceneBelief.empty(), away, Ks, (0,)))
    assert c.index in (1, 2)


def test_occlusion_aware_nbv_avoids_views_where_the_parts_are_hidden():
    belief, edges, cands, Ks = _setup()
    plain = NBVPolicy(edges).choose(_decision(belief, cands, Ks))
    visib = np.ones((len(cands), len(belief)))
    visib[plain.index] = 0.0  # the paper's favourite candidate sees every part hidden
    aware = NBVPolicy(edges, NBVConfig(occlusion_aware=True)).choose(_decision(belief, cands, Ks, visib=visib))
    assert aware.index != plain.index
    assert aware.scores[plain.index] == pytest.approx(scene_objective(current_entropy(belief).h_6d, belief.ids)[0])


def test_stopping_rule():
    rule = StoppingRule(max_views=4, entropy_threshold=-10.0)
    assert rule.reason(2, 0.0) is None
    assert "budget" in rule.reason(4, 0.0)
    assert "threshold" in rule.reason(3, -11.0)
    assert rule.reason(3, float("nan")) is None
    with pytest.raises(ValueError):
        StoppingRule(max_views=0)


def test_max_distance_metrics_differ_on_a_near_and_a_far_camera():
    from activepose.geometry.viewpoints import look_at
    from activepose.nbv import MaxDistancePolicy
    from activepose.nbv.policies import farthest_candidate

    visited = look_at(np.array([[0.0, 0.0, 0.5]]), np.zeros((1, 3)), up=(0, 1, 0))
    # Candidate 0: same direction, far away; candidate 1: 30° off, close.
    eyes = np.array([[0.0, 0.0, 1.5], [0.25, 0.0, 0.433]])
    cands = look_at(eyes, np.zeros((2, 3)), up=(0, 1, 0))
    rem = np.array([0, 1])
    assert farthest_candidate(cands, rem, visited, "position")[0] == 0
    assert farthest_candidate(cands, rem, visited, "angle")[0] == 1
    with pytest.raises(ValueError, match="metric"):
        MaxDistancePolicy("manhattan")
