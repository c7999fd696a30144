"""`activepose estimate`, `evaluate` and `demo` end to end on small real inputs."""

import csv
import json

import numpy as np
from PIL import Image

from activepose.cli import main


def test_estimate_learned_writes_bop_csv_and_timed_json(bin_dataset, tmp_path):
    out = tmp_path / "est.csv"
    rc = main(["estimate", "--dataset", str(bin_dataset), "--scene", "0", "--views", "0,2,4,5", "--out", str(out)])
    assert rc == 0
    rows = list(csv.DictReader(out.open()))
    assert rows and set(rows[0]) == {"scene_id", "im_id", "obj_id", "score", "R", "t", "time"}
    assert {int(r["im_id"]) for r in rows} == {0, 2, 4, 5}
    R = np.array([float(x) for x in rows[0]["R"].split()]).reshape(3, 3)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-6)
    doc = json.loads(out.with_suffix(".json").read_text())
    assert doc["measurements"] == "learned" and doc["views_chosen"] == [0, 2, 4, 5]
    assert {"detect", "mecnet", "associate", "translation", "orientation"} <= set(doc["timings_ms_per_view"])
    assert doc["objects"] and all(len(o["t_w_o"]) == 3 for o in doc["objects"])
    # mm in the CSV: the bin is ~0.3 m across, parts 0.3-0.8 m from the camera
    t = np.array([float(x) for x in rows[0]["t"].split()])
    assert 200 < t[2] < 1000


def test_estimate_refuses_views_out_of_range(bin_dataset, tmp_path, capsys):
    rc = main(["estimate", "--dataset", str(bin_dataset), "--scene", "0", "--views", "0,9", "--out",
               str(tmp_path / "x.csv")])
    assert rc == 2 and "views [9] out of range" in capsys.readouterr().err
    assert not (tmp_path / "x.csv").exists()


def test_estimate_goes_on_past_an_unreadable_view(bin_dataset, tmp_path, caplog):
    import shutil

    ds = tmp_path / "ds"
    shutil.copytree(bin_dataset, ds)
    (ds / "000000" / "rgb" / "000002.jpg").unlink()
    (ds / "000000" / "rgb" / "000004.jpg").write_bytes(b"not a jpeg")
    out = tmp_path / "est.csv"
    rc = main(["estimate", "--dataset", str(ds), "--scene", "0", "--views", "0,2,4,5", "--out", str(out)])
    assert rc == 0
    assert "view 2: skipped" in caplog.text and "no image 000002" in caplog.text
    assert "view 4: skipped" in caplog.text
    doc = json.loads(out.with_suffix(".json").read_text())
    assert doc["objects"]  # from views 0 and 5
    assert all(set(o["views"]) <= {0, 5} for o in doc["objects"])
    skipped = {d["view"]: d["why"] for d in doc["views_skipped"]}  # the results say which views counted for nothing
    assert sorted(skipped) == [2, 4] and "no image 000002" in skipped[2]


def test_evaluate_writes_tables_and_curves(bin_dataset, tmp_path):
    out = tmp_path / "eval"
    rc = main(["evaluate", "--dataset", str(bin_dataset), "--measurements", "simulated", "--view-counts", "2,4",
               "--policies", "nbv,random,max-distance", "--max-views", "4", "--out", str(out)])
    assert rc == 0
    report = (out / "report.md").read_text()
    assert "ADD* (2 views)" in report and "ADD* (4 views)" in report and "| zigzag |" in report
    assert "nbv" in report and "max-distance" in report
    assert "## False estimates" in report and "| 2 + 2, max-distance |" in report
    rows = list(csv.DictReader((out / "accuracy.csv").open()))
    assert [int(r["views"]) for r in rows] == [2, 4]
    assert all(0 <= float(r["false_share"]) <= 1 and int(r["estimates"]) > 0 for r in rows)
    assert all(0 <= float(r["strict"]) <= 1 for r in rows)
    for png in ("accuracy_vs_views.png", "add_vs_views.png"):
        assert Image.open(out / png).size[0] > 100


