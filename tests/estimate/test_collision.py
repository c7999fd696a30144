"""Interpenetration of estimates: the part's voxel volume, pairwise overlaps, and suppression."""

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from activepose.estimate.collision import (
    PartVolume,
    overlap_matrix,
    overlap_matrix_reference,
    suppress_interpenetrating,
)
from activepose.objects import builtin_part

FAST = settings(max_examples=25, deadline=None)
BOX = (0.04, 0.02, 0.01)


@pytest.fixture(scope="module")
def box_volume():
    return PartVolume.from_mesh(trimesh.creation.box(extents=BOX))


@pytest.fixture(scope="module")
def eye_bolt():
    model = builtin_part("eye_bolt")
    return model, PartVolume.from_mesh(model.mesh)


def _pose(R=None, t=(0.0, 0.0, 0.0)):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = np.eye(3) if R is None else R, t
    return T


@FAST
@given(st.floats(0.0, 1.0), st.integers(0, 2**32 - 1))
def test_a_box_slid_along_its_length_overlaps_by_what_is_left(box_volume, frac, seed):
    """Two boxes, the second shifted by ``frac`` of the length: each holds ``1 - frac`` of the other, wherever
    the pair is put (a common rigid motion changes nothing)."""
    G = _pose(Rotation.random(random_state=seed).as_matrix(), np.random.default_rng(seed).normal(0, 0.1, 3))
    T = np.stack([G @ _pose(), G @ _pose(t=(frac * BOX[0], 0.0, 0.0))])
    ov = overlap_matrix(T, box_volume)
    tol = 1.5 * box_volume.pitch_m / BOX[0]
    assert abs(ov[0, 1] - (1 - frac)) <= tol and abs(ov[1, 0] - (1 - frac)) <= tol
    assert ov[0, 0] == ov[1, 1] == 0.0


def test_volume_is_the_mesh_inside(eye_bolt):
    """The grid's inside agrees with the mesh's own (ray parity) away from the surface, and has its volume."""
    model, vol = eye_bolt
    rng = np.random.default_rng(3)
    p = rng.uniform(model.mesh.bounds[0], model.mesh.bounds[1], (3000, 3))
    far = np.abs(trimesh.proximity.signed_distance(model.mesh, p)) > vol.pitch_m
    assert far.sum() > 1000
    assert (vol.contains(p[far]) == model.mesh.contains(p[far])).mean() > 0.995
    assert vol.occupancy.sum() * vol.pitch_m**3 == pytest.approx(model.mesh.volume, rel=0.1)


def test_a_mesh_with_a_hole_has_the_inside_of_the_closed_one(eye_bolt):
    """CAD exports are often not closed. The eye bolt's two largest faces taken out: the majority of three
    ray axes gives nearly the closed mesh's voxels (rays along z alone get 38 of 825 wrong)."""
    model, vol = eye_bolt
    holed = model.mesh.copy()
    keep = np.ones(len(holed.faces), dtype=bool)
    keep[np.argsort(-holed.area_faces)[:2]] = False
    holed.update_faces(keep)
    assert not holed.is_watertight
    other = PartVolume.from_mesh(holed)
    assert other.occupancy.shape == vol.occupancy.shape
    assert (other.occupancy != vol.occupancy).sum() <= 0.01 * vol.occupancy.sum()


def test_grid_overlaps_match_the_mesh_reference(eye_bolt):
    """The fast overlaps against the slow one that asks ``mesh.contains`` point by point, on crowded poses."""
    model, vol = eye_bolt
    rng = np.random.default_rng(5)
    T = np.stack([_pose(R, rng.normal(0, 0.008, 3)) for R in Rotation.random(6, random_state=7).as_matrix()])
    fast = overlap_matrix(T, vol)
    ref = overlap_matrix_reference(T, model.mesh, vol.samples_o)
    assert (ref > 0.05).sum() >= 6  # the poses do clash
    np.testing.assert_allclose(fast, ref, atol=0.03)
    np.testing.assert_allclose(fast, fast.T, atol=0.03)  # identical parts: the shared volume is the same share


def test_far_apart_parts_do_not_overlap_and_one_pose_twice_does(eye_bolt):
    _, vol = eye_bolt
    T = np.stack([_pose(), _pose(), _pose(t=(0.0, 0.0, 2.01 * vol.radius_m))])
    ov = overlap_matrix(T, vol)
    assert ov[0, 1] == ov[1, 0] == 1.0
    assert (ov[2] == 0).all() and (ov[:, 2] == 0).all()


def test_suppression_keeps_the_best_of_a_clash_and_lets_the_dropped_suppress_nothing(box_volume):
    """a clashes with b, b with c, not a with c; d is alone. Best first: a beats b, and b, dropped, does not
    take c out."""
    L = BOX[0]
    T = np.stack([_pose(), _pose(t=(0.5 * L, 0, 0)), _pose(t=(1.0 * L + 0.2 * L, 0, 0)), _pose(t=(0, 1.0, 0))])
    assert suppress_interpenetrating(T, np.array([0.0, 1.0, 2.0, 3.0]), box_volume).tolist() == [True, False, True,
                                                                                                  True]
    # b best: it takes out both neighbours
    assert suppress_interpenetrating(T, np.array([1.0, 0.0, 2.0, 3.0]), box_volume).tolist() == [False, True, False,
                                                                                                  True]
    # a tolerance above the clash lets all stay
    assert suppress_interpenetrating(T, np.arange(4.0), box_volume, max_overlap=0.9).all()


def test_bad_input_is_refused(box_volume):
    with pytest.raises(ValueError, match="part.stl: the mesh is flat"):
        PartVolume.from_mesh(trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]]), where="part.stl")
    with pytest.raises(ValueError, match="part.stl: need a non-empty triangle mesh"):
        PartVolume.from_mesh(trimesh.Trimesh(), where="part.stl")
    with pytest.raises(ValueError, match=r"T_w_o must have shape \(E, 4, 4\), got \(4, 4\)"):
        overlap_matrix(np.eye(4), box_volume)
    with pytest.raises(ValueError, match="NaN"):
        overlap_matrix(np.full((2, 4, 4), np.nan), box_volume)
    T = np.stack([_pose(), _pose()])
    with pytest.raises(ValueError, match=r"rank must have shape \(2,\), got \(3,\)"):
        suppress_interpenetrating(T, np.zeros(3), box_volume)
    with pytest.raises(ValueError, match="max_overlap"):
        suppress_interpenetrating(T, np.zeros(2), box_volume, max_overlap=float("nan"))
