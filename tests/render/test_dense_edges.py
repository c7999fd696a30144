"""Dense edge regions (a thread's creases) outlined: synthetic maps, a property test, a rendered eye bolt."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from activepose.geometry import so3
from activepose.objects import builtin_part
from activepose.render import RenderItem, edge_maps, make_renderer, outline_dense_edges


def test_lines_up_to_twice_the_radius_are_kept_and_a_filled_block_becomes_its_border():
    e = np.zeros((60, 80), bool)
    for i, w in enumerate((1, 2, 3, 4)):  # vertical bands 1..4 px wide
        e[5:55, 6 + 8 * i:6 + 8 * i + w] = True
    e[20:40, 45:75] = True  # a 20 × 30 block: a thread's merged creases
    out = outline_dense_edges(e, 2.0)
    np.testing.assert_array_equal(out[:, :40], e[:, :40])
    block = np.zeros_like(e)
    block[20:40, 45:75] = True
    border = block & ~ndimage.binary_erosion(block)
    assert out[border].all()
    # The opening rounds the corners, so a pixel or two beside each corner stays too; nothing deeper.
    assert not out[ndimage.binary_erosion(block, iterations=2)].any()
    assert (out[:, 40:] & ~border[:, 40:]).sum() <= 4 * 3


def test_lines_argument_replaces_the_map_outside_dense_regions_and_errors_quote_shapes():
    prob = np.zeros((40, 40), np.float32)
    prob[10:30, 10:30] = 0.9  # plateau
    prob[35, :] = 0.6  # a thin line
    ridge = np.zeros_like(prob)
    ridge[35, 5:35] = 1.0  # its ridge, shorter than the line
    out = outline_dense_edges(prob, 2.0, 0.5, ridge)
    assert out[35].sum() == 30 and not out[35, :5].any()
    assert out[10, 12:28].all() and not out[12:28, 12:28].any()  # border (the opening rounds its corners)
    assert outline_dense_edges(prob, 0.5, 0.5, ridge).sum() == 30  # radius < 1: lines unchanged
    with pytest.raises(ValueError, match=r"\(40, 40, 1\)"):
        outline_dense_edges(prob[..., None], 2.0)
    with pytest.raises(ValueError, match=r"\(40, 39\)"):
        outline_dense_edges(prob, 2.0, 0.5, ridge[:, 1:])


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(1.0, 3.5))
def test_outline_is_a_subset_that_changes_only_dense_regions(seed, radius):
    rng = np.random.default_rng(seed)
    e = ndimage.binary_dilation(rng.random((48, 48)) < 0.03, iterations=int(rng.integers(0, 4)))
    out = outline_dense_edges(e, radius)
    assert not (out & ~e).any()
    r = int(np.floor(radius))
    disk = np.hypot(*np.mgrid[-r:r + 1, -r:r + 1]) <= radius
    dense = ndimage.binary_opening(e, disk)
    np.testing.assert_array_equal(out[~dense], e[~dense])
    inner = ndimage.binary_erosion(dense, border_value=0)
    assert not out[inner].any()
    assert out[dense & ~inner].all()


def test_rendered_eye_bolt_thread_reduces_to_the_shank_silhouette():
    """The ribs, 1 mm apart, fill the shank with creases at 0.6 m on a 60° 640×480 camera."""
    model = builtin_part("eye_bolt")
    K = np.array([[554.3, 0, 159.5], [0, 554.3, 119.5], [0, 0, 1.0]])
    r = make_renderer("auto", 320, 240)
    try:
        r.add_mesh("part", model.mesh)
        T = np.eye(4)
        T[:3, :3] = so3.exp(np.array([np.pi / 2, 0.0, 0.0]))  # shank (z) across the image, ring face-on
        T[2, 3] = 0.6
        out = r.render(K, [RenderItem("part", T, 1)])
    finally:
        r.release()
    e = edge_maps(out.depth, out.normals, out.instance)
    fg = out.instance == 1
    silhouette = fg & ~ndimage.binary_erosion(fg, border_value=0)
    thinned = outline_dense_edges(e, 2.0)
    inside = ndimage.binary_erosion(fg, iterations=2)
    assert (e & inside).sum() > 40  # the thread's creases
    assert (thinned & inside).sum() < 0.5 * (e & inside).sum()
    assert thinned[silhouette].mean() > 0.9  # the outline is still there
