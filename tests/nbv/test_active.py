"""ActiveSession on a small hand-made dataset scene (simulated measurements), and ``activepose active``."""

import csv
import json

import numpy as np
import pytest

from activepose.cli import main
from activepose.data.bop import atomic_write_json, camera_entry, gt_entry, load_scene
from activepose.estimate import NoiseModel
from activepose.geometry import camera, candidate_views, se3, so3
from activepose.nbv import (
    ActiveConfig,
    ActiveSession,
    EdgePoints,
    StoppingRule,
    make_policy,
    scene_ground_truth,
    write_results,
)
from activepose.objects import builtin_part

K = camera.intrinsics(554.3, 554.3, 319.5, 239.5)


@pytest.fixture(scope="module")
def model():
    return builtin_part("zigzag")


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, model):
    """One BOP scene: 9 parts on a grid, 16 candidate views, visible fractions made up per view."""
    rng = np.random.default_rng(0)
    xy = np.stack(np.meshgrid([-0.08, 0, 0.08], [-0.06, 0, 0.06]), -1).reshape(-1, 2)[:9]
    T_w_o = np.stack([se3.make_T(so3.random_rotation(rng), np.r_[p, 0.02]) for p in xy])
    T_w_c = candidate_views(16, distance_range=(0.45, 0.7), max_polar_deg=40.0)
    visib = rng.uniform(0.3, 1.0, size=(16, len(T_w_o)))
    root = tmp_path_factory.mktemp("ds")
    sc = root / "test" / "000000"
    sc.mkdir(parents=True)
    cams, gts, infos = {}, {}, {}
    for v in range(16):
        cams[str(v)] = camera_entry(K, T_w_c[v], 1.0)
        gts[str(v)] = [gt_entry(1, np.linalg.inv(T_w_c[v]) @ T) for T in T_w_o]
        infos[str(v)] = [{"visib_fract": float(f)} for f in visib[v]]
    atomic_write_json(sc / "scene_camera.json", cams)
    atomic_write_json(sc / "scene_gt.json", gts)
    atomic_write_json(sc / "scene_gt_info.json", infos)
    return root, T_w_o, visib


def _session(model, scene, name, **kw):
    edges = EdgePoints.from_model(model, 24)
    cfg = ActiveConfig(init_views=(0, 1), stop=StoppingRule(5))
    return ActiveSession.from_scene(scene, model, make_policy(name, edges), edges, cfg,
                                    noise=NoiseModel(outlier_rate=0.05), seed=3, **kw)


def test_scene_ground_truth_reads_the_dataset(dataset):
    root, T_w_o, visib = dataset
    T, v = scene_ground_truth(load_scene(root / "test" / "000000"))
    np.testing.assert_allclose(T, T_w_o, atol=1e-6)
    np.testing.assert_allclose(v, visib, atol=1e-6)


@pytest.mark.parametrize("name", ["nbv", "random", "max-distance"])
def test_session_records_every_step(model, dataset, name):
    scene = load_scene(dataset[0] / "test" / "000000")
    res = _session(model, scene, name).run()
    assert [len(s.views) for s in res.steps] == [2, 3, 4, 5]
    assert res.steps[0].views == (0, 1) and res.steps[0].chosen is None
    assert len(set(res.views)) == 5 and "budget" in res.stop_reason
    for s in res.steps[1:]:
        assert s.chosen == s.views[-1]
        assert np.isfinite(s.predicted_entropy) and np.isfinite(s.entropy)
        assert 0.0 <= s.strict_rate <= 1.0 and 0.0 <= s.add_rate <= 1.0
    # predicted entropy falls with every view; the entropy reached may rise a little at one step (an
    # outlier orientation opens a mixture component: −ln w grows) but falls over the run
    assert all(s.predicted_entropy < p.entropy for p, s in zip(res.steps[:-1], res.steps[1:], strict=True))
    assert res.steps[-1].entropy_same_parts < res.steps[1].entropy
    assert res.steps[-1].add_rate >= 0.5


def test_outcomes_rank_like_the_prediction(model, dataset):
    from scipy.stats import spearmanr

    scene = load_scene(dataset[0] / "test" / "000000")
    s = _session(model, scene, "nbv")
    for v in (0, 1):  # the session driven by hand: initial views, then every candidate tried
        s._add(v)
    belief = s.belief()
    cands = np.arange(2, 16)
    pred = np.array([s.predicted(belief, int(v)) for v in cands])
    got, ids = s.outcomes(cands)
    assert set(ids) == set(belief.ids)
    assert spearmanr(pred, got).statistic > 0.3


