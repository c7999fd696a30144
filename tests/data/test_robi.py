"""ROBI reader on small hand-written scenes in the ROBI layout (mm in files, metres in memory)."""

import json
import logging

import numpy as np
import pytest
from PIL import Image

from activepose.data import RobiScene, list_robi_scenes, load_robi_scene, robi_objects
from activepose.data.robi import SENSORS, read_robi_intrinsics, read_robi_view
from activepose.geometry import camera, so3
from activepose.nbv import scene_ground_truth

W, H = 64, 48
FX, FY, CX, CY = 50.125, 49.875, 31.25, 23.75

# Three instances (keys written out of order; "Object_10" must sort after "Object_2"), mm.
INSTANCES = {10: ([0.3, -0.2, 1.1], [40.0, -25.0, 12.0]), 1: ([0.0, 0.0, 0.4], [-30.0, 10.0, 8.0]),
             2: ([1.2, 0.5, -0.3], [5.0, 35.0, 20.0])}
# Two views (numbers 0 and 3): camera looking down from about 0.7 m, slightly tilted, mm.
DOWN = np.diag([1.0, -1.0, -1.0])
VIEWS = {0: (so3.exp(np.array([0.1, -0.05, 0.2])) @ DOWN, [20.0, -10.0, 700.0]),
         3: (so3.exp(np.array([-0.15, 0.1, -0.4])) @ DOWN, [-60.0, 40.0, 650.0])}


