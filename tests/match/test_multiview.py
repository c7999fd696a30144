"""Multi-view chamfer verification and refinement of poses, on edges of the real renderer."""

import copy

import numpy as np
import pytest

from activepose.geometry import so3
from activepose.geometry.viewpoints import look_at
from activepose.match import TemplateBank, TemplateConfig
from activepose.match.multiview import (
    MultiViewParams,
    PoseAligner,
    align_poses,
    align_poses_reference,
    multiview_costs,
    nearest_template_views,
    pose_view,
)
from activepose.net.data import CropSetConfig
from activepose.objects import builtin_part
from activepose.pipeline import FrontEndConfig, LearnedFrontEnd
from activepose.render import RenderItem, edge_maps, make_renderer, outline_dense_edges
from activepose.synth import default_K

W, H = 640, 480
K = default_K(W, H)


@pytest.fixture(scope="module")
def part():
    return builtin_part("eye_bolt")


@pytest.fixture(scope="module")
def bank(part):
    return TemplateBank.build(part, 0.6, 128, TemplateConfig(n_views=300, n_inplane=24))


@pytest.fixture(scope="module")
def scene(part):
    """A part at a known world pose and the edge maps of three cameras around it."""
    R_w_o = so3.exp(np.array([0.9, -0.4, 0.3]))
    t_w_o = np.array([0.02, -0.01, 0.03])
    eyes = np.array([[0.0, -0.35, 0.5], [0.35, 0.1, 0.45], [-0.3, 0.25, 0.5]])
    T_w_c = look_at(eyes, t_w_o + [0.01, 0.0, 0.0])
    r = make_renderer("auto", W, H, near=0.05, far=3.0)
    try:
        r.add_mesh("p", part.mesh)
        maps = []
        for T in T_w_c:
            T_c_o = np.linalg.inv(T) @ _T(R_w_o, t_w_o)
            out = r.render(K, [RenderItem("p", T_c_o, 1)])
            # The thread's creases fill the shank at this scale: outlined, as MEC-Net learned its targets.
            e = outline_dense_edges(edge_maps(out.depth, out.normals, out.instance), CropSetConfig().dense_radius_px)
            maps.append(e.astype(np.float32))
    finally:
        r.release()
    return R_w_o, t_w_o, T_w_c, maps


def _T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _err_deg(R, R_true, part):
    return float(np.degrees(so3.angle_between(R[None], R_true[None] @ part.symmetries).min()))


def _views(scene, bank, t_w_o, params=None):
    _, _, T_w_c, maps = scene
    params = params or MultiViewParams()
    return [pose_view(e, T, K, t_w_o, bank, params) for e, T in zip(maps, T_w_c, strict=True)]


def test_the_thread_is_outlined_in_the_templates(bank):
    # Ribs 1 mm apart: dense at the templates' scale (TemplateConfig.dense_radius_mm); what the front end
    # reads to outline MEC-Net's plateaus for this part (FrontEndConfig.dense_min_fraction).
    assert bank.dense_fraction > 0.05
    from activepose.net import FramePredictor
    from activepose.net.checkpoint import shipped_weights

    outlined = FramePredictor.load(part="eye_bolt")  # builtin.pt: MEC-Net learned outlined targets
    assert outlined.edge_dense_radius_px > 0
    on = FrontEndConfig(dense_radius_px=2.0)
    assert LearnedFrontEnd(outlined, bank).dense_radius_px == 0  # off by default
    assert LearnedFrontEnd(outlined, bank, on).dense_radius_px == 2.0
    strict = FrontEndConfig(dense_radius_px=2.0, dense_min_fraction=0.5)
    assert LearnedFrontEnd(outlined, bank, strict).dense_radius_px == 0
    raw = FramePredictor.load(shipped_weights("generic"))  # learned the raw edge definition
    assert raw.edge_dense_radius_px == 0 and LearnedFrontEnd(raw, bank, on).dense_radius_px == 0


