"""The learned front end on a rendered bin: centres, orientations from MEC-Net edges, input checks."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from activepose.data.bop import load_scene, scene_dir
from activepose.geometry import se3, so3
from activepose.nbv import scene_ground_truth
from activepose.pipeline import check_frame, ridges
from activepose.pipeline.maps import ridges_reference


def test_ridges_thin_a_blurred_line_onto_its_centre():
    img = np.zeros((64, 64), np.float32)
    rr = np.arange(8, 56)
    img[rr, rr // 2 + 10] = 1.0  # a slanted line x = y / 2 + 10
    blurred = ndimage.gaussian_filter(img, 1.5)
    blurred /= blurred.max()
    r = ridges(blurred, 0.3)
    ys, xs = np.nonzero(r)
    assert len(ys) > 30
    dist = np.abs(xs - (ys // 2 + 10))  # horizontal distance to the line
    assert np.percentile(dist, 95) <= 1
    per_row = np.bincount(ys)[12:52]
    assert per_row.max() <= 2  # one or two pixels wide, where the blurred band is ~7 px
    assert (blurred > 0.3).sum(axis=1)[12:52].mean() > 2 * per_row.mean()


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 70), st.integers(1, 70), st.floats(0.3, 1.5), st.floats(0.05, 0.7),
       st.sampled_from(["noise", "smooth", "plateaus"]))
def test_compiled_ridges_are_the_reference_pixels(seed, H, W, sigma, threshold, kind):
    """Noise and smoothed noise, maps smaller than the filter (the reference runs) and NaN pixels: the same ridge
    pixels as scipy's and numpy's. On quantised maps a pixel can tie its neighbours along the normal exactly, and
    the last bit of the smoothing decides: there at most 1 % of the pixels may differ."""
    rng = np.random.default_rng(seed)
    e = rng.random((H, W)).astype(np.float32)
    if kind != "noise":
        e = ndimage.gaussian_filter(e, 1.5) * 3
    if kind == "plateaus":
        e = np.round(e * 4) / 4
    e[rng.random((H, W)) < 0.01] = np.nan
    got, ref = ridges(e, threshold, sigma), ridges_reference(e, threshold, sigma)
    if kind == "plateaus":
        assert np.mean(got != ref) <= 0.01
    else:
        np.testing.assert_array_equal(got, ref)


def test_the_ridges_kernel_is_a_cacheable_module_global():
    from activepose.pipeline import _compiled

    assert _compiled.ridges_kernel.py_func.__closure__ is None


def test_check_frame_errors_name_the_problem():
    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    img = np.zeros((480, 640, 3), np.uint8)
    out, _ = check_frame(img[..., 0], K)
    assert out.shape == (480, 640, 3)
    with pytest.raises(ValueError, match="uint8"):
        check_frame(img.astype(np.float32), K)
    with pytest.raises(ValueError, match=r"\(480, 640, 5\)"):
        check_frame(np.zeros((480, 640, 5), np.uint8), K)
    K_big = np.array([[1083.0, 0, 639.5], [0, 1083.0, 511.5], [0, 0, 1]])
    with pytest.raises(ValueError, match="view 3: image size 640×480 disagrees with K"):
        check_frame(img, K_big, "view 3")


def test_front_end_centres_and_orientations_on_a_fresh_bin(bin_dataset, frontend):
    scene = load_scene(scene_dir(bin_dataset, 0))
    T_w_o, visib = scene_ground_truth(scene)
    errs_px, errs_deg, n_visible = [], [], 0
    for v in range(3):
        f = frontend.measure(scene.rgb(v), scene.K[v])
        assert len(f) == len(f.measurements) == len(f.intensity) == len(f.boxes)
        assert np.all((f.intensity >= 0) & (f.intensity <= 1))
        assert np.all(np.linalg.eigvalsh(f.measurements.cov_u) >= 0.25 - 1e-9)  # the Σ_u floor
        T_c_o = se3.inv_T(scene.T_w_c[v]) @ T_w_o
        uv = (scene.K[v] @ T_c_o[:, :3, 3].T).T
        uv = uv[:, :2] / uv[:, 2:]
        for g in np.flatnonzero(visib[v] > 0.9):
            n_visible += 1
            d = np.linalg.norm(f.measurements.u - uv[g], axis=1)
            k = int(np.argmin(d))
            if d[k] > 5:
                continue
            errs_px.append(d[k])
            got = f.orient(k, T_c_o[g, :3, 3])
            assert got is not None and got[0].shape == (3, 3) and 0 < got[1] <= 1
            errs_deg.append(np.degrees(np.linalg.norm(so3.log(got[0].T @ T_c_o[g, :3, :3]))))
        assert f.seconds["detect"] > 0 and f.seconds["mecnet"] > 0 and f.seconds["orientation"] > 0
    assert len(errs_px) >= 0.7 * n_visible
    assert np.median(errs_px) < 3.0
    # Measured 88 % on held-out bins with the true translation (LINE-2D + chamfer on MEC-Net's edge ridges).
    assert np.mean(np.array(errs_deg) < 10) >= 0.65


def test_empty_image_gives_no_detections(frontend):
    K = np.array([[600.0, 0, 319.5], [0, 600.0, 239.5], [0, 0, 1]])
    f = frontend.measure(np.full((480, 640, 3), 90, np.uint8), K)
    assert len(f) == 0 and f.measurements.u.shape == (0, 2)


def test_stored_edges_outline_a_plateau_and_keep_the_ridge_of_a_line():
    from activepose.pipeline.frontend import _Edge

    img = np.zeros((64, 64), np.float32)
    img[40, 8:56] = 1.0
    prob = ndimage.gaussian_filter(img, 1.2)
    prob /= prob.max()
    prob[8:28, 10:40] = 0.95  # a thread's creases, which MEC-Net predicts as a plateau
    plain, _ = _Edge.of(prob, thin=True, threshold=0.3)
    got, _ = _Edge.of(prob, thin=True, threshold=0.3, dense_radius_px=2.0)
    full, full_plain = got.full(64, 64), plain.full(64, 64)
    np.testing.assert_array_equal(full[34:], full_plain[34:])  # the line's ridge is untouched
    assert full[40, 12:52].all()
    assert not full[11:25, 13:37].any()  # nothing inside the plateau
    assert full[8, 12:38].all() and full[27, 12:38].all()  # its outline


def test_the_refined_centre_is_the_image_of_the_weights_vote_point(bin_dataset, frontend):
    """Weights voting for the part's centroid (``vote_point``): the same match's refined centre is the image
    of that point, ``R_c_o · c`` from the origin's, and the multi-view aligner is told the same point."""
    import copy

    from activepose.objects import builtin_part
    from activepose.pipeline import LearnedFrontEnd

    model = builtin_part("zigzag")
    pred = copy.copy(frontend.predictor)
    pred.vote_point = "centroid"
    fe = LearnedFrontEnd(pred, frontend.bank, frontend.config, model)
    c = model.mesh.centroid
    np.testing.assert_allclose(fe.center_o, c)
    np.testing.assert_allclose(fe.pose_aligner(model).center_o, c)
    scene = load_scene(scene_dir(bin_dataset, 0))
    T_w_o, visib = scene_ground_truth(scene)
    T_c_o = se3.inv_T(scene.T_w_c[0]) @ T_w_o
    a, b = frontend.measure(scene.rgb(0), scene.K[0]), fe.measure(scene.rgb(0), scene.K[0])
    np.testing.assert_array_equal(a.measurements.u, b.measurements.u)
    K = scene.K[0]
    checked = 0
    for g in np.flatnonzero(visib[0] > 0.9)[:4]:
        t = T_c_o[g, :3, 3]
        uv = K @ t
        k = int(np.argmin(np.linalg.norm(a.measurements.u - uv[:2] / uv[2], axis=1)))
        got_a, got_b = a.orient(k, t), b.orient(k, t)
        if got_a is None or got_a[2] is None:
            continue
        np.testing.assert_allclose(got_b[0], got_a[0])
        # the refined translation is within a few mm of t, where the projection is locally linear
        p0, p1 = K @ t, K @ (t + got_a[0] @ c)
        shift = p1[:2] / p1[2] - p0[:2] / p0[2]
        assert np.linalg.norm(shift) > 0.5
        np.testing.assert_allclose(got_b[2] - got_a[2], shift, atol=0.05)
        checked += 1
    assert checked >= 2


