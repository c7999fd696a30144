"""ActivePoseEstimator, the live API: views in, poses with covariances out, a next view; bad input."""

import dataclasses

import numpy as np
import pytest

from activepose.data.bop import load_scene, scene_dir
from activepose.estimate import ProbeConfig, RescueConfig
from activepose.evaluate import EvalConfig, evaluate_scene
from activepose.geometry import candidate_views, se3
from activepose.nbv import scene_ground_truth
from activepose.objects import builtin_part
from activepose.pipeline import ActivePoseEstimator


@pytest.fixture(scope="module")
def live(bin_dataset, frontend):
    scene = load_scene(scene_dir(bin_dataset, 0))
    est = ActivePoseEstimator("zigzag", scene.K[0], bank=frontend.bank, predictor=frontend.predictor)
    for v in range(4):
        est.add_view(scene.rgb(v), scene.T_w_c[v])
    return est, scene


def test_poses_of_a_bin_from_four_views(live):
    est, scene = live
    poses = est.poses()
    T_gt, visib = scene_ground_truth(scene)
    model = builtin_part("zigzag")
    T = np.stack([p.T_w_o for p in poses])
    ev = evaluate_scene(T, T_gt, model.points, model, model.diameter, visib[:4], config=EvalConfig())
    # Held-out bins, 4 views: ADD* 83 % with the shipped weights; this bin of 10 well-spread parts is easier.
    assert ev.add_rate >= 0.6
    for p in poses:
        assert p.cov_t.shape == (3, 3) and np.all(np.linalg.eigvalsh(p.cov_t) > 0)
        assert 0 < p.sigma_t_mm < 50 and p.n_views >= 2
        assert np.isfinite(p.entropy_t)
    good = [p for p in poses if p.cov_R is not None]
    assert good and all(np.isfinite(p.sigma_R_deg) and p.sigma_R_deg < 20 for p in good)
    assert len(est.timings) == 4
    assert {"detect", "mecnet", "associate", "translation", "orientation", "total"} <= set(est.timings[-1])


def test_poses_filter_by_support_and_views(live):
    est, _ = live
    every = est.poses(min_support=0.0, min_views=1)
    strict = est.poses(min_support=0.6, min_views=3)
    assert {p.id for p in strict} <= {p.id for p in every}
    assert all(p.support >= 0.6 and p.n_views >= 3 for p in strict)
    assert {p.id for p in every} - {p.id for p in strict} == {p.id for p in every if p.support < 0.6 or p.n_views < 3}


def test_next_best_view_ranks_candidates(live):
    est, scene = live
    cands = candidate_views(55)
    nxt = est.next_best_view(cands)
    assert nxt.index is not None and np.allclose(nxt.T_w_c, cands[nxt.index])
    assert nxt.predicted_entropy.shape == (55,) and np.isfinite(nxt.predicted_entropy).all()
    assert nxt.ranking[0] == nxt.index and len(nxt.ranking) == 55
    now = sum(p.entropy_6d for p in est.poses())
    assert nxt.predicted_entropy[nxt.index] < now
    rnd = est.next_best_view(cands, policy="random", seed=3)
    assert 0 <= rnd.index < 55
    empty = est.next_best_view(np.zeros((0, 4, 4)))
    assert empty.index is None and "no candidates" in empty.reason
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        est.next_best_view(np.eye(4))


def test_occlusion_aware_next_view_weighs_information_by_rendered_visibility(live):
    """Visible fractions in [0, 1] scale each part's predicted information down: every candidate's predicted
    entropy is at least plain NBV's, and above it where parts hide (or leave the frame)."""
    est, _ = live
    cands = candidate_views(55)
    plain = est.next_best_view(cands, policy="nbv")
    occl = est.next_best_view(cands)  # the default
    assert est.information.resolution_px == pytest.approx(est.frontend.resolution_px)
    assert occl.index is not None and np.isfinite(occl.predicted_entropy).all()
    assert np.all(occl.predicted_entropy >= plain.predicted_entropy - 1e-9)
    assert np.any(occl.predicted_entropy > plain.predicted_entropy + 1e-3)
    renderer = est._vis
    est.next_best_view(cands[:5], policy="nbv-occlusion")
    assert est._vis is renderer  # made once


def test_next_best_view_scores_the_poses_before_the_rescue_and_poses_rescues(live, monkeypatch):
    """The opt-in rescue is paid once, by ``poses()``; NBV's belief takes the poses before it."""
    est, _ = live
    seen = []
    real = est.estimator.objects
    monkeypatch.setattr(est.estimator, "objects", lambda rescue=True: seen.append(rescue) or real(rescue=rescue))
    est.next_best_view(candidate_views(10), policy="nbv")
    assert seen == [False]
    est.poses()
    assert seen == [False, True]


