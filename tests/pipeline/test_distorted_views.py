"""Lens distortion at the front end: a distorted image, given its distortion, gives the pinhole image's
detections, through the front end, the live API and the dataset acquisition that evaluation uses."""

import numpy as np
import pytest

from activepose.data.bop import load_scene, scene_dir
from activepose.geometry import distort_image, distort_pixels
from activepose.nbv import learned_acquire
from activepose.pipeline import ActivePoseEstimator

LENS = [-0.25, 0.08, 0.001, -0.0015, 0.0]  # ~40 px at the corners of the 640×480 synthetic camera


def _nearest(u_ref, u):
    """Distance from each reference centre to the nearest centre of ``u``."""
    return np.linalg.norm(u_ref[:, None] - u[None], axis=-1).min(axis=1)


@pytest.fixture(scope="module")
def views(bin_dataset, frontend):
    """A pinhole image with the parts off-centre, where the lens moves them by 2-17 px: view 1 of the bin shifted
    by (140, 100) px (the comparison needs only a pinhole image, not one consistent with the scene's poses)."""
    scene = load_scene(scene_dir(bin_dataset, 0))
    img, K = np.roll(scene.rgb(1), (100, 140), axis=(0, 1)), scene.K[1]
    return scene, img, distort_image(img, K, LENS), frontend.measure(img, K)


def test_a_distorted_image_given_its_distortion_gives_the_pinhole_detections(views, frontend):
    scene, _, distorted, pinhole = views
    K = scene.K[1]
    got = frontend.measure(distorted, K, "distorted", dist=LENS)
    assert len(pinhole) >= 6 and abs(len(got) - len(pinhole)) <= 1
    u0 = pinhole.measurements.u
    moved = distort_pixels(u0, K, LENS)
    far = np.linalg.norm(moved - u0, axis=1) > 2.5
    assert far.sum() >= 4
    # Both resamplings blur the image a little: the network's centres move by about as much (median 0.5 px,
    # a few ambiguous parts by 3-4 px) as on the pinhole image shifted half a pixel and back.
    d = _nearest(u0, got.measurements.u)
    assert np.median(d) < 1.0 and np.all(d[far] < 1.0)
    assert got.seconds["undistort"] > 0 and "undistort" not in pinhole.seconds
    # Without its distortion the parts are where the lens put them, not at their pinhole centres.
    raw = frontend.measure(distorted, K, "distorted")
    assert np.all(_nearest(u0[far], raw.measurements.u) > 1.5)
    assert np.median(_nearest(moved[far], raw.measurements.u)) < 1.0
    with pytest.raises(ValueError, match=r"distorted: dist: distortion needs 4 or 5 coefficients .* got 3"):
        frontend.measure(distorted, K, "distorted", dist=[0.1, 0.0, 0.0])


def test_the_live_api_and_dataset_acquisition_undistort_each_view(views, frontend):
    scene, img, distorted, pinhole = views
    K = scene.K[1]
    est = ActivePoseEstimator("zigzag", K, bank=frontend.bank, predictor=frontend.predictor, dist=LENS)
    est.add_view(distorted, scene.T_w_c[1])
    est.add_view(img, scene.T_w_c[1], dist=[0, 0, 0, 0])  # a pinhole view of the same camera
    u0 = pinhole.measurements.u
    far = np.linalg.norm(distort_pixels(u0, K, LENS) - u0, axis=1) > 2.5
    assert np.all(_nearest(u0[far], est.frames[0].measurements.u) < 1.0)
    np.testing.assert_allclose(est.frames[1].measurements.u, u0, atol=1e-6)
    assert "undistort" in est.timings[0] and "undistort" not in est.timings[1]
    with pytest.raises(ValueError, match="view 2: dist: .*finite"):
        est.add_view(img, scene.T_w_c[1], dist=[np.nan, 0, 0, 0])
    assert len(est.frames) == 2
    with pytest.raises(ValueError, match="ActivePoseEstimator: dist: .*got 8"):
        ActivePoseEstimator("zigzag", K, bank=frontend.bank, predictor=frontend.predictor, dist=[0.0] * 8)

    class DistortedScene:  # what evaluation reads from a loader: rgb(i), K[i], dist[i]
        path, im_ids, K = scene.path, scene.im_ids, scene.K
        dist = np.tile(LENS, (len(scene.im_ids), 1))

        def rgb(self, i):
            return distorted

    got = learned_acquire(DistortedScene(), frontend)(1)
    np.testing.assert_allclose(got.measurements.u, est.frames[0].measurements.u, atol=1e-6)