def test_a_probe_at_a_part_s_image_measures_that_part(bin_dataset, frontend):
    """MEC-Net on a box at a part's image (≤ 6 px off, as the estimate puts it), without the detector:
    the voted centre is that part's, and the measurement has its orientation and edges."""
    from activepose.objects import builtin_part

    scene = load_scene(scene_dir(bin_dataset, 0))
    T_w_o, visib = scene_ground_truth(scene)
    diameter = builtin_part("zigzag").diameter
    rng = np.random.default_rng(3)
    f = frontend.measure(scene.rgb(0), scene.K[0])
    T_c_o = se3.inv_T(scene.T_w_c[0]) @ T_w_o
    errs = []
    for g in np.flatnonzero(visib[0] > 0.9):
        p = T_c_o[g, :3, 3]
        uv = (scene.K[0] @ p)[:2] / p[2]
        pr = f.probe(uv + rng.uniform(-6, 6, 2), scene.K[0][0, 0] * 0.5 * diameter / p[2])
        assert pr is not None
        errs.append(np.linalg.norm(pr.u - uv))
        assert pr.cov_u.shape == (2, 2) and np.all(np.linalg.eigvalsh(pr.cov_u) > 0)
    assert len(errs) >= 5 and np.median(errs) < 2.0
    got = pr.measurer.orient(pr.detection, p)
    assert got is not None and got[0].shape == (3, 3)
    edge, mask = pr.measurer.maps(pr.detection)
    assert edge.shape == mask.shape == scene.rgb(0).shape[:2] and edge.max() > 0
    assert f.seconds["probe"] > 0
    assert len(f) == len(f.measurements)  # probing leaves the frame's own detections as they were


