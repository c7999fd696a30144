"""SE(3): exp/log, closed-form inverse, point transforms, validation, pose error."""

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from activepose.geometry import se3, so3

FAST = settings(max_examples=60, deadline=None)

unit_vectors = (
    hnp.arrays(float, 3, elements=st.floats(-1.0, 1.0))
    .filter(lambda v: np.linalg.norm(v) > 0.1)
    .map(lambda v: v / np.linalg.norm(v))
)
translations = hnp.arrays(float, 3, elements=st.floats(-2.0, 2.0))


def twists(lo: float, hi: float):
    return st.builds(
        lambda rho, n, th: np.concatenate([rho, n * th]), translations, unit_vectors, st.floats(lo, hi)
    )


def random_T(rng, n=None):
    return se3.make_T(so3.random_rotation(rng, n), rng.uniform(-1, 1, size=(3,) if n is None else (n, 3)))


seeds = st.integers(0, 2**32 - 1)


@FAST
@given(st.one_of(twists(0.0, np.pi - 1e-3), twists(1e-12, 1e-5), twists(np.pi - 1e-3, np.pi - 1e-9)))
def test_se3_log_exp_roundtrip(xi):
    np.testing.assert_allclose(se3.se3_log(se3.se3_exp(xi)), xi, atol=1e-9)


@FAST
@given(twists(0.0, 3.0))
def test_se3_exp_matches_matrix_exponential(xi):
    A = np.zeros((4, 4))
    A[:3, :3] = so3.hat(xi[3:])
    A[:3, 3] = xi[:3]
    np.testing.assert_allclose(se3.se3_exp(xi), scipy.linalg.expm(A), atol=1e-12)


@FAST
@given(seeds)
def test_se3_exp_log_roundtrip_random(seed):
    T = random_T(np.random.default_rng(seed), 10)
    xi = se3.se3_log(T)
    assert xi.shape == (10, 6)
    assert np.all(np.linalg.norm(xi[:, 3:], axis=-1) <= np.pi)
    np.testing.assert_allclose(se3.se3_exp(xi), T, atol=1e-12)


def test_se3_exp_special_cases():
    np.testing.assert_array_equal(se3.se3_exp(np.zeros(6)), np.eye(4))
    T = se3.se3_exp(np.array([0.1, -0.2, 0.3, 0, 0, 0]))
    np.testing.assert_allclose(T, se3.make_T(np.eye(3), [0.1, -0.2, 0.3]), atol=1e-15)
    with pytest.raises(ValueError, match=r"\(5,\)"):
        se3.se3_exp(np.zeros(5))


@FAST
@given(seeds)
def test_inv_T(seed):
    T = random_T(np.random.default_rng(seed), 7)
    Ti = se3.inv_T(T)
    np.testing.assert_allclose(T @ Ti, np.broadcast_to(np.eye(4), T.shape), atol=1e-14)
    np.testing.assert_allclose(Ti, np.linalg.inv(T), atol=1e-13)
    np.testing.assert_allclose(se3.inv_T(T[0]), Ti[0], atol=0)
    se3.check_T(Ti)


@FAST
@given(seeds)
def test_transform_points(seed):
    rng = np.random.default_rng(seed)
    T_a_b, T_b_c = random_T(rng, 3), random_T(rng, 3)
    p = rng.normal(size=(5, 3))
    ph = np.concatenate([p, np.ones((5, 1))], axis=1)
    expect = np.einsum("kij,nj->kni", T_a_b, ph)[..., :3]
    np.testing.assert_allclose(se3.transform_points(T_a_b, p), expect, atol=1e-14)
    # Composition: p_a = T_a_b (T_b_c p_c).
    np.testing.assert_allclose(
        se3.transform_points(T_a_b @ T_b_c, p),
        se3.transform_points(T_a_b, se3.transform_points(T_b_c, p)),
        atol=1e-13,
    )
    np.testing.assert_allclose(
        se3.transform_points(se3.inv_T(T_a_b), se3.transform_points(T_a_b, p)),
        np.broadcast_to(p, (3, 5, 3)),
        atol=1e-13,
    )


