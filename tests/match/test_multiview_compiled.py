"""The compiled multi-view alignment (``MultiViewParams.backend="numba"``) against its numpy reference: the refinement
and scoring kernel, the silhouettes' splat and closing, the nearest template views, the hypotheses' de-duplication
and :class:`PoseAligner` end to end, on rendered views of a symmetric part."""

from types import SimpleNamespace

import numpy as np
import pytest
from scipy import ndimage

from activepose.estimate.alignment import RefinerView
from activepose.geometry import so3
from activepose.geometry.viewpoints import look_at
from activepose.match import TemplateBank
from activepose.match import _multiview_kernels as C
from activepose.match.multiview import (
    MultiViewParams,
    PoseAligner,
    align_poses,
    distinct_rotations,
    distinct_rotations_reference,
    multiview_costs,
    nearest_template_views,
    pose_view,
)
from activepose.match.silhouette import (
    _mask_window,
    _window_iou,
    _window_iou_compiled,
    closing,
    point_spacing,
    silhouette_iou,
)
from activepose.objects import builtin_part
from activepose.pipeline.frontend import silhouette_points
from activepose.render import RenderItem, edge_maps, make_renderer, outline_dense_edges
from activepose.synth import default_K

W, H = 640, 480
K = default_K(W, H)
NUMBA, NUMPY = MultiViewParams(backend="numba"), MultiViewParams(backend="numpy")


def _T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


@pytest.fixture(scope="module")
def setup():
    """The eye bolt (two symmetries) at a known pose, seen by three cameras: edge maps, visible masks, its bank."""
    part = builtin_part("eye_bolt")
    bank = TemplateBank.cached(part)
    R_w_o = so3.exp(np.array([0.9, -0.4, 0.3]))
    t_w_o = np.array([0.02, -0.01, 0.03])
    T_w_c = look_at(np.array([[0.0, -0.35, 0.5], [0.35, 0.1, 0.45], [-0.3, 0.25, 0.5]]), t_w_o + [0.01, 0.0, 0.0])
    r = make_renderer("auto", W, H, near=0.05, far=3.0)
    try:
        r.add_mesh("p", part.mesh)
        maps, masks = [], []
        for T in T_w_c:
            out = r.render(K, [RenderItem("p", np.linalg.inv(T) @ _T(R_w_o, t_w_o), 1)])
            maps.append(outline_dense_edges(edge_maps(out.depth, out.normals, out.instance), 2.0).astype(np.float32))
            masks.append((out.instance == 1).astype(np.float32))
    finally:
        r.release()
    pts = silhouette_points(part)
    return SimpleNamespace(part=part, bank=bank, R=R_w_o, t=t_w_o, T_w_c=T_w_c, maps=maps, masks=masks, pts=pts,
                           spacing=point_spacing(pts))


def _hypotheses(s, n, deg, mm, seed):
    """``n`` poses about the truth (rotations ~``deg``, translations ~``mm``), some turned by a symmetry."""
    rng = np.random.default_rng(seed)
    R = so3.exp(np.radians(deg) * rng.normal(size=(n, 3))) @ s.R @ s.part.symmetries[rng.integers(0, 2, n)]
    return R, s.t + 1e-3 * mm * rng.normal(size=(n, 3))


def _views(s, t_w_o):
    return [pose_view(e, T, K, t_w_o, s.bank) for e, T in zip(s.maps, s.T_w_c, strict=True)]


