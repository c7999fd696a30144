"""Lens distortion (OpenCV's k1, k2, p1, p2, k3): forward model against a scalar reference, its inverse,
pixel and image remaps, coefficient validation."""

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from activepose.geometry import camera, distortion
from activepose.geometry.distortion import (
    check_dist,
    distort_image,
    distort_normalized,
    distort_pixels,
    project_points,
    undistort_image,
    undistort_normalized,
    undistort_pixels,
)

FAST = settings(max_examples=100, deadline=None)
K0 = np.array([[600.0, 0.0, 319.5], [0.0, 610.0, 239.5], [0.0, 0.0, 1.0]])
LENS = [-0.28, 0.09, 0.0012, -0.0008, -0.01]  # a wide-angle lens: strong barrel distortion


def reference_project(P, K, dist):
    """OpenCV's documented model written out point by point, in plain floats."""
    k1, k2, p1, p2, k3 = (list(dist) + [0.0])[:5]
    fx, s, cx, fy, cy = K[0][0], K[0][1], K[0][2], K[1][1], K[1][2]
    out = []
    for X, Y, Z in P:
        x, y = X / Z, Y / Z
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        out.append((fx * xd + s * yd + cx, fy * yd + cy))
    return np.array(out)


@pytest.mark.parametrize("dist", [LENS, LENS[:4], [0.1, -0.02, 0.0, 0.003, 0.001], [0.0, 0.0, 0.002, 0.0]])
def test_forward_model_matches_a_scalar_reference(dist):
    rng = np.random.default_rng(3)
    P = np.column_stack([rng.uniform(-0.4, 0.4, (50, 2)), rng.uniform(0.5, 1.5, 50)])
    K = K0.copy()
    K[0, 1] = 1.5  # skew too
    want = reference_project(P.tolist(), K.tolist(), dist)
    np.testing.assert_allclose(project_points(P, K, dist), want, rtol=0, atol=1e-10)
    # Batched shapes keep their leading axes.
    assert project_points(P.reshape(5, 10, 3), K, dist).shape == (5, 10, 2)
    xy = P[:, :2] / P[:, 2:]
    np.testing.assert_allclose(camera.project(K, np.column_stack([distort_normalized(xy, dist), np.ones(50)])),
                               want, atol=1e-10)


coef = st.floats(-1.0, 1.0)


@FAST
@given(st.floats(-0.6, 0.6), st.floats(-0.6, 0.6), st.floats(-0.3, 0.3), st.floats(-0.05, 0.05),
       st.floats(-0.005, 0.005), st.floats(-0.005, 0.005), st.floats(-0.02, 0.02))
def test_undistort_inverts_distort(x, y, k1, k2, p1, p2, k3):
    dist = [k1, k2, p1, p2, k3]
    xy = np.array([x, y])
    # Only where the model is one-to-one (always so for |k1| <= 0.3 inside r = 0.6; near folds at the corners).
    a, b, c = distortion._jacobian(xy[0], xy[1], np.array(dist))
    assume(a * c - b * b > 0.05)
    back = undistort_normalized(distort_normalized(xy, dist), dist)
    np.testing.assert_allclose(back, xy, rtol=0, atol=1e-9)


def test_corners_of_a_strong_lens_need_the_newton_steps():
    corner = np.array([[319.5 / 600, 239.5 / 600]])
    xd = distort_normalized(corner, [-0.3, 0, 0, 0, 0])
    np.testing.assert_allclose(undistort_normalized(xd, [-0.3, 0, 0, 0, 0]), corner, atol=1e-13)
    # The fixed point alone is 2e-4 off after OpenCV's 5 steps: refused rather than returned.
    assert np.isnan(undistort_normalized(xd, [-0.3, 0, 0, 0, 0], iters=5, newton=0)).all()
    np.testing.assert_allclose(undistort_normalized(xd, [-0.3, 0, 0, 0, 0], iters=60, newton=0), corner, atol=1e-12)


