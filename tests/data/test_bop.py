"""BOP scene reader and camera entries: the optional per-image lens distortion ``cam_dist``."""

import json

import numpy as np
import pytest

from activepose.data.bop import camera_entry, load_scene
from activepose.geometry import look_at

K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])


def _write(tmp_path, entries):
    (tmp_path / "scene_camera.json").write_text(json.dumps({str(i): e for i, e in enumerate(entries)}))
    (tmp_path / "scene_gt.json").write_text(json.dumps({str(i): [] for i in range(len(entries))}))
    return load_scene(tmp_path)


def test_cam_dist_round_trips_beside_cam_k(tmp_path):
    T = look_at(np.array([0.1, 0.0, 0.6]), np.zeros(3))
    plain = camera_entry(K, T, 0.1)
    assert "cam_dist" not in plain and camera_entry(K, T, 0.1, dist=[0, 0, 0, 0]) == plain
    with_dist = camera_entry(K, T, 0.1, dist=[-0.2, 0.05, 0.001, -0.002])
    assert with_dist["cam_dist"] == [-0.2, 0.05, 0.001, -0.002, 0.0]
    assert {k: v for k, v in with_dist.items() if k != "cam_dist"} == plain

    sc = _write(tmp_path, [plain, plain])
    assert sc.dist is None
    np.testing.assert_allclose(sc.T_w_c[0], T, atol=1e-12)
    sc = _write(tmp_path, [with_dist, plain])  # a view without: zeros
    assert sc.dist.shape == (2, 5)
    np.testing.assert_array_equal(sc.dist, [[-0.2, 0.05, 0.001, -0.002, 0.0], [0.0] * 5])


@pytest.mark.parametrize("bad, match", [([0.1, 0.2, 0.3], "got 3"), ([0.1, "x", 0, 0], "must be numbers"),
                                        ([0.1, None, 0, 0, 0], "must be numbers")])
def test_a_bad_cam_dist_names_the_file_and_image(tmp_path, bad, match):
    entry = camera_entry(K, np.eye(4), 1.0)
    with pytest.raises(ValueError, match=rf"scene_camera.json: image 1: cam_dist: .*{match}"):
        _write(tmp_path, [entry, {**entry, "cam_dist": bad}])
    with pytest.raises(ValueError, match="camera_entry: dist: .*got 6"):
        camera_entry(K, np.eye(4), 1.0, dist=[0.1] * 6)


@pytest.mark.parametrize("field, value, match", [("cam_K", [600.0, 0, 319.5, 0, float("nan"), 239.5, 0, 0, 1], "cam_K"),
                                                 ("cam_K", [0.0, 0, 319.5, 0, 600.0, 239.5, 0, 0, 1], "cam_K"),
                                                 ("cam_R_w2c", [1.2, 0, 0, 0, 1, 0, 0, 0, 1], "cam_R_w2c"),
                                                 ("cam_t_w2c", [0.0, float("inf"), 600.0], "cam_t_w2c")])
def test_a_bad_camera_names_the_file_image_and_field(tmp_path, field, value, match):
    entry = camera_entry(K, np.eye(4), 1.0)
    with pytest.raises(ValueError, match=rf"scene_camera.json: image 1: {match}"):
        _write(tmp_path, [entry, {**entry, field: value}])


def test_a_rotation_printed_to_six_digits_is_read_as_an_exact_one(tmp_path):
    T = look_at(np.array([0.1, 0.05, 0.6]), np.zeros(3))
    entry = camera_entry(K, T, 1.0)
    entry["cam_R_w2c"] = [round(x, 6) for x in entry["cam_R_w2c"]]
    R = load_scene(_write(tmp_path, [entry]).path).T_w_c[0, :3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(R, T[:3, :3], atol=1e-5)