def test_orientation_is_found_from_a_translation_several_px_off(bin_dataset, frontend):
    """LINE-2D screened at the projection alone (``screen_radius`` 0) loses a part whose translation estimate
    projects 10 RoI px off its image (early estimates do); searching ±16 px around it finds it again."""
    from dataclasses import replace

    from activepose.match.roi import canonical_side
    from activepose.pipeline import LearnedFrontEnd

    narrow = LearnedFrontEnd(frontend.predictor, frontend.bank, replace(frontend.config, screen_radius=0))
    assert frontend.config.screen_radius == 16
    scene = load_scene(scene_dir(bin_dataset, 0))
    T_w_o, visib = scene_ground_truth(scene)
    K = scene.K[0]
    T_c_o = se3.inv_T(scene.T_w_c[0]) @ T_w_o
    wide_f, narrow_f = frontend.measure(scene.rgb(0), K), narrow.measure(scene.rgb(0), K)
    good = {"wide": 0, "narrow": 0}
    n = 0
    for g in np.flatnonzero(visib[0] > 0.9):
        t = T_c_o[g, :3, 3]
        uv = K @ t
        k = int(np.argmin(np.linalg.norm(wide_f.measurements.u - uv[:2] / uv[2], axis=1)))
        b = frontend.bank
        step_px = canonical_side(t, K, b.z_r, b.roi_size, b.focal)[0] / b.roi_size
        t_off = t + np.array([10.0 * step_px * t[2] / K[0, 0], 0.0, 0.0])  # 10 RoI px to the right
        n += 1
        for name, f in (("wide", wide_f), ("narrow", narrow_f)):
            got = f.orient(k, t_off)
            if got is not None and np.degrees(np.linalg.norm(so3.log(got[0].T @ T_c_o[g, :3, :3]))) < 10:
                good[name] += 1
    assert n >= 4
    assert good["wide"] >= 0.5 * n and good["wide"] >= good["narrow"] + 3, good


@pytest.mark.parametrize("bad", [-1, 2.5, "16"])
def test_a_bad_screen_radius_is_refused(bad):
    from activepose.pipeline.frontend import FrontEndConfig

    with pytest.raises(ValueError, match="screen_radius"):
        FrontEndConfig(screen_radius=bad)
    assert FrontEndConfig(screen_radius=None).screen_radius is None


