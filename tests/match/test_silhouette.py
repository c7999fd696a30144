"""Silhouette agreement in the multi-view pose choice: the splat of surface points against rendered masks."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from activepose.geometry import so3
from activepose.match import TemplateBank
from activepose.match.multiview import MultiViewParams, PoseAligner
from activepose.match.silhouette import closing, point_spacing, silhouette_iou
from activepose.objects import builtin_part
from activepose.pipeline.frontend import silhouette_points
from activepose.render import RenderItem, make_renderer

W, H = 640, 480
K = np.array([[554.3, 0, 319.5], [0, 554.3, 239.5], [0, 0, 1.0]])  # the default camera: 60° across 640 px


@pytest.fixture(scope="module")
def eye_bolt():
    model = builtin_part("eye_bolt")
    pts = silhouette_points(model)
    r = make_renderer("auto", W, H)
    r.add_mesh("part", model.mesh)
    yield model, pts, point_spacing(pts), r
    r.release()


def _mask(r, R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return (r.render(K, [RenderItem("part", T, 1)]).instance == 1).astype(np.float32)


FACE_ON = so3.exp(np.array([np.pi / 2, 0.0, 0.0]))  # shank (z) across the image, ring face-on
TURNED = FACE_ON @ so3.exp(np.array([0.0, 0.0, np.pi / 2]))  # ring turned 90° about the shank: edge-on


@pytest.mark.parametrize("z", [0.4, 0.8])
def test_splat_matches_the_rendered_silhouette_and_tells_the_ring_turned(eye_bolt, z):
    _, pts, spacing, r = eye_bolt
    t = np.array([0.01, -0.005, z])
    mask = _mask(r, FACE_ON, t)
    same = silhouette_iou(pts, FACE_ON, t, mask, np.eye(4), K, spacing)
    assert same > 0.85
    assert silhouette_iou(pts, TURNED, t, mask, np.eye(4), K, spacing) < same - 0.25
    # 2 px to the side costs overlap
    shifted = t + np.array([2.0 * z / K[0, 0], 0.0, 0.0])
    assert silhouette_iou(pts, FACE_ON, shifted, mask, np.eye(4), K, spacing) < same - 0.05


def test_camera_pose_is_applied_and_degenerate_inputs_give_nan(eye_bolt):
    _, pts, spacing, r = eye_bolt
    t_c = np.array([0.0, 0.0, 0.4])
    mask = _mask(r, FACE_ON, t_c)
    T_w_c = np.eye(4)
    T_w_c[:3, :3] = so3.exp(np.array([0.3, -0.2, 0.5]))
    T_w_c[:3, 3] = [0.1, 0.2, -0.05]
    R_w, t_w = T_w_c[:3, :3] @ FACE_ON, T_w_c[:3, :3] @ t_c + T_w_c[:3, 3]
    assert silhouette_iou(pts, R_w, t_w, mask, T_w_c, K, spacing) == pytest.approx(
        silhouette_iou(pts, FACE_ON, t_c, mask, np.eye(4), K, spacing))
    assert np.isnan(silhouette_iou(pts, FACE_ON, t_c, np.zeros((H, W)), np.eye(4), K, spacing))
    assert np.isnan(silhouette_iou(pts, FACE_ON, -t_c, mask, np.eye(4), K, spacing))


@settings(max_examples=8, deadline=None)
@given(st.lists(st.floats(-np.pi, np.pi), min_size=3, max_size=3), st.floats(0.4, 0.8))
def test_any_pose_overlaps_its_own_rendered_silhouette(eye_bolt, rotvec, z):
    _, pts, spacing, r = eye_bolt
    R = so3.exp(np.array(rotvec))
    t = np.array([0.0, 0.0, z])
    iou = silhouette_iou(pts, R, t, _mask(r, R, t), np.eye(4), K, spacing)
    assert 0.8 < iou <= 1.0


def test_aligner_choice_weighs_silhouettes(eye_bolt):
    """A wrong hypothesis slightly cheaper by chamfer loses to the right one whose silhouette fits."""
    model, pts, _, r = eye_bolt
    bank = TemplateBank.cached(model)
    t = np.array([0.0, 0.01, 0.4])
    views = []
    for rv in ([0.0, 0.0, 0.0], [0.35, 0.0, 0.0]):
        T_w_c = np.eye(4)
        T_w_c[:3, :3] = so3.exp(np.array(rv))
        T_c_w = np.linalg.inv(T_w_c)
        views.append((None, T_w_c, K, _mask(r, T_c_w[:3, :3] @ FACE_ON, T_c_w[:3, :3] @ t + T_c_w[:3, 3])))
    R = np.stack([TURNED, FACE_ON])
    tt = np.stack([t, t])
    cost = np.array([0.80, 0.82])
    assert PoseAligner(bank, MultiViewParams(), points_o=pts)._choose(R, tt, cost, views) == 1
    assert PoseAligner(bank, MultiViewParams(silhouette_weight=0.0), points_o=pts)._choose(R, tt, cost, views) == 0
    assert PoseAligner(bank, MultiViewParams())._choose(R, tt, cost, views) == 0  # no points: chamfer alone
    with pytest.raises(ValueError, match=r"points_o must have shape .*\(5, 2\)"):
        PoseAligner(bank, points_o=np.zeros((5, 2)))


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 40), st.integers(1, 40), st.integers(1, 9),
       st.sampled_from([0.0, 0.02, 0.1, 0.3, 0.7, 1.0]))
def test_closing_from_distance_transforms_equals_scipys(seed, h, w, k, density):
    # The splat's closing (two city-block distance transforms) against ndimage.binary_closing, borders included.
    m = np.random.default_rng(seed).random((h, w)) < density
    np.testing.assert_array_equal(closing(m, k), closing(m, k, backend="reference"))


def test_closing_of_a_splat_fills_its_gaps_and_rejects_bad_input():
    m = np.zeros((40, 40), bool)
    m[5:34:2, 5:34:2] = True  # a grid of points 2 px apart: its inside closed, nothing beyond it
    c = closing(m, 2)
    assert c[7:32, 7:32].all() and not c[:4].any() and not c[:, 36:].any()
    np.testing.assert_array_equal(c, closing(m, 2, backend="reference"))
    with pytest.raises(ValueError, match="2-D mask"):
        closing(np.zeros((2, 2, 2), bool), 1)
    with pytest.raises(ValueError, match="iterations"):
        closing(m, 0)
