"""The live API against a careless robot program: random sequences of valid and invalid calls. A rejected call
leaves the state as it was; an image added again is counted once."""

import numpy as np
import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, rule, run_state_machine_as_test

from activepose.data.bop import load_scene, scene_dir
from activepose.pipeline import ActivePoseEstimator


def _bad_inputs(scene, v):
    """Ways a robot program gets a view wrong, each with what it damages."""
    img, T, K = scene.rgb(v), scene.T_w_c[v].copy(), scene.K[v].copy()
    mm = T.copy()
    mm[:3, 3] *= 1000.0
    skew = T.copy()
    skew[:3, :3] *= 1.1
    nan_T = T.copy()
    nan_T[1, 3] = np.nan
    nan_K = K.copy()
    nan_K[0, 0] = np.nan
    return {
        "pose in mm": (img, mm, None, None),
        "not a rotation": (img, skew, None, None),
        "NaN pose": (img, nan_T, None, None),
        "pose of wrong shape": (img, T[:3], None, None),
        "NaN K": (img, T, nan_K, None),
        "image cut": (img[:100], T, None, None),
        "dist of 3": (img, T, None, [0.1, 0.0, 0.0]),
        "NaN dist": (img, T, None, [np.nan, 0.0, 0.0, 0.0]),
    }


def _state(est):
    return (est.estimator.n_views, len(est.frames), [p.T_w_o.tobytes() for p in est.poses()])


@pytest.mark.slow
def test_random_calls_leave_the_state_alone_when_rejected(bin_dataset, frontend):
    scene = load_scene(scene_dir(bin_dataset, 0))
    n_views = len(scene.im_ids)

    class Robot(RuleBasedStateMachine):
        def __init__(self):
            super().__init__()
            self.est = ActivePoseEstimator("zigzag", scene.K[0], bank=frontend.bank, predictor=frontend.predictor)
            self.added: set[int] = set()

        @rule(v=st.integers(0, n_views - 1))
        def add_a_view(self, v):
            self.est.add_view(scene.rgb(v), scene.T_w_c[v])
            self.added.add(v)

        @rule(v=st.integers(0, n_views - 1), kind=st.sampled_from(sorted(_bad_inputs(scene, 0))))
        def add_a_bad_view(self, v, kind):
            before = _state(self.est)
            img, T, K, dist = _bad_inputs(scene, v)[kind]
            with pytest.raises(ValueError):
                self.est.add_view(img, T, K, dist)
            assert _state(self.est) == before, kind

        @invariant()
        def each_image_counts_once(self):
            assert self.est.estimator.n_views == len(self.added)
            confident = self.est.poses(confident=True)
            assert all(np.isfinite(p.T_w_o).all() and np.isfinite(p.cov_t).all() for p in confident)

    run_state_machine_as_test(Robot, settings=settings(max_examples=4, stateful_step_count=8, deadline=None,
                                                       suppress_health_check=list(HealthCheck)))