def test_screen_radius_follows_the_projected_translation_uncertainty(frontend):
    """The screening radius covers ``sigmas`` σ of the translation's image (σ from a finite-difference
    projection, not the code's Jacobian), less the spread's ±4 px, in steps of 4, capped at the maximum."""
    from activepose.geometry import camera
    from activepose.match.roi import canonical_side
    from activepose.pipeline.frontend import screen_radius_for

    bank = frontend.bank
    K = np.array([[600.0, 0, 319.5], [0, 610.0, 239.5], [0, 0, 1]])
    t = np.array([0.03, -0.02, 0.55])
    rng = np.random.default_rng(0)
    A = rng.normal(size=(3, 3))
    shape = A @ A.T + 0.1 * np.eye(3)
    shape /= np.linalg.eigvalsh(shape)[-1]
    eps = 1e-7
    J = np.stack([(camera.project(K, (t + eps * e)[None]) - camera.project(K, (t - eps * e)[None]))[0] / (2 * eps)
                  for e in np.eye(3)], axis=1)
    px_per_roi = canonical_side(t, K, bank.z_r, bank.roi_size, bank.focal).min() / bank.roi_size
    last = -1
    for s_mm in (0.001, 0.1, 0.3, 0.5, 1.0, 2.0, 4.0, 8.0, 50.0):
        cov = (s_mm * 1e-3) ** 2 * shape
        r = screen_radius_for(t, cov, K, bank, 3.0, 16)
        sigma_px = np.sqrt(np.linalg.eigvalsh(J @ cov @ J.T)[-1])
        need = 3.0 * sigma_px / px_per_roi - 4
        want = 0 if need <= 0 else min(16, 4 * int(np.ceil(need / 4 - 1e-9)))
        assert r == want and r % 4 == 0 and r >= last, (s_mm, r, want)
        last = r
    assert screen_radius_for(t, 1e-12 * shape, K, bank, 3.0, 16) == 0
    assert screen_radius_for(t, 1e-2 * shape, K, bank, 3.0, 16) == 16


def test_a_confident_translation_is_matched_on_the_narrow_search(bin_dataset, frontend):
    """With ``screen_sigmas``, ``orient`` given a tight covariance matches as the narrow search does and
    a loose one as the wide search does: the same orientations and scores."""
    from dataclasses import replace

    from activepose.pipeline import LearnedFrontEnd

    adaptive = LearnedFrontEnd(frontend.predictor, frontend.bank, replace(frontend.config, screen_sigmas=3.0))
    narrow = LearnedFrontEnd(frontend.predictor, frontend.bank, replace(frontend.config, screen_radius=0))
    scene = load_scene(scene_dir(bin_dataset, 0))
    T_w_o, visib = scene_ground_truth(scene)
    K = scene.K[0]
    T_c_o = se3.inv_T(scene.T_w_c[0]) @ T_w_o
    fa, fn, fw = (fe.measure(scene.rgb(0), K) for fe in (adaptive, narrow, frontend))
    n, differ = 0, 0
    for g in np.flatnonzero(visib[0] > 0.9)[:6]:
        t = T_c_o[g, :3, 3] + np.array([0.002, -0.001, 0.0])  # a little off: the searches differ
        uv = K @ t
        k = int(np.argmin(np.linalg.norm(fa.measurements.u - uv[:2] / uv[2], axis=1)))
        tight, loose = 1e-12 * np.eye(3), 1e-4 * np.eye(3)
        for cov, ref in ((tight, fn), (loose, fw), (None, fw)):
            got, want = fa.orient(k, t, cov), ref.orient(k, t)
            assert (got is None) == (want is None)
            if got is not None:
                assert np.allclose(got[0], want[0]) and got[1] == pytest.approx(want[1])
                n += 1
        a, b = fn.orient(k, t), fw.orient(k, t)
        differ += a is not None and b is not None and (a[1] != pytest.approx(b[1]) or not np.allclose(a[0], b[0]))
    assert n >= 9 and differ >= 1, (n, differ)  # else this test could not tell the two searches apart


def test_a_bad_screen_sigmas_is_refused():
    from activepose.pipeline.frontend import FrontEndConfig

    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="screen_sigmas"):
            FrontEndConfig(screen_sigmas=bad)


def test_nbv_takes_the_front_end_s_resolution_unless_told_otherwise(frontend):
    """MEC-Net measures in a crop of 1.22 × the box resized to its input: that size, in image pixels, is the
    resolution NBV's measurement model uses by default; an explicit value wins, and the switch turns it off."""
    from dataclasses import replace

    from activepose.nbv import InformationConfig
    from activepose.net.predictor import INFERENCE_BOX_SCALE
    from activepose.pipeline import LearnedFrontEnd

    crop = frontend.predictor.mecnet.cfg.crop
    assert frontend.resolution_px == pytest.approx(crop / INFERENCE_BOX_SCALE)
    assert frontend.information(InformationConfig()).resolution_px == pytest.approx(crop / INFERENCE_BOX_SCALE)
    assert frontend.information(InformationConfig(resolution_px=60.0)).resolution_px == 60.0
    off = LearnedFrontEnd(frontend.predictor, frontend.bank, replace(frontend.config, nbv_resolution=False))
    assert off.information(InformationConfig()).resolution_px is None
