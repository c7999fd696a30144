"""ObjectModel: loading, units, symmetry sets, BOP round trip and bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from activepose.geometry import so3
from activepose.objects import ObjectModel, builtin_part, write_models_info
from activepose.objects.groups import rotation_about, same_rotation_set
from activepose.objects.model import mesh_diameter
from activepose.objects.symmetry import symmetry_errors


def _box_mm(size=(30.0, 40.0, 50.0)) -> trimesh.Trimesh:
    return trimesh.creation.box(size)


# ----------------------------------------------------------------------------- construction


def test_from_trimesh_mm_converts_to_metres_and_diameter_is_exact():
    model = ObjectModel.from_trimesh(_box_mm(), "box", units="mm")
    assert np.allclose(model.extents, [0.03, 0.04, 0.05])
    assert model.diameter == pytest.approx(np.sqrt(0.03**2 + 0.04**2 + 0.05**2), rel=1e-12)
    assert model.points.shape == (1000, 3)
    assert model.symmetries.shape == (1, 3, 3) and np.allclose(model.symmetries[0], np.eye(3))
    assert model.symmetry_offsets.shape == (1, 3)
    assert not model.is_symmetric


def test_units_auto_uses_extents():
    assert ObjectModel.from_trimesh(_box_mm(), "mm", units="auto").extents.max() == pytest.approx(0.05)
    small = _box_mm((0.03, 0.04, 0.05))
    assert ObjectModel.from_trimesh(small, "m", units="auto").extents.max() == pytest.approx(0.05)


def test_mesh_diameter_matches_brute_force():
    rng = np.random.default_rng(3)
    v = rng.normal(size=(300, 3))
    brute = np.sqrt(((v[:, None] - v[None]) ** 2).sum(-1).max())
    assert mesh_diameter(v) == pytest.approx(brute, rel=1e-12)


def test_points_are_on_the_surface_spread_and_deterministic():
    model = builtin_part("gear")
    again = ObjectModel.from_trimesh(model.mesh, "gear-again", units="m")
    assert np.array_equal(model.points, again.points)
    _, dist, _ = trimesh.proximity.closest_point(model.mesh, model.points[:200])
    assert dist.max() < 1e-9
    d, _ = __import__("scipy.spatial", fromlist=["cKDTree"]).cKDTree(model.points).query(model.points, k=2)
    assert d[:, 1].min() > 0.2 * np.sqrt(model.mesh.area / len(model.points))  # no clumps
    with pytest.raises(ValueError):
        model.points[0, 0] = 1.0  # read-only


def test_discrete_generator_is_completed_to_its_group():
    hexagon = trimesh.creation.cylinder(radius=15.0, height=10.0, sections=6)
    model = ObjectModel.from_trimesh(hexagon, "hex", symmetries_discrete=[rotation_about([0, 0, 1], np.pi / 3)],
                                     units="mm")
    assert model.n_symmetries == 6 and len(model.symmetries_discrete) == 5
    assert np.allclose(model.symmetries[0], np.eye(3))
    expected = rotation_about(np.array([0.0, 0.0, 1.0]), 2 * np.pi * np.arange(6) / 6)
    assert same_rotation_set(model.symmetries, expected, tol_deg=1e-6)
    assert np.all(symmetry_errors(model) < 0.002)


def test_rounded_printed_matrices_still_form_a_group():
    hexagon = trimesh.creation.cylinder(radius=15.0, height=10.0, sections=6)
    T = np.tile(np.eye(4), (5, 1, 1))
    T[:, :3, :3] = rotation_about(np.array([0.0, 0.0, 1.0]), np.pi / 3 * np.arange(1, 6))
    rows = np.round(T.reshape(5, 16), 4).tolist()  # as a file printed with 4 decimals
    model = ObjectModel.from_trimesh(hexagon, "hex", symmetries_discrete=rows, units="mm")
    assert model.n_symmetries == 6
    assert np.all(so3.is_rotation(model.symmetries, atol=1e-9))


def test_continuous_symmetry_is_discretised_and_combined_with_flips():
    cyl = trimesh.creation.cylinder(radius=15.0, height=30.0, sections=64)
    flip = np.diag([1.0, -1.0, -1.0, 1.0]).ravel().tolist()  # BOP row: half turn about x
    cont = [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]
    only_cont = ObjectModel.from_trimesh(cyl, "cyl", symmetries_continuous=cont, units="mm")
    both = ObjectModel.from_trimesh(cyl, "cyl", symmetries_discrete=[flip], symmetries_continuous=cont,
                                    units="mm")
    coarse = ObjectModel.from_trimesh(cyl, "cyl", symmetries_continuous=cont, units="mm", continuous_step_deg=30)
    assert only_cont.n_symmetries == 72  # default 5° step
    assert both.n_symmetries == 144
    assert coarse.n_symmetries == 12
    # A group: closed under products.
    R = both.symmetries
    prods = np.einsum("aij,bjk->abik", R, R).reshape(-1, 3, 3)
    ang = so3.angle_between(prods[:, None], R[None])
    assert ang.min(axis=1).max() < 1e-6
    assert np.all(symmetry_errors(both) < 0.005)


def test_symmetry_offset_for_an_axis_off_the_origin():
    cyl = trimesh.creation.cylinder(radius=10.0, height=20.0, sections=64)
    cyl.apply_translation([8.0, 0.0, 0.0])  # axis through (8, 0, 0) mm
    model = ObjectModel.from_trimesh(cyl, "off", symmetries_continuous=[{"axis": [0, 0, 1], "offset": [8, 0, 0]}],
                                     units="mm", continuous_step_deg=90)
    assert model.n_symmetries == 4
    half = np.argmin(so3.angle_between(model.symmetries, rotation_about(np.array([0, 0, 1.0]), np.pi)))
    assert np.allclose(model.symmetry_offsets[half], [0.016, 0.0, 0.0])  # t = c - R c, metres
    assert np.all(symmetry_errors(model) < 0.005)


def test_model_hash_keys_geometry_and_symmetry():
    cyl = trimesh.creation.cylinder(radius=10.0, height=20.0, sections=32)
    a = ObjectModel.from_trimesh(cyl, "a", units="mm")
    b = ObjectModel.from_trimesh(cyl, "b", units="mm")
    c = a.with_symmetries(symmetries_continuous=[{"axis": [0, 0, 1]}])
    assert a.model_hash == b.model_hash  # the name does not matter
    assert c.model_hash != a.model_hash and c.n_symmetries == 72
    assert len(a.model_hash) == 40


# ----------------------------------------------------------------------------- BOP round trip


def test_ply_and_models_info_round_trip_mm_to_m(tmp_path):
    gear = builtin_part("gear")
    mesh_mm = gear.mesh.copy()
    mesh_mm.apply_scale(1000.0)
    ply = tmp_path / "obj_000007.ply"
    mesh_mm.export(ply)
    info = write_models_info({7: gear}, tmp_path / "models_info.json")
    table = json.loads(info.read_text())
    entry = table["7"]
    assert entry["diameter"] == pytest.approx(gear.diameter * 1000.0)
    assert entry["size_x"] == pytest.approx(gear.extents[0] * 1000.0)
    assert len(entry["symmetries_discrete"]) == 11 and len(entry["symmetries_discrete"][0]) == 16

    for source in (None, info, entry, table):  # beside, path, one entry, whole mapping
        loaded = ObjectModel.from_file(ply, models_info=source)
        assert loaded.obj_id == 7
        assert loaded.source == ply
        assert loaded.diameter == pytest.approx(gear.diameter, rel=1e-6)
        assert np.allclose(loaded.mesh.bounds, gear.mesh.bounds, atol=1e-7)
        assert same_rotation_set(loaded.symmetries, gear.symmetries, tol_deg=1e-4)
        again = loaded.to_models_info_entry()
        assert again["diameter"] == pytest.approx(entry["diameter"], rel=1e-6)
        assert np.allclose(again["symmetries_discrete"], entry["symmetries_discrete"], atol=1e-6)


def test_continuous_entry_round_trip_keeps_offset_in_mm(tmp_path):
    cyl = trimesh.creation.cylinder(radius=10.0, height=20.0, sections=64)
    cyl.apply_translation([0.0, 5.0, 0.0])
    model = ObjectModel.from_trimesh(cyl, "c", units="mm",
                                     symmetries_continuous=[{"axis": [0, 0, 2], "offset": [0, 5, 0]}])
    entry = model.to_models_info_entry()
    assert entry["symmetries_continuous"] == [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 5.0, 0.0]}]
    path = tmp_path / "obj_000001.stl"
    cyl.export(path)
    loaded = ObjectModel.from_file(path, models_info=entry)
    assert np.allclose(loaded.symmetries_continuous[0]["offset"], [0.0, 0.005, 0.0])
    assert loaded.n_symmetries == model.n_symmetries


def test_no_models_info_beside_means_no_symmetry_and_names_json_is_used(tmp_path):
    ply = tmp_path / "obj_000003.ply"
    _box_mm().export(ply)
    assert ObjectModel.from_file(ply).n_symmetries == 1
    (tmp_path / "names.json").write_text(json.dumps({"3": "brick"}))
    (tmp_path / "models_info.json").write_text(json.dumps({"9": {"diameter": 1.0}}))  # other id only
    model = ObjectModel.from_file(ply)
    assert model.name == "brick" and model.n_symmetries == 1
    assert model.extents.max() == pytest.approx(0.05)


# ----------------------------------------------------------------------------- bad input


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.ply"):
        ObjectModel.from_file(tmp_path / "nope.ply")


def test_empty_file(tmp_path):
    p = tmp_path / "obj_000001.ply"
    p.write_bytes(b"")
    with pytest.raises(ValueError, match=r"obj_000001\.ply.*empty"):
        ObjectModel.from_file(p)


@pytest.mark.parametrize("suffix", [".ply", ".stl", ".obj"])
def test_garbage_file(tmp_path, suffix):
    p = tmp_path / f"junk{suffix}"
    p.write_bytes(b"this is not a mesh \x00\x01\x02" * 10)
    with pytest.raises(ValueError, match=f"junk\\{suffix}"):
        ObjectModel.from_file(p)


def test_point_cloud_without_faces(tmp_path):
    p = tmp_path / "cloud.ply"
    trimesh.PointCloud(np.random.default_rng(0).normal(size=(20, 3))).export(p)
    with pytest.raises(ValueError, match="cloud.ply"):
        ObjectModel.from_file(p)


def test_degenerate_meshes():
    flat = trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], faces=[[0, 1, 2], [1, 3, 2]])
    with pytest.raises(ValueError, match="flat.*degenerate"):
        ObjectModel.from_trimesh(flat, "flat")
    nan = _box_mm()
    nan.vertices[0] = [np.nan, 0.0, 0.0]
    with pytest.raises(ValueError, match="NaN"):
        ObjectModel.from_trimesh(nan, "nan", units="mm")
    with pytest.raises(ValueError, match="no faces"):
        ObjectModel.from_trimesh(trimesh.Trimesh(), "empty")


def test_non_rotation_symmetry_in_models_info(tmp_path):
    ply = tmp_path / "obj_000002.ply"
    _box_mm().export(ply)
    info = tmp_path / "models_info.json"
    scaled = (np.diag([2.0, 1.0, 1.0, 1.0])).ravel().tolist()
    mirror = (np.diag([-1.0, 1.0, 1.0, 1.0])).ravel().tolist()
    for bad in (scaled, mirror, [1.0, 0.0, 0.0]):
        info.write_text(json.dumps({"2": {"diameter": 70.7, "symmetries_discrete": [bad]}}))
        with pytest.raises(ValueError, match=r"models_info\.json entry 2.*symmetries_discrete\[0\]"):
            ObjectModel.from_file(ply)
    info.write_text(json.dumps({"2": {"symmetries_continuous": [{"axis": [0, 0, 0]}]}}))
    with pytest.raises(ValueError, match="symmetries_continuous"):
        ObjectModel.from_file(ply)


def test_models_info_problems(tmp_path):
    ply = tmp_path / "obj_000002.ply"
    _box_mm().export(ply)
    with pytest.raises(FileNotFoundError, match="missing.json"):
        ObjectModel.from_file(ply, models_info=tmp_path / "missing.json")
    info = tmp_path / "info.json"
    info.write_text(json.dumps({"5": {"diameter": 1.0}}))
    with pytest.raises(ValueError, match="no entry for object 2"):
        ObjectModel.from_file(ply, models_info=info)
    info.write_text("{not json")
    with pytest.raises(ValueError, match="info.json.*invalid JSON"):
        ObjectModel.from_file(ply, models_info=info)
    plain = tmp_path / "part.ply"
    _box_mm().export(plain)
    info.write_text(json.dumps({"2": {"diameter": 1.0}}))
    with pytest.raises(ValueError, match="no obj_NNNNNN id"):
        ObjectModel.from_file(plain, models_info=info)
    with pytest.raises(ValueError, match="units"):
        ObjectModel.from_file(plain, units="inch")


def test_a_file_of_no_plausible_size_needs_its_units_and_inches_are_read(tmp_path, caplog):
    huge = tmp_path / "huge.stl"
    _box_mm((1390.0, 700.0, 300.0)).export(huge)      # read as mm: 1.6 m across
    with pytest.raises(ValueError, match="huge.stl.*state the file's units"):
        ObjectModel.from_file(huge)
    inch = tmp_path / "inch.stl"
    _box_mm((2.0, 1.5, 1.0)).export(inch)             # 2 × 1.5 × 1 in, read as auto: 2.7 mm (mm) or 2.7 m (m)
    with pytest.raises(ValueError, match="state the file's units"):
        ObjectModel.from_file(inch)
    model = ObjectModel.from_file(inch, units="in")
    assert model.extents.max() == pytest.approx(2.0 * 0.0254)
    assert ObjectModel.from_file(huge, units="mm").extents.max() == pytest.approx(1.39)  # stated: taken


def test_several_bodies_are_reported(tmp_path, caplog):
    a, b = _box_mm(), _box_mm()
    b.apply_translation((80.0, 0.0, 0.0))
    p = tmp_path / "two.stl"
    trimesh.util.concatenate([a, b]).export(p)
    ObjectModel.from_file(p)
    assert "holds 2 separate bodies" in caplog.text