def test_bad_views_are_refused_and_leave_the_state_alone(live, bin_dataset):
    est, scene = live
    n = est.estimator.n_views
    before = [p.T_w_o for p in est.poses()]
    img = scene.rgb(4)
    with pytest.raises(ValueError, match="disagrees with K"):
        est.add_view(img[:240, :320], scene.T_w_c[4])
    bad_T = scene.T_w_c[4].copy()
    bad_T[:3, :3] *= 1.2
    with pytest.raises(ValueError, match="T_w_c"):
        est.add_view(img, bad_T)
    nan_T = scene.T_w_c[4].copy()
    nan_T[0, 3] = np.nan
    with pytest.raises(ValueError):
        est.add_view(img, nan_T)
    mm_T = scene.T_w_c[4].copy()
    mm_T[:3, 3] *= 1000.0  # the pose in millimetres
    with pytest.raises(ValueError, match="millimetres"):
        est.add_view(img, mm_T)
    # The same image again, with its pose or another's: counted once, named in a warning.
    again = est.add_view(scene.rgb(1), scene.T_w_c[1])
    assert again is est.reports[1]
    est.add_view(scene.rgb(2), scene.T_w_c[3])
    assert est.estimator.n_views == n
    assert all(np.allclose(a, p.T_w_o) for a, p in zip(before, est.poses(), strict=True))
    assert any("view 1's again; not added" in w for w in est.warnings)
    assert any("view 2's again, with another camera pose" in w for w in est.warnings)


def test_a_view_without_detections_is_accepted(bin_dataset, frontend):
    scene = load_scene(scene_dir(bin_dataset, 0))
    est = ActivePoseEstimator("zigzag", scene.K[0], bank=frontend.bank, predictor=frontend.predictor)
    est.add_view(np.full((480, 640, 3), 100, np.uint8), scene.T_w_c[0])
    assert est.poses() == [] and est.estimator.n_views == 1
    nxt = est.next_best_view(candidate_views(10))
    assert nxt.index is not None  # nothing known yet: the farthest-candidate fallback, said so
    with pytest.raises(ValueError, match="no intrinsics"):
        ActivePoseEstimator("zigzag", bank=frontend.bank, predictor=frontend.predictor).add_view(
            scene.rgb(0), scene.T_w_c[0])


def test_each_part_gets_the_shipped_weights_trained_on_it_else_the_generic_ones(tmp_path, monkeypatch,
                                                                                 zigzag_only_weights):
    import activepose.net.checkpoint as checkpoint
    from activepose.net import FramePredictor
    from activepose.nn.datasets import GENERIC_PART
    from activepose.objects import BUILTIN_PARTS

    for part in BUILTIN_PARTS:  # trained on all six: builtin.pt
        assert checkpoint.default_weights(part).name == "builtin.pt"
        assert part in checkpoint.load_file(checkpoint.default_weights(part))["parts"]
    assert checkpoint.default_weights("hex_nut").name == "generic.pt"  # a part no shipped network saw
    assert FramePredictor.load(part="gear").part == GENERIC_PART
    with pytest.raises(ValueError, match="not 'gear'"):
        FramePredictor.load(zigzag_only_weights, part="gear")
    # A part's own shipped weights come first.
    monkeypatch.setattr(checkpoint, "shipped_weights", lambda part: zigzag_only_weights.parent / f"{part}.pt")
    assert checkpoint.default_weights("zigzag") == zigzag_only_weights
    assert FramePredictor.load(part="zigzag").part == "zigzag"
    # Without shipped generic weights, a part without its own is a clear error.
    monkeypatch.setattr(checkpoint, "shipped_weights", lambda part: tmp_path / f"{part}.pt")
    monkeypatch.setattr(checkpoint, "_SHIPPED_PARTS", {})
    with pytest.raises(FileNotFoundError, match="no shipped weights for part 'gear'"):
        ActivePoseEstimator("gear")


def test_device_is_a_constructor_argument_cpu_by_default(bin_dataset, frontend, monkeypatch):
    import torch

    from activepose.errors import InputError

    scene = load_scene(scene_dir(bin_dataset, 0))
    est = ActivePoseEstimator("zigzag", scene.K[0], bank=frontend.bank, device="cpu")
    assert est.frontend.predictor.device == torch.device("cpu")
    assert not any(f.name == "device" for f in dataclasses.fields(est.config))  # the machine's, not the method's
    est.add_view(scene.rgb(0), scene.T_w_c[0])
    assert len(est.frames[0]) > 0
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(InputError, match="CUDA is not available"):
        ActivePoseEstimator("zigzag", scene.K[0], bank=frontend.bank, device="cuda")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)  # no network runs: the mismatch stops it first
    with pytest.raises(InputError, match="the given predictor runs on cpu"):
        ActivePoseEstimator("zigzag", scene.K[0], bank=frontend.bank, predictor=frontend.predictor, device="cuda")


