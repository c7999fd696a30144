"""Chamfer re-ranking and Gauss-Newton refinement of LINE-2D hypotheses, with the real renderer."""

import logging

import numpy as np
import pytest

from activepose.geometry import so3
from activepose.geometry.camera import project
from activepose.match import TemplateBank, TemplateConfig, estimate_orientation, ray_rotation
from activepose.match.refine import (
    RerankParams,
    capped_distance,
    capped_distance_reference,
    query_edges,
    refine_and_score,
    rerank,
    reverse_distances,
    reverse_distances_reference,
)
from activepose.objects import builtin_part
from activepose.render import RenderItem, edge_maps, make_renderer
from activepose.synth import default_K

W, H = 640, 480
K = default_K(W, H)


@pytest.fixture(scope="module")
def part():
    return builtin_part("din_clip")


@pytest.fixture(scope="module")
def bank(part):
    return TemplateBank.build(part, 0.6, 128, TemplateConfig(n_views=160, n_inplane=24))


@pytest.fixture(scope="module")
def renderer(part):
    r = make_renderer("auto", W, H, near=0.05, far=3.0)
    r.add_mesh("p", part.mesh)
    yield r
    r.release()


def _T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _edges(renderer, R, t):
    out = renderer.render(K, [RenderItem("p", _T(R, t), 1)])
    return edge_maps(out.depth, out.normals, out.instance)


def _err(R, R_true, part):
    return float(np.degrees(so3.angle_between(R[None], R_true[None] @ part.symmetries).min()))


def _pose(bank, k, deg, seed):
    axis = np.random.default_rng(seed).normal(size=3)
    return bank.R_c_o[k] @ so3.exp(np.radians(deg) * axis / np.linalg.norm(axis))


def test_dense_edge_points_reproject_onto_the_template_edges(bank, part):
    assert bank.edge_points_o.shape[1] == TemplateConfig().n_edge_points
    assert (bank.n_edge > 50).all()
    r = make_renderer("auto", bank.roi_size, bank.roi_size, near=0.05, far=3.0)
    try:
        r.add_mesh("p", part.mesh)
        for n in (3, 700, 2000):
            out = r.render(bank.K, [RenderItem("p", _T(bank.R_c_o[n], [0, 0, bank.z_r]), 1)])
            ys, xs = np.nonzero(edge_maps(out.depth, out.normals, out.instance))
            v = bank.view[n]
            pts = bank.edge_points_o[v, :bank.n_edge[v]].astype(float)
            uv = project(bank.K, pts @ bank.R_c_o[n].T + [0, 0, bank.z_r])
            d = np.min(np.hypot(uv[:, None, 0] - xs[None], uv[:, None, 1] - ys[None]), axis=1)
            assert np.mean(d <= 1.0) > 0.95
            tan = bank.edge_tangents_o[v, :bank.n_edge[v]]
            np.testing.assert_allclose(np.linalg.norm(tan, axis=1), 1.0, atol=1e-5)
    finally:
        r.release()


def test_reverse_distances_fast_path_equals_reference():
    rng = np.random.default_rng(1)
    q = rng.uniform(0, 40, (150, 2))
    uv = rng.uniform(0, 40, (6, 90, 2))
    valid = rng.uniform(size=(6, 90)) < 0.8
    valid[2] = False  # no point: every query point is missed
    ref = reverse_distances_reference(q, uv, valid, 3.0)
    np.testing.assert_allclose(reverse_distances(q, uv, valid, 3.0), ref, rtol=1e-12)
    assert ref[2] == 3.0 and (ref <= 3.0).all()


