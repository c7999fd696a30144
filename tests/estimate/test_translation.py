"""Translation: Jacobian vs finite differences, Gauss-Newton vs scipy least_squares, covariance calibration,
χ² gating, incremental refinement, bad input."""

import logging

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import least_squares

from activepose.estimate import translation as tr
from activepose.geometry import camera, se3, so3, viewpoints

FAST = settings(max_examples=30, deadline=None)
K0 = camera.intrinsics(554.3, 554.3, 319.5, 239.5)


def make_views(rng, n_views, t_w_o=None, sigma=1.5, aniso=True):
    """Cameras over a bin looking at its centre, the centres of one point and noisy measurements."""
    T_w_c = viewpoints.candidate_views(55, seed=int(rng.integers(1 << 30)))[rng.choice(55, n_views, replace=False)]
    t = rng.uniform(-0.08, 0.08, 3) * [1, 1, 0.5] + [0, 0, 0.03] if t_w_o is None else np.asarray(t_w_o)
    covs = []
    for _ in range(n_views):
        a = rng.uniform(1.0, 2.0) if aniso else 1.0
        R2 = so3.exp(np.array([0, 0, rng.uniform(0, np.pi)]))[:2, :2]
        covs.append(sigma**2 * R2 @ np.diag([a, 1 / a]) @ R2.T)
    cov = np.array(covs)
    p_c = se3.transform_points(se3.inv_T(T_w_c), t[None])[:, 0]
    u_true = camera.project(K0, p_c)
    u = u_true + np.einsum("vij,vj->vi", np.linalg.cholesky(cov), rng.normal(size=(n_views, 2)))
    return t, u, cov, T_w_c, u_true


