"""Camera-pose error: the camera Jacobian against finite differences, the camera's share of a centre's covariance,
the joint correction of cameras and points, and the scene estimator with a calibration error and with one wrong
view."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from activepose.estimate import (
    EXACT_CAMERAS,
    SIMULATED_SCENE,
    AssociationConfig,
    CameraConfig,
    NoiseModel,
    SceneEstimator,
    bundle_adjust,
    camera_covariance,
    camera_jacobian,
    simulate_views,
)
from activepose.evaluate import evaluate_scene
from activepose.evaluate.conditions import perturb_cameras
from activepose.geometry import camera, se3, so3, viewpoints
from activepose.objects import builtin_part

K0 = camera.intrinsics(554.3, 554.3, 319.5, 239.5)
BIN = ((-0.18, -0.14, -0.02), (0.18, 0.14, 0.12))
CFG = dataclasses.replace(SIMULATED_SCENE, association=AssociationConfig(workspace=BIN))


def _uv(p_c, delta):
    """Image of ``p_c`` from the camera moved by ``delta = (ρ, φ)``: ``p' = Exp(φ) p + ρ``."""
    return camera.project(K0, so3.exp(delta[3:]) @ p_c + delta[:3])


@settings(max_examples=40, deadline=None)
@given(st.floats(-0.2, 0.2), st.floats(-0.15, 0.15), st.floats(0.3, 1.2))
def test_camera_jacobian_matches_finite_differences(x, y, z):
    p = np.array([x, y, z])
    J = camera_jacobian(p[None], K0)[0]
    eps = 1e-7
    num = np.stack([(_uv(p, eps * e) - _uv(p, -eps * e)) / (2 * eps) for e in np.eye(6)], axis=1)
    np.testing.assert_allclose(J, num, rtol=1e-5, atol=1e-3)


def test_camera_covariance_is_the_propagated_pose_error():
    rng = np.random.default_rng(0)
    uv, z = np.array([[100.0, 400.0]]), 0.7
    C = camera_covariance(uv, z, K0, 2e-3, np.radians(0.3))[0]
    p = camera.back_project(K0, uv, np.array([z]))[0]
    draws = rng.normal(size=(20000, 6)) * np.r_[np.full(3, 2e-3), np.full(3, np.radians(0.3))]
    pix = np.array([_uv(p, d) for d in draws])
    np.testing.assert_allclose(np.cov(pix.T), C, atol=0.02 * np.trace(C))
    # the rotation's share does not depend on the depth, the translation's falls with it
    far = camera_covariance(uv, 2 * z, K0, 0.0, np.radians(0.3))[0]
    np.testing.assert_allclose(far, camera_covariance(uv, z, K0, 0.0, np.radians(0.3))[0], rtol=1e-9)
    np.testing.assert_allclose(camera_covariance(uv, 2 * z, K0, 2e-3, 0.0)[0],
                               camera_covariance(uv, z, K0, 2e-3, 0.0)[0] / 4, rtol=1e-9)


def _bin_and_cameras(seed, M=16, V=8):
    rng = np.random.default_rng(seed)
    q = rng.uniform([-0.12, -0.09, 0.0], [0.12, 0.09, 0.05], (M, 3))
    T_w_c = viewpoints.candidate_views(V, distance_range=(0.4, 0.8), max_polar_deg=40, seed=seed)
    return rng, q, T_w_c


