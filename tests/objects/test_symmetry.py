"""Symmetry groups: algebra, numerical detection, BOP output, inspection and models_info I/O."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from activepose.geometry import so3
from activepose.objects import ObjectModel, builtin_part, detect_symmetries, inspect_model, write_models_info
from activepose.objects.builtin import builtin_mesh
from activepose.objects.groups import close_group, discretise_continuous, rotation_about, same_rotation_set
from activepose.objects.symmetry import symmetry_errors

Z = np.array([0.0, 0.0, 1.0])
SHARED = (Path(__file__).parents[2] / ".." / "shared" / "models").resolve()


# ----------------------------------------------------------------------------- group algebra


def test_close_group_from_a_generator():
    R, t = close_group(rotation_about(Z, np.pi / 3)[None])
    assert len(R) == 6 and np.allclose(R[0], np.eye(3)) and np.allclose(t, 0)
    assert same_rotation_set(R, rotation_about(Z, np.pi / 3 * np.arange(6)))


def test_close_group_dihedral_and_octahedral():
    flip = rotation_about(np.array([1.0, 0.0, 0.0]), np.pi)
    R, _ = close_group(np.stack([rotation_about(Z, np.pi / 2), flip]))
    assert len(R) == 8
    R, _ = close_group(np.stack([rotation_about(Z, np.pi / 2), rotation_about(np.array([1.0, 0, 0]), np.pi / 2)]))
    assert len(R) == 24


def test_axes_without_a_common_point_do_not_close():
    R = np.stack([rotation_about(Z, np.pi), rotation_about(Z, np.pi)])
    t = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])  # half turns about two parallel lines: a translation
    with pytest.raises(ValueError, match="does not close"):
        close_group(R, t, max_size=100)


def test_discretise_continuous_divides_the_turn():
    R, t = discretise_continuous(Z, np.array([1.0, 0.0, 0.0]), 7.0)
    assert len(R) == 52  # ceil(360 / 7): a step that divides 360°
    p = np.array([1.0, 0.0, 5.0])  # on the axis: fixed
    assert np.allclose(R @ p + t, p)


def test_same_rotation_set():
    A = rotation_about(Z, np.pi / 2 * np.arange(4))
    assert same_rotation_set(A, A[::-1])
    assert not same_rotation_set(A, A[:3])
    assert not same_rotation_set(A, rotation_about(Z, np.pi / 2 * np.arange(4) + 0.1))


# ----------------------------------------------------------------------------- detection


def _summary_group(mesh, **kw):
    r = detect_symmetries(mesh, units="mm", **kw)
    return r, len(r.rotations)


def test_box_is_d2():
    r, n = _summary_group(trimesh.creation.box([40.0, 30.0, 20.0]))
    assert n == 4 and sorted(o for _, o in r.discrete) == [2, 2, 2] and not r.continuous


def test_hexagonal_prism_is_d6():
    r, n = _summary_group(trimesh.creation.cylinder(radius=15.0, height=10.0, sections=6))
    assert n == 12
    orders = sorted(o for _, o in r.discrete)
    assert orders == [2] * 6 + [6]
    six = next(a for a, o in r.discrete if o == 6)
    assert abs(six @ Z) > np.cos(np.radians(0.5))


def test_cylinder_is_continuous_with_a_flip_and_cone_without():
    r, n = _summary_group(trimesh.creation.cylinder(radius=15.0, height=30.0, sections=64))
    assert len(r.continuous) == 1 and abs(r.continuous[0] @ Z) > 0.9999
    assert [o for _, o in r.discrete] == [2] and n == 144
    info = r.to_models_info()
    assert len(info["symmetries_discrete"]) == 1 and info["symmetries_continuous"][0]["axis"] == [0.0, 0.0, 1.0]
    cone = trimesh.creation.cone(radius=15.0, height=30.0, sections=64)
    cone.apply_translation(-cone.bounds.mean(axis=0))
    r, n = _summary_group(cone)
    assert len(r.continuous) == 1 and not r.discrete and n == 72


def test_moved_gear_axis_and_offset_are_recovered():
    mesh = builtin_mesh("gear")
    rng = np.random.default_rng(1)
    R = so3.random_rotation(rng)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = [5.0, -3.0, 2.0]
    mesh.apply_transform(T)
    r = detect_symmetries(mesh, units="mm")
    assert [o for _, o in r.discrete] == [12] and not r.continuous
    axis = r.discrete[0][0]
    assert abs(axis @ R[:, 2]) > np.cos(np.radians(0.2))
    assert np.linalg.norm(np.cross(r.offset - T[:3, 3], R[:, 2])) < 0.05  # mm off the true axis
    # The report's rigid maps (with translations) map the moved gear onto itself.
    assert np.all(symmetry_errors(mesh, r.rotations, r.translations) < 0.005)


def test_cube_is_octahedral():
    r, n = _summary_group(trimesh.creation.box([30.0, 30.0, 30.0]))
    assert n == 24
    assert sorted(o for _, o in r.discrete) == [2] * 6 + [3] * 4 + [4] * 3


def test_report_round_trips_through_models_info():
    hexagon = trimesh.creation.cylinder(radius=15.0, height=10.0, sections=6)
    r = detect_symmetries(hexagon, units="mm")
    entry = r.to_models_info()
    model = ObjectModel.from_trimesh(hexagon, "hex", symmetries_discrete=entry["symmetries_discrete"], units="mm")
    assert same_rotation_set(model.symmetries, r.rotations, tol_deg=0.5)
    again = builtin_part("eye_bolt").with_symmetries(**detect_symmetries(builtin_part("eye_bolt")).to_symmetries())
    assert same_rotation_set(again.symmetries, builtin_part("eye_bolt").symmetries, tol_deg=0.5)


def test_detect_accepts_a_path(tmp_path):
    p = tmp_path / "obj_000001.stl"
    trimesh.creation.box([40.0, 30.0, 20.0]).export(p)
    r = detect_symmetries(p)
    assert len(r.rotations) == 4 and r.scale_to_mm == 1000.0


# ----------------------------------------------------------------------------- inspection and I/O


def test_inspect_model(tmp_path):
    gear = builtin_part("gear")
    mesh = gear.mesh.copy()
    mesh.apply_scale(1000.0)
    ply = tmp_path / "obj_000004.ply"
    mesh.export(ply)
    write_models_info({4: gear}, tmp_path / "models_info.json")
    info = inspect_model(ply)
    assert info["obj_id"] == 4 and info["n_faces"] == len(gear.mesh.faces) and info["watertight"]
    assert info["diameter_mm"] == pytest.approx(gear.diameter * 1000.0, rel=1e-6)
    assert info["detected"]["discrete"][0]["order"] == 12 and info["detected"]["n_rotations"] == 12
    assert info["declared"]["n_rotations"] == 12 and info["agrees"] is True
    # The surface centroid lies on the 12-fold axis (z), below the origin (the hub is not centred in z).
    assert info["centroid_mm"][:2] == pytest.approx([0.0, 0.0], abs=1e-3) and info["centroid_mm"][2] < -1.0
    json.dumps(info)  # plain JSON types only


def test_write_models_info_is_atomic_and_sorted(tmp_path):
    path = tmp_path / "models" / "models_info.json"
    write_models_info({10: {"diameter": 1.0}, 2: builtin_part("dsub")}, path)
    table = json.loads(path.read_text())
    assert list(table) == ["2", "10"] and table["10"] == {"diameter": 1.0}
    assert table["2"]["symmetries_discrete"][0][5] == pytest.approx(1.0)  # half turn about y keeps y
    before = path.read_text()
    with pytest.raises(TypeError, match="entry 3"):
        write_models_info({3: object()}, path)
    assert path.read_text() == before  # a failed write leaves the old file
    assert sorted(p.name for p in path.parent.iterdir()) == ["models_info.json"]  # no temp files left


# ----------------------------------------------------------------------------- real CAD parts (optional)


def _shared_truth():
    if not (SHARED / "models_info.json").is_file():
        return []
    return sorted(int(k) for k in json.loads((SHARED / "models_info.json").read_text()))


@pytest.mark.skipif(not _shared_truth(), reason=f"no shared CAD models at {SHARED}")
@pytest.mark.parametrize("obj_id", _shared_truth() or [0])
def test_detection_matches_shared_models_info(obj_id):
    model = ObjectModel.from_file(SHARED / f"obj_{obj_id:06d}.ply")  # truth from models_info.json beside it
    report = detect_symmetries(model, continuous_step_deg=model.continuous_step_deg)
    assert same_rotation_set(report.rotations, model.symmetries, tol_deg=2.0), (
        f"{model.name}: detected {report.summary()}, declared {model.n_symmetries} rotations"
    )
    assert len(report.continuous) == len(model.symmetries_continuous)