def test_no_inverse_beyond_the_fold_is_nan():
    # r_d = r (1 - 0.3 r²) peaks at 0.70 (r = 1.05): nothing distorts to r_d = 0.8.
    got = undistort_normalized(np.array([[0.8, 0.0], [0.5, 0.0]]), [-0.3, 0, 0, 0])
    assert np.isnan(got[0]).all() and np.isfinite(got[1]).all()


def test_pixels_round_trip_over_the_image():
    v, u = np.mgrid[0:480:7, 0:640:9].astype(float)
    uv = np.stack([u, v], -1)
    back = distort_pixels(undistort_pixels(uv, K0, LENS), K0, LENS)
    np.testing.assert_allclose(back, uv, atol=1e-8)
    # Barrel distortion pulls pinhole pixels towards the principal point, more at the corners.
    d = distort_pixels(np.array([[0.0, 0.0], [319.5, 239.5]]), K0, LENS)
    assert np.all(d[0] > 5.0) and np.allclose(d[1], [319.5, 239.5])


def test_zero_distortion_is_the_identity_exactly():
    rng = np.random.default_rng(0)
    xy = rng.normal(size=(20, 2))
    for zero in (None, [0, 0, 0, 0], np.zeros(5), np.zeros((1, 5))):
        assert np.array_equal(distort_normalized(xy, zero), xy)
        assert np.array_equal(undistort_normalized(xy, zero), xy)
    img = rng.integers(0, 256, (30, 40, 3), dtype=np.uint8)
    assert np.array_equal(undistort_image(img, K0, [0.0] * 5), img)
    assert np.array_equal(distort_image(img, K0, None), img)
    P = np.column_stack([rng.uniform(-1, 1, (20, 2)), rng.uniform(0.5, 2, 20)])
    np.testing.assert_allclose(project_points(P, K0, None), camera.project(K0, P), atol=1e-12)


@pytest.mark.parametrize("bad, match", [
    ([0.1, 0.2, 0.3], r"cam 7: distortion needs 4 or 5 coefficients .* got 3: \[0.1, 0.2, 0.3\]"),
    ([0.1] * 6, r"cam 7: .*got 6"),
    ([0.1] * 8, r"cam 7: .*got 8 \(8: the rational model, not supported\)"),
    ([0.1, np.nan, 0.0, 0.0], r"cam 7: distortion coefficients must be finite, got \[0.1, nan, 0.0, 0.0\]"),
    ([0.1, 0.0, np.inf, 0.0, 0.0], r"cam 7: .*finite"),
    ("0.1 0 0 0", r"cam 7: distortion must be 4 or 5 numbers .*'0.1 0 0 0'"),
    (["0.1", "0", "0", "0"], r"cam 7: distortion coefficients must be numbers, got \['0.1'"),
    ([0.1, None, 0.0, 0.0], r"cam 7: .*must be numbers"),
    ([[0.1, 0.0], [0.0, 0.0]], r"cam 7: .*shape \(2, 2\)"),
])
def test_check_dist_errors_name_the_field(bad, match):
    with pytest.raises(ValueError, match=match):
        check_dist(bad, "cam 7")


def test_check_dist_accepts_opencv_forms():
    assert check_dist(None) is None and check_dist([0, 0, 0, 0, 0]) is None
    np.testing.assert_array_equal(check_dist([0.1, 0.2, 0.3, 0.4]), [0.1, 0.2, 0.3, 0.4, 0.0])
    np.testing.assert_array_equal(check_dist(np.array([[1, 2, 3, 4, 5]])), [1, 2, 3, 4, 5])
    assert check_dist(np.array([[1], [2], [3], [4], [5]])).dtype == float


def _pattern(H, W):
    v, u = np.mgrid[0:H, 0:W].astype(float)
    return 0.5 + 0.25 * np.sin(u / 9.0) * np.cos(v / 11.0) + 0.2 * np.sin((u + v) / 23.0)


