"""The rerun recording (``activepose[viewer]``): ``active --rerun``, ``demo --rerun``, ``recorder=`` of the API.

Each recording is read back from its ``.rrd`` file and checked against what the run did: one image and one frustum per
view added, one entity per part estimated, the candidates each choice scored and the view it chose."""

import collections
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from activepose.cli import main
from activepose.errors import InputError


@pytest.fixture(scope="module")
def rerun():
    return pytest.importorskip("rerun")


@pytest.fixture(scope="module")
def bin8(tmp_path_factory):
    """One bin of 6 zigzags seen from 8 views (640×480): the candidates of the active loop."""
    from activepose.objects import builtin_part
    from activepose.synth import SynthConfig, generate_dataset

    out = tmp_path_factory.mktemp("viewer") / "ds"
    generate_dataset(builtin_part("zigzag"), out, SynthConfig(scenes=1, views=8, parts=(6, 6), seed=11,
                                                              material="matte"), workers=1, progress=False)
    return out


def read_rrd(path) -> dict[str, list[dict]]:
    """Entity path → its rows (component → value, ``view`` the timeline's), in the order logged."""
    from rerun.chunk import RrdReader

    rows = collections.defaultdict(list)
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        keep = [n for n in batch.schema.names if n != "log_time"]  # nanosecond times need pandas to be read
        rows[chunk.entity_path].extend(batch.select(keep).to_pylist())
    for r in rows.values():
        r.sort(key=lambda row: (row.get("view") or 0, row["rerun.controls.RowId"]))
    return dict(rows)


def with_column(rows: list[dict], column: str) -> list[dict]:
    return [r for r in rows if r.get(column) is not None]


def parts_at(rec: dict, view: int) -> set[int]:
    """The part ids whose pose was logged at ``view`` (the last state of that step)."""
    return {int(e.rsplit("/", 1)[1]) for e, rows in rec.items() if e.count("/") == 3 and e.startswith("/world/parts/")
            and any(r.get("view") == view and r.get("Transform3D:translation") is not None for r in rows)}


def check_views(rec: dict, n: int) -> None:
    views = sorted(e for e in rec if e.count("/") == 3 and e.startswith("/world/views/"))
    assert views == sorted(f"/world/views/{k}" for k in range(n))
    for k in range(n):
        cams = with_column(rec[f"/world/views/{k}"], "Pinhole:image_from_camera")
        assert len(cams) == 1 and cams[0]["view"] == k  # one frustum per camera, at its step
        assert len(with_column(rec[f"/world/views/{k}/image"], "EncodedImage:blob")) == 1  # one image per view
        for what in ("boxes", "masks", "edges", "centres"):
            assert f"/world/views/{k}/image/{what}" in rec


def test_active_records_views_parts_candidates_and_choices(rerun, bin8, tmp_path, monkeypatch):
    from activepose.nbv import policies

    scored = []  # the scores of every choice the policy made, as it made them
    choose = policies.NBVPolicy.choose

    def spy(self, decision):
        got = choose(self, decision)
        scored.append((np.asarray(got.scores, float).copy(), got.index))
        return got

    monkeypatch.setattr(policies.NBVPolicy, "choose", spy)
    out, rrd = tmp_path / "o.csv", tmp_path / "rec" / "out.rrd"  # the recording's folder is made
    rc = main(["active", "--dataset", str(bin8), "--scene", "0", "--max-views", "4", "--policy", "nbv", "--out",
               str(out), "--rerun", str(rrd)])
    assert rc == 0
    assert sorted(p.name for p in rrd.parent.iterdir()) == ["out.rrd"]  # no temporary left beside it
    doc = json.loads(out.with_suffix(".json").read_text())
    rec = read_rrd(rrd)

    check_views(rec, 4)
    labels = [with_column(rec[f"/world/views/{k}"], "label")[0]["label"] for k in range(4)]
    assert labels == [[f"candidate {v}"] for v in doc["views_chosen"]]

    # the parts: at the last step exactly those written to the results, each with its points and ellipsoid
    final = {o["id"] for o in doc["objects"]}
    assert final and parts_at(rec, 3) == final
    for i in final:
        assert with_column(rec[f"/world/parts/{i}/points"], "Points3D:positions")
        assert with_column(rec[f"/world/parts/{i}/sigma_t"], "Ellipsoids3D:half_sizes")
    assert len(with_column(rec["/plots/entropy"], "Scalars:scalars")) == 3 + 1  # 3 steps, then the final poses

    # the candidates: as many as each NBV step scored, with the policy's scores; one chosen view per step
    assert len(scored) == 2
    cands = with_column(rec["/world/candidates"], "Points3D:positions")
    assert [r["view"] for r in cands] == [1, 2]
    for row, (scores, _) in zip(cands, scored, strict=True):
        fin = np.flatnonzero(np.isfinite(scores))
        assert len(row["Points3D:positions"]) == len(fin) == len(row["index"]) > 0
        assert row["index"] == fin.tolist() and np.allclose(row["score"], scores[fin])
    chosen = with_column(rec["/world/next_view"], "index")
    assert [r["view"] for r in chosen] == [1, 2]
    assert [r["index"][0] for r in chosen] == [c for _, c in scored] == doc["views_chosen"][2:]
    assert with_column(rec["/world/next_view"], "Pinhole:image_from_camera")  # drawn as a frustum