def _T_mm(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _T_w_o_mm(i):
    w, t = INSTANCES[i]
    return _T_mm(so3.exp(np.array(w)), t)


def _flat(T):
    return [float(x) for x in np.asarray(T).ravel()]


YML = f"""%YAML:1.0
---
image_width: {W}
image_height: {H}
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ {FX!r}, 0., {CX!r},
       0., {FY!r}, {CY!r},
       0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ 0.1, 0.01, 0., 0., 0. ]
"""


def make_robi(root, sensor="Ensenso", nested=True, yml=True, scene="Scene_1", grey=None):
    """Write ``root/Zigzag/<scene>`` with 3 instances and 2 views; view 0 in line form with visibilities."""
    s = SENSORS[sensor]
    sdir = root / "Zigzag" / scene
    base = sdir / s.name if nested else sdir
    img_dir = base / s.folder
    img_dir.mkdir(parents=True)
    gt = {f"Object_{i}": _flat(_T_w_o_mm(i)) for i in INSTANCES}
    (sdir / "GT_world2obj.json").write_text(json.dumps(gt))
    (base / "list.txt").write_text(f"view_0\n{s.prefix}_view_3\n\n")
    R0, t0 = VIEWS[0]
    p0 = _flat(_T_mm(R0, t0))
    lines = ('{"cam_pose": [' + ", ".join(map(repr, p0[:8])) + ",\n" + ", ".join(map(repr, p0[8:])) + "]}\n"
             + '{"object_1_visibility": 0.8}\n{"object_2_visibility": 0.25}\n')
    (img_dir / f"{s.prefix}_view_0.json").write_text(lines)
    R3, t3 = VIEWS[3]
    (img_dir / f"{s.prefix}_view_3.json").write_text(json.dumps({"cam_pose": _flat(_T_mm(R3, t3))}, indent=1))
    rng = np.random.default_rng(0)
    for n in VIEWS:
        shape = (H, W) if sensor == "Ensenso" else (H, W, 3)
        a = rng.integers(0, 256, size=shape, dtype=np.uint8) if grey is None else grey
        Image.fromarray(a).save(img_dir / f"{s.prefix}_view_{n}.bmp")
    if yml:
        (root / "cam").mkdir(exist_ok=True)
        (root / "cam" / s.cam_file).write_text(YML)
    return sdir


@pytest.fixture
def scene_dir(tmp_path):
    return make_robi(tmp_path)


def test_poses_in_metres(scene_dir):
    sc = load_robi_scene(scene_dir)
    assert isinstance(sc, RobiScene) and sc.sensor == "Ensenso"
    assert sc.im_ids == [0, 3]
    assert sc.T_w_o.shape == (3, 4, 4) and sc.T_w_c.shape == (2, 4, 4) and sc.K.shape == (2, 3, 3)
    order = [1, 2, 10]
    for g, i in enumerate(order):
        T = _T_w_o_mm(i)
        T[:3, 3] /= 1000.0
        np.testing.assert_allclose(sc.T_w_o[g], T, atol=1e-12)
    for v, n in enumerate(sc.im_ids):
        R, t = VIEWS[n]
        T_w_c = _T_mm(R, np.array(t) / 1000.0)
        np.testing.assert_allclose(sc.T_w_c[v], T_w_c, atol=1e-12)
        assert [g["gt_id"] for g in sc.gt[v]] == [0, 1, 2]
        assert [g["inst_id"] for g in sc.gt[v]] == order
        for g in sc.gt[v]:
            assert g["obj_id"] == 1 and g["bbox_visib"] is None
            np.testing.assert_allclose(g["T_c_o"], np.linalg.inv(T_w_c) @ sc.T_w_o[g["gt_id"]], atol=1e-12)


def test_projection_of_instance_origins(scene_dir):
    sc = load_robi_scene(scene_dir)
    for v, n in enumerate(sc.im_ids):
        R, t = VIEWS[n]
        for g, i in enumerate([1, 2, 10]):
            p_c = R.T @ ((np.array(INSTANCES[i][1]) - np.array(t)) / 1000.0)  # independent: Rᵀ (t_o - t_c)
            uv = np.array([FX * p_c[0] / p_c[2] + CX, FY * p_c[1] / p_c[2] + CY])
            got = camera.project(sc.K[v], sc.gt[v][g]["T_c_o"][:3, 3])
            np.testing.assert_allclose(got, uv, atol=1e-9)


def test_visibilities(scene_dir):
    sc = load_robi_scene(scene_dir)
    assert [g["visib_fract"] for g in sc.gt[0]] == [0.8, 0.25, 0.0]  # Object_10 not listed: 0
    assert [g["visib_fract"] for g in sc.gt[1]] == [1.0, 1.0, 1.0]  # no visibility lines: not given
    assert sc.visib_given.tolist() == [True, False]


def test_view_json_forms(tmp_path):
    T = _T_mm(VIEWS[0][0], VIEWS[0][1])
    p = tmp_path / "v.json"
    p.write_text(json.dumps({"cam_pose": _flat(T), "object_3_visibility": 0.5}))
    T_w_c, vis = read_robi_view(p)
    assert vis == {3: 0.5}
    np.testing.assert_allclose(T_w_c[:3, 3], np.array(VIEWS[0][1]) / 1000.0)
    p.write_text('{"cam_pose": ' + json.dumps(_flat(T)) + '},\n"object_4_visibility": 0.125,\n')
    assert read_robi_view(p)[1] == {4: 0.125}
    p.write_text('{"cam_pose": [1, 2, 3]}\n{"object_1_visibility": 0.5}\n')
    with pytest.raises(ValueError, match=r"v\.json: cam_pose: expected 16 floats"):
        read_robi_view(p)
    p.write_text(json.dumps({"cam_pose": _flat(T), "object_1_visibility": 80}))
    with pytest.raises(ValueError, match="object_1_visibility.*fraction"):
        read_robi_view(p)


def test_intrinsics_yml(scene_dir, tmp_path):
    K, size = read_robi_intrinsics(tmp_path / "cam" / "Ensenso_LEFT.yml")
    assert K.tolist() == [[FX, 0.0, CX], [0.0, FY, CY], [0.0, 0.0, 1.0]]
    assert size == (W, H)
    sc = load_robi_scene(scene_dir)
    assert sc.K[0].tolist() == K.tolist() and sc.K[1].tolist() == K.tolist()
    plain = tmp_path / "plain.yml"  # ROBI toolkit form
    plain.write_text("depth_scale: 0.03125\nwidth: 1280\nheight: 1024\nfx: 1083.097046\nfy: 1083.097046\n"
                     "cx: 379.326874\ncy: 509.437195\n")
    K, size = read_robi_intrinsics(plain)
    np.testing.assert_array_equal(K, SENSORS["Ensenso"].K)
    assert size == (1280, 1024)
    plain.write_text("fx: 1.0\n")
    with pytest.raises(ValueError, match="plain.yml: no 3×3"):
        read_robi_intrinsics(plain)


def test_fallback_intrinsics_and_size_warning(tmp_path, caplog):
    sdir = make_robi(tmp_path, sensor="RealSense", yml=False)
    with caplog.at_level(logging.WARNING, logger="activepose.data.robi"):
        sc = load_robi_scene(sdir, sensor="realsense")
    assert sc.sensor == "RealSense"
    np.testing.assert_array_equal(sc.K[0], [[923.844666, 0, 644.324097], [0, 923.844666, 361.015259], [0, 0, 1]])
    assert "RealSense_RGB.yml" in caplog.text and "documented" in caplog.text
    assert "image is 64×48 but the intrinsics are for 1280×720" in caplog.text
    assert sc.image_paths[0].name == "RGB_view_0.bmp" and sc.image_paths[0].parent.name == "Color"


def test_rgb_grey_and_colour(tmp_path):
    grey = np.arange(H * W, dtype=np.uint8).reshape(H, W)
    sc = load_robi_scene(make_robi(tmp_path / "a", grey=grey))
    im = sc.rgb(1)
    assert im.shape == (H, W, 3) and im.dtype == np.uint8
    assert all(np.array_equal(im[..., c], grey) for c in range(3))
    colour = np.random.default_rng(1).integers(0, 256, size=(H, W, 3), dtype=np.uint8)
    sc = load_robi_scene(make_robi(tmp_path / "b", sensor="RealSense", grey=colour), sensor="RealSense")
    np.testing.assert_array_equal(sc.rgb(0), colour)
    with pytest.raises(NotImplementedError, match="no instance masks"):
        sc.mask_visib(0, 0)


def test_depth(scene_dir):
    d = np.full((H, W), 32000, np.uint16)
    d[0, 0] = 0
    (scene_dir / "Ensenso" / "Depth").mkdir()
    Image.fromarray(d).save(scene_dir / "Ensenso" / "Depth" / "DEPTH_view_0.png")
    sc = load_robi_scene(scene_dir)
    z = sc.depth(0)
    assert z.dtype == np.float32 and z[0, 0] == 0 and z[1, 1] == pytest.approx(1.0)  # 32000 · 0.03125 mm
    with pytest.raises(FileNotFoundError, match="DEPTH_view_3.png"):
        sc.depth(1)


def test_flat_layout_and_root_object_scene(tmp_path):
    make_robi(tmp_path, nested=False, scene="Scene_2")
    make_robi(tmp_path, scene="Scene_10", yml=False)
    (tmp_path / "Zigzag" / "Scene_1").mkdir()
    (tmp_path / "Zigzag" / "notes").mkdir()
    assert robi_objects(tmp_path) == ["Zigzag"]
    assert [p.name for p in list_robi_scenes(tmp_path, "Zigzag")] == ["Scene_1", "Scene_2", "Scene_10"]
    sc = load_robi_scene(tmp_path, object="Zigzag", scene=2)
    assert sc.im_ids == [0, 3] and sc.image_paths[0] == tmp_path / "Zigzag" / "Scene_2" / "Stereo" / "LEFT_view_0.bmp"
    assert load_robi_scene(tmp_path, "Zigzag", "Scene_10").im_ids == [0, 3]
    with pytest.raises(FileNotFoundError, match="Bolt: object folder does not exist"):
        list_robi_scenes(tmp_path, "Bolt")


def test_scene_ground_truth(scene_dir):
    sc = load_robi_scene(scene_dir)
    T_w_o, visib = scene_ground_truth(sc)
    assert T_w_o.shape == (3, 4, 4) and visib.shape == (2, 3)
    np.testing.assert_array_equal(visib, [[0.8, 0.25, 0.0], [1.0, 1.0, 1.0]])
    np.testing.assert_array_equal(T_w_o, sc.T_w_o)


def test_errors(scene_dir, tmp_path):
    with pytest.raises(ValueError, match="unknown ROBI sensor 'Kinect'"):
        load_robi_scene(scene_dir, sensor="Kinect")
    with pytest.raises(ValueError, match="give both object and scene"):
        load_robi_scene(tmp_path, object="Zigzag")
    with pytest.raises(FileNotFoundError, match="Scene_7: ROBI scene folder does not exist"):
        load_robi_scene(tmp_path, "Zigzag", 7)

    view = scene_dir / "Ensenso" / "Stereo" / "LEFT_view_3.json"
    good = view.read_text()
    bad = json.loads(good)
    bad["cam_pose"][0] *= 1.5  # scaled rotation: not rigid
    view.write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="LEFT_view_3.json: cam_pose.*not a rotation"):
        load_robi_scene(scene_dir)
    view.unlink()
    with pytest.raises(FileNotFoundError, match="LEFT_view_3.json: missing"):
        load_robi_scene(scene_dir)
    view.write_text(good)

    img = scene_dir / "Ensenso" / "Stereo" / "LEFT_view_0.bmp"
    img.rename(img.with_suffix(".bak"))
    with pytest.raises(FileNotFoundError, match="LEFT_view_0.bmp: image missing"):
        load_robi_scene(scene_dir)
    img.with_suffix(".bak").rename(img)

    lst = scene_dir / "Ensenso" / "list.txt"
    lst.write_text("\n \n")
    with pytest.raises(ValueError, match="list.txt: empty view list"):
        load_robi_scene(scene_dir)
    lst.write_text("view_0\nfoo.bmp\n")
    with pytest.raises(ValueError, match="list.txt:2: cannot read a view number from 'foo.bmp'"):
        load_robi_scene(scene_dir)
    lst.write_text("view_0\n")

    gt_path = scene_dir / "GT_world2obj.json"
    gt = json.loads(gt_path.read_text())
    gt["Object_2"] = gt["Object_2"][:15]
    gt_path.write_text(json.dumps(gt))
    with pytest.raises(ValueError, match="GT_world2obj.json: Object_2: expected 16 floats.*got 15"):
        load_robi_scene(scene_dir)
    gt["Object_2"] = _flat(np.diag([1.0, 1.0, -1.0, 1.0]))  # reflection
    gt_path.write_text(json.dumps(gt))
    with pytest.raises(ValueError, match="GT_world2obj.json: Object_2.*not a rotation"):
        load_robi_scene(scene_dir)
    gt_path.unlink()
    with pytest.raises(FileNotFoundError, match="GT_world2obj.json: missing"):
        load_robi_scene(scene_dir)


