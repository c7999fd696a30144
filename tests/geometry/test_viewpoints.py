"""Viewpoints: look-at poses, Fibonacci spheres, template view spheres, candidate views over a bin."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from activepose.geometry import camera, se3, so3, viewpoints

FAST = settings(max_examples=75, deadline=None)

K0 = camera.intrinsics(600.0, 600.0, 319.5, 239.5)
positions = hnp.arrays(float, 3, elements=st.floats(-3.0, 3.0))
directions = (
    hnp.arrays(float, 3, elements=st.floats(-1.0, 1.0))
    .filter(lambda v: np.linalg.norm(v) > 0.1)
    .map(lambda v: v / np.linalg.norm(v))
)


def _probe_directions(n=5000):
    s = np.random.default_rng(0).normal(size=(n, 3))
    return s / np.linalg.norm(s, axis=1, keepdims=True)


def _covering_radius(dirs, probes):
    """Largest angle from any probe direction to its nearest direction in ``dirs``."""
    return np.arccos(np.clip(probes @ dirs.T, -1.0, 1.0)).min(axis=1).max()


@FAST
@given(positions, directions, st.floats(0.01, 3.0), directions)
def test_look_at(target, view, dist, up):
    eye = target - dist * view
    T_w_c = viewpoints.look_at(eye, target, up)
    se3.check_T(T_w_c, "T_w_c")
    R = T_w_c[:3, :3]
    np.testing.assert_allclose(T_w_c[:3, 3], eye)
    np.testing.assert_allclose(R[:, 2], view, atol=1e-12)
    p_c = se3.transform_points(se3.inv_T(T_w_c), target)
    assert p_c[2] == pytest.approx(dist)
    np.testing.assert_allclose(camera.project(K0, p_c), [319.5, 239.5], atol=1e-6)
    if np.linalg.norm(np.cross(view, up)) > 1e-3:
        assert abs(R[:, 0] @ up) < 1e-12  # no roll: image rows stay level w.r.t. up
        assert R[:, 1] @ up < 0.0  # and up points up in the image (y is down)


def test_look_at_up_parallel_to_view_direction():
    down = viewpoints.look_at([0.0, 0.0, 1.0], [0.0, 0.0, 0.0])
    se3.check_T(down)
    np.testing.assert_allclose(down[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-15)  # fallback up +y
    up_view = viewpoints.look_at([0.0, 0.0, -1.0], [0.0, 0.0, 0.0])
    se3.check_T(up_view)
    np.testing.assert_allclose(up_view[:3, 2], [0, 0, 1])
    along_y = viewpoints.look_at([0.0, 0.0, 0.0], [0.0, 2.0, 0.0], up=[0.0, 1.0, 0.0])  # fallback +x
    se3.check_T(along_y)
    np.testing.assert_allclose(along_y[:3, 2], [0, 1, 0])
    with pytest.raises(ValueError, match="coincide"):
        viewpoints.look_at(np.ones(3), np.ones(3))


@pytest.mark.parametrize("shape", [(3,), (5, 3), (2, 4, 3)])
def test_look_at_batched(shape):
    rng = np.random.default_rng(1)
    eye = rng.normal(size=shape) + [0.0, 0.0, 5.0]
    T = viewpoints.look_at(eye, np.zeros(3))
    assert T.shape == shape[:-1] + (4, 4)
    flat = T.reshape(-1, 4, 4)
    one_by_one = np.stack([viewpoints.look_at(e, np.zeros(3)) for e in eye.reshape(-1, 3)])
    np.testing.assert_allclose(flat, one_by_one)
    # A degenerate pose in a batch gets the fallback without disturbing the others.
    Tb = viewpoints.look_at(np.array([[0.0, 0.0, 2.0], [1.0, 0.0, 2.0]]), np.zeros(3))
    assert np.all(so3.is_rotation(Tb[:, :3, :3]))
    np.testing.assert_allclose(Tb[1], viewpoints.look_at([1.0, 0.0, 2.0], np.zeros(3)))
    with pytest.raises(ValueError, match=r"\(5, 2\)"):
        viewpoints.look_at(np.zeros((5, 2)), np.ones(3))


@pytest.mark.parametrize("n", [1, 2, 50, 200])
def test_fibonacci_sphere(n):
    d = viewpoints.fibonacci_sphere(n)
    assert d.shape == (n, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-15)
    if n >= 50:
        assert np.linalg.norm(d.mean(axis=0)) < 1e-3  # balanced
        ang = np.arccos(np.clip(d @ d.T, -1, 1))
        np.fill_diagonal(ang, np.inf)
        nn = ang.min(axis=1)
        assert nn.min() > 0.8 * nn.max()  # no clumps
        assert _covering_radius(d, _probe_directions()) < 0.85 * np.sqrt(4 * np.pi / n)  # no holes


@pytest.mark.parametrize("max_polar_deg", [10.0, 45.0, 90.0, 135.0])
def test_fibonacci_hemisphere(max_polar_deg):
    d = viewpoints.fibonacci_hemisphere(100, max_polar_deg)
    assert d.shape == (100, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-15)
    assert np.all(d[:, 2] >= np.cos(np.radians(max_polar_deg)))
    probes = _probe_directions()
    probes = probes[probes[:, 2] >= np.cos(np.radians(max_polar_deg))]
    cap_area = 2 * np.pi * (1 - np.cos(np.radians(max_polar_deg)))
    assert _covering_radius(d, probes) < np.sqrt(cap_area / 100)  # random points: ~2-3x this
    with pytest.raises(ValueError, match="max_polar_deg"):
        viewpoints.fibonacci_hemisphere(10, 0.0)


def test_view_sphere_rotations():
    n_views, n_inplane, z_r = 300, 6, 0.5
    R, d = viewpoints.view_sphere_rotations(n_views, n_inplane, return_directions=True)
    assert R.shape == (n_views * n_inplane, 3, 3) and d.shape == (n_views * n_inplane, 3)
    assert np.all(so3.is_rotation(R, atol=1e-12))
    np.testing.assert_array_equal(viewpoints.view_sphere_rotations(n_views, n_inplane), R)
    # Object at t_c_o = [0, 0, z_r]: camera centre in the object frame is z_r d, origin on the axis.
    t_c_o = np.array([0.0, 0.0, z_r])
    cam_o = -np.einsum("nji,j->ni", R, t_c_o)
    np.testing.assert_allclose(cam_o, z_r * d, atol=1e-12)
    # Equivalently the optical axis, seen from the object, points from the camera back to the origin.
    minus_z = np.broadcast_to([0.0, 0.0, -1.0], d.shape)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R, d), minus_z, atol=1e-12)
    # In-plane steps are rotations about the optical axis by 2π/n_inplane.
    R_rel = R[1] @ R[0].T
    np.testing.assert_allclose(R_rel, so3.exp([0.0, 0.0, 2 * np.pi / n_inplane]), atol=1e-12)
    assert len(np.unique(np.round(d, 12), axis=0)) == n_views
    # The distinct view directions cover the sphere without holes.
    assert _covering_radius(d[::n_inplane], _probe_directions()) < np.radians(10.0)


def test_view_sphere_rotations_cap():
    R, d = viewpoints.view_sphere_rotations(40, 1, max_polar_deg=60.0, return_directions=True)
    assert R.shape == (40, 3, 3)
    assert np.all(d[:, 2] >= 0.5)
    with pytest.raises(ValueError, match="n_inplane"):
        viewpoints.view_sphere_rotations(10, 0)


def _check_candidates(T, center, distance_range, max_polar_deg):
    assert np.all(so3.is_rotation(T[:, :3, :3], atol=1e-12))
    se3.check_T(T, "T_w_c")
    offset = T[:, :3, 3] - center
    dist = np.linalg.norm(offset, axis=1)
    assert np.all((dist >= distance_range[0] - 1e-12) & (dist <= distance_range[1] + 1e-12))
    assert np.all(T[:, 2, 3] > center[2])  # above the floor
    polar = np.degrees(np.arccos(offset[:, 2] / dist))
    assert np.all(polar <= max_polar_deg + 1e-9)
    p_c = se3.transform_points(se3.inv_T(T), center)
    np.testing.assert_allclose(p_c[:, 2], dist, atol=1e-12)
    principal = np.broadcast_to([319.5, 239.5], (len(T), 2))
    np.testing.assert_allclose(camera.project(K0, p_c), principal, atol=1e-8)
    np.testing.assert_allclose(T[:, 1, 0], 0.0, atol=1e-12)  # camera x ⟂ world +y: stable in-plane
    assert np.all(T[:, 1, 1] < 0)  # world +y towards the image top
    return dist


def test_candidate_views_default():
    T = viewpoints.candidate_views()
    assert T.shape == (55, 4, 4)
    dist = _check_candidates(T, np.zeros(3), (0.4, 0.8), 45.0)
    assert dist.min() < 0.42 and dist.max() > 0.78  # spread over the whole range
    assert abs(np.median(dist) - 0.6) < 0.03
    np.testing.assert_array_equal(viewpoints.candidate_views(), T)  # deterministic


@pytest.mark.parametrize("seed", [None, 0, 7])
def test_candidate_views_options(seed):
    center = np.array([0.3, -0.1, 0.05])
    T = viewpoints.candidate_views(30, center, (0.5, 0.6), max_polar_deg=80.0, seed=seed)
    assert T.shape == (30, 4, 4)
    _check_candidates(T, center, (0.5, 0.6), 80.0)
    np.testing.assert_array_equal(viewpoints.candidate_views(30, center, (0.5, 0.6), 80.0, seed=seed), T)
    if seed is not None:
        assert not np.allclose(viewpoints.candidate_views(30, center, (0.5, 0.6), 80.0), T)


def test_candidate_views_errors():
    with pytest.raises(ValueError, match="max_polar_deg"):
        viewpoints.candidate_views(max_polar_deg=100.0)
    with pytest.raises(ValueError, match="distance_range"):
        viewpoints.candidate_views(distance_range=(0.8, 0.4))
    with pytest.raises(ValueError, match=r"\(2,\)"):
        viewpoints.candidate_views(center=(0.0, 0.0))


def test_package_exports():
    import activepose.geometry as g

    for name in g.__all__:
        assert hasattr(g, name)
    assert g.look_at is viewpoints.look_at and g.make_T is se3.make_T
