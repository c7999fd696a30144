"""Template banks with the real renderer: features, 3D points, matching back, ray correction, files."""

import logging

import numpy as np
import pytest

from activepose.geometry import so3
from activepose.geometry.camera import project
from activepose.match import (
    MatchParams,
    StaleTemplateBank,
    TemplateBank,
    TemplateConfig,
    crop_edge_roi,
    estimate_orientation,
    ray_rotation,
)
from activepose.objects import builtin_part
from activepose.render import RenderItem, edge_maps, make_renderer
from activepose.synth import default_K

W, H = 640, 480
K = default_K(W, H)
SMALL = TemplateConfig(n_views=200, n_inplane=24)


@pytest.fixture(scope="module")
def zigzag():
    return builtin_part("zigzag")


@pytest.fixture(scope="module")
def bank(zigzag):
    return TemplateBank.build(zigzag, 0.6, 128, SMALL)


@pytest.fixture(scope="module")
def renderer(zigzag):
    r = make_renderer("auto", W, H, near=0.05, far=3.0)
    r.add_mesh("zigzag", zigzag.mesh)
    yield r
    r.release()


def _T(R, t):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _edges(renderer, key, T):
    out = renderer.render(K, [RenderItem(key, T, 1)])
    return edge_maps(out.depth, out.normals, out.instance)


def _t_at(uv, z):
    return np.array([(uv[0] - K[0, 2]) * z / K[0, 0], (uv[1] - K[1, 2]) * z / K[1, 1], z])


def _err_deg(R, R_true, symmetries):
    return float(np.degrees(so3.angle_between(R[None], R_true[None] @ symmetries).min()))


def _near_template(bank, k, deg, seed):
    axis = np.random.default_rng(seed).normal(size=3)
    return bank.R_c_o[k] @ so3.exp(np.radians(deg) * axis / np.linalg.norm(axis))


def test_bank_layout_and_3d_points_reproject_onto_their_features(bank):
    N, F = bank.labels.shape
    assert len(bank) == N == len(bank.R_c_o) and F == SMALL.n_features
    assert N > 0.9 * SMALL.n_views * SMALL.n_inplane  # zigzag has no symmetry: nothing pruned
    assert so3.is_rotation(bank.R_c_o).all()
    rng = np.random.default_rng(0)
    for n in rng.choice(N, 20, replace=False):
        off, lab, pts = bank.features(n)
        assert len(off) == bank.n_valid[n] >= SMALL.min_features
        assert lab.min() >= 0 and lab.max() < 8
        # Object-frame points seen from the template pose land on the feature pixels (rolls round to ±1 px).
        p_c = pts @ bank.R_c_o[n].T + [0.0, 0.0, bank.z_r]
        uv = project(bank.K, p_c)
        assert np.abs(uv - off).max() <= 1.0
        # and lie on the part's surface (within the mesh's extent)
        assert np.all(np.abs(pts) <= np.abs(bank.meta["diameter"]))
    assert bank.dense_fraction < 0.01  # the bracket's creases are all far apart


def test_analytic_rolls_agree_with_rendered_rolls(bank, zigzag):
    r = make_renderer("auto", bank.roi_size, bank.roi_size, near=0.05, far=3.0)
    try:
        r.add_mesh("p", zigzag.mesh)
        for n in (5, 250, 1000 + 7):
            out = r.render(bank.K, [RenderItem("p", _T(bank.R_c_o[n], [0, 0, bank.z_r]), 1)])
            e = edge_maps(out.depth, out.normals, out.instance)
            ys, xs = np.nonzero(e)
            off, _, _ = bank.features(n)
            d = np.min(np.hypot(off[:, None, 0] - xs[None], off[:, None, 1] - ys[None]), axis=1)
            assert np.mean(d <= 1.0) > 0.95, f"template {n}: rolled features off the rendered edges"
    finally:
        r.release()


def test_rendered_known_pose_is_matched_back_within_10_deg(bank, renderer, zigzag):
    hits = 0
    for i, k in enumerate((17, 900, 2222, 3333)):
        R = _near_template(bank, k, 3.0, i)
        t = _t_at((W / 2 + 20, H / 2 - 15), 0.55)
        e = _edges(renderer, "zigzag", _T(R, t))
        ms = estimate_orientation(e, t, K, bank, top_k=5)
        assert 1 <= len(ms) <= 5
        R_top, score = ms[0]  # DESIGN §5: unpacks as (R_c_o, score)
        assert 0.0 <= score <= 1.0 and all(0.0 <= m.score <= 1.0 for m in ms)
        # Best first: by the chamfer re-ranking's cost (default), by LINE-2D score without it.
        assert [m.chamfer for m in ms] == sorted(m.chamfer for m in ms)
        l2d = estimate_orientation(e, t, K, bank, top_k=5, rerank=None)
        assert [m.score for m in l2d] == sorted((m.score for m in l2d), reverse=True)
        hits += _err_deg(R_top, R, zigzag.symmetries) < 10.0
    assert hits == 4