def _centres(q, T_w_c):
    T_c_w = se3.inv_T(T_w_c)
    p = np.einsum("vij,mj->mvi", T_c_w[:, :3, :3], q) + T_c_w[:, :3, 3]
    return camera.project(K0, p, check=False)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bundle_adjust_recovers_a_hand_eye_error(seed):
    rng, q, T_w_c = _bin_and_cameras(seed)
    stated = perturb_cameras(T_w_c, 2.0, 0.3, rng, shared=True)
    u = _centres(q, T_w_c)
    M, V = u.shape[:2]
    T_c_w = se3.inv_T(stated)
    q0 = q + rng.normal(0, 3e-3, q.shape)
    W = np.tile(np.eye(2), (M, V, 1, 1))
    args = (q0, u, W, np.ones((M, V), bool), T_c_w[:, :3, :3], T_c_w[:, :3, 3], np.repeat(K0[None], V, 0))
    ad = bundle_adjust(*args, shared_sigma=(2e-3, np.radians(0.3)))
    held = bundle_adjust(*args, view_sigma=(1e-9, 1e-9))  # the stated cameras, held
    err, err_held = (np.linalg.norm(a.q_w - q, axis=1) for a in (ad, held))
    assert np.max(err) < 1e-3 and np.median(err) < 0.25 * np.median(err_held)
    fixed = np.array([se3.make_T(c.R, c.rho) @ T for c, T in zip(ad.views, T_c_w, strict=True)])
    err_t, err_R = se3.pose_error(se3.inv_T(fixed), T_w_c)
    was_t, was_R = se3.pose_error(stated, T_w_c)
    assert np.max(err_t) < 0.5 * np.min(was_t) and np.max(err_R) < 0.75 * np.min(was_R)
    assert ad.shared.mahalanobis2 < 22.46


def test_bundle_adjust_leaves_exact_cameras_alone():
    rng, q, T_w_c = _bin_and_cameras(3)
    u = _centres(q, T_w_c) + rng.normal(0, 0.5, (16, 8, 2))
    T_c_w = se3.inv_T(T_w_c)
    W = np.tile(np.eye(2) / 0.25, (16, 8, 1, 1))
    args = (q, u, W, np.ones((16, 8), bool), T_c_w[:, :3, :3], T_c_w[:, :3, 3], np.repeat(K0[None], 8, 0))
    ad = bundle_adjust(*args, shared_sigma=(1e-3, np.radians(0.1)), view_sigma=(2e-4, np.radians(0.02)))
    # the priors' σ bound how far noise can move the scene (the world frame is the stated cameras')
    assert np.max(np.linalg.norm(ad.q_w - q, axis=1)) < 1.5e-3
    assert ad.shared.mahalanobis2 < 22.46 and max(c.mahalanobis2 for c in ad.views) < 22.46
    with pytest.raises(ValueError, match="nothing to adjust"):
        bundle_adjust(q, u, W, np.ones((16, 8), bool), T_c_w[:, :3, :3], T_c_w[:, :3, 3], np.repeat(K0[None], 8, 0))


NOISE = NoiseModel.constant(1.0, 4.0, 0.0)


def _run(model, T_w_o, T_w_c_true, T_w_c_stated, config, seed=1):
    sims = simulate_views(T_w_o, T_w_c_true, K0, NOISE, seed, None, model.symmetries)
    est = SceneEstimator(model, config)
    for v, s in enumerate(sims):
        est.add_view(s.measurements, T_w_c_stated[v], K0)
    return est


def _bin(rng, n=14):
    t = np.c_[rng.uniform(-0.1, 0.1, n), rng.uniform(-0.07, 0.07, n), rng.uniform(0.0, 0.04, n)]
    return se3.make_T(so3.random_rotation(rng, n), t)


def _errors(model, est, T_w_o):
    objs = est.objects()
    ev = evaluate_scene(np.stack([o.T_w_o for o in objs]), T_w_o, model.points, model, model.diameter)
    e = np.full(len(T_w_o), np.inf)
    for g, i in enumerate(ev.match):
        if i >= 0:
            e[g] = np.linalg.norm(objs[i].t_w_o - T_w_o[g, :3, 3])
    return ev, e


def test_a_calibration_error_is_corrected():
    model = builtin_part("zigzag")
    rng = np.random.default_rng(4)
    T_w_o = _bin(rng)
    T_w_c = viewpoints.candidate_views(55, seed=21)[::7]
    stated = perturb_cameras(T_w_c, 2.0, 0.3, np.random.default_rng(9), shared=True)
    exact = _run(model, T_w_o, T_w_c, stated, CFG)
    cam = CameraConfig(sigma_mm=2.0, sigma_deg=0.3, view_sigma_mm=0.2, view_sigma_deg=0.02)
    fixed = _run(model, T_w_o, T_w_c, stated, dataclasses.replace(CFG, camera=cam))
    _, e_exact = _errors(model, exact, T_w_o)
    ev, e_fixed = _errors(model, fixed, T_w_o)
    assert np.all(np.isfinite(e_fixed))
    assert np.median(e_fixed) < 0.7 * np.median(e_exact[np.isfinite(e_exact)])
    res = fixed.view_residuals
    assert len(res) == len(T_w_c) and not any(r.left_out for r in res) and not fixed.warnings
    assert all(r.parts >= 4 for r in res[3:])