@pytest.mark.parametrize("iterations,max_points", [(0, 96), (3, 96), (8, 96), (8, 192)])
def test_the_kernel_refines_and_scores_as_the_numpy_path(setup, iterations, max_points):
    # Far enough that points leave the truncation, hypotheses stop at different steps and some leave the crops.
    R0, t0 = _hypotheses(setup, 12, 6.0, 3.0, iterations + max_points)
    views = _views(setup, setup.t)
    got = [align_poses(views, setup.bank, R0, t0, MultiViewParams(iterations=iterations, max_points=max_points,
                                                                  backend=b)) for b in ("numba", "numpy")]
    for a, b in zip(*got, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(multiview_costs(views, setup.bank, R0, t0, NUMBA),
                               multiview_costs(views, setup.bank, R0, t0, NUMPY), rtol=1e-12)
    if iterations:
        assert not np.allclose(got[0][0], R0)  # they moved
    # no views: nothing moves, every cost 0 (as the numpy path)
    for b in (NUMBA, NUMPY):
        R, t, c = align_poses([], setup.bank, R0, t0, b)
        assert np.array_equal(R, R0) and np.array_equal(t, t0) and np.all(c == 0)


def test_the_kernel_picks_the_template_view_nearest_the_viewing_direction():
    """``mv_nearest`` is ``nearest_template_views`` (first maximum over symmetry, then view) with a 3-fold axis."""
    rng = np.random.default_rng(5)
    axes = rng.normal(size=(50, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    axes[7] = 0.0  # a view without templates
    syms = so3.exp(np.array([[0, 0, 0], [0, 0, 2 * np.pi / 3], [0, 0, -2 * np.pi / 3]]))
    bank = SimpleNamespace(symmetries=syms, _mv_axes=axes)
    R = so3.random_rotation(rng, 200)
    t = rng.normal(size=(200, 3)) * 0.05 + [0.0, 0.0, 0.6]
    view, S = nearest_template_views(bank, R, t)
    for h in range(200):
        v, s = C.mv_nearest(R[h, 0], R[h, 1], R[h, 2], t[h, 0], t[h, 1], t[h, 2], axes, syms)
        assert v == view[h] and np.array_equal(syms[s], S[h])


def test_the_compiled_silhouette_iou_is_the_reference(setup):
    s = setup
    R0, t0 = _hypotheses(s, 40, 20.0, 4.0, 1)
    far = t0.copy()
    far[:5] += [0.3, 0.0, 0.0]  # projected far off the mask: 0 without a splat
    n = {"finite": 0, "zero": 0}
    for mask, T in zip(s.masks, s.T_w_c, strict=True):
        win = _mask_window(mask, 0.5)
        T_c_w = np.linalg.inv(T)
        for R, t in zip(R0, far, strict=True):
            ref = _window_iou(s.pts, R, t, win, T, K, s.spacing)
            got = _window_iou_compiled(s.pts, R, t, win, T, T_c_w, K, s.spacing)
            assert got == pytest.approx(ref, abs=1e-12)
            n["finite"] += 0 < ref < 1
            n["zero"] += ref == 0
        assert silhouette_iou(s.pts, s.R, s.t, mask, T, K, s.spacing) == pytest.approx(
            silhouette_iou(s.pts, s.R, s.t, mask, T, K, s.spacing, backend="numpy"), abs=1e-12)
    assert n["finite"] > 80 and n["zero"] >= 15
    # behind the camera, and an empty mask: NaN both ways
    behind = s.T_w_c[0][:3, 3] + 0.1 * (s.T_w_c[0][:3, 3] - s.t)
    for backend in ("numba", "numpy"):
        assert np.isnan(silhouette_iou(s.pts, s.R, behind, s.masks[0], s.T_w_c[0], K, s.spacing, backend=backend))
        assert np.isnan(silhouette_iou(s.pts, s.R, s.t, 0 * s.masks[0], s.T_w_c[0], K, s.spacing, backend=backend))


def _pack_bits(m):
    words = np.zeros((m.shape[0], (m.shape[1] + 63) // 64), np.uint64)
    for y, x in zip(*np.nonzero(m), strict=True):
        words[y, x >> 6] |= np.uint64(1) << np.uint64(x & 63)
    return words


def _unpack_bits(words, w):
    bits = (words[:, :, None] >> np.arange(64, dtype=np.uint64)) & np.uint64(1)
    return bits.reshape(len(words), -1)[:, :w].astype(bool)


def test_the_bit_and_separable_closings_are_scipy_s():
    rng = np.random.default_rng(0)
    for _ in range(150):
        h, w = (int(x) for x in rng.integers(1, 150, 2))
        m = rng.random((h, w)) < rng.uniform(0.01, 0.6)
        k = int(rng.integers(1, 7))
        ref = ndimage.binary_closing(m, iterations=k)
        assert np.array_equal(_unpack_bits(C.bit_closing(_pack_bits(m), w, k), w), ref), (h, w, k)
        out = np.empty_like(m)
        C.l1_closing_sep(m, k, out)
        assert np.array_equal(out, ref) and np.array_equal(closing(m, k), ref)


def test_distinct_rotations_are_the_reference_s():
    rng = np.random.default_rng(1)
    S = so3.exp(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, np.pi]]))
    for _ in range(50):
        base = so3.random_rotation(rng, 4)
        near = so3.exp(np.radians(rng.uniform(0, 4)) * rng.normal(size=(12, 3))) @ base[rng.integers(0, 4, 12)]
        R = np.concatenate([base, near @ S[rng.integers(0, 2, 12)]])
        assert np.array_equal(distinct_rotations(R, S, 2.0), distinct_rotations_reference(R, S, 2.0))
    assert distinct_rotations(base[:1], S, 2.0).shape == (1, 3, 3)


def test_the_aligner_chooses_and_polishes_as_the_numpy_path(setup):
    """Both backends choose the same hypothesis (chamfer + silhouettes) and polish it alike; a view's scratch
    (:class:`~activepose.estimate.alignment.RefinerView`) holds its mask's window and changes nothing."""
    s = setup
    R0, _ = _hypotheses(s, 10, 10.0, 0.0, 4)
    plain = [(e, T, K, m) for e, T, m in zip(s.maps, s.T_w_c, s.masks, strict=True)]
    scratch = [{} for _ in plain]
    keyed = [RefinerView(v, d) for v, d in zip(plain, scratch, strict=True)]
    start = s.t + [0.002, -0.001, 0.0]
    out = {}
    for backend in ("numba", "numpy"):
        aligner = PoseAligner(s.bank, MultiViewParams(backend=backend), points_o=s.pts)
        out[backend] = aligner(R0, start, plain)
        again = aligner(R0, start, keyed)
        assert np.array_equal(again[0], out[backend][0]) and again[2] == out[backend][2]
    assert all("mask_window" in d for d in scratch)
    (Ra, ta, ca), (Rb, tb, cb) = out["numba"], out["numpy"]
    np.testing.assert_allclose(Ra, Rb, atol=1e-9)
    np.testing.assert_allclose(ta, tb, atol=1e-12)
    assert ca == pytest.approx(cb, rel=1e-9)
    err = np.degrees(so3.angle_between(Ra[None], s.R[None] @ s.part.symmetries).min())
    assert err < 6.0 and np.linalg.norm(ta - s.t) < 3e-3  # and it found the part
