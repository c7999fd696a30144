"""Visibility predicted by rendering the estimated bin."""

import numpy as np

from activepose.geometry import camera, look_at, se3
from activepose.nbv import VisibilityConfig, VisibilityPredictor
from activepose.objects import builtin_part


def test_a_part_under_another_is_predicted_hidden():
    model = builtin_part("zigzag")
    vp = VisibilityPredictor(model, VisibilityConfig(scale=0.25, bin=False))
    try:
        K = camera.intrinsics(554.3, 554.3, 319.5, 239.5)
        T_w_o = np.stack([se3.make_T(np.eye(3), [0, 0, 0.0]), se3.make_T(np.eye(3), [0, 0, 0.03]),
                          se3.make_T(np.eye(3), [0.09, 0, 0.0])])
        top = look_at(np.array([0, 0, 0.6]), np.zeros(3))
        side = look_at(np.array([0.0, -0.6, 0.02]), np.zeros(3))
        away = look_at(np.array([0, 0, 0.6]), np.array([0, 0, 1.5]))
        v = vp.predict(T_w_o, np.stack([top, side, away]), K)
        assert v.shape == (3, 3)
        assert v[0, 0] < 0.5 and v[0, 1] > 0.9 and v[0, 2] > 0.9   # from above the lower part is covered
        assert v[1, 0] > v[0, 0]                                   # from the side it shows
        np.testing.assert_array_equal(v[2], 0.0)                   # out of the frame
        assert vp.predict(T_w_o[:0], top[None], K).shape == (1, 0)
    finally:
        vp.release()
