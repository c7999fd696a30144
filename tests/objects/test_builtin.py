"""Built-in parametric parts: size, mesh quality and their declared symmetry groups."""

from __future__ import annotations

import numpy as np
import pytest

from activepose.objects import BUILTIN_PARTS, DEFAULT_PART, builtin_part, describe_parts, detect_symmetries
from activepose.objects.builtin import builtin_mesh
from activepose.objects.groups import same_rotation_set
from activepose.objects.symmetry import symmetry_errors

# name -> [(axis, order)] of the true proper-rotation group; [] = no symmetry.
TRUE_GROUPS = {
    "zigzag": [],
    "gear": [((0, 0, 1), 12)],
    "dsub": [((0, 1, 0), 2)],
    "tube_fitting": [((0, 1, 0), 2)],
    "eye_bolt": [((0, 0, 1), 2)],
    "din_clip": [],
}


def test_names_and_default():
    assert DEFAULT_PART == "zigzag"
    assert set(TRUE_GROUPS) <= set(BUILTIN_PARTS)
    assert BUILTIN_PARTS[0] == DEFAULT_PART
    with pytest.raises(ValueError, match="unknown built-in part 'nope'.*zigzag"):
        builtin_part("nope")


def test_cached_and_fresh_meshes():
    assert builtin_part("gear") is builtin_part("gear")
    a, b = builtin_mesh("gear"), builtin_mesh("gear")
    assert a is not b and np.array_equal(a.vertices, b.vertices)


def test_describe_parts():
    rows = describe_parts()
    assert [r["name"] for r in rows] == list(BUILTIN_PARTS)
    for r in rows:
        assert r["description"] and r["symmetry"]
        assert len(r["size_mm"]) == 3 and r["n_faces"] < 5000
    assert {r["name"]: r["n_symmetries"] for r in rows}["gear"] == 12


@pytest.mark.parametrize("name", BUILTIN_PARTS)
def test_part_geometry(name):
    model = builtin_part(name)
    mesh = model.mesh
    assert 0.020 <= model.diameter <= 0.080
    assert 0.020 <= model.extents.max() <= 0.080
    assert len(mesh.faces) < 5000
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    assert len(mesh.split(only_watertight=False)) == 1  # one solid, no loose shells
    assert np.allclose(mesh.bounds.mean(axis=0), 0.0, atol=1e-9)  # origin at the bounding-box centre
    assert model.source is None and model.obj_id is None


@pytest.mark.parametrize("name", BUILTIN_PARTS)
def test_declared_group_is_real_and_complete(name):
    model = builtin_part(name)
    expected = sum(n - 1 for _, n in TRUE_GROUPS[name]) + 1
    assert model.n_symmetries == expected
    # Declared symmetries map the surface onto itself (95 % of samples within 0.2 % of the diameter).
    assert np.all(symmetry_errors(model) < 0.002)
    # ... and the detector finds that group and nothing more.
    report = detect_symmetries(model)
    assert same_rotation_set(report.rotations, model.symmetries, tol_deg=1.0), report.summary()
    assert len(report.discrete) == len(TRUE_GROUPS[name]) and not report.continuous
    for (axis, order), (true_axis, true_order) in zip(report.discrete, TRUE_GROUPS[name], strict=True):
        assert order == true_order
        assert abs(float(np.dot(axis, true_axis))) > np.cos(np.radians(0.5))
    assert np.allclose(report.offset, 0.0, atol=1e-6)


def test_zigzag_has_no_half_turn_symmetry_at_all():
    # Belt and braces for the default part: no half turn about a dense set of axes passes.
    model = builtin_part("zigzag")
    rng = np.random.default_rng(0)
    axes = rng.normal(size=(400, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    axes = np.vstack([axes, np.eye(3)])
    from activepose.objects.groups import rotation_about

    errors = symmetry_errors(model, rotation_about(axes, np.full(len(axes), np.pi)), n_query=600)
    assert errors.min() > 0.05