def test_viewing_ray_correction_near_an_image_corner(bank, renderer, zigzag):
    t = _t_at((45, 40), 0.5)  # about 31° off the optical axis
    R_ray = ray_rotation(t)
    assert np.allclose(R_ray @ [0, 0, 1], t / np.linalg.norm(t))
    errs_on, errs_off = [], []
    for i, k in enumerate((40, 1500, 3100)):
        R = R_ray @ _near_template(bank, k, 2.0, 10 + i)  # the template's view, seen along the ray
        e = _edges(renderer, "zigzag", _T(R, t))
        # LINE-2D alone, so that the correction's effect is not mixed with the chamfer refinement's.
        on = estimate_orientation(e, t, K, bank, top_k=1, rerank=None)
        off = estimate_orientation(e, t, K, bank, top_k=1, ray_correction=False, rerank=None)
        assert _err_deg(estimate_orientation(e, t, K, bank, top_k=1)[0].R_c_o, R, zigzag.symmetries) < 10.0
        errs_on.append(_err_deg(on[0].R_c_o, R, zigzag.symmetries))
        errs_off.append(_err_deg(off[0].R_c_o, R, zigzag.symmetries))
        assert np.allclose(on[0].R_template, off[0].R_c_o)  # correction is exactly R_ray · R_template
    assert max(errs_on) < 10.0
    assert min(errs_off) > 20.0


def test_fast_path_equals_reference_and_screening_finds_the_exhaustive_best(bank, renderer):
    R = _near_template(bank, 1234, 2.0, 99)
    t = _t_at((W / 2, H / 2), 0.6)
    roi = crop_edge_roi(_edges(renderer, "zigzag", _T(R, t)), t, K, bank.z_r, bank.roi_size, bank.focal)
    fast = bank.match(roi, 5, MatchParams(backend="numba"))
    ref = bank.match(roi, 5, MatchParams(backend="reference"))
    assert [m.template for m in fast] == [m.template for m in ref]
    np.testing.assert_allclose([m.score for m in fast], [m.score for m in ref], atol=1e-6)
    exh = bank.match(roi, 1, MatchParams(exhaustive=True))
    assert exh[0].template == fast[0].template


def test_part_partly_outside_the_image_is_padded_not_a_crash(bank, renderer):
    R = bank.R_c_o[100]
    t = _t_at((-8.0, H / 2), 0.6)  # centre just left of the image: half the part is cut off
    e = _edges(renderer, "zigzag", _T(R, t))
    assert e.any()
    roi = crop_edge_roi(e, t, K, bank.z_r, bank.roi_size, bank.focal)
    assert roi.shape == (128, 128) and not roi[:, :40].any()  # the outside reads as no edge
    ms = estimate_orientation(e, t, K, bank)
    assert isinstance(ms, list)
    far = _t_at((-2000.0, H / 2), 0.6)  # entirely outside: nothing to match, said so
    assert estimate_orientation(e, far, K, bank) == []


def test_empty_edge_map_gives_no_match_and_says_so(bank, caplog):
    with caplog.at_level(logging.INFO, logger="activepose.match"):
        assert estimate_orientation(np.zeros((H, W), bool), _t_at((320, 240), 0.5), K, bank) == []
    assert "no match" in caplog.text
    with pytest.raises(ValueError, match="canonical scale"):
        bank.match(np.zeros((64, 64)))
    with pytest.raises(ValueError, match="in front"):
        estimate_orientation(np.zeros((H, W)), [0.0, 0.0, -1.0], K, bank)


def test_save_load_roundtrip_and_stale_files(bank, zigzag, tmp_path, caplog):
    path = bank.save(tmp_path / "zigzag.npz")
    back = TemplateBank.load(path, model=zigzag)
    for name in ("R_c_o", "offsets", "labels", "n_valid", "source", "points_o", "symmetries"):
        np.testing.assert_array_equal(getattr(back, name), getattr(bank, name))
    assert back.z_r == bank.z_r and back.focal == bank.focal
    # Built for another part: a clear error naming both.
    with pytest.raises(StaleTemplateBank, match="zigzag.*gear|rebuild"):
        TemplateBank.load(path, model=builtin_part("gear"))
    with pytest.raises(StaleTemplateBank, match="other parameters"):
        TemplateBank.load(path, expect_key="0" * 40)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip file")
    with pytest.raises(StaleTemplateBank, match="not a readable"):
        TemplateBank.load(bad)
    with pytest.raises(FileNotFoundError):
        TemplateBank.load(tmp_path / "missing.npz")