def test_evaluate_learned_reports_front_end_time(bin_dataset, tmp_path):
    out = tmp_path / "eval"
    rc = main(["evaluate", "--dataset", str(bin_dataset), "--view-counts", "4", "--policies", "nbv", "--max-views", "3",
               "--out", str(out)])
    assert rc == 0
    report = (out / "report.md").read_text()
    assert "learned measurements" in report and "| mecnet |" in report
    assert "image size above 104.9" in report  # NBV's model has the front end's resolution by default
    acc = list(csv.DictReader((out / "accuracy.csv").open()))
    assert float(acc[0]["add"]) >= 0.5


def test_demo_runs_and_writes_pictures(tmp_path, capsys):
    out = tmp_path / "demo"
    rc = main(["demo", "--out", str(out), "--parts", "8", "--max-views", "3", "--quiet"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "parts estimated" in text and "within 5mm/10°" in text and "ADD* mm" in text and "pick" in text
    for name in ("overlays.png", "accuracy_entropy.png", "results.csv", "results.json"):
        assert (out / name).exists()
    img = np.asarray(Image.open(out / "overlays.png").convert("RGB")).astype(int)
    green = (img[..., 1] > 180) & (img[..., 0] < 100) & (img[..., 2] < 100)
    assert green.sum() > 200  # correct estimates are outlined in green
    doc = json.loads((out / "results.json").read_text())
    assert len(doc["views_chosen"]) == 3 and doc["policy"] == "nbv-occlusion"


def test_evaluate_config_file_reaches_the_nbv_policies(bin_dataset, tmp_path, monkeypatch):
    from activepose.nbv import policies

    seen = []
    real = policies.NBVPolicy.__init__

    def spy(self, edges, config):
        seen.append((config.information.reference_depth_m, config.information.resolution_px, config.occlusion_aware))
        real(self, edges, config)

    monkeypatch.setattr(policies.NBVPolicy, "__init__", spy)
    cfg = tmp_path / "nbv.toml"
    cfg.write_text("[information]\nreference_depth_m = 0.6\nresolution_px = 104\n")
    rc = main(["evaluate", "--dataset", str(bin_dataset), "--measurements", "simulated", "--view-counts", "",
               "--policies", "nbv,nbv-occlusion,random", "--max-views", "3", "--config", str(cfg),
               "--out", str(tmp_path / "eval")])
    assert rc == 0 and seen == [(0.6, 104.0, False), (0.6, 104.0, True)]
    report = (tmp_path / "eval" / "report.md").read_text()
    assert "0.6 m / depth" in report and "above 104 px" in report


def test_evaluate_config_file_reaches_the_estimator_and_the_front_end(bin_dataset, tmp_path, monkeypatch):
    from activepose.estimate import scene

    seen = []
    real = scene.SceneEstimator.__init__

    def spy(self, symmetries, config, *a, **k):
        seen.append(config.probe.enabled)
        real(self, symmetries, config, *a, **k)

    monkeypatch.setattr(scene.SceneEstimator, "__init__", spy)
    cfg = tmp_path / "pipeline.toml"
    cfg.write_text("[frontend]\nnbv_resolution = false\n\n[scene.probe]\nenabled = false\n")
    rc = main(["evaluate", "--dataset", str(bin_dataset), "--view-counts", "4", "--policies", "nbv", "--max-views", "3",
               "--config", str(cfg), "--out", str(tmp_path / "eval")])
    assert rc == 0 and seen == [False, False]  # on by default
    report = (tmp_path / "eval" / "report.md").read_text()
    assert "image size above" not in report  # NBV's model without the front end's resolution
    acc = list(csv.DictReader((tmp_path / "eval" / "accuracy.csv").open()))
    assert float(acc[0]["add"]) >= 0.5


def test_estimate_config_file_changes_the_poses_written(bin_dataset, tmp_path):
    """A workspace far from the bin (a ``[scene.association]`` key of the file) lets no part be created."""
    args = ["estimate", "--dataset", str(bin_dataset), "--scene", "0", "--views", "0,2,4", "--measurements",
            "simulated", "--part", "zigzag"]
    assert main([*args, "--out", str(tmp_path / "a.csv")]) == 0
    assert json.loads((tmp_path / "a.json").read_text())["objects"]
    cfg = tmp_path / "far.toml"
    cfg.write_text("[scene.association]\nworkspace = [[5.0, 5.0, 5.0], [6.0, 6.0, 6.0]]\n")
    assert main([*args, "--config", str(cfg), "--out", str(tmp_path / "b.csv")]) == 0
    assert json.loads((tmp_path / "b.json").read_text())["objects"] == []
