"""Test conditions: camera errors as a hand-eye calibration's or per view, wrong intrinsics, distorted and degraded
images, the ground truth untouched, every draw reproducible."""

import numpy as np
import pytest

from activepose.evaluate.conditions import Condition, ConditionedScene, conditioned_loader, perturb_cameras
from activepose.geometry import se3, so3, viewpoints
from activepose.synth.degrade import Degradation


def test_a_hand_eye_error_is_one_camera_frame_error_for_every_view():
    T_w_c = viewpoints.candidate_views(12, seed=1)
    rng = np.random.default_rng(0)
    stated = perturb_cameras(T_w_c, 2.0, 0.3, rng, shared=True)
    E = se3.inv_T(stated) @ T_w_c  # T_c_w(stated) · T_w_c = E
    np.testing.assert_allclose(E, np.broadcast_to(E[0], E.shape), atol=1e-12)
    assert 0 < np.linalg.norm(E[0, :3, 3]) < 0.02 and 0 < np.degrees(np.linalg.norm(so3.log(E[0, :3, :3]))) < 2
    each = perturb_cameras(T_w_c, 2.0, 0.3, np.random.default_rng(0), shared=False)
    E2 = se3.inv_T(each) @ T_w_c
    assert np.ptp(E2[:, :3, 3], axis=0).max() > 1e-4
    se3.check_T(stated, "stated")


class _Scene:
    def __init__(self):
        self.path = type("P", (), {"name": "000003"})()
        self.T_w_c = viewpoints.candidate_views(4, seed=2)
        self.K = np.repeat(np.array([[500.0, 0, 79.5], [0, 500.0, 59.5], [0, 0, 1]])[None], 4, axis=0)
        self.T_w_o = np.eye(4)[None]
        self.gt = [["truth"]] * 4

    def rgb(self, i):
        y, x = np.mgrid[:120, :160]
        return np.repeat(((x * 2 + y + 40 * i) % 256).astype(np.uint8)[..., None], 3, axis=2)


def test_a_conditioned_scene_states_what_the_condition_says_and_keeps_the_truth():
    s = _Scene()
    c = Condition("all", 1.0, 0.1, focal_scale=1.01, dist=(-0.1, 0, 0, 0), degradation=Degradation(noise_sigma=8))
    cs = ConditionedScene(s, c)
    assert cs.gt is s.gt and cs.T_w_o is s.T_w_o and cs.path is s.path
    assert not np.allclose(cs.T_w_c, s.T_w_c) and np.allclose(cs.T_w_c_true, s.T_w_c)
    np.testing.assert_allclose(cs.K[:, 0, 0], 505.0)
    np.testing.assert_allclose(cs.dist, [[-0.1, 0, 0, 0, 0]] * 4)
    a, b = cs.rgb(1), ConditionedScene(_Scene(), c).rgb(1)
    np.testing.assert_array_equal(a, b)  # reproducible
    assert a.shape == s.rgb(1).shape and a.dtype == np.uint8
    assert np.abs(a.astype(int) - s.rgb(1)).mean() > 3
    assert ConditionedScene(s, Condition("d", dist=(-0.1, 0, 0, 0), dist_given=False)).dist is None


def test_the_clean_condition_is_the_plain_loader():
    def loader(p):
        return p

    assert conditioned_loader(Condition(), loader) is loader
    assert conditioned_loader(Condition(seed=3), loader) is loader
    assert isinstance(conditioned_loader(Condition(focal_scale=1.01), lambda p: _Scene())("x"), ConditionedScene)
    with pytest.raises(ValueError, match="camera_error"):
        Condition(camera_error="sometimes")
    with pytest.raises(ValueError, match="focal_scale"):
        Condition(focal_scale=0.0)