def test_nearest_template_view_of_a_template_is_its_own(bank):
    rng = np.random.default_rng(0)
    k = rng.choice(len(bank.R_c_o), 40, replace=False)
    t = np.tile([0.0, 0.0, bank.z_r], (len(k), 1))
    view, S = nearest_template_views(bank, bank.R_c_o[k], t)
    np.testing.assert_array_equal(view, bank.view[k])
    # The part seen from R_c_o · S along the template's axis: the same direction (symmetry or not).
    axes = np.einsum("hji,j->hi", bank.R_c_o[k] @ S, [0.0, 0.0, 1.0])
    ref = np.einsum("hji,j->hi", bank.R_c_o[k], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(np.einsum("hi,hi->h", axes, ref), 1.0, atol=1e-9)


def test_nearest_template_view_equals_a_brute_force_search_with_a_three_fold_axis():
    from types import SimpleNamespace

    rng = np.random.default_rng(5)
    axes = rng.normal(size=(50, 3))
    syms = so3.exp(np.array([[0, 0, 0], [0, 0, 2 * np.pi / 3], [0, 0, -2 * np.pi / 3]]))
    bank = SimpleNamespace(symmetries=syms, _mv_axes=axes / np.linalg.norm(axes, axis=1, keepdims=True))
    R = so3.random_rotation(rng, 30)
    t = rng.normal(size=(30, 3)) * 0.05 + [0.0, 0.0, 0.6]
    view, S = nearest_template_views(bank, R, t)
    for h in range(30):
        d_o = R[h].T @ (t[h] / np.linalg.norm(t[h]))
        best = max(((float((s.T @ d_o) @ a), v, s) for s in syms for v, a in enumerate(bank._mv_axes)),
                   key=lambda x: x[0])
        assert view[h] == best[1]
        np.testing.assert_allclose(S[h], best[2], atol=1e-12)


def test_hand_derived_step_equals_the_finite_difference_reference(scene, bank):
    R_w_o, t_w_o, _, _ = scene
    views = _views(scene, bank, t_w_o)
    R0 = np.stack([so3.exp(np.radians(4.0) * np.array([0.6, -0.8, 0.0])) @ R_w_o,
                   so3.exp(np.radians(-3.0) * np.array([0.0, 0.0, 1.0])) @ R_w_o])
    t0 = np.stack([t_w_o + [0.001, -0.0015, 0.0], t_w_o + [0.0, 0.0, 0.002]])
    for backend in ("numba", "numpy"):
        p = MultiViewParams(iterations=2, backend=backend)
        fast = align_poses(views, bank, R0, t0, p)
        ref = align_poses_reference(views, bank, R0, t0, p)
        for a, b in zip(fast, ref, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)


def test_compiled_normal_equations_equal_the_numpy_path(scene, bank):
    R_w_o, t_w_o, _, _ = scene
    views = _views(scene, bank, t_w_o)
    rng = np.random.default_rng(3)
    # Perturbed far enough that some points leave the truncation and some hypotheses stop early.
    R0 = so3.exp(np.radians(6.0) * rng.normal(size=(6, 3))) @ R_w_o
    t0 = t_w_o + 0.003 * rng.normal(size=(6, 3))
    got = [align_poses(views, bank, R0, t0, MultiViewParams(iterations=6, backend=b)) for b in ("numba", "numpy")]
    for a, b in zip(*got, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
    assert not np.allclose(got[0][0], R0)  # the hypotheses moved
    with pytest.raises(ValueError, match="backend"):
        MultiViewParams(backend="cuda")


def test_alignment_pulls_perturbed_poses_onto_the_truth_and_the_cost_knows_which(scene, bank, part):
    R_w_o, t_w_o, _, _ = scene
    rng = np.random.default_rng(3)
    R0, t0 = [], []
    for _ in range(8):
        ax = rng.normal(size=3)
        R0.append(so3.exp(np.radians(7.0) * ax / np.linalg.norm(ax)) @ R_w_o)
        d = rng.normal(size=3)
        t0.append(t_w_o + 0.002 * d / np.linalg.norm(d))
    R0, t0 = np.stack(R0), np.stack(t0)
    views = _views(scene, bank, t0[0])
    before = multiview_costs(views, bank, R0, t0)
    R, t, cost = align_poses(views, bank, R0, t0)
    assert (cost < before).all()
    err = np.array([_err_deg(R[h], R_w_o, part) for h in range(8)])
    # 1–3°: with the thread outlined the ribs no longer pin the shank's position along its axis to a rib
    good = err < 5.0
    # Some start in the basin of a local minimum ~18° about the shank (ribs and the eye's facets in line).
    assert good.sum() >= 3
    assert np.all(np.linalg.norm(t[good] - t_w_o, axis=1) < 1e-3)
    assert good[np.argmin(cost)] and cost[good].max() < cost[~good].min()


def test_the_views_together_tell_a_turn_about_the_shank(scene, bank, part):
    """The eye bolt's ribbed shank (its z axis) looks the same turned; the ring does not."""
    R_w_o, t_w_o, _, _ = scene
    views = _views(scene, bank, t_w_o)
    turned = R_w_o @ so3.exp(np.radians(30.0) * np.array([0.0, 0.0, 1.0]))
    hyps = np.stack([turned, R_w_o])
    R, t, cost = align_poses(views, bank, hyps, np.repeat(t_w_o[None], 2, 0))
    assert cost[1] < cost[0]
    pv = [(e, T, K) for e, T in zip(scene[3], scene[2], strict=True)]
    aligner = PoseAligner(bank, MultiViewParams(polish_iterations=0))
    best = aligner([e for e in hyps], t_w_o, pv)
    # within 2° with the raw rib lines, 3° with the thread outlined (test above)
    assert _err_deg(best[0], R_w_o, part) < 4.0 and best[2] == pytest.approx(cost.min(), rel=1e-9)
    assert aligner.calls == 1 and aligner.seconds > 0
    polished = PoseAligner(bank)(hyps, t_w_o, pv)  # the chosen one refined further on all its edge points
    assert _err_deg(polished[0], R_w_o, part) < 4.0 and np.isfinite(polished[2])
    # Given the position of another point c of the part (the voted centres' point), it answers the origin's.
    c = np.array([0.006, -0.004, 0.003])
    off = PoseAligner(bank, MultiViewParams(polish_iterations=0), center_o=c)(hyps, t_w_o + R_w_o @ c, pv)
    assert _err_deg(off[0], R_w_o, part) < 4.0 and np.linalg.norm(off[1] - best[1]) < 1e-6
    with pytest.raises(ValueError, match="center_o"):
        PoseAligner(bank, center_o=[np.inf, 0.0, 0.0])


def test_aligner_needs_two_views_with_edges_and_is_shared_by_copies(scene, bank):
    R_w_o, t_w_o, T_w_c, maps = scene
    aligner = PoseAligner(bank)
    empty = np.zeros((H, W), np.float32)
    assert aligner(R_w_o[None], t_w_o, [(maps[0], T_w_c[0], K), (empty, T_w_c[1], K)]) is None
    behind = T_w_c[1] @ _T(so3.exp(np.array([0.0, np.pi, 0.0])), [0, 0, 0])  # looks away from the part
    assert pose_view(maps[1], behind, K, t_w_o, bank) is None
    assert copy.deepcopy({"a": aligner})["a"] is aligner


def test_truncation_in_edge_map_pixels_keeps_the_cost_at_twice_the_resolution(scene, bank):
    """The same edge maps at twice the resolution (each edge pixel 2 × 2 image px, as MEC-Net's maps of a large
    window are): in image px the cost of the true pose grows by half; in the maps' own pixels it stays near the
    low-resolution cost, and the aligner still ranks a pose 3° and 1 mm off after it. Where the maps' pixel is
    an image pixel, nothing changes."""
    R_w_o, t_w_o, T_w_c, maps = scene
    K2 = K.copy()
    K2[:2, :2] *= 2.0
    K2[:2, 2] = 2.0 * K[:2, 2] + 0.5
    lo = [(e, T, K) for e, T in zip(maps, T_w_c, strict=True)]
    hi = [(np.kron(e, np.ones((2, 2), np.float32)), T, K2) for e, T in zip(maps, T_w_c, strict=True)]
    depth = np.median([(np.linalg.inv(T) @ np.r_[t_w_o, 1.0])[2] for T in T_w_c])
    params = MultiViewParams(iterations=0, polish_iterations=0)
    plain, scaled = PoseAligner(bank, params), PoseAligner(bank, params, edge_scale_m=depth / K[0, 0])
    assert scaled.params_at(t_w_o, lo) is params and scaled.params_at(t_w_o, hi).truncate_px == 2 * params.truncate_px
    off_R = so3.exp(np.radians(3.0) * np.array([0.6, 0.0, 0.8])) @ R_w_o
    off_t = t_w_o + np.array([0.001, 0.0, 0.0])
    for R, t in ((R_w_o, t_w_o), (off_R, off_t)):
        low = plain(R[None], t, lo)[2]
        assert scaled(R[None], t, lo)[2] == low
        assert plain(R[None], t, hi)[2] > 1.4 * low
        assert scaled(R[None], t, hi)[2] == pytest.approx(low, rel=0.2)
    assert scaled(R_w_o[None], t_w_o, hi)[2] < scaled(off_R[None], off_t, hi)[2]
    with pytest.raises(ValueError, match="edge_scale_m"):
        PoseAligner(bank, edge_scale_m=0.0)
