"""OrientationMixture's single Gauss-Newton steps for large components: the compiled step against the numpy
functions, and long sequences read only at the end against the reference."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from activepose.estimate import mixture
from activepose.estimate import orientation as ori
from activepose.geometry import se3, so3

from .test_orientation import SYMMETRIES, assert_same_mixture


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(sorted(SYMMETRIES)), st.floats(0.0, 85.0))
def test_compiled_step_is_one_gauss_newton_step_of_the_numpy_functions(seed, sym, off_deg):
    rng = np.random.default_rng(seed)
    S = ori.check_symmetries(SYMMETRIES[sym])
    R = so3.random_rotation(rng)
    axis = rng.normal(size=3)
    M = R @ so3.exp(np.radians(off_deg) * axis / np.linalg.norm(axis)) @ S[rng.integers(len(S))]
    w = float(rng.uniform(0.1, 2.0))
    A = rng.normal(size=(3, 3))
    info = 50.0 * (A @ A.T + np.eye(3))  # the other members' information
    R_out, info_out = np.empty((3, 3)), np.empty((3, 3))
    assert mixture._kernels().step(R, np.ascontiguousarray(M.reshape(9)), w, S, info, R_out, info_out)
    r, _ = ori.symmetric_residual(R, M, S)
    J = ori.orientation_jacobian(r, R)
    H = info + w * J.T @ J
    np.testing.assert_allclose(info_out, H, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(R_out, so3.exp(-np.linalg.solve(H, w * J.T @ r)) @ R, atol=1e-13)


def test_compiled_step_declines_a_member_beyond_a_right_angle():
    R_out, info_out = np.full((3, 3), 7.0), np.full((3, 3), 7.0)
    M = so3.exp(np.radians(100.0) * np.array([0.0, 0.0, 1.0]))
    assert not mixture._kernels().step(np.eye(3), np.ascontiguousarray(M.reshape(9)), 1.0, np.eye(3)[None],
                                       np.eye(3), R_out, info_out)
    assert np.all(R_out == 7.0) and np.all(info_out == 7.0)


@pytest.mark.parametrize(("noise_deg", "sym"), [(1.0, "none"), (5.0, "half-turn"), (12.0, "none")])
def test_a_long_sequence_read_once_is_the_reference(noise_deg, sym):
    """600 calls, one large component (and, at 12°, outliers past the gate): the same flags at every call; in
    between the stepped mean stays within 1e-3 rad (0.06°) of the refit; the first read gives the reference's
    mixture."""
    rng = np.random.default_rng(int(noise_deg))
    S = SYMMETRIES[sym]
    R_w_o = so3.exp(np.radians(noise_deg) * rng.normal(size=(600, 3))) @ so3.random_rotation(rng)
    R_w_o = R_w_o @ S[rng.integers(len(S), size=600)]
    fast, ref = mixture.OrientationMixture(S), mixture._ReferenceMixture(S)
    stepped, worst = 0, 0.0
    for k, (R, C) in enumerate(zip(R_w_o, so3.random_rotation(rng, 600), strict=True)):
        T, s = se3.make_T(C, rng.normal(size=3)), float(rng.uniform(0.2, 1.0))
        assert fast.add(C.T @ R, T, s) == ref.add(C.T @ R, T, s), k
        m = fast._mix
        if m.stepped and k % 25 == 0:
            stepped += 1
            rows = np.flatnonzero(m.alive[: m.nc])
            heaviest = rows[np.argmax(m.scores()[rows])]
            worst = max(worst, float(so3.angle_between(m.R[heaviest][None], ref.best()[None] @ S).min()))
    assert stepped > 10 and worst < 1e-3
    assert_same_mixture(fast, ref)
    assert not fast._mix.stepped
