"""Measurement simulator: calibrated centre noise, view-dependent σ, outliers, detection, determinism."""

import numpy as np
import pytest

from activepose.estimate import simulate as sim
from activepose.geometry import camera, se3, so3, viewpoints
from activepose.objects import builtin_part

K0 = camera.intrinsics(554.3, 554.3, 319.5, 239.5)
T_CAM = viewpoints.look_at(np.array([0.0, 0.0, 0.6]), np.zeros(3))


def parts(n, rng, spread=0.05):
    R = so3.random_rotation(rng, n)
    t = np.c_[rng.uniform(-spread, spread, (n, 2)), np.zeros(n)]
    return se3.make_T(R, t)


def test_centre_noise_is_drawn_from_the_reported_covariance():
    rng = np.random.default_rng(0)
    T_w_o = parts(400, rng)
    view = sim.simulate_view(T_w_o, T_CAM, K0, sim.NoiseModel(), rng)
    m = view.measurements
    p_c = se3.transform_points(se3.inv_T(T_CAM), T_w_o[view.gt_index, :3, 3])
    e = m.u - camera.project(K0, p_c)
    d2 = np.einsum("ni,nij,nj->n", e, np.linalg.inv(m.cov_u), e)
    assert 1.75 < d2.mean() < 2.25  # χ²(2): mean 2, s.e. 0.1
    ratio = np.sqrt(np.linalg.eigvalsh(m.cov_u)).T
    assert (ratio[1] / ratio[0]).max() > 1.2  # anisotropic


def test_sigma_grows_with_depth_occlusion_and_foreshortening():
    n = sim.NoiseModel()
    f = sim.noise_factor(n, np.array([0.6, 1.2, 0.6, 0.6]), np.array([1.0, 1.0, 0.5, 1.0]), np.array([1, 1, 1, 0.0]))
    assert f[0] == pytest.approx(1.0)
    assert f[1] == pytest.approx(2.0)
    assert f[2] == pytest.approx(2.0)  # 1 + 2·0.5
    assert f[3] == pytest.approx(2.0)  # edge-on
    const = sim.NoiseModel.constant()
    assert np.allclose(sim.noise_factor(const, np.array([0.3, 1.5]), np.array([0.2, 1.0]), np.array([0.0, 1.0])), 1)


def test_outlier_rate_kinds_and_inlier_orientation_noise():
    rng = np.random.default_rng(1)
    model = builtin_part("zigzag")
    T_w_o = parts(2000, rng)
    noise = sim.NoiseModel.constant(rot_sigma_deg=5.0, outlier_rate=0.2)
    v = sim.simulate_view(T_w_o, T_CAM, K0, noise, rng, symmetries=model.symmetries,
                          flip_axes=sim.confusion_axes(model.points, model.symmetries))
    out = v.kind != sim.INLIER
    assert 0.17 < out.mean() < 0.23
    assert set(np.unique(v.kind)) == {sim.INLIER, sim.RANDOM, sim.FLIP, sim.INPLANE}
    R_true = (se3.inv_T(T_CAM) @ T_w_o[v.gt_index])[:, :3, :3]
    ang = so3.angle_between(v.measurements.R_c_o, R_true)
    inl = ang[~out]
    # the angle of an isotropic rotation-vector error with per-axis σ: E[θ²] = 3σ²
    assert np.sqrt(np.mean(inl**2)) == pytest.approx(np.radians(5.0) * np.sqrt(3), rel=0.1)
    assert np.degrees(ang[v.kind == sim.FLIP]).min() > 150  # half-turns, with the same noise
    assert np.all(v.measurements.score > 0)


def test_symmetric_equivalents_are_reported():
    rng = np.random.default_rng(2)
    model = builtin_part("gear")
    T_w_o = parts(300, rng)
    v = sim.simulate_view(T_w_o, T_CAM, K0, sim.NoiseModel.constant(rot_sigma_deg=0.0, outlier_rate=0.0), rng,
                          symmetries=model.symmetries)
    R_true = (se3.inv_T(T_CAM) @ T_w_o[v.gt_index])[:, :3, :3]
    raw = np.degrees(so3.angle_between(v.measurements.R_c_o, R_true))
    best = np.degrees(so3.angle_between(v.measurements.R_c_o[:, None], R_true[:, None] @ model.symmetries).min(1))
    assert raw.max() > 20 and best.max() < 1e-6


def test_detection_depends_on_visibility_and_image_bounds():
    rng = np.random.default_rng(3)
    T_w_o = parts(6, rng)
    T_w_o[5, :3, 3] = [2.0, 0.0, 0.0]  # far outside the field of view
    vis = np.array([0.05, 0.09, 0.5, 0.9, 1.0, 1.0])
    for seed in range(20):
        v = sim.simulate_view(T_w_o, T_CAM, K0, sim.NoiseModel(), seed, visib=vis)
        assert set(v.gt_index.tolist()) == {2, 3, 4}
    lowvis = sim.simulate_view(T_w_o[:1], T_CAM, K0, sim.NoiseModel(), 0, visib=np.array([0.3])).sigma_px
    full = sim.simulate_view(T_w_o[:1], T_CAM, K0, sim.NoiseModel(), 0, visib=np.array([1.0])).sigma_px
    assert lowvis[0] > full[0]


def test_false_detections_and_determinism():
    T_w_o = parts(10, np.random.default_rng(4))
    noise = sim.NoiseModel(false_detections=3.0)
    a = sim.simulate_views(T_w_o, np.stack([T_CAM, T_CAM]), K0, noise, 5)
    b = sim.simulate_views(T_w_o, np.stack([T_CAM, T_CAM]), K0, noise, 5)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.measurements.u, y.measurements.u)
        np.testing.assert_array_equal(x.gt_index, y.gt_index)
    n_false = sum(int((v.gt_index < 0).sum()) for v in a)
    assert n_false > 0
    assert all(np.all(v.kind[v.gt_index < 0] == sim.CLUTTER) for v in a)


@pytest.mark.parametrize(
    "kw, message",
    [
        (dict(sigma_px=0.0), "sigma_px"),
        (dict(rot_sigma_deg=-1.0), "rot_sigma_deg"),
        (dict(anisotropy=0.5), "anisotropy"),
        (dict(outlier_rate=1.5), "outlier_rate"),
        (dict(outlier_mix=(0.0, 0.0, 0.0)), "outlier_mix"),
        (dict(detect_visib=(0.5, 0.2)), "detect_visib"),
        (dict(covariance_scale=0.0), "covariance_scale"),
    ],
)
def test_noise_model_validation(kw, message):
    with pytest.raises(ValueError, match=message):
        sim.NoiseModel(**kw)
