"""Physics bins and BOP datasets, with the real physics engine and renderer."""

import json
from pathlib import Path

import numpy as np
import pytest

from activepose.data import list_scenes, load_scene
from activepose.geometry.camera import project
from activepose.objects import builtin_part
from activepose.synth import BinSpec, SynthConfig, drop_parts, generate_dataset, render_scene

SMALL = dict(width=160, height=120, views=2, parts=(4, 6))


@pytest.fixture(scope="module")
def zigzag():
    return builtin_part("zigzag")


def test_drop_parts_rest_inside_bin_deterministically(zigzag):
    spec = BinSpec()
    T1 = drop_parts(zigzag.mesh, 12, spec, seed=3)
    T2 = drop_parts(zigzag.mesh, 12, spec, seed=3)
    np.testing.assert_allclose(T1, T2)
    assert len(T1) >= 11
    t = T1[:, :3, 3]
    assert (np.abs(t[:, 0]) < spec.size_x / 2).all() and (np.abs(t[:, 1]) < spec.size_y / 2).all()
    # Resting, not hovering: every part is lower than a few part sizes, some touch the floor.
    assert t[:, 2].max() < 4 * zigzag.diameter
    pts = np.einsum("nij,pj->npi", T1[:, :3, :3], zigzag.points) + t[:, None]
    lowest = pts[..., 2].min(axis=1)
    assert lowest.min() > -0.003 and (lowest < 0.003).sum() >= 3
    # Parts do not interpenetrate much: origins are apart by a fair fraction of the part size.
    d = np.linalg.norm(t[:, None] - t[None], axis=-1) + np.eye(len(t))
    assert d.min() > 0.05 * zigzag.diameter


def test_render_scene_is_deterministic_and_consistent(zigzag):
    cfg = SynthConfig(seed=5, **SMALL)
    a = render_scene(zigzag, cfg, 0, None)
    b = render_scene(zigzag, cfg, 0, None)
    for va, vb in zip(a["arrays"], b["arrays"], strict=True):
        np.testing.assert_array_equal(va["rgb"], vb["rgb"])
        np.testing.assert_array_equal(va["instance"], vb["instance"])
    c = render_scene(zigzag, SynthConfig(seed=6, **SMALL), 0, None)
    assert not np.array_equal(a["T_w_o"][:1], c["T_w_o"][:1])
    # The rendered instance of each well-visible part lies where its pose projects it.
    K = a["K"]
    for v in range(len(a["arrays"])):
        T_c_w = np.linalg.inv(a["T_w_c"][v])
        for i, info in enumerate(a["info"][str(v)]):
            if info["visib_fract"] < 0.9:
                continue
            p_c = (T_c_w @ a["T_w_o"][i])[:3, 3]
            u, w = np.round(project(K, p_c)).astype(int)
            x0, y0, bw, bh = info["bbox_obj"]
            assert x0 - 1 <= u <= x0 + bw + 1 and y0 - 1 <= w <= y0 + bh + 1


def test_dataset_layout_and_round_trip(zigzag, tmp_path):
    out = tmp_path / "ds"
    cfg = SynthConfig(scenes=2, seed=1, material="metal", image_format="png", **SMALL)
    summary = generate_dataset(zigzag, out, cfg, progress=False)
    assert summary["scenes"] == 2 and summary["views"] == 4
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no partial folders left
    info = json.loads((out / "models" / "models_info.json").read_text())
    assert abs(info["1"]["diameter"] - zigzag.diameter * 1000) < 1e-6
    assert (out / "models" / "obj_000001.ply").exists()
    scenes = list_scenes(out)
    assert [p.name for p in scenes] == ["000000", "000001"]
    sc = load_scene(scenes[0])
    assert sc.K.shape == (2, 3, 3) and sc.T_w_c.shape == (2, 4, 4) and sc.T_w_o is not None
    for v in range(2):
        assert sc.rgb(v).shape == (120, 160, 3)
        depth = sc.depth(v)
        T_c_w = np.linalg.inv(sc.T_w_c[v])
        for g in sc.gt[v]:
            # scene_gt (camera frame) agrees with the world poses and the camera pose.
            np.testing.assert_allclose(g["T_c_o"], T_c_w @ sc.T_w_o[g["gt_id"]], atol=1e-6)
            vis, full, edge = sc.mask_visib(v, g["gt_id"]), sc.mask(v, g["gt_id"]), sc.edge(v, g["gt_id"])
            assert not (vis & ~full).any() and not (edge & ~vis).any()
            assert 0.0 <= g["visib_fract"] <= 1.0
            if full.sum():
                assert abs(g["visib_fract"] - vis.sum() / full.sum()) < 1e-9
            if vis.sum() > 30:
                assert edge.any()
                # Depth of the visible part is within a part diameter of its centre's depth.
                z = depth[vis]
                assert np.abs(np.median(z) - g["T_c_o"][2, 3]) < zigzag.diameter