@pytest.mark.parametrize("offset", ["5cm", "5deg"])
def test_one_wrong_view_is_named_and_left_out(offset):
    model = builtin_part("zigzag")
    rng = np.random.default_rng(5)
    T_w_o = _bin(rng)
    T_w_c = viewpoints.candidate_views(55, seed=23)[::7]
    bad = 4
    stated = T_w_c.copy()
    R = np.eye(3) if offset == "5cm" else so3.exp([np.radians(5), 0, 0])
    E = se3.make_T(R, [0.05, 0, 0] if offset == "5cm" else np.zeros(3))
    stated[bad] = se3.inv_T(E @ se3.inv_T(T_w_c[bad]))
    keep = [v for v in range(len(T_w_c)) if v != bad]
    for cam in (EXACT_CAMERAS, CameraConfig()):
        cfg = dataclasses.replace(CFG, camera=cam)
        without = _run(model, T_w_o, T_w_c[keep], T_w_c[keep], cfg)
        est = _run(model, T_w_o, T_w_c, stated, cfg)
        assert any(f"view {bad}:" in w for w in est.warnings), est.warnings
        assert est.view_residuals[bad].left_out
        assert sum(r.left_out for r in est.view_residuals) == 1
        ev_w, _ = _errors(model, without, T_w_o)
        ev, _ = _errors(model, est, T_w_o)
        assert ev.strict_rate >= ev_w.strict_rate - 1e-9 and ev.add_rate >= ev_w.add_rate - 1e-9
        assert ev.n_false <= ev_w.n_false


def test_camera_config_refuses_bad_values():
    with pytest.raises(ValueError, match="sigma_mm"):
        CameraConfig(sigma_mm=-1)
    with pytest.raises(ValueError, match="view_sigma_deg"):
        CameraConfig(view_sigma_deg=float("nan"))


def test_consistent_shift_tells_a_moved_view_from_one_with_parts_hidden():
    from activepose.estimate.cameras import consistent_shift

    rng = np.random.default_rng(2)
    P = rng.uniform([200, 150], [440, 330], (16, 2))
    moved = P[:12] + [45.0, -20.0] + rng.normal(0, 1.0, (12, 2))
    shift, n, still, chance = consistent_shift(P, moved, 6.0)
    np.testing.assert_allclose(shift, [45, -20], atol=3)
    assert n >= 11 and still <= 2 and chance <= 2
    hidden = P[rng.permutation(16)[:6]] + rng.normal(0, 1.0, (6, 2))  # a crowded view: few found, none moved
    shift, n, still, _ = consistent_shift(P, hidden, 6.0)
    assert still == 6 and n == 6
    assert consistent_shift(P[:0], moved, 6.0)[1] == 0


@pytest.mark.parametrize("seed", [4, 6])
def test_exact_cameras_stay_as_stated_where_the_evidence_prefers_them(seed):
    """With exact poses a correction only fits the centres' noise: its evidence loses to the stated poses', so no
    view is moved; the same bin with a 2 mm / 0.3° calibration error is corrected with the default σ."""
    model = builtin_part("zigzag")
    T_w_o = _bin(np.random.default_rng(seed))
    T_w_c = viewpoints.candidate_views(55, seed=21)[::7]
    cfg = dataclasses.replace(CFG, camera=CameraConfig())
    est = _run(model, T_w_o, T_w_c, T_w_c, cfg)
    assert all(r.parts == 0 for r in est.view_residuals), est.view_residuals
    stated = perturb_cameras(T_w_c, 2.0, 0.3, np.random.default_rng(9), shared=True)
    moved = _run(model, T_w_o, T_w_c, stated, cfg)
    assert sum(r.parts > 0 for r in moved.view_residuals) >= len(T_w_c) - 1