def test_transform_points_shapes():
    rng = np.random.default_rng(3)
    T1, Tk = random_T(rng), random_T(rng, 4)
    assert se3.transform_points(T1, np.zeros((6, 3))).shape == (6, 3)
    assert se3.transform_points(T1, np.zeros((2, 6, 3))).shape == (2, 6, 3)
    assert se3.transform_points(Tk, np.zeros((6, 3))).shape == (4, 6, 3)
    assert se3.transform_points(Tk, np.zeros((4, 6, 3))).shape == (4, 6, 3)
    np.testing.assert_allclose(se3.transform_points(T1, np.zeros(3)), T1[:3, 3])
    assert se3.transform_points(Tk, np.zeros(3)).shape == (4, 3)
    with pytest.raises(ValueError, match=r"\(6, 2\)"):
        se3.transform_points(T1, np.zeros((6, 2)))
    with pytest.raises(ValueError, match=r"\(3, 4\)"):
        se3.transform_points(np.zeros((3, 4)), np.zeros((6, 3)))
    with pytest.raises(ValueError, match="broadcast"):
        se3.transform_points(Tk, np.zeros((3, 6, 3)))


def test_make_T_broadcasts():
    R = so3.exp(np.array([0.1, 0.2, 0.3]))
    T = se3.make_T(R, np.arange(15.0).reshape(5, 3))
    assert T.shape == (5, 4, 4)
    np.testing.assert_array_equal(T[:, 3], np.broadcast_to([0, 0, 0, 1], (5, 4)))
    np.testing.assert_array_equal(T[2, :3, :3], R)
    assert se3.make_T(np.broadcast_to(R, (2, 3, 3, 3)), np.zeros(3)).shape == (2, 3, 4, 4)
    with pytest.raises(ValueError, match=r"\(3, 2\)"):
        se3.make_T(np.eye(3)[:, :2], np.zeros(3))
    with pytest.raises(ValueError, match="broadcast"):
        se3.make_T(np.broadcast_to(R, (2, 3, 3)), np.zeros((5, 3)))


def test_check_T_errors():
    rng = np.random.default_rng(4)
    T = random_T(rng, 2)
    assert se3.check_T(T, "T_w_c") is not None
    with pytest.raises(ValueError, match=r"T_w_c must have shape.*\(3, 4\)"):
        se3.check_T(np.zeros((3, 4)), "T_w_c")
    bad = T.copy()
    bad[1, 0, 3] = np.nan
    with pytest.raises(ValueError, match=r"T_w_c.*NaN"):
        se3.check_T(bad, "T_w_c")
    bad = T.copy()
    bad[1, 3, 0] = 0.5
    with pytest.raises(ValueError, match=r"T_w_c.*last row.*index \(1,\)"):
        se3.check_T(bad, "T_w_c")
    bad = T.copy()
    bad[0, :3, :3] *= 1.1
    with pytest.raises(ValueError, match=r"T_w_c\[\.\.\., :3, :3\].*not a rotation"):
        se3.check_T(bad, "T_w_c")
    bad = T[0].copy()
    bad[:3, 0] *= -1
    with pytest.raises(ValueError, match=r"T_c_o.*det=-1"):
        se3.check_T(bad, "T_c_o")


@FAST
@given(seeds, st.floats(0.0, np.pi), translations)
def test_pose_error(seed, angle, dt):
    rng = np.random.default_rng(seed)
    T = random_T(rng)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    T2 = se3.make_T(T[:3, :3] @ so3.exp(angle * axis), T[:3, 3] + dt)
    rot, trans = se3.pose_error(T, T2)
    assert abs(rot - angle) < 1e-7
    assert abs(trans - np.linalg.norm(dt)) < 1e-12
    rot_b, trans_b = se3.pose_error(np.stack([T, T2]), T2)
    assert rot_b.shape == trans_b.shape == (2,)
    np.testing.assert_allclose(rot_b, [rot, 0.0], atol=1e-7)