def test_cli_evaluate_reads_a_robi_root(tmp_path):
    from activepose.cli import main

    make_robi(tmp_path / "robi")
    out = tmp_path / "report"
    rc = main(["evaluate", "--robi", str(tmp_path / "robi"), "--object", "Zigzag", "--sensor", "Ensenso",
               "--part", "zigzag", "--measurements", "simulated", "--view-counts", "2", "--policies", "",
               "--out", str(out)])
    assert rc == 0
    text = (out / "report.md").read_text()
    assert "ADD* (2 views)" in text and "| zigzag |" in text
    assert main(["evaluate", "--robi", str(tmp_path / "robi"), "--part", "zigzag", "--out", str(out)]) == 2


def test_camera_yml_gives_the_lens_distortion(scene_dir, tmp_path):
    from activepose.data.robi import read_robi_camera

    K, size, dist = read_robi_camera(tmp_path / "cam" / "Ensenso_LEFT.yml")
    assert K.tolist() == read_robi_intrinsics(tmp_path / "cam" / "Ensenso_LEFT.yml")[0].tolist() and size == (W, H)
    assert dist.tolist() == [0.1, 0.01, 0.0, 0.0, 0.0]
    sc = load_robi_scene(scene_dir)
    assert sc.dist.shape == (2, 5) and sc.dist.tolist() == [[0.1, 0.01, 0.0, 0.0, 0.0]] * 2

    head = YML.split("distortion_coefficients")[0]
    yml = tmp_path / "d.yml"
    for name, shape, data, want in [
        ("D", "rows: 4\n   cols: 1", "-0.2, 0.05,\n  0.001, -0.002", [-0.2, 0.05, 0.001, -0.002, 0.0]),
        ("dist_coeffs", "rows: 1\n   cols: 5", "0, 0, 0, 0, 0", None),
    ]:
        yml.write_text(head + f"{name}: !!opencv-matrix\n   {shape}\n   dt: d\n   data: [ {data} ]\n")
        got = read_robi_camera(yml)[2]
        assert (got is None) if want is None else got.tolist() == want
    yml.write_text(head)
    assert read_robi_camera(yml)[2] is None
    sc = load_robi_scene(scene_dir, cam_file=yml)
    assert sc.dist is None

    yml.write_text(head + "D: !!opencv-matrix\n   rows: 1\n   cols: 3\n   dt: d\n   data: [ 0.1, 0.2, 0.3 ]\n")
    with pytest.raises(ValueError, match=r"d\.yml: D: distortion needs 4 or 5 coefficients .* got 3"):
        read_robi_camera(yml)
    yml.write_text(head + "D: !!opencv-matrix\n   rows: 2\n   cols: 4\n   dt: d\n   data: [ 0, 0, 0, 0, 0, 0, 0, 0 ]\n")
    with pytest.raises(ValueError, match=r"d\.yml: D: distortion must be a 1×N or N×1 matrix, got 2×4"):
        read_robi_camera(yml)
    yml.write_text(head + "D: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n   data: [ 0.1, nan, 0, 0, 0 ]\n")
    with pytest.raises(ValueError, match=r"d\.yml: D: distortion coefficients must be finite, got \[0.1, nan"):
        read_robi_camera(yml)
