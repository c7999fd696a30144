"""`benchmarks/run.py`: manifests checked before any work, a tiny benchmark run end to end (one bin, simulated
measurements), its result checked against tolerances, rewritten, imported and turned into docs/results.md."""

import importlib.util
import json
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "benchmarks"

TINY = """
description = "one small bin, simulated measurements"
kind = "parts"

[data]
parts = ["zigzag"]
scenes = 1
seeds = [5]
measurements = "simulated"

[evaluation]
view_counts = [2, 4]
policies = ["random"]

[pipeline]
threads = 1
"""


@pytest.fixture(scope="module")
def run():
    spec = importlib.util.spec_from_file_location("bench_run_under_test", BENCH / "run.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up
    spec.loader.exec_module(mod)
    yield mod
    sys.modules.pop(spec.name, None)


@pytest.fixture(scope="module")
def small_bin(tmp_path_factory):
    """One 640×480 bin of 5 zigzags from 4 views (a stand-in for bench_parts' 55-view held-out bins)."""
    from activepose.objects import builtin_part
    from activepose.synth import SynthConfig, generate_dataset

    out = tmp_path_factory.mktemp("bench_run") / "ds"
    cfg = SynthConfig(scenes=1, views=4, parts=(5, 5), seed=5, material="matte")
    generate_dataset(builtin_part("zigzag"), out, cfg, workers=1, progress=False)
    return out


@pytest.fixture
def tiny(tmp_path, run, small_bin, monkeypatch):
    """A manifest folder with the tiny manifest, a results folder, and bench_parts reading the small bin."""
    manifests, results = tmp_path / "manifests", tmp_path / "results"
    manifests.mkdir()
    (manifests / "tiny.toml").write_text(TINY)
    monkeypatch.setattr(sys.modules["bench_parts"], "bench_dataset", lambda model, scenes, seed: small_bin)
    return manifests, results


def test_every_shipped_manifest_parses(run):
    paths = run.list_manifests()
    names = {p.stem for p in paths}
    assert {"builtin16", "fandisk48", "match", "net", "render", "synth", "nbv"} <= names
    for path in paths:
        m = run.load_manifest(path)
        assert m.kind in run.KINDS and m.description
        if m.kind == "script":
            assert (BENCH / m.script).is_file()
    b = run.load_manifest(BENCH / "manifests" / "builtin16.toml")
    assert b.data.parts == ("zigzag", "gear", "dsub", "tube_fitting", "eye_bolt", "din_clip")
    assert b.data.seeds == (901,) and b.data.scenes == 16 and b.evaluation.view_counts == (4, 8)
    assert b.evaluation.policies == ("nbv-occlusion", "random")


@pytest.mark.parametrize("text, key", [
    (TINY + "\nbins = 3\n", "bins"),  # an unknown top-level key
    (TINY.replace("threads = 1", "threads = 1\nno_such_setting = 2"), "no_such_setting"),  # not in PipelineConfig
    (TINY.replace("scenes = 1", "scenes = \"one\""), "scenes"),  # a wrong type
    (TINY.replace("[evaluation]", "[evaluation]\nviews = 3"), "views"),
    (TINY.replace('policies = ["random"]', 'policies = ["best"]'), "best"),  # not a policy
])
def test_a_bad_key_is_refused_naming_the_file_and_the_key(run, tmp_path, text, key):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(run.ManifestError) as e:
        run.load_manifest(path)
    assert str(path) in str(e.value) and key in str(e.value)
    assert run.main(["--manifests", str(tmp_path), "--out", str(tmp_path / "r"), "bad"]) == 2
    assert not (tmp_path / "r").exists()  # refused before any work


def test_missing_weights_stop_the_run_before_any_work(run, tmp_path):
    (tmp_path / "w.toml").write_text(TINY.replace('measurements = "simulated"', 'weights = "cache:no/such.pt"'))
    m = run.load_manifest(tmp_path / "w.toml")
    with pytest.raises(run.ManifestError, match="weights of zigzag not found"):
        run.run_parts(m, measure=lambda *a: pytest.fail("measured without weights"))


def test_a_tiny_run_writes_metrics_config_provenance_and_checks_them(run, tiny, tmp_path):
    manifests, results = tiny
    assert run.main(["--manifests", str(manifests), "--out", str(results), "tiny"]) == 0
    res = json.loads((results / "tiny.json").read_text())
    assert res["seeds"] == [5] and res["scenes"] == 1 and res["imported"] is None
    assert res["machine"]["cpus"] and res["machine"]["torch_threads"] == 1 and res["machine"]["platform"]
    assert res["wall_s"] >= 0 and res["date"] and res["commit"] is not None
    assert res["config"]["pipeline"]["threads"] == 1  # the resolved config, every field
    from activepose.config import from_dict, to_dict
    from activepose.pipeline import PipelineConfig

    assert from_dict(PipelineConfig, res["config"]["pipeline"]) == PipelineConfig(threads=1)
    assert to_dict(PipelineConfig(threads=1)) == res["config"]["pipeline"]
    (row,) = res["rows"]
    # the metrics are the rows' pooled rates, in %
    for key in ("add_2", "strict_2", "add_4", "strict_4", "add_random", "strict_random"):
        assert res["metrics"][f"zigzag.{key}"]["value"] == pytest.approx(100 * row[key], abs=0.01)
        assert res["metrics"][f"zigzag.{key}"]["bins"] == 1
    md = (results / "tiny.md").read_text()
    assert "python benchmarks/run.py --manifests" in md and "| zigzag | 1 |" in md

    # --check: the expected metrics from this very run pass; one moved beyond its tolerance fails
    got = res["metrics"]["zigzag.add_4"]["value"]
    text = (manifests / "tiny.toml").read_text()
    (manifests / "tiny.toml").write_text(text + f'\n[expected]\n"zigzag.add_4" = [{got}, 0.5]\n')
    assert run.main(["--manifests", str(manifests), "--out", str(results), "tiny", "--rewrite", "--check"]) == 0
    (manifests / "tiny.toml").write_text(text + f'\n[expected]\n"zigzag.add_4" = [{got + 1}, 0.5]\n')
    assert run.main(["--manifests", str(manifests), "--out", str(results), "tiny", "--rewrite", "--check"]) == 1
    (manifests / "tiny.toml").write_text(text + '\n[expected]\n"zigzag.add_9" = [50, 1]\n')
    assert run.main(["--manifests", str(manifests), "--out", str(results), "tiny", "--rewrite", "--check"]) == 1

    # an earlier run's rows imported as the result, marked so in docs/results.md
    old = tmp_path / "old.json"
    old.write_text(json.dumps([dict(row, weights="old.pt +probe")]))
    (manifests / "tiny.toml").write_text(text)
    assert run.main(["--manifests", str(manifests), "--out", str(results), "tiny", "--import", str(old),
                     "--label", "+probe", "--commit", "abc123"]) == 0
    imported = json.loads((results / "tiny.json").read_text())
    assert imported["imported"]["label"] == "+probe" and imported["metrics"] == res["metrics"]
    assert imported["imported"]["sources"] == [{"file": str(old), "commit": "abc123", "tracked": False,
                                                "date": imported["imported"]["sources"][0]["date"]}]
    docs = tmp_path / "results.md"
    assert run.main(["--manifests", str(manifests), "--out", str(results), "--docs", "--docs-out", str(docs)]) == 0
    text = docs.read_text()
    assert "## tiny: one small bin, simulated measurements" in text and "imported from an earlier run" in text
    assert f"python benchmarks/run.py --manifests {manifests} tiny" in text


def test_the_label_lists_what_differs_from_the_defaults(run):
    import bench_parts

    from activepose.config import to_dict
    from activepose.pipeline import PipelineConfig

    assert bench_parts.run_label("w.pt", PipelineConfig(threads=2)) == "w.pt"  # threads: the same poses
    assert bench_parts.run_label("w.pt", PipelineConfig(detector_threshold=0.3)) == "w.pt detector_threshold=0.3"
    base = to_dict(PipelineConfig())
    got = bench_parts.config_changes({**base, "frontend": {**base["frontend"], "x": 1}}, base)
    assert got == ["frontend.x=1"]


def test_seeds_pool_per_part_and_each_row_is_saved_as_it_comes(run, tiny):
    manifests, _ = tiny
    (manifests / "two.toml").write_text(TINY.replace("seeds = [5]", "seeds = [5, 6]"))
    m = run.load_manifest(manifests / "two.toml")
    saved = []
    res = run.run_parts(m, save=saved.append)
    assert [len(r["rows"]) for r in saved] == [1] and saved[0]["partial"] and not res["partial"]
    assert [r["seed"] for r in res["rows"]] == [5, 6]
    assert res["metrics"]["zigzag.add_4"]["bins"] == 2  # the two seeds' bins, kept apart
    assert "partial" in run.result_markdown(saved[0])
