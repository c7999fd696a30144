"""Fisher information, Jacobians against finite differences, entropies and the GMM bound."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from activepose.estimate import differential_entropy, estimate_translation, mixture_entropy_upper_bound
from activepose.geometry import camera, look_at, so3
from activepose.nbv import (
    EdgePoints,
    InformationConfig,
    SceneBelief,
    build_belief,
    current_entropy,
    entropy_from_information,
    gmm_entropy_upper_bound,
    image_extent_px,
    orientation_information,
    pose_entropy,
    predict_entropy,
    resolution_weight,
    rotation_jacobian,
    translation_information,
    translation_jacobian,
)

K = camera.intrinsics(550.0, 560.0, 319.5, 239.5)


def _cam(rng, target=(0.0, 0.0, 0.0)):
    d = rng.normal(size=3)
    d[2] = abs(d[2]) + 0.5
    target = np.asarray(target)
    return look_at(target + 0.6 * d / np.linalg.norm(d), target)


seeds = st.integers(0, 2**31 - 1)


@settings(max_examples=30, deadline=None)
@given(seeds)
def test_translation_jacobian_matches_finite_differences(seed):
    rng = np.random.default_rng(seed)
    T = _cam(rng)[None]
    t = rng.uniform(-0.05, 0.05, size=(1, 3))
    J, front = translation_jacobian(t, T, K)
    assert front.all()

    def proj(x):
        p = np.linalg.inv(T[0]) @ np.r_[x, 1.0]
        return camera.project(K, p[:3])

    eps = 1e-6
    num = np.stack([(proj(t[0] + eps * e) - proj(t[0] - eps * e)) / (2 * eps) for e in np.eye(3)], -1)
    np.testing.assert_allclose(J[0, 0], num, rtol=1e-5, atol=1e-3)


@settings(max_examples=30, deadline=None)
@given(seeds)
def test_rotation_jacobian_matches_finite_differences(seed):
    rng = np.random.default_rng(seed)
    T = _cam(rng)
    R = so3.random_rotation(rng)
    t = rng.uniform(-0.05, 0.05, size=3)
    x = rng.uniform(-0.03, 0.03, size=(5, 3))
    J, front = rotation_jacobian(R, t, x, T, K)
    assert J.shape == (5, 2, 3) and front.all()

    def proj(phi):
        p_w = (so3.exp(phi) @ R @ x.T).T + t
        p_c = (np.linalg.inv(T) @ np.c_[p_w, np.ones(5)].T).T[:, :3]
        return camera.project(K, p_c)

    eps = 1e-6
    num = np.stack([(proj(eps * e) - proj(-eps * e)) / (2 * eps) for e in np.eye(3)], -1)
    np.testing.assert_allclose(J, num, rtol=1e-5, atol=1e-3)


@settings(max_examples=20, deadline=None)
@given(seeds)
def test_orientation_information_is_the_stacked_jtj(seed):
    rng = np.random.default_rng(seed)
    T = np.stack([_cam(rng) for _ in range(4)])
    R = so3.random_rotation(rng, 4)
    t = rng.uniform(-0.05, 0.05, size=(4, 3))
    x = rng.uniform(-0.03, 0.03, size=(4, 7, 3))
    w = rng.uniform(0, 1, size=(4, 7))
    info = orientation_information(R, t, x, T, K, w, edge_sigma_px=2.0)
    J, _ = rotation_jacobian(R, t, x, T, K)
    ref = np.einsum("np,npra,nprb->nab", w, J, J) / 4.0
    np.testing.assert_allclose(info, ref, rtol=1e-8, atol=1e-6 * np.abs(ref).max())


def test_translation_information_gives_the_estimator_covariance():
    """equ_trans_cov: inverse of the summed per-view information is the Gauss-Newton covariance."""
    rng = np.random.default_rng(3)
    T = np.stack([_cam(rng) for _ in range(5)])
    t = np.array([0.01, -0.02, 0.03])
    u = np.array([camera.project(K, (np.linalg.inv(Tk) @ np.r_[t, 1])[:3]) for Tk in T])
    cov_u = np.tile(np.eye(2) * 1.5**2, (5, 1, 1))
    _, cov = estimate_translation(u, cov_u, T, K)
    info = translation_information(t[None], T, K, 1.5)[0].sum(axis=0)
    np.testing.assert_allclose(np.linalg.inv(info), cov, rtol=1e-4)


def test_entropies_match_the_estimator_and_the_bound_holds():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 3, 3))
    cov = A @ np.swapaxes(A, -1, -2) * 1e-3 + np.eye(3) * 1e-4
    np.testing.assert_allclose(entropy_from_information(np.linalg.inv(cov)), differential_entropy(cov), rtol=1e-10)
    w = np.array([0.5, 0.3, 0.2])
    h = differential_entropy(cov[:3])
    np.testing.assert_allclose(gmm_entropy_upper_bound(w, h), mixture_entropy_upper_bound(w, cov[:3]), rtol=1e-12)
    # the bound is above a Monte-Carlo estimate of the true mixture entropy
    means = np.array([[0, 0, 0], [0.05, 0, 0], [0, 0.05, 0.0]])
    k = rng.choice(3, size=20000, p=w)
    L = np.linalg.cholesky(cov[:3])
    xs = means[k] + np.einsum("nij,nj->ni", L[k], rng.normal(size=(20000, 3)))
    inv = np.linalg.inv(cov[:3])
    d = xs[:, None] - means[None]
    logp = -0.5 * np.einsum("nci,cij,ncj->nc", d, inv, d) - 0.5 * np.linalg.slogdet(2 * np.pi * cov[:3])[1]
    h_mc = -np.mean(np.log(np.exp(logp) @ w))
    assert gmm_entropy_upper_bound(w, h) >= h_mc - 0.02
    # padding components (weight 0) do not count; a part without components is NaN
    np.testing.assert_allclose(gmm_entropy_upper_bound(np.r_[w, 0.0], np.r_[h, 99.0]), gmm_entropy_upper_bound(w, h))
    assert np.isnan(gmm_entropy_upper_bound(np.zeros(2), np.zeros(2)))
    assert pose_entropy(1.0, np.nan, 2.0, 3.0) == 2.0


def _belief(rng, M=5, C=2):
    t = rng.uniform(-0.1, 0.1, size=(M, 3)) * [1, 1, 0.3]
    R = so3.random_rotation(rng, M * C).reshape(M, C, 3, 3)
    w = np.tile(np.array([0.7, 0.3])[:C] / np.array([0.7, 0.3])[:C].sum(), (M, 1))
    cfg = InformationConfig()
    return SceneBelief(np.arange(M), t, np.tile(np.eye(3) * 1e5, (M, 1, 1)) + cfg.prior_t, R, w,
                       np.tile(np.eye(3) * 1e2, (M, C, 1, 1)) + cfg.prior_R)


def _edges(rng):
    return EdgePoints(np.eye(3), rng.uniform(-0.02, 0.02, size=(3, 16, 3)))


@settings(max_examples=15, deadline=None)
@given(seeds)
def test_a_view_never_raises_entropy_and_hidden_views_give_nothing(seed):
    rng = np.random.default_rng(seed)
    b, edges = _belief(rng), _edges(rng)
    T = np.stack([_cam(rng) for _ in range(6)])
    now = current_entropy(b)
    pe = predict_entropy(b, T, K, edges)
    assert pe.h_6d.shape == (6, 5)
    assert np.all(pe.h_t <= now.h_t + 1e-9) and np.all(pe.h_phi <= now.h_phi + 1e-9)
    assert np.all(pe.h_6d < now.h_6d)  # every part is in view of every camera here
    hidden = predict_entropy(b, T, K, edges, visib=np.zeros((6, 5)))
    np.testing.assert_allclose(hidden.h_6d, np.broadcast_to(now.h_6d, (6, 5)))
    half = predict_entropy(b, T, K, edges, visib=np.full((6, 5), 0.5))
    assert np.all((half.h_6d >= pe.h_6d - 1e-9) & (half.h_6d <= now.h_6d + 1e-9))


def test_a_camera_looking_away_gives_nothing():
    rng = np.random.default_rng(1)
    b, edges = _belief(rng), _edges(rng)
    away = look_at(np.array([0, 0, 0.6]), np.array([0, 0, 1.2]))[None]
    pe = predict_entropy(b, away, K, edges)
    np.testing.assert_allclose(pe.h_6d, current_entropy(b).h_6d)


def test_belief_survives_degenerate_covariances():
    from activepose.estimate import Component, ObjectEstimate

    comp = Component(np.eye(3), 1.0, np.eye(3) * 0.01, 1.0, (0,))
    obj = ObjectEstimate(0, np.eye(4), np.zeros(3), np.zeros((3, 3)), np.eye(3), np.eye(3), (comp,), 0.0, 0.0, 0.0,
                         (0,), (0,), (), 0)
    rng = np.random.default_rng(0)
    T = _cam(rng)[None]
    b = build_belief([obj], T, K, _edges(rng))
    assert np.all(np.isfinite(current_entropy(b).h_6d))
    assert len(build_belief([], T, K, _edges(rng))) == 0


def test_edge_points_from_a_bank_follow_the_view():
    class Bank:  # the TemplateBank fields EdgePoints.from_bank reads
        view = np.array([0, 0, 1])
        R_c_o = np.stack([np.eye(3), np.eye(3), so3.exp(np.array([np.pi, 0, 0]))])
        edge_points_o = np.stack([np.full((10, 3), 1.0), np.full((10, 3), 2.0)])
        n_edge = np.array([10, 4])

    e = EdgePoints.from_bank(Bank, n_points=4)
    assert e.points.shape == (2, 4, 3)
    np.testing.assert_allclose(e.dirs, [[0, 0, -1], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(e.select(np.array([[0, 0, 3.0], [0.1, 0, -1]]))[:, 0, 0], [2.0, 1.0])
    with pytest.raises(ValueError):
        EdgePoints(np.zeros((2, 3)) + 1, np.zeros((3, 4, 3)))


@settings(max_examples=15, deadline=None)
@given(seeds)
def test_a_reference_depth_makes_a_view_worth_the_same_near_or_far(seed):
    """σ ∝ z_ref / z: moving a camera along its ray to the part leaves the centre's information exactly the
    same (its Jacobian is ∝ 1/z on the axis) and the edge points' nearly (perspective across a 4 cm part);
    with constant σ (paper) the nearer camera is worth more. At z = z_ref both models agree."""
    rng = np.random.default_rng(seed)
    b, edges = _belief(rng, M=1), _edges(rng)
    d = rng.normal(size=3)
    d[2] = abs(d[2]) + 0.5
    d /= np.linalg.norm(d)
    t = b.t[0]
    T = np.stack([look_at(t + r * d, t) for r in (0.4, 0.6, 0.8)])
    cfg = InformationConfig(reference_depth_m=0.6)
    ref = predict_entropy(b, T, K, edges, cfg)
    np.testing.assert_allclose(ref.h_t[0], ref.h_t[2], atol=1e-6)
    np.testing.assert_allclose(ref.h_phi[0], ref.h_phi[2], atol=0.05)
    paper = predict_entropy(b, T, K, edges)
    assert paper.h_t[0, 0] < paper.h_t[1, 0] < paper.h_t[2, 0]
    np.testing.assert_allclose(ref.h_6d[1], paper.h_6d[1])
    with pytest.raises(ValueError, match="reference_depth_m"):
        InformationConfig(reference_depth_m=0.0)


def test_a_reference_depth_weighs_past_views_alike():
    """The belief's orientation information from a past view at depth z scales by (z / z_ref)² — the same
    model as the predictions, so a past and a predicted view from one place count the same."""
    from activepose.estimate import Component, ObjectEstimate

    rng = np.random.default_rng(3)
    comp = Component(np.eye(3), 1.0, np.eye(3) * 0.01, 1.0, (0,))
    obj = ObjectEstimate(0, np.eye(4), np.zeros(3), np.eye(3) * 1e-6, np.eye(3), np.eye(3), (comp,), 0.0, 0.0,
                         0.0, (0,), (0,), (), 0)
    edges = _edges(rng)
    for r in (0.4, 0.9):
        T = look_at(np.array([0.1, 0.0, r]), np.zeros(3))[None]
        z = np.linalg.norm([0.1, 0.0, r])
        cfg = InformationConfig(reference_depth_m=0.6)
        paper, ref = build_belief([obj], T, K, edges), build_belief([obj], T, K, edges, cfg)
        np.testing.assert_allclose(ref.info_R - cfg.prior_R, (z / 0.6) ** 2 * (paper.info_R - cfg.prior_R),
                                   rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(ref.info_t, paper.info_t)  # the estimator's own covariance, untouched


@settings(max_examples=30, deadline=None)
@given(seeds)
def test_image_extent_is_the_larger_side_of_the_projected_points(seed):
    rng = np.random.default_rng(seed)
    R, t = so3.random_rotation(rng, 1)[0], rng.uniform(-0.05, 0.05, 3)
    pts = rng.uniform(-0.03, 0.03, size=(16, 3))
    T = _cam(rng)
    T_c_w = np.linalg.inv(T)
    uv = np.array([camera.project(K, T_c_w[:3, :3] @ (R @ x + t) + T_c_w[:3, 3]) for x in pts])  # one point at a time
    want = max(np.ptp(uv[:, 0]), np.ptp(uv[:, 1]))
    np.testing.assert_allclose(image_extent_px(R, t, pts, T, K), want, rtol=1e-9)
    behind = look_at(t - 0.5 * T[:3, 2], t - 1.0 * T[:3, 2])  # looking away from the part
    assert image_extent_px(R, t, pts, behind, K) == 0.0


def test_the_resolution_model_leaves_small_images_alone_and_weighs_large_ones_down():
    """σ ∝ image size above ``resolution_px``: a part imaged larger than that from a near camera is worth
    what it is worth at the distance where it is imaged exactly that large, and never more; below it the
    paper's model holds unchanged."""
    np.testing.assert_allclose(resolution_weight(np.array([50.0, 100.0, 200.0]), 100.0), [1.0, 1.0, 0.25])
    np.testing.assert_allclose(resolution_weight(np.array([500.0]), None), [1.0])
    rng = np.random.default_rng(5)
    b, edges = _belief(rng, M=1), _edges(rng)
    t = b.t[0]
    T = np.stack([look_at(t + np.array([0.0, 0.0, r]), t) for r in (0.2, 0.5, 1.0)])
    ext = image_extent_px(b.R[0, 0], t, edges.points[0], T, K)
    assert ext[0] > 80.0 > ext[1] > ext[2]  # 4 cm of part: ~110 px at 0.2 m, ~44 px at 0.5 m
    cfg = InformationConfig(resolution_px=80.0)
    paper, res = predict_entropy(b, T, K, edges), predict_entropy(b, T, K, edges, cfg)
    np.testing.assert_allclose(res.h_6d[1:], paper.h_6d[1:])      # small images: unchanged
    assert res.h_t[0, 0] > paper.h_t[0, 0] and res.h_phi[0, 0] > paper.h_phi[0, 0]  # the near view is worth less
    assert res.h_6d[0, 0] < current_entropy(b).h_6d[0, 0]          # ... yet still something
    with pytest.raises(ValueError, match="resolution_px"):
        InformationConfig(resolution_px=-1.0)