def test_compiled_refinement_equals_the_numpy_reference(bank, renderer):
    R0 = so3.exp(np.array([0.02, -0.03, 0.01])) @ bank.R_c_o[900]
    t = np.array([0.02, -0.01, 0.55])
    e = _edges(renderer, R0, t)
    uv0 = project(K, t)
    q = query_edges(e, uv0, 40.0)
    views = bank.view[[900, 901, 50, 1800]]
    R = np.stack([bank.R_c_o[i] for i in (900, 901, 50, 1800)])
    ts = np.repeat(t[None], 4, axis=0) + [0.001, 0.0, 0.0]
    pts = bank.edge_points_o[views].astype(float)
    for p in (RerankParams(), RerankParams(iterations=2)):
        fast = refine_and_score(q, R, ts, K, pts, bank.n_edge[views], p)
        slow = RerankParams(**{**vars(p), "backend": "reference"})
        ref = refine_and_score(q, R, ts, K, pts, bank.n_edge[views], slow)
        for a, b in zip(fast, ref, strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


def test_refinement_pulls_an_off_grid_pose_onto_the_truth(bank, renderer, part):
    errs_l2d, errs_ref = [], []
    for i, k in enumerate((120, 1300, 2500)):
        R = _pose(bank, k, 4.5, i)  # between grid points
        t = np.array([0.01, 0.015, 0.5])
        e = _edges(renderer, R, t)
        l2d = estimate_orientation(e, t, K, bank, top_k=1, rerank=None)
        ref = estimate_orientation(e, t, K, bank, top_k=1)
        assert np.allclose(ref[0].R_c_o, ray_rotation(t) @ ref[0].R_template)  # still R_ray · R_template
        errs_l2d.append(_err(l2d[0].R_c_o, R, part))
        errs_ref.append(_err(ref[0].R_c_o, R, part))
        assert hasattr(ref[0], "chamfer") and ref[0].t_refined.shape == (3,)
    assert max(errs_ref) < 5.0
    assert np.mean(errs_ref) < np.mean(errs_l2d)


def test_rerank_puts_the_right_hypothesis_first(bank, renderer, part):
    R = _pose(bank, 1700, 2.0, 7)
    t = np.array([-0.02, 0.01, 0.6])
    e = _edges(renderer, R, t)
    ms = estimate_orientation(e, t, K, bank, top_k=12, rerank=None)
    right = min(range(len(ms)), key=lambda i: _err(ms[i].R_c_o, R, part))
    # Put the right hypothesis last: re-ranking must bring it back to the top.
    shuffled = [m for i, m in enumerate(ms) if i != right] + [ms[right]]
    out = rerank(e, t, K, bank, shuffled, RerankParams())
    assert len(out) == len(shuffled)
    assert _err(out[0].R_c_o, R, part) < 10.0  # a hit (the small test bank: views ~16° apart)
    assert [m.chamfer for m in out] == sorted(m.chamfer for m in out)


def test_no_edges_near_the_part_leaves_the_hypotheses_alone(bank, renderer, caplog):
    R = bank.R_c_o[10]
    t = np.array([0.0, 0.0, 0.6])
    ms = estimate_orientation(_edges(renderer, R, t), t, K, bank, top_k=3, rerank=None)
    with caplog.at_level(logging.INFO, logger="activepose.match"):
        out = rerank(np.zeros((H, W), bool), t, K, bank, ms)
    assert "skipped" in caplog.text
    assert [m.template for m in out] == [m.template for m in ms]
    assert rerank(np.zeros((H, W), bool), t, K, bank, []) == []
    with pytest.raises(ValueError, match="backend"):
        RerankParams(backend="gpu")


def test_capped_distance_fast_path_equals_scipy_reference():
    rng = np.random.default_rng(3)
    for shape, frac in (((40, 57), 0.02), ((9, 5), 0.1), ((30, 30), 0.001)):
        on = rng.uniform(size=shape) < frac
        on[0, 0] = True  # at least one edge pixel (query_edges returns None without)
        d_fast, g_fast = capped_distance(on, 6.0)
        d_ref, g_ref = capped_distance_reference(on, 6.0)
        np.testing.assert_allclose(d_fast, d_ref, atol=1e-12)
        np.testing.assert_allclose(g_fast, g_ref, atol=1e-12)
    with pytest.raises(ValueError, match="distance_cap"):
        RerankParams(truncate_px=3.0, distance_cap=4.0)
