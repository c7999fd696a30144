"""SO(3) maps: round trips at θ→0 and θ→π, Jacobians against finite differences, checks."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from activepose.geometry import so3

FAST = settings(max_examples=75, deadline=None)

unit_vectors = (
    hnp.arrays(float, 3, elements=st.floats(-1.0, 1.0))
    .filter(lambda v: np.linalg.norm(v) > 0.1)
    .map(lambda v: v / np.linalg.norm(v))
)


def rotvecs(lo: float, hi: float):
    return st.builds(lambda n, th: n * th, unit_vectors, st.floats(lo, hi))


vectors = hnp.arrays(float, 3, elements=st.floats(-10.0, 10.0))
E = np.eye(3)


@FAST
@given(rotvecs(1e-5, np.pi - 1e-3))
def test_log_exp_roundtrip_generic(w):
    np.testing.assert_allclose(so3.log(so3.exp(w)), w, atol=1e-12)


@FAST
@given(rotvecs(1e-12, 1e-5))
def test_log_exp_roundtrip_small_angle(w):
    # Relative error: at these angles an absolute tolerance would accept returning zero.
    err = np.linalg.norm(so3.log(so3.exp(w)) - w)
    assert err <= 1e-10 * np.linalg.norm(w)


@FAST
@given(rotvecs(np.pi - 1e-9, np.pi))
def test_log_exp_roundtrip_near_pi(w):
    R = so3.exp(w)
    v = so3.log(R)
    assert np.linalg.norm(v) <= np.pi + 1e-15
    np.testing.assert_allclose(so3.exp(v), R, atol=1e-12)
    if np.pi - np.linalg.norm(w) > 1e-12:
        np.testing.assert_allclose(v, w, atol=1e-8)
    else:  # at exactly π, w and -w are the same rotation
        assert min(np.linalg.norm(v - w), np.linalg.norm(v + w)) < 1e-8


@FAST
@given(st.integers(0, 2**32 - 1))
def test_exp_log_roundtrip_random_rotations(seed):
    R = so3.random_rotation(np.random.default_rng(seed), 20)
    w = so3.log(R)
    th = np.linalg.norm(w, axis=-1)
    assert np.all((th >= 0) & (th <= np.pi))
    np.testing.assert_allclose(so3.exp(w), R, atol=1e-12)


def test_log_of_identity_and_exact_pi():
    np.testing.assert_array_equal(so3.log(np.eye(3)), np.zeros(3))
    R = np.diag([1.0, -1.0, -1.0])  # π about x
    v = so3.log(R)
    np.testing.assert_allclose(np.abs(v), [np.pi, 0, 0], atol=1e-15)


@FAST
@given(rotvecs(0.0, np.pi))
def test_exp_is_rotation(w):
    assert so3.is_rotation(so3.exp(w), atol=1e-12)


def _fd_right_jacobian(w, eps=1e-6):
    R = so3.exp(w)
    cols = [
        (so3.log(R.T @ so3.exp(w + eps * e)) - so3.log(R.T @ so3.exp(w - eps * e))) / (2 * eps) for e in E
    ]
    return np.stack(cols, axis=-1)


@FAST
@given(rotvecs(0.0, 3.0))
def test_right_jacobian_finite_differences(w):
    np.testing.assert_allclose(so3.right_jacobian(w), _fd_right_jacobian(w), atol=1e-8)


@FAST
@given(rotvecs(1e-10, 1e-3))
def test_right_jacobian_finite_differences_small_angle(w):
    np.testing.assert_allclose(so3.right_jacobian(w), _fd_right_jacobian(w), atol=1e-8)


@FAST
@given(st.one_of(rotvecs(0.0, np.pi), rotvecs(1e-12, 1e-3), rotvecs(np.pi - 1e-8, np.pi)))
def test_right_jacobian_inverse_is_inverse(w):
    np.testing.assert_allclose(so3.right_jacobian_inv(w) @ so3.right_jacobian(w), E, atol=1e-12)


def _fd_log_right(w, eps=1e-6):
    R = so3.exp(w)
    cols = [(so3.log(R @ so3.exp(eps * e)) - so3.log(R @ so3.exp(-eps * e))) / (2 * eps) for e in E]
    return np.stack(cols, axis=-1)


@FAST
@given(st.one_of(rotvecs(0.0, np.pi - 0.05), rotvecs(1e-10, 1e-3)))
def test_right_jacobian_inv_finite_differences(w):
    # Kept below π - 0.05: a perturbation across π wraps log to the antipodal vector.
    np.testing.assert_allclose(so3.right_jacobian_inv(w), _fd_log_right(w), atol=1e-7)


@FAST
@given(vectors, vectors)
def test_hat_vee(w, v):
    W = so3.hat(w)
    np.testing.assert_array_equal(so3.vee(W), w)
    np.testing.assert_array_equal(W, -W.T)
    np.testing.assert_allclose(W @ v, np.cross(w, v), atol=1e-12)


@pytest.mark.parametrize("shape", [(3,), (5, 3), (2, 4, 3)])
def test_batch_shapes(shape):
    rng = np.random.default_rng(0)
    w = rng.normal(size=shape)
    b = shape[:-1]
    R = so3.exp(w)
    assert R.shape == b + (3, 3)
    assert so3.hat(w).shape == b + (3, 3)
    assert so3.vee(so3.hat(w)).shape == shape
    assert so3.log(R).shape == shape
    np.testing.assert_allclose(so3.exp(so3.log(R)), R, atol=1e-12)
    assert so3.right_jacobian(w).shape == b + (3, 3)
    assert so3.right_jacobian_inv(w).shape == b + (3, 3)
    assert np.shape(so3.angle_between(R, np.eye(3))) == b
    assert so3.project_to_so3(R).shape == b + (3, 3)
    assert np.shape(so3.is_rotation(R)) == b
    assert np.all(so3.is_rotation(R))
    assert so3.check_rotation(R).shape == b + (3, 3)
    # Batched results equal the per-element ones.
    flat = w.reshape(-1, 3)
    np.testing.assert_allclose(R.reshape(-1, 3, 3), np.stack([so3.exp(x) for x in flat]), atol=1e-15)
    np.testing.assert_allclose(so3.log(R).reshape(-1, 3), np.stack([so3.log(so3.exp(x)) for x in flat]))


@FAST
@given(rotvecs(1e-12, np.pi), st.integers(0, 2**32 - 1))
def test_angle_between(w, seed):
    R0 = so3.random_rotation(np.random.default_rng(seed))
    th = np.linalg.norm(w)
    got = so3.angle_between(R0, R0 @ so3.exp(w))
    assert abs(got - th) <= 1e-9 * th + 1e-14
    assert abs(so3.angle_between(R0 @ so3.exp(w), R0) - got) < 1e-14


@FAST
@given(st.integers(0, 2**32 - 1), st.floats(0.0, 1e-2))
def test_project_to_so3(seed, noise):
    rng = np.random.default_rng(seed)
    R = so3.random_rotation(rng, 4)
    np.testing.assert_allclose(so3.project_to_so3(R), R, atol=1e-13)
    M = R + noise * rng.normal(size=R.shape)
    P = so3.project_to_so3(M)
    assert np.all(so3.is_rotation(P, atol=1e-12))
    # A reflection is projected onto a proper rotation, not left with det -1.
    assert so3.is_rotation(so3.project_to_so3(-R[0]), atol=1e-12)


def test_check_rotation_errors():
    R = so3.exp(np.array([0.3, -0.2, 0.1]))
    with pytest.raises(ValueError, match=r"R_bad \(shape \(3, 3\)\).*det=-1"):
        so3.check_rotation(-R, name="R_bad")
    with pytest.raises(ValueError, match=r"shape \(2, 3, 3\).*index \(1,\).*det=8"):
        so3.check_rotation(np.stack([R, 2 * R]))
    nan = np.stack([R, R])
    nan[0, 1, 1] = np.nan
    with pytest.raises(ValueError, match=r"shape \(2, 3, 3\).*NaN"):
        so3.check_rotation(nan)
    with pytest.raises(ValueError, match=r"\(3, 4\)"):
        so3.check_rotation(np.zeros((3, 4)))
    with pytest.raises(ValueError, match=r"\(3,\)"):
        so3.check_rotation(np.zeros(3))
    assert so3.check_rotation(R) is not None


def test_random_rotation():
    rng = np.random.default_rng(1)
    assert so3.random_rotation(rng).shape == (3, 3)
    R = so3.random_rotation(rng, 2000)
    assert R.shape == (2000, 3, 3)
    assert np.all(so3.is_rotation(R, atol=1e-12))
    # Haar measure: E[R] = 0.
    assert np.abs(R.mean(axis=0)).max() < 0.06