def test_estimator_with_a_candidate_leaves_the_session_as_it_was(model, dataset):
    scene = load_scene(dataset[0] / "test" / "000000")
    s = _session(model, scene, "nbv")
    for v in (0, 1):
        s._add(v)
    before = [(o.id, o.t_w_o.copy()) for o in s.estimator.objects()]
    acc = s.evaluation()
    est, got = s.estimator_with(5)
    assert est.n_views == 3 and s.estimator.n_views == 2 and s.views == [0, 1]
    assert [(o.id, o.t_w_o.tolist()) for o in s.estimator.objects()] == [(i, t.tolist()) for i, t in before]
    # the copy is what the loop makes of the same view
    s._add(5)
    assert [o.t_w_o.tolist() for o in est.objects()] == [o.t_w_o.tolist() for o in s.estimator.objects()]
    ev = s.evaluation_of(est, [0, 1, 5])
    assert ev.n_trials == s.evaluation().n_trials > acc.n_trials
    assert ev.add_rate == s.evaluation().add_rate


def test_the_belief_has_the_nbv_policy_s_measurement_model(model, dataset):
    """The past views an NBV policy scores against are weighed as its predictions are (here a resolution small
    enough to weigh every view down); a model given to the session wins; other policies get the defaults."""
    from activepose.nbv import InformationConfig, NBVConfig

    scene = load_scene(dataset[0] / "test" / "000000")
    edges = EdgePoints.from_model(model, 24)
    coarse = InformationConfig(resolution_px=10.0)

    def session(policy, information=None):
        cfg = ActiveConfig(init_views=(0, 1), stop=StoppingRule(4), information=information)
        s = ActiveSession.from_scene(scene, model, policy, edges, cfg, noise=NoiseModel(outlier_rate=0.0), seed=3)
        for v in (0, 1):
            s._add(v)
        return s

    nbv = make_policy("nbv", edges, NBVConfig(information=coarse))
    own = session(nbv)
    assert own.information is coarse
    told = session(nbv, InformationConfig())
    assert told.information == InformationConfig()
    assert session(make_policy("random")).information == InformationConfig()
    a, b = own.belief(), told.belief()
    assert len(a) == len(b) > 0
    # orientation information of the same parts from the same views: less where the views count for less
    assert np.all(np.trace(a.info_R, axis1=-2, axis2=-1) < np.trace(b.info_R, axis1=-2, axis2=-1) + 1e-9)
    assert np.any(np.trace(a.info_R, axis1=-2, axis2=-1) < 0.9 * np.trace(b.info_R, axis1=-2, axis2=-1))
    np.testing.assert_allclose(own.belief(information=InformationConfig()).info_R, b.info_R)  # on request


def test_learned_measurements_need_a_front_end(model, dataset):
    scene = load_scene(dataset[0] / "test" / "000000")
    edges = EdgePoints.from_model(model, 8)
    with pytest.raises(ValueError, match="frontend"):
        ActiveSession.from_scene(scene, model, make_policy("random"), edges, measurements="learned")
    with pytest.raises(ValueError, match="not among"):
        ActiveSession(scene.T_w_c, scene.K, lambda v: None, model, make_policy("random"), edges,
                      ActiveConfig(init_views=(0, 99)))


@pytest.mark.parametrize("policy", [["max-distance"], ["nbv-occlusion", "--config", "ref_depth.toml"]])
def test_cli_active_writes_bop_csv_and_json(dataset, tmp_path, policy):
    (tmp_path / "ref_depth.toml").write_text("[information]\nreference_depth_m = 0.6\n")
    policy = [str(tmp_path / p) if p.endswith(".toml") else p for p in policy]
    root = dataset[0]
    out = tmp_path / "res.csv"
    rc = main(["active", "--dataset", str(root), "--scene", "0", "--init", "2,5", "--max-views", "4",
               "--policy", *policy, "--measurements", "simulated", "--part", "zigzag", "--no-templates",
               "--out", str(out)])
    assert rc == 0
    rows = list(csv.DictReader(out.open()))
    assert list(rows[0]) == ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]
    doc = json.loads(out.with_suffix(".json").read_text())
    assert doc["views_chosen"][:2] == [2, 5] and len(doc["views_chosen"]) == 4
    assert {r["im_id"] for r in rows} == {str(v) for v in doc["views_chosen"]}
    assert len(rows) == 4 * len(doc["objects"])
    o = doc["objects"][0]
    assert len(o["t_w_o"]) == 3 and np.shape(o["cov_t"]) == (3, 3) and "entropy_6d" in o
    # the CSV pose is the world pose seen from that view's camera (as the estimator corrected it), in mm
    scene = load_scene(root / "test" / "000000")
    r = rows[0]
    v = scene.im_ids.index(int(r["im_id"]))
    cam = next(c for c in doc["cameras_in_use"] if c["view"] == int(r["im_id"]))
    T_w_c = se3.make_T(np.array(cam["R_w_c"]), np.array(cam["t_w_c"]) / 1000.0)
    assert se3.pose_error(T_w_c, scene.T_w_c[v])[0] < 5e-3  # within the calibration's prior of the stated
    T_w_o = se3.make_T(np.array(o["R_w_o"]), np.array(o["t_w_o"]) / 1000.0)
    T_c_o = np.linalg.inv(T_w_c) @ T_w_o
    np.testing.assert_allclose(np.array(r["t"].split(), float), 1000 * T_c_o[:3, 3], atol=1e-2)
    assert [x["view"] for x in doc["view_residuals"]] == doc["views_chosen"] and doc["warnings"] == []