def reference_fit(u, cov, T_w_c, K, t0):
    """Slow, obviously correct: scipy least_squares on the whitened residuals, numerical Jacobian."""
    L_inv = np.linalg.inv(np.linalg.cholesky(cov))

    def res(t):
        p_c = se3.transform_points(se3.inv_T(T_w_c), t[None])[:, 0]
        r = camera.project(K, p_c, check=False) - u
        return np.einsum("vij,vj->vi", L_inv, r).ravel()

    sol = least_squares(res, t0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    J = sol.jac
    return sol.x, np.linalg.inv(J.T @ J), float(np.sum(sol.fun**2))


@FAST
@given(st.integers(0, 2**32 - 1), st.integers(1, 6))
def test_jacobian_matches_finite_differences(seed, n_views):
    rng = np.random.default_rng(seed)
    t, _u, _cov, T_w_c, _ = make_views(rng, n_views)
    J = tr.translation_jacobian(t, T_w_c, K0)
    assert J.shape == (n_views, 2, 3)
    eps = 1e-7

    def f(x):
        return camera.project(K0, se3.transform_points(se3.inv_T(T_w_c), x[None])[:, 0])

    fd = np.stack([(f(t + eps * e) - f(t - eps * e)) / (2 * eps) for e in np.eye(3)], axis=-1)
    np.testing.assert_allclose(J, fd, rtol=1e-6, atol=1e-3)
    # batched form agrees with the single-point form
    Jb = tr.translation_jacobian(np.stack([t, t]), T_w_c, K0)
    np.testing.assert_allclose(Jb[1], J)


@FAST
@given(st.integers(0, 2**32 - 1), st.integers(2, 8))
def test_gauss_newton_matches_least_squares_reference(seed, n_views):
    rng = np.random.default_rng(seed)
    t, u, cov, T_w_c, _ = make_views(rng, n_views)
    res = tr.fit_translation(u, cov, T_w_c, K0, gate=np.inf)  # no gating: compare the pure solver
    t_ref, cov_ref, cost_ref = reference_fit(u, cov, T_w_c, K0, t + 0.01)
    np.testing.assert_allclose(res.t_w_o, t_ref, atol=1e-9)
    np.testing.assert_allclose(res.cov, cov_ref, rtol=1e-4, atol=1e-14)
    assert res.cost == pytest.approx(cost_ref, rel=1e-6, abs=1e-9)
    assert res.entropy == pytest.approx(0.5 * np.log((2 * np.pi * np.e) ** 3 * np.linalg.det(cov_ref)), abs=1e-3)


def test_noise_free_recovery_and_contract_shapes():
    rng = np.random.default_rng(3)
    t, _u, cov, T_w_c, u_true = make_views(rng, 5)
    t_est, cov_t = tr.estimate_translation(u_true, cov, T_w_c, K0)
    assert t_est.shape == (3,) and cov_t.shape == (3, 3)
    np.testing.assert_allclose(t_est, t, atol=1e-10)
    np.testing.assert_allclose(cov_t, cov_t.T)
    assert np.all(np.linalg.eigvalsh(cov_t) > 0)
    # per-view K gives the same answer
    t2, _ = tr.estimate_translation(u_true, cov, T_w_c, np.broadcast_to(K0, (5, 3, 3)))
    np.testing.assert_allclose(t2, t, atol=1e-10)


def test_covariance_is_calibrated_nees():
    rng = np.random.default_rng(7)
    nees = []
    for _ in range(300):
        t, u, cov, T_w_c, _ = make_views(rng, int(rng.integers(2, 9)))
        res = tr.fit_translation(u, cov, T_w_c, K0, gate=np.inf)
        e = res.t_w_o - t
        nees.append(e @ np.linalg.solve(res.cov, e))
    # χ²(3): mean 3, standard error of the mean of 300 draws ≈ 0.14
    assert 2.5 < np.mean(nees) < 3.5


def test_entropy_falls_as_views_are_added():
    rng = np.random.default_rng(11)
    t, u, cov, T_w_c, _ = make_views(rng, 6)
    h = [tr.fit_translation(u[:k], cov[:k], T_w_c[:k], K0, gate=np.inf).entropy for k in range(2, 7)]
    assert np.all(np.diff(h) < 0)
    c = tr.fit_translation(u, cov, T_w_c, K0).cov
    assert tr.differential_entropy(c) == pytest.approx(0.5 * np.log((2 * np.pi * np.e) ** 3 * np.linalg.det(c)))
    assert np.isnan(tr.differential_entropy(-np.eye(3)))


def test_outlier_view_is_rejected_and_reported(caplog):
    rng = np.random.default_rng(5)
    t, u, cov, T_w_c, _ = make_views(rng, 6)
    u_bad = u.copy()
    u_bad[2] += [25.0, -10.0]
    res = tr.fit_translation(u_bad, cov, T_w_c, K0)
    assert res.rejected.tolist() == [2]
    assert res.used.tolist() == [0, 1, 3, 4, 5]
    assert res.chi2[2] > tr.CHI2_2DOF_99
    clean = tr.fit_translation(np.delete(u, 2, 0), np.delete(cov, 2, 0), np.delete(T_w_c, 2, 0), K0, gate=np.inf)
    np.testing.assert_allclose(res.t_w_o, clean.t_w_o, atol=1e-12)
    with caplog.at_level(logging.WARNING, logger="activepose.estimate.translation"):
        t_est, _ = tr.estimate_translation(u_bad, cov, T_w_c, K0)
    assert "rejected" in caplog.text and "[2]" in caplog.text
    np.testing.assert_allclose(t_est, clean.t_w_o, atol=1e-12)


def test_outlier_in_the_first_pair_does_not_poison_the_start():
    rng = np.random.default_rng(8)
    t, u, cov, T_w_c, _ = make_views(rng, 5)
    u[0] += [60.0, 40.0]
    res = tr.fit_translation(u, cov, T_w_c, K0)
    assert res.rejected.tolist() == [0]
    assert np.linalg.norm(res.t_w_o - t) < 0.005


def test_two_inconsistent_views_are_flagged_not_singled_out():
    rng = np.random.default_rng(9)
    t, u, cov, T_w_c, _ = make_views(rng, 2)
    # move one centre along the direction that breaks the epipolar constraint
    res_ok = tr.fit_translation(u, cov, T_w_c, K0)
    assert res_ok.consistent and res_ok.dof == 1
    for shift in ([40.0, 0.0], [0.0, 40.0]):
        r = tr.fit_translation(u + [shift, [0.0, 0.0]], cov, T_w_c, K0)
        if not r.consistent:
            break
    assert not r.consistent
    assert len(r.rejected) == 0 and np.all(np.isnan(r.chi2))


def test_view_seeing_the_point_behind_it_is_rejected():
    rng = np.random.default_rng(12)
    t, u, cov, T_w_c, _ = make_views(rng, 4)
    # a fifth camera looking away from the point: whatever it measured, the point is behind it
    T_away = viewpoints.look_at(np.array([0.0, 0.0, 0.5]), np.array([0.0, 0.0, 1.5]))
    res = tr.fit_translation(np.r_[u, [[320.0, 240.0]]], np.r_[cov, cov[:1]], np.r_[T_w_c, T_away[None]], K0)
    assert res.rejected.tolist() == [4]
    assert np.isinf(res.chi2[4])


def test_incremental_refinement_equals_batch():
    rng = np.random.default_rng(13)
    t, u, cov, T_w_c, _ = make_views(rng, 7)
    R_c_w, t_c_w = tr.cameras_from_poses(T_w_c)
    K = np.broadcast_to(K0, (7, 3, 3))
    W = np.linalg.inv(cov)
    valid = np.zeros((1, 7), dtype=bool)
    valid[0, :2] = True
    t_k = tr.triangulate(u[:2], T_w_c[:2], K0)[None]
    for k in range(2, 8):
        valid[0, :k] = True
        t_k, H, _c, _it, ok = tr.gauss_newton(t_k, u[None], W[None], valid, R_c_w, t_c_w, K)
        assert ok[0]
        batch = tr.fit_translation(u[:k], cov[:k], T_w_c[:k], K0, gate=np.inf)
        np.testing.assert_allclose(t_k[0], batch.t_w_o, atol=1e-9)
        np.testing.assert_allclose(np.linalg.inv(H[0]), batch.cov, rtol=1e-6)


def test_deletion_chi2_equals_leave_one_out_innovation():
    rng = np.random.default_rng(14)
    t, u, cov, T_w_c, _ = make_views(rng, 6, sigma=0.5)
    res = tr.fit_translation(u, cov, T_w_c, K0, gate=np.inf)
    R_c_w, t_c_w = tr.cameras_from_poses(T_w_c)
    for k in range(6):
        keep = np.arange(6) != k
        loo = tr.fit_translation(u[keep], cov[keep], T_w_c[keep], K0, gate=np.inf)
        d2 = tr.innovation_chi2(loo.t_w_o[None], loo.cov[None], u[k:k + 1], cov[k:k + 1], R_c_w[k], t_c_w[k], K0)
        assert res.chi2[k] == pytest.approx(float(d2[0, 0]), rel=2e-3, abs=1e-6)


def test_triangulate_exact_and_parallel_rays_refused():
    rng = np.random.default_rng(15)
    t, _u, _cov, T_w_c, u_true = make_views(rng, 3)
    np.testing.assert_allclose(tr.triangulate(u_true, T_w_c, K0), t, atol=1e-10)
    same = np.stack([T_w_c[0], T_w_c[0]])
    with pytest.raises(ValueError, match="parallel"):
        tr.triangulate(u_true[[0, 0]], same, K0)
    with pytest.raises(ValueError, match="depth|parallel|pair"):
        tr.estimate_translation(u_true[[0, 0]], np.stack([np.eye(2)] * 2), same, K0)


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda a: a.update(u=a["u"][:1], cov=a["cov"][:1], T=a["T"][:1]), "at least 2 views"),
        (lambda a: a["u"].__setitem__((1, 0), np.nan), "NaN"),
        (lambda a: a["cov"].__setitem__(1, np.diag([1.0, -1.0])), "positive definite"),
        (lambda a: a["cov"].__setitem__(1, np.ones((2, 2))), "singular"),
        (lambda a: a["cov"].__setitem__((1, 0, 1), 0.5), "symmetric"),
        (lambda a: a["cov"].__setitem__((0, 0, 0), np.inf), "NaN or infinite"),
        (lambda a: a["T"].__setitem__((1, 0, 0), 2.0), "not a rotation"),
        (lambda a: a["T"].__setitem__((1, 0, 3), np.nan), "NaN"),
        (lambda a: a.update(u=a["u"][:, :1]), r"shape \(K, 2\)"),
        (lambda a: a.update(cov=a["cov"][:2]), r"\(3, 2, 2\)"),
        (lambda a: a.update(K=np.eye(4)), r"\(3, 3\) or \(3, 3, 3\)"),
    ],
)
def test_bad_input_raises_clear_errors(mutate, message):
    rng = np.random.default_rng(16)
    _t, u, cov, T_w_c, _ = make_views(rng, 3)
    a = {"u": u.copy(), "cov": cov.copy(), "T": T_w_c.copy(), "K": K0}
    mutate(a)
    with pytest.raises(ValueError, match=message):
        tr.estimate_translation(a["u"], a["cov"], a["T"], a["K"])