def test_estimator_records_from_the_python_api(rerun, bin8, tmp_path):
    from activepose import ActivePoseEstimator
    from activepose.data.bop import load_scene, scene_dir
    from activepose.pipeline import RerunRecorder

    scene = load_scene(scene_dir(bin8, 0))
    path = tmp_path / "live.rrd"
    with RerunRecorder(path) as recorder:
        est = ActivePoseEstimator("zigzag", scene.K[0], recorder=recorder)
        for v in (0, 3):
            est.add_view(scene.rgb(v), scene.T_w_c[v])
        est.add_view(scene.rgb(3), scene.T_w_c[3])  # the same image again: not added, not logged
        nxt = est.next_best_view(scene.T_w_c, policy="nbv")
        assert not path.exists()  # written when the recorder closes
    rec = read_rrd(path)
    check_views(rec, 2)
    image = with_column(rec["/world/views/0/image"], "EncodedImage:blob")[0]
    assert image["EncodedImage:media_type"] == ["image/jpeg"]
    assert parts_at(rec, 1) == {o.id for o in est.estimator.objects(rescue=False)} != set()
    cands = with_column(rec["/world/candidates"], "index")
    assert len(cands) == 1 and len(cands[0]["index"]) == np.isfinite(nxt.predicted_entropy).sum() > 0
    chosen = with_column(rec["/world/next_view"], "index")
    assert len(chosen) == 1 and chosen[0]["index"] == [nxt.index] and chosen[0]["view"] == 1


def test_demo_passes_its_recorder_to_the_run(rerun, tmp_path, monkeypatch, capsys):
    import activepose.pipeline as pipeline
    from activepose.pipeline import DemoResult, RerunRecorder

    got = {}

    def fake_run_demo(out, cfg, progress, log_step, device, recorder):
        got["recorder"] = recorder
        recorder.log_view(0, np.eye(4), np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]]))
        assert not (tmp_path / "d.rrd").exists()
        paths = {k: Path(k) for k in ("overlays", "curves", "results", "json")}
        return DemoResult([], [], [], paths, dict.fromkeys(("total", "dataset", "load", "active", "pictures"), 0.0))

    monkeypatch.setattr(pipeline, "run_demo", fake_run_demo)
    assert main(["demo", "--out", str(tmp_path / "demo"), "--quiet", "--rerun", str(tmp_path / "d.rrd")]) == 0
    assert isinstance(got["recorder"], RerunRecorder)
    assert "/world/views/0" in read_rrd(tmp_path / "d.rrd")
    assert "d.rrd" in capsys.readouterr().out


def _unwritable(tmp_path, kind: str) -> Path:
    if kind == "folder":
        (tmp_path / "a.rrd").mkdir()
        return tmp_path / "a.rrd"
    if kind == "under-a-file":
        (tmp_path / "file").write_text("x")
        return tmp_path / "file" / "sub" / "a.rrd"
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    return locked / "sub" / "a.rrd"


@pytest.mark.parametrize("kind", ["folder", "under-a-file", "read-only"])
@pytest.mark.parametrize("cmd", ["active", "demo"])
def test_unwritable_recording_path_stops_before_any_work(rerun, tmp_path, monkeypatch, capsys, cmd, kind):
    import os

    import activepose.pipeline as pipeline

    if kind == "read-only" and os.geteuid() == 0:
        pytest.skip("root writes in read-only folders")

    def no_work(*a, **k):
        raise AssertionError("the run started")

    monkeypatch.setattr(pipeline, "run_scene", no_work)
    monkeypatch.setattr(pipeline, "run_demo", no_work)
    path = _unwritable(tmp_path, kind)
    argv = (["active", "--dataset", str(tmp_path / "ds"), "--scene", "0", "--out", str(tmp_path / "o.csv")]
            if cmd == "active" else ["demo", "--out", str(tmp_path / "demo")])
    assert main([*argv, "--rerun", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--rerun" in err[0] and str(path) in err[0], err
    assert not (tmp_path / "o.csv").exists() and not (tmp_path / "demo").exists()


def test_an_error_leaves_no_recording(rerun, tmp_path):
    from activepose.pipeline import RerunRecorder

    path = tmp_path / "r.rrd"
    with pytest.raises(RuntimeError, match="robot"), RerunRecorder(path) as rec:
        rec.log_view(0, np.eye(4), np.diag([500.0, 500.0, 1.0]))
        raise RuntimeError("robot stopped")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(InputError, match="give a path"):
        RerunRecorder()


def test_viewer_spawns_rerun(rerun, tmp_path, monkeypatch):
    from activepose.pipeline import RerunRecorder

    calls = []
    monkeypatch.setattr(rerun.RecordingStream, "spawn", lambda self, **kw: calls.append(kw))
    RerunRecorder(spawn=True).close()
    assert calls == [{"connect": True}]


def test_missing_rerun_says_how_to_install_it(tmp_path, monkeypatch, capsys):
    from activepose.pipeline import RerunRecorder

    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` fails as where the extra is not installed
    with pytest.raises(InputError, match=r"pip install activepose\[viewer\]"):
        RerunRecorder(tmp_path / "r.rrd")
    argv = ["active", "--dataset", str(tmp_path), "--scene", "0", "--out", str(tmp_path / "o.csv")]
    assert main([*argv, "--rerun", str(tmp_path / "r.rrd")]) == 2
    assert "pip install activepose[viewer]" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