def test_undistort_image_recovers_a_distorted_smooth_pattern():
    H, W = 120, 160
    K = np.array([[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]])
    img = np.stack([_pattern(H, W), 1.0 - _pattern(H, W)], -1)
    dimg = distort_image(img, K, LENS)
    assert dimg.shape == img.shape and dimg.dtype == img.dtype
    assert np.abs(dimg - img).max() > 0.2  # the remap moved things
    back = undistort_image(dimg, K, LENS)
    inner = (slice(15, H - 15), slice(20, W - 20))
    assert np.abs(back[inner] - img[inner]).max() < 0.01
    # Barrel: the distorted camera sees past the pinhole render's corners, which it has no pixels for.
    assert np.all(dimg[0, 0] == 0) and np.all(dimg[10:-10, 10:-10] != 0)
    u8 = np.round(255 * img[..., 0]).astype(np.uint8)
    back8 = undistort_image(distort_image(u8, K, LENS), K, LENS)
    assert back8.dtype == np.uint8 and back8.shape == (H, W)
    assert np.abs(back8[inner].astype(int) - u8[inner]).max() <= 3


def test_image_remaps_move_a_spot_where_the_point_maps_go():
    H, W = 120, 160
    K = np.array([[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]])
    v, u = np.mgrid[0:H, 0:W].astype(float)
    p = np.array([25.0, 20.0])  # pinhole pixel near a corner
    spot = np.exp(-((u - p[0]) ** 2 + (v - p[1]) ** 2) / (2 * 1.5 ** 2))
    got = distort_image(spot, K, LENS)
    centroid = np.array([(got * u).sum(), (got * v).sum()]) / got.sum()
    want = distort_pixels(p, K, LENS)
    assert np.linalg.norm(want - p) > 3
    np.testing.assert_allclose(centroid, want, atol=0.15)
    q = np.array([30.0, 100.0])  # distorted pixel
    spot = np.exp(-((u - q[0]) ** 2 + (v - q[1]) ** 2) / (2 * 1.5 ** 2))
    got = undistort_image(spot, K, LENS)
    centroid = np.array([(got * u).sum(), (got * v).sum()]) / got.sum()
    np.testing.assert_allclose(centroid, undistort_pixels(q, K, LENS), atol=0.15)


def test_sampling_maps_are_built_once_per_camera_and_size():
    img = np.zeros((40, 50, 3), np.uint8)
    K = np.array([[50.0, 0.0, 24.5], [0.0, 50.0, 19.5], [0.0, 0.0, 1.0]])
    undistort_image(img, K, LENS)
    key = ("undistort", K.tobytes(), check_dist(LENS).tobytes(), 40, 50)
    m = distortion._MAPS[key]
    undistort_image(img + 1, K, LENS)
    assert distortion._MAPS[key] is m
    for n in range(distortion.MAP_CACHE_SIZE + 1):
        undistort_image(img, K, [0.01 * (n + 1), 0, 0, 0])
    assert len(distortion._MAPS) == distortion.MAP_CACHE_SIZE and key not in distortion._MAPS


def test_image_input_is_checked():
    with pytest.raises(ValueError, match=r"undistort_image: expected an \(H, W\) or \(H, W, C\) image, got shape"):
        undistort_image(np.zeros(5), K0, LENS)
    with pytest.raises(ValueError, match=r"undistort_image: K must have shape \(3, 3\), got \(2, 3, 3\)"):
        undistort_image(np.zeros((4, 4)), np.stack([K0, K0]), LENS)
    with pytest.raises(ValueError, match="bool"):
        distort_image(np.zeros((4, 4), bool), K0, LENS)
    with pytest.raises(ValueError, match="behind the camera"):
        project_points(np.array([[0.0, 0.0, -1.0]]), K0, LENS)