def test_every_view_behind_raises():
    eyes = np.array([[0.0, 0.0, 0.5], [0.1, 0.0, 0.5]])
    T_away = viewpoints.look_at(eyes, eyes + [0.0, 0.0, 1.0])
    # these two rays diverge: their closest points lie behind the cameras
    with pytest.raises(ValueError, match="front"):
        tr.estimate_translation(np.array([[320.0, 240.0], [300.0, 240.0]]), np.stack([np.eye(2)] * 2), T_away, K0)


def test_gauss_newton_refuses_a_point_that_runs_off_to_infinity():
    """Two cameras side by side whose centres' rays diverge slightly: from a start that the views fix
    (0.5 m ahead) the fit slides out along the rays, where H vanishes. ``ok`` must say so and the
    iteration must not fail on the singular H (seen on held-out bins with wrong pairings of parts)."""
    T_w_c = np.stack([se3.make_T(np.eye(3), [x, 0.0, 0.0]) for x in (-0.1, 0.1)])
    R_c_w, t_c_w = tr.cameras_from_poses(T_w_c)
    K = np.broadcast_to(K0, (2, 3, 3))
    W = np.broadcast_to(np.eye(2), (1, 2, 2, 2))
    t0 = np.array([[0.0, 0.0, 0.5]])
    valid = np.ones((1, 2), dtype=bool)

    def fit(d_px, max_iter=50):
        u = np.tile(K0[:2, 2], (1, 2, 1)) + [[[-d_px, 0.0], [d_px, 0.0]]]
        return tr.gauss_newton(t0, u, W, valid, R_c_w, t_c_w, K, max_iter=max_iter)

    for d_px in (0.3, 0.0):  # diverging, parallel
        assert fit(d_px, max_iter=0)[4][0]  # the start is fixed by the views
        t, H, _c, _it, ok = fit(d_px)
        assert not ok[0] and t[0, 2] > 1e3
    t, _H, _c, _it, ok = fit(-3.0)  # converging rays: a proper point, 0.1 m / (3 px / f) ahead
    assert ok[0] and t[0, 2] == pytest.approx(0.1 * K0[0, 0] / 3.0, rel=1e-6)


def test_chi2_constants_are_scipy_s_quantiles():
    from scipy.stats import chi2

    assert tr.CHI2_2DOF_99 == pytest.approx(chi2.ppf(0.99, 2), rel=1e-12)
    assert tr.CHI2_1DOF_99 == pytest.approx(chi2.ppf(0.99, 1), rel=1e-12)
    assert tr.CHI2_2DOF_95 == pytest.approx(chi2.ppf(0.95, 2), rel=1e-12)