def test_cached_bank_is_reused_and_a_stale_file_rebuilt(zigzag, tmp_path, caplog):
    cfg = TemplateConfig(n_views=30, n_inplane=6)
    b1 = TemplateBank.cached(zigzag, 0.6, 64, cfg, cache=tmp_path)
    path = TemplateBank.cache_path(zigzag, 0.6, 64, cfg, cache=tmp_path)
    assert path.exists()
    mtime = path.stat().st_mtime_ns
    b2 = TemplateBank.cached(zigzag, 0.6, 64, cfg, cache=tmp_path)
    assert path.stat().st_mtime_ns == mtime and len(b2) == len(b1)
    assert TemplateBank.cache_path(zigzag, 0.6, 64, TemplateConfig(n_views=31, n_inplane=6), cache=tmp_path) != path
    path.write_bytes(b"truncated")
    with caplog.at_level(logging.WARNING):
        b3 = TemplateBank.cached(zigzag, 0.6, 64, cfg, cache=tmp_path)
    assert "rebuilding" in caplog.text and len(b3) == len(b1)
    TemplateBank.load(path, model=zigzag)  # the rebuilt file is whole again


def test_symmetric_views_are_pruned_and_still_matched():
    gear = builtin_part("gear")  # 12-fold about z
    cfg = TemplateConfig(n_views=200, n_inplane=24)
    pruned = TemplateBank.build(gear, 0.6, 96, cfg)
    assert len(pruned.view_dirs) < 0.4 * cfg.n_views
    r = make_renderer("auto", W, H, near=0.05, far=3.0)
    try:
        r.add_mesh("gear", gear.mesh)
        for i in range(3):
            R = so3.random_rotation(np.random.default_rng(i))  # any orientation, not only the kept domain
            t = _t_at((300, 260), 0.45)
            ms = estimate_orientation(_edges(r, "gear", _T(R, t)), t, K, pruned, top_k=5)
            assert min(_err_deg(m.R_c_o, R, gear.symmetries) for m in ms) < 12.0
    finally:
        r.release()


def test_near_pool_holds_exactly_the_templates_within_the_angle(bank, zigzag):
    rng = np.random.default_rng(3)
    R = so3.exp(rng.normal(size=(2, 3)))
    pool = bank.near(R, 20.0)
    ang = np.degrees(np.stack([so3.angle_between(bank.R_c_o[:, None], (R[h] @ zigzag.symmetries)[None]).min(1)
                               for h in range(2)]).min(0))
    assert set(pool.tolist()) == set(np.flatnonzero(ang < 20.0).tolist())
    assert 0 < len(pool) < len(bank) // 10


def test_search_near_a_hypothesis_stays_near_it_and_finds_the_pose_there(bank, renderer, zigzag):
    R = _near_template(bank, 2222, 3.0, 5)
    t = _t_at((W / 2 + 30, H / 2 + 10), 0.55)
    e = _edges(renderer, "zigzag", _T(R, t))
    wide = bank.with_params(screen_radius=8)
    # Near the truth: found as the whole bank finds it.
    near = estimate_orientation(e, t, K, wide, top_k=3, near=(so3.exp(np.radians(8.0) * np.array([1, 0, 0])) @ R,
                                                                15.0))
    assert _err_deg(near[0].R_c_o, R, zigzag.symmetries) < 10.0
    # Near a wrong orientation: every hypothesis stays within the pool's angle (plus the re-ranking's refinement).
    R_wrong = so3.exp(np.array([0.0, np.pi / 2, 0.0])) @ R
    far = estimate_orientation(e, t, K, wide, top_k=3, near=(R_wrong, 15.0))
    assert far and all(_err_deg(m.R_c_o, R_wrong, zigzag.symmetries) < 25.0 for m in far)
    assert far[0].score < near[0].score


@pytest.mark.parametrize("two_fold", [False, True])
def test_compiled_nms_keeps_what_the_reference_keeps_and_grid_neighbours_count_as_one(bank, two_fold):
    """The compiled greedy NMS against the numpy one on runs of consecutive templates (a view's in-plane rolls,
    exactly one step apart) with tied scores; at an NMS angle of one roll step no two kept hypotheses are that
    close, whatever the last bit of their products."""
    import copy

    b = copy.copy(bank)
    if two_fold:
        b.symmetries = np.stack([np.eye(3), so3.exp(np.array([0.0, 0.0, np.pi]))])
    step = 360.0 / SMALL.n_inplane
    rng = np.random.default_rng(7)
    for trial in range(12):
        start = int(rng.integers(0, len(b) - 300))
        idx = np.arange(start, start + 300)
        scores = np.round(rng.uniform(0.3, 0.9, len(idx)), 2)  # ties
        offs = np.zeros((len(idx), 2))
        for nms_deg in (0.0, 10.0, step):
            for top_k in (1, 5, 16):
                got = [m.template for m in b._top_k(idx, scores, offs, top_k, MatchParams(nms_deg=nms_deg))]
                ref = [m.template for m in b._top_k(idx, scores, offs, top_k,
                                                    MatchParams(nms_deg=nms_deg, backend="reference"))]
                assert got == ref, (trial, nms_deg, top_k)
                if nms_deg == step and len(got) > 1:
                    R = b.R_c_o[got]
                    ang = np.degrees(so3.angle_between(R[:, None, None], R[None, :, None] @ b.symmetries[None, None]))
                    ang = ang.min(-1)[~np.eye(len(got), dtype=bool)]
                    assert ang.min() > step + 1e-6