def test_cli_active_learned_on_a_dataset_without_images_names_the_file(dataset, tmp_path, caplog):
    root = dataset[0]
    assert main(["active", "--dataset", str(root), "--scene", "0", "--measurements", "learned", "--part", "zigzag",
                 "--out", str(tmp_path / "x.csv")]) == 2
    assert "rgb: no image 000000" in caplog.text
    assert not (tmp_path / "x.csv").exists()


def test_write_results_is_atomic_and_standalone(model, dataset, tmp_path):
    scene = load_scene(dataset[0] / "test" / "000000")
    res = _session(model, scene, "random").run()
    write_results(res, scene, 0, tmp_path / "a" / "r.csv", tmp_path / "a" / "r_info.json", policy="random")
    assert (tmp_path / "a" / "r_info.json").exists()
    assert not list((tmp_path / "a").glob(".*tmp"))
    # The JSON cannot be written (a folder stands at its path): the CSV of the earlier run stays too.
    before = (tmp_path / "a" / "r.csv").read_text()
    (tmp_path / "a" / "blocked").mkdir()
    with pytest.raises(OSError):
        write_results(res, scene, 7, tmp_path / "a" / "r.csv", tmp_path / "a" / "blocked", policy="random")
    assert (tmp_path / "a" / "r.csv").read_text() == before
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["blocked", "r.csv", "r_info.json"]


def test_an_acquired_measurer_is_given_the_translation_covariance(model, dataset):
    """The session hands each view's measurer to the estimator, whose ``orient`` calls carry the translation
    covariance (the learned front end narrows its LINE-2D search with it)."""
    from activepose.estimate import Measurements, simulate_view
    from activepose.nbv import Acquired

    scene = load_scene(dataset[0] / "test" / "000000")
    T_w_o = dataset[1]
    covs = []

    class Orienter:
        def __init__(self, T_c_o):
            self.T_c_o = T_c_o

        def orient(self, det, t_c_o, cov_t_c):
            covs.append(cov_t_c)
            return self.T_c_o[det, :3, :3], 0.9

        def maps(self, det):
            return None

        def probe(self, u, radius_px):
            return None

    def acquire(v):
        sim = simulate_view(T_w_o, scene.T_w_c[v], K, NoiseModel(), 10 + v)
        m = sim.measurements
        return Acquired(Measurements(m.u, m.cov_u), measurer=Orienter(se3.inv_T(scene.T_w_c[v]) @ T_w_o[sim.gt_index]))

    edges = EdgePoints.from_model(model, 24)
    s = ActiveSession(scene.T_w_c, K, acquire, model, make_policy("random", edges, seed=0), edges,
                      ActiveConfig(init_views=(0, 1, 2, 3), stop=StoppingRule(4)))
    s.run()
    assert covs
    assert all(c.shape == (3, 3) and np.all(np.linalg.eigvalsh(c) > 0) for c in covs)


def test_steps_count_the_false_estimates_that_clutter_makes(model, dataset):
    """With detections of nothing in every view, some estimates match no part: each step records as many
    as the metric finds on the session's estimates, and how many of them pass the confidence filter with the
    part's volume."""
    from activepose.estimate import confident, part_volume
    from activepose.evaluate import evaluate_scene

    scene = load_scene(dataset[0] / "test" / "000000")
    edges = EdgePoints.from_model(model, 24)
    cfg = ActiveConfig(init_views=tuple(range(8)), stop=StoppingRule(10))
    found = 0
    for seed in range(3):
        s = ActiveSession.from_scene(scene, model, make_policy("random", seed=seed), edges, cfg,
                                     noise=NoiseModel(false_detections=6.0, outlier_rate=0.5), seed=seed)
        last = s.run().steps[-1]
        objs = s.estimator.objects()
        ev = evaluate_scene(np.stack([o.T_w_o for o in objs]), dataset[1], model.points, model, model.diameter)
        keep = confident(objs, volume=part_volume(model))
        assert (last.n_objects, last.n_false) == (len(objs), ev.n_false)
        assert (last.n_confident, last.n_false_confident) == (keep.sum(), (ev.false_est & keep).sum())
        found += last.n_false
    assert found > 0  # the clutter made some: the counts above are not all zeros