def _drop_nearest(frame, uv):
    """``frame`` without its detection nearest ``uv (2,)`` px: the detector missed that part."""
    from activepose.estimate import Measurements

    k = int(np.argmin(np.linalg.norm(frame.measurements.u - uv, axis=1)))
    keep = [i for i in range(len(frame)) if i != k]
    m = frame.measurements
    return dataclasses.replace(frame, measurements=Measurements(m.u[keep], m.cov_u[keep]), boxes=frame.boxes[keep],
                               scores=frame.scores[keep], intensity=frame.intensity[keep],
                               _edges=[frame._edges[i] for i in keep], _masks=[frame._masks[i] for i in keep])


@pytest.mark.parametrize("probe", [False, True])
def test_a_part_the_detector_missed_is_probed_where_the_estimate_puts_it(bin_dataset, frontend, probe):
    """Views 2 and 3 lose their detection of one fully visible part. Without probing its estimate has
    views 0 and 1 only; with ``probe_misses`` MEC-Net measures it at its projection in view 2 (a
    three-view object is not probed further by default)."""
    from activepose.pipeline import PipelineConfig

    scene = load_scene(scene_dir(bin_dataset, 0))
    T_gt, visib = scene_ground_truth(scene)

    def image_of(v, g):
        p = (se3.inv_T(scene.T_w_c[v]) @ T_gt[g])[:3, 3]
        return (scene.K[v] @ p)[:2] / p[2]

    # The part: fully visible in the four views, detected within 1.5 px in views 0 and 1 (a part whose
    # two first detections disagree is taken apart by any third view, probed or not).
    first = [frontend.measure(scene.rgb(v), scene.K[v]).measurements.u for v in range(2)]
    err = np.array([[np.linalg.norm(first[v] - image_of(v, g), axis=1).min() for v in range(2)]
                    for g in range(len(T_gt))]).max(axis=1)
    err[visib[:4].min(axis=0) < 0.9] = np.inf
    g = int(np.argmin(err))
    assert err[g] < 1.5
    est = ActivePoseEstimator("zigzag", scene.K[0], bank=frontend.bank, predictor=frontend.predictor,
                              config=PipelineConfig(scene=dataclasses.replace(
                                  PipelineConfig().scene, probe=ProbeConfig(enabled=probe))))
    measure = est.frontend.measure

    def missing_g(image, K, where):
        f = measure(image, K, where)
        v = int(where.split()[-1])
        return _drop_nearest(f, image_of(v, g)) if v >= 2 else f

    est.frontend.measure = missing_g
    for v in range(4):
        est.add_view(scene.rgb(v), scene.T_w_c[v])
    near = [p for p in est.poses() if np.linalg.norm(p.T_w_o[:3, 3] - T_gt[g, :3, 3]) < 0.005]
    assert len(near) == 1
    probed = {(o, w) for r in est.reports for o, w in r.probed}
    if probe:
        # (other parts may be probed too: a two-view part's misses are, wherever the estimate puts it)
        assert near[0].n_views == 3 and {w for o, w in probed if o == near[0].id} == {2}
        assert "probe" in est.timings[-1]
    else:
        assert near[0].n_views == 2 and probed == set()


def test_poses_confident_keeps_what_the_confidence_filter_keeps(live):
    from activepose.estimate import PartVolume, confident

    est, _ = live
    assert isinstance(est.volume, PartVolume)
    objs = est.estimator.objects()
    keep = confident(objs, volume=est.volume)
    got = est.poses(min_views=1, confident=True)
    assert [p.id for p in got] == [o.id for o, k in zip(objs, keep, strict=True) if k]
    assert all(p.support >= 0.5 for p in got)


def test_the_poses_are_the_same_on_one_thread_and_on_two(bin_dataset, frontend):
    """``callback_threads`` runs LINE-2D, the alignment and the rescue's starts at once; the results are used in
    one thread's order, so the poses must not change to the bit."""
    from activepose.pipeline import PipelineConfig

    scene = load_scene(scene_dir(bin_dataset, 0))
    got, rescued = [], []
    for n in (1, 2):
        # a ratio of 1.0 with no cost floor sends the worse-fitting half of the parts through the rescue
        est = ActivePoseEstimator("zigzag", scene.K[0], bank=frontend.bank, predictor=frontend.predictor,
                                  config=PipelineConfig(scene=dataclasses.replace(
                                      PipelineConfig().scene, callback_threads=n,
                                      rescue=RescueConfig(fit_ratio=1.0, min_cost=0.0))))
        for v in range(3):
            est.add_view(scene.rgb(v), scene.T_w_c[v])
        got.append(est.poses(min_support=0.0, min_views=1))
        rescued.append(len(est.estimator.rescue.cache))
    assert rescued[0] == rescued[1] >= 2
    assert len(got[0]) == len(got[1]) >= 5
    for a, b in zip(*got, strict=True):
        assert a.id == b.id and np.array_equal(a.T_w_o, b.T_w_o) and np.array_equal(a.cov_t, b.cov_t)
        assert a.alignment_cost == b.alignment_cost or (np.isnan(a.alignment_cost) and np.isnan(b.alignment_cost))


def test_the_product_runs_its_callbacks_on_two_threads():
    from activepose.pipeline import PipelineConfig

    assert PipelineConfig().scene.callback_threads == 2
