"""Pinhole camera: projection and Jacobian, back-projection, rays, intrinsics validation."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from activepose.geometry import camera

FAST = settings(max_examples=75, deadline=None)

Ks = st.builds(
    camera.intrinsics,
    st.floats(100.0, 2000.0),
    st.floats(100.0, 2000.0),
    st.floats(0.0, 1000.0),
    st.floats(0.0, 800.0),
    st.one_of(st.just(0.0), st.floats(-5.0, 5.0)),
)
points = st.tuples(st.floats(-2.0, 2.0), st.floats(-2.0, 2.0), st.floats(0.1, 5.0)).map(np.array)
point_sets = hnp.arrays(float, (6, 3), elements=st.floats(-2.0, 2.0)).map(
    lambda p: np.concatenate([p[:, :2], 0.1 + np.abs(p[:, 2:])], axis=1)
)

K0 = camera.intrinsics(600.0, 610.0, 319.5, 239.5)


@FAST
@given(Ks, points)
def test_project_jacobian_finite_differences(K, p):
    eps = 1e-6
    fd = np.stack(
        [
            (camera.project(K, p + eps * e) - camera.project(K, p - eps * e)) / (2 * eps)
            for e in np.eye(3)
        ],
        axis=-1,
    )
    J = camera.project_jacobian(K, p)
    assert J.shape == (2, 3)
    np.testing.assert_allclose(J, fd, rtol=1e-6, atol=1e-3)


@FAST
@given(Ks, point_sets)
def test_back_project_inverts_project(K, p):
    uv = camera.project(K, p)
    np.testing.assert_allclose(camera.back_project(K, uv, p[:, 2]), p, rtol=1e-10, atol=1e-12)
    rays = camera.pixel_rays(K, uv)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-14)
    np.testing.assert_allclose(rays, p / np.linalg.norm(p, axis=-1, keepdims=True), atol=1e-12)


@FAST
@given(Ks, hnp.arrays(float, (5, 2), elements=st.floats(-100.0, 1500.0)), st.floats(0.05, 10.0))
def test_project_inverts_back_project(K, uv, depth):
    p = camera.back_project(K, uv, depth)
    np.testing.assert_allclose(p[:, 2], depth)
    np.testing.assert_allclose(camera.project(K, p), uv, atol=1e-9)


def test_principal_point_and_pixel_convention():
    # The optical axis hits (cx, cy); with cx = (W - 1)/2 that is the centre of a W-wide image.
    np.testing.assert_allclose(camera.project(K0, [0.0, 0.0, 2.0]), [319.5, 239.5])
    # x right, y down: +x goes to larger u, +y to larger v.
    u, v = camera.project(K0, [0.1, 0.2, 1.0])
    assert u == pytest.approx(319.5 + 60.0) and v == pytest.approx(239.5 + 122.0)


@pytest.mark.parametrize("shape", [(3,), (5, 3), (2, 4, 3)])
def test_batch_shapes(shape):
    rng = np.random.default_rng(0)
    p = rng.uniform(-1, 1, size=shape)
    p[..., 2] = rng.uniform(0.5, 2.0, size=shape[:-1])
    b = shape[:-1]
    uv = camera.project(K0, p)
    assert uv.shape == b + (2,)
    assert camera.project_jacobian(K0, p).shape == b + (2, 3)
    assert camera.back_project(K0, uv, p[..., 2]).shape == shape
    assert camera.back_project(K0, uv, 1.0).shape == shape
    assert camera.pixel_rays(K0, uv).shape == shape


def test_batched_K():
    Ks = np.stack([K0, camera.scale_K(K0, 0.5), camera.intrinsics(300, 300, 100, 80)])
    p = np.array([[0.1, -0.2, 1.0], [0.3, 0.1, 2.0], [-0.2, 0.2, 0.7]])
    uv = camera.project(Ks, p)
    np.testing.assert_allclose(uv, np.stack([camera.project(Ki, pi) for Ki, pi in zip(Ks, p, strict=True)]))
    J = camera.project_jacobian(Ks, p)
    np.testing.assert_allclose(J[1], camera.project_jacobian(Ks[1], p[1]))
    np.testing.assert_allclose(camera.back_project(Ks, uv, p[:, 2]), p, atol=1e-12)


def test_project_rejects_points_behind_camera():
    p = np.array([[0, 0, 1.0], [0, 0, -1.0], [0, 0, 0.0], [1, 1, 2.0], [0, 0, 3.0]])
    with pytest.raises(ValueError, match="2 of 5 points are behind the camera"):
        camera.project(K0, p)
    with pytest.raises(ValueError, match="behind the camera"):
        camera.project_jacobian(K0, p)
    uv = camera.project(K0, p[[0, 1, 3]], check=False)  # inner loops may skip the test
    assert uv.shape == (3, 2)
    with pytest.raises(ValueError, match=r"\(4, 2\)"):
        camera.project(K0, np.ones((4, 2)))


def test_check_K_errors():
    assert camera.check_K(K0) is not None
    assert camera.check_K(np.stack([K0, K0])).shape == (2, 3, 3)
    with pytest.raises(ValueError, match=r"K_rgb must have shape.*\(3, 4\)"):
        camera.check_K(np.zeros((3, 4)), "K_rgb")
    bad = K0.copy()
    bad[0, 2] = np.nan
    with pytest.raises(ValueError, match="K_rgb.*NaN"):
        camera.check_K(bad, "K_rgb")
    for i, j, val, msg in [(0, 0, 0.0, "fx, fy > 0"), (1, 1, -5.0, "fx, fy > 0"),
                           (2, 0, 1.0, "last row"), (2, 2, 2.0, "last row"), (1, 0, 3.0, "upper triangular")]:
        bad = K0.copy()
        bad[i, j] = val
        with pytest.raises(ValueError, match=msg):
            camera.check_K(bad)
    with pytest.raises(ValueError, match="fx, fy > 0"):
        camera.intrinsics(-1.0, 1.0, 0.0, 0.0)


@FAST
@given(Ks, points, st.floats(0.1, 4.0), st.floats(0.1, 4.0))
def test_scale_K_pixel_centre_convention(K, p, sx, sy):
    # Resizing maps pixel edges to pixel edges: u' + 0.5 = (u + 0.5) * sx.
    uv = camera.project(K, p)
    uv2 = camera.project(camera.scale_K(K, sx, sy), p)
    np.testing.assert_allclose(uv2, (uv + 0.5) * [sx, sy] - 0.5, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(camera.scale_K(camera.scale_K(K, sx, sy), 1 / sx, 1 / sy), K, atol=1e-9)


def test_scale_K_examples():
    # A 640x480 image halved: its centre (319.5, 239.5) becomes the centre of 320x240, (159.5, 119.5).
    K2 = camera.scale_K(K0, 0.5)
    np.testing.assert_allclose(K2, camera.intrinsics(300.0, 305.0, 159.5, 119.5))
    np.testing.assert_array_equal(camera.scale_K(K0, 1.0, 1.0), K0)
    with pytest.raises(ValueError, match="> 0"):
        camera.scale_K(K0, 0.0)
