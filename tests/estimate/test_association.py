"""Association: epipolar geometry, Hungarian matching with gating, new objects from the pool, taking
detections back from wrongly paired young objects."""

import dataclasses

import numpy as np
import pytest

from activepose.estimate import association as asc
from activepose.estimate import translation as tr
from activepose.geometry import camera, se3, viewpoints

K0 = camera.intrinsics(554.3, 554.3, 319.5, 239.5)


def project(T_w_c, t):
    return camera.project(K0, se3.transform_points(se3.inv_T(T_w_c), t))


def test_fundamental_matrix_and_calibrated_epipolar_chi2():
    rng = np.random.default_rng(0)
    T = viewpoints.candidate_views(55, seed=1)[[3, 20]]
    t = rng.uniform(-0.1, 0.1, (500, 3))
    ua, ub = project(T[0], t), project(T[1], t)
    F = asc.fundamental_matrix(T[0], K0, T[1], K0)
    xa, xb = np.c_[ua, np.ones(500)], np.c_[ub, np.ones(500)]
    alg = np.einsum("ni,ij,nj->n", xb, F, xa)
    assert np.abs(alg).max() < 1e-9 * np.abs(F).max() * 640**2
    cov = np.broadcast_to(np.diag([2.0, 1.0]), (500, 2, 2))
    na = np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.normal(size=(500, 2)))
    nb = np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.normal(size=(500, 2)))
    d2 = np.diag(asc.epipolar_chi2(ua + na, cov, ub + nb, cov, F))
    assert 0.85 < d2.mean() < 1.15  # χ²(1)


def test_associate_hungarian_with_gating():
    rng = np.random.default_rng(1)
    T = viewpoints.candidate_views(55, seed=2)[0]
    t = np.c_[np.arange(6) * 0.02, np.zeros(6), np.zeros(6)]  # a row of parts 2 cm apart
    cov_t = np.broadcast_to(np.eye(3) * 1e-6, (6, 3, 3))
    perm = rng.permutation(6)
    u = project(T, t)[perm] + rng.normal(scale=1.0, size=(6, 2))
    u[0] += 60.0  # detection perm[0] is far from everything
    cov_u = np.broadcast_to(np.eye(2), (6, 2, 2))
    R_c_w, t_c_w = tr.cameras_from_poses(T)
    m, d, d2 = asc.associate(t, cov_t, u, cov_u, R_c_w, t_c_w, K0)
    assert d2.shape == (6, 6)
    pairs = dict(zip(d.tolist(), m.tolist(), strict=True))
    assert 0 not in pairs  # gated out
    assert all(pairs[k] == perm[k] for k in range(1, 6))
    assert asc.assign(np.full((2, 2), np.inf), 9.0)[0].size == 0
    r, c = asc.assign(np.array([[1.0, np.inf], [2.0, np.inf]]), np.inf)  # no gate, one column unusable
    assert r.tolist() == [0] and c.tolist() == [0]


def _pool(entries):
    """entries: (view, u, owner, fresh)."""
    view = np.array([e[0] for e in entries])
    return asc.Pool(view=view, det=np.arange(len(entries)), u=np.array([e[1] for e in entries], dtype=float),
                    cov=np.broadcast_to(np.eye(2) * 2.25, (len(entries), 2, 2)).copy(),
                    fresh=np.array([e[3] for e in entries]), owner=np.array([e[2] for e in entries]))


def test_supported_hypothesis_takes_detections_from_a_wrong_young_object():
    T = viewpoints.candidate_views(55, seed=3)[[0, 10, 20, 30]]
    R_c_w, t_c_w = tr.cameras_from_poses(T)
    K = np.broadcast_to(K0, (4, 3, 3))
    A = np.array([[0.0, 0.0, 0.02]])
    B = np.array([[0.04, 0.01, 0.02]])
    # young object 7 wrongly paired A in view 0 with B in view 1; A is unexplained in views 1, 2, 3
    pool = _pool([
        (0, project(T[0], A)[0], 7, False),
        (1, project(T[1], B)[0], 7, False),
        (1, project(T[1], A)[0], -1, True),
        (2, project(T[2], A)[0], -1, True),
        (3, project(T[3], A)[0], -1, True),
    ])
    hyps = asc.propose_objects(pool, T, R_c_w, t_c_w, K)
    assert len(hyps) == 1
    h = hyps[0]
    assert h.views.tolist() == [0, 1, 2, 3] and h.pool_index.tolist() == [0, 2, 3, 4]
    assert h.steals == (7,)
    np.testing.assert_allclose(h.t_w_o, A[0], atol=1e-9)



def test_views_outside_the_pool_change_nothing():
    """A long session's older views, which the pool no longer draws on, leave the hypotheses as they are (and the
    fits run over the pool's views only)."""
    rng = np.random.default_rng(5)
    views = viewpoints.candidate_views(55, seed=6)
    T = views[[0, 12, 24, 36]]
    t = rng.uniform(-0.05, 0.05, (5, 3)) * [1, 1, 0.3]
    entries = [(w, u + rng.normal(scale=0.5, size=2), -1, w == 3) for w in range(4) for u in project(T[w], t)]
    pool = _pool(entries)
    hyps = asc.propose_objects(pool, T, *tr.cameras_from_poses(T), np.broadcast_to(K0, (4, 3, 3)))
    assert len(hyps) == 5 and all(len(h.views) == 4 for h in hyps)
    # the same detections as views 40..43 of a 44-view session
    T_long = np.concatenate([views[rng.integers(0, 55, 40)], T])
    shifted = dataclasses.replace(pool, view=pool.view + 40)
    long = asc.propose_objects(shifted, T_long, *tr.cameras_from_poses(T_long), np.broadcast_to(K0, (44, 3, 3)))
    assert len(long) == len(hyps)
    for a, b in zip(hyps, long, strict=True):
        assert (b.views - 40).tolist() == a.views.tolist() and b.dets.tolist() == a.dets.tolist()
        np.testing.assert_allclose(b.t_w_o, a.t_w_o, atol=1e-12)
        np.testing.assert_allclose(b.H, a.H, rtol=1e-9)

def test_two_view_pairs_are_one_to_one_and_respect_the_workspace():
    T = viewpoints.candidate_views(55, seed=4)[[0, 25]]
    R_c_w, t_c_w = tr.cameras_from_poses(T)
    K = np.broadcast_to(K0, (2, 3, 3))
    t = np.array([[0.0, 0.0, 0.02], [0.05, 0.02, 0.01], [-0.04, 0.03, 0.03]])
    entries = [(0, u, -1, True) for u in project(T[0], t)] + [(1, u, -1, True) for u in project(T[1], t)[::-1]]
    hyps = asc.propose_objects(_pool(entries), T, R_c_w, t_c_w, K)
    assert len(hyps) == 3
    for h in hyps:
        i = int(np.argmin(np.linalg.norm(t - h.t_w_o, axis=1)))
        np.testing.assert_allclose(h.t_w_o, t[i], atol=1e-9)
        assert h.dets.tolist() == [i, 5 - i]
    # a workspace that excludes the parts: nothing is created
    far = asc.AssociationConfig(workspace=((1.0, 1.0, 1.0), (2.0, 2.0, 2.0)))
    assert asc.propose_objects(_pool(entries), T, R_c_w, t_c_w, K, far) == []


def test_association_config_validation():
    with pytest.raises(ValueError, match="workspace"):
        asc.AssociationConfig(workspace=((0, 0, 0), (0, 1, 1)))
    with pytest.raises(ValueError, match="gate"):
        asc.AssociationConfig(gate=-1.0)