def test_existing_output_is_refused_and_failures_leave_nothing(zigzag, tmp_path, monkeypatch):
    out = tmp_path / "ds"
    out.mkdir()
    with pytest.raises(FileExistsError, match="ds"):
        generate_dataset(zigzag, out, SynthConfig(**SMALL), progress=False)
    # A camera that sees nothing: principal point far outside the image.
    bad = SynthConfig(K=(200.0, 0, -5000.0, 0, 200.0, -5000.0, 0, 0, 1), **SMALL)
    with pytest.raises(ValueError, match="sees none"):
        generate_dataset(zigzag, tmp_path / "new", bad, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_overwrite_replaces_only_a_dataset_and_never_what_appeared_meanwhile(zigzag, tmp_path, monkeypatch):
    import activepose.synth.dataset as ds

    one = SynthConfig(scenes=1, **SMALL)
    (tmp_path / "file").write_text("x")
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "a.txt").write_text("keep me")
    for out, word in ((tmp_path / "file", "is a file"), (notes, "not a dataset")):
        with pytest.raises(FileExistsError, match=word):
            generate_dataset(zigzag, out, one, overwrite=True, progress=False)
    assert (notes / "a.txt").read_text() == "keep me"
    # A folder made at the output while the run works is not replaced at its end.
    late = tmp_path / "late"
    job = ds._scene_job

    def scene_then_someone_writes(j):
        late.mkdir(exist_ok=True)
        (late / "theirs.txt").write_text("theirs")
        return job(j)

    monkeypatch.setattr(ds, "_scene_job", scene_then_someone_writes)
    with pytest.raises(FileExistsError, match="changed while this run"):
        generate_dataset(zigzag, late, one, progress=False)
    assert [p.name for p in late.iterdir()] == ["theirs.txt"]
    monkeypatch.setattr(ds, "_scene_job", job)
    # A killed run's partial output (its process gone) is removed by the next run; a dataset is replaced.
    dead = tmp_path / ".ds.partial-999999999"
    dead.mkdir()
    generate_dataset(zigzag, tmp_path / "ds", one, progress=False)
    generate_dataset(zigzag, tmp_path / "ds", one, overwrite=True, progress=False)
    assert not dead.exists() and (tmp_path / "ds" / "dataset_info.json").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_bad_config_is_rejected():
    with pytest.raises(ValueError, match="material"):
        SynthConfig(material="wood")
    with pytest.raises(ValueError, match="candidate"):
        SynthConfig(views=60)
    with pytest.raises(ValueError, match="parts"):
        SynthConfig(parts=(5, 2))


@pytest.mark.slow
def test_workers_do_not_change_the_result(zigzag, tmp_path):
    cfg = SynthConfig(scenes=2, seed=2, image_format="png", **{**SMALL, "views": 1})
    generate_dataset(zigzag, tmp_path / "a", cfg, workers=1, progress=False)
    generate_dataset(zigzag, tmp_path / "b", cfg, workers=2, progress=False)
    for s in ("000000", "000001"):
        for f in ("scene_gt.json", "scene_gt_info.json", "scene_camera.json"):
            assert (tmp_path / "a" / s / f).read_text() == (tmp_path / "b" / s / f).read_text()
        assert (tmp_path / "a" / s / "rgb" / "000000.png").read_bytes() == \
            (tmp_path / "b" / s / "rgb" / "000000.png").read_bytes()


def test_tiny_renderer_fallback_makes_the_same_annotations(zigzag):
    gl = render_scene(zigzag, SynthConfig(seed=7, renderer="gl", **SMALL), 0, None)
    tiny = render_scene(zigzag, SynthConfig(seed=7, renderer="tiny", **SMALL), 0, None)
    for v in range(SMALL["views"]):
        a, b = gl["arrays"][v]["instance"], tiny["arrays"][v]["instance"]
        both = (a > 0) | (b > 0)
        assert (a[both] == b[both]).mean() > 0.97


def test_scene_geometry_matches_render_and_is_cached(zigzag, tmp_path, monkeypatch):
    from activepose.synth import scene_geometry

    monkeypatch.setenv("ACTIVEPOSE_CACHE", str(tmp_path))
    cfg = SynthConfig(seed=9, **SMALL)
    full = render_scene(zigzag, cfg, 1, None)
    geo = scene_geometry(zigzag, cfg, 1, cache="geo")
    np.testing.assert_array_equal(geo["T_w_o"], full["T_w_o"])
    assert geo["visib"].shape == (SMALL["views"], len(full["T_w_o"]))
    assert len(list((tmp_path / "geo").glob("*.npz"))) == 1
    again = scene_geometry(zigzag, cfg, 1, cache="geo")
    np.testing.assert_array_equal(again["visib"], geo["visib"])


def _files(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name != "dataset_info.json"}


def test_a_killed_synth_resumes_to_the_same_files(zigzag, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    cfg = dict(scenes=5, width=64, height=48, views=2, parts=(2, 3), seed=4, renderer="gl")
    generate_dataset(zigzag, tmp_path / "whole", SynthConfig(**cfg), progress=False)
    out = tmp_path / "resumed"
    code = ("from activepose.objects import builtin_part\nfrom activepose.synth import SynthConfig, generate_dataset\n"
            f"generate_dataset(builtin_part('zigzag'), {str(out)!r}, SynthConfig(**{cfg!r}), workers=2, "
            "progress=False)\n")
    mark = f"synth-kill-test-{os.getpid()}-{time.monotonic_ns()}"
    proc = subprocess.Popen([sys.executable, "-c", code], env={**os.environ, "ACTIVEPOSE_TEST_MARK": mark})
    partial = tmp_path / ".resumed.partial"
    deadline = time.monotonic() + 120
    while not list(partial.glob("000000")) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert partial.exists() and not out.exists()
    deadline = time.monotonic() + 60  # a worker still starting leaves when it finds its parent gone
    while _marked(mark) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _marked(mark)  # its workers and resource tracker died with it: no orphan renders on
    generate_dataset(zigzag, out, SynthConfig(**cfg), progress=False)
    assert _files(out) == _files(tmp_path / "whole")
    assert not partial.exists()


def _marked(mark: str) -> list[str]:
    """Command lines of the live processes whose environment holds ``mark``."""
    found = []
    for p in Path("/proc").iterdir():
        try:
            if p.name.isdigit() and mark.encode() in (p / "environ").read_bytes():
                if (p / "stat").read_text().rsplit(")", 1)[1].split()[0] not in ("Z", "X"):
                    found.append((p / "cmdline").read_text())
        except OSError:
            continue
    return found
