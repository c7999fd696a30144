"""The command line, run in-process and as a real subprocess."""

import json
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from activepose.cli import COMMANDS, main


def test_help_runs_without_gpu_or_network():
    r = subprocess.run([sys.executable, "-m", "activepose.cli", "--help"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0
    for cmd in COMMANDS:
        assert cmd in r.stdout


def test_help_imports_neither_torch_nor_the_library():
    code = ("import sys\nfrom activepose.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "print(sorted(m for m in sys.modules if m == 'torch' or m.startswith(('activepose.pipeline', "
            "'activepose.estimate', 'activepose.net'))))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip().splitlines()[-1] == "[]"


@pytest.mark.parametrize("cmd", [[], *([c] for c in COMMANDS), ["model", "inspect"], ["model", "preview"]])
def test_every_help_fits_on_one_screen(cmd, capsys):
    with pytest.raises(SystemExit) as e:
        main([*cmd, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert len(out.splitlines()) <= 40, out
    assert max(len(line) for line in out.splitlines()) <= 80, out


def test_every_command_is_registered_and_builds():
    from activepose.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    assert tuple(sub.choices) == COMMANDS
    for name, parser in sub.choices.items():
        assert parser.get_default("run") is not None or name == "model"


BAD_CONFIGS = [
    ("unknown.toml", "detector_treshold = 0.3\n", "'detector_treshold'"),
    ("nested.toml", "[scene.rescue]\nfit_ration = 0.8\n", "'scene.rescue.fit_ration'"),
    ("type.toml", "[frontend]\nscreen_sigmas = \"wide\"\n", "'frontend.screen_sigmas'"),
    ("broken.toml", "detector_threshold = \n", "not valid TOML"),
]


@pytest.mark.parametrize("name,text,key", BAD_CONFIGS)
@pytest.mark.parametrize("cmd", [
    ["estimate", "--scene", "0", "--views", "0,1", "--out", "o.csv"],
    ["active", "--scene", "0", "--out", "o.csv"],
    ["evaluate", "--out", "o"],
])
def test_a_bad_config_file_fails_before_any_work_naming_file_and_key(tmp_path, capsys, monkeypatch, cmd, name,
                                                                     text, key):
    import activepose.objects

    def no_work(*a, **k):
        raise AssertionError("work started before the config was checked")

    monkeypatch.setattr(activepose.objects, "builtin_part", no_work)
    cfg = tmp_path / name
    cfg.write_text(text)
    rc = main([cmd[0], "--dataset", str(tmp_path / "no_dataset"), *cmd[1:], "--config", str(cfg)])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(cfg) in err and key in err and "Traceback" not in err


def test_a_bad_config_file_of_demo_synth_and_templates_names_file_and_key(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[frontend]\ntop_k = 2.5\n")
    assert main(["demo", "--out", str(tmp_path / "demo"), "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert str(cfg) in err and "'frontend.top_k' must be an integer" in err
    assert not (tmp_path / "demo").exists()
    cfg.write_text("views = -1\n")  # SynthConfig refuses it
    assert main(["synth", "--out", str(tmp_path / "ds"), "--config", str(cfg)]) == 2
    assert str(cfg) in capsys.readouterr().err and not (tmp_path / "ds").exists()
    cfg.write_text("n_views = [1, 2]\n")
    assert main(["templates", "--out", str(tmp_path / "b.npz"), "--config", str(cfg)]) == 2
    assert "'n_views' must be an integer" in capsys.readouterr().err
    assert main(["estimate", "--dataset", "d", "--scene", "0", "--views", "0", "--out", "o.csv", "--config",
                 str(tmp_path / "missing.toml")]) == 2
    assert "missing.toml: config file not found" in capsys.readouterr().err


def test_synth_config_file_under_the_flags(tmp_path):
    cfg = tmp_path / "synth.toml"
    cfg.write_text("width = 96\nheight = 72\nmax_polar_deg = 30.0\n")
    out = tmp_path / "ds"
    assert main(["synth", "--part", "gear", "--scenes", "1", "--views", "1", "--parts", "2", "--height", "80",
                 "--config", str(cfg), "--out", str(out), "--quiet"]) == 0
    info = json.loads((out / "dataset_info.json").read_text())["config"]
    assert (info["width"], info["height"], info["max_polar_deg"], info["scenes"]) == (96, 80, 30.0, 1)
    assert Image.open(out / "000000" / "rgb" / "000000.jpg").size == (96, 80)


def test_model_list_prints_every_builtin_part(capsys):
    from activepose.objects import BUILTIN_PARTS

    assert main(["model", "list"]) == 0
    out = capsys.readouterr().out
    for name in BUILTIN_PARTS:
        assert name in out
    assert "zigzag (default)" in out


def test_synth_writes_dataset_and_refuses_to_overwrite(tmp_path):
    out = tmp_path / "ds"
    args = ["synth", "--part", "gear", "--scenes", "1", "--views", "2", "--parts", "3", "--width", "128",
            "--height", "96", "--out", str(out), "--quiet", "--seed", "4"]
    assert main(args) == 0
    info = json.loads((out / "dataset_info.json").read_text())
    assert info["model"] == "gear" and info["config"]["seed"] == 4
    assert Image.open(out / "000000" / "rgb" / "000000.jpg").size == (128, 96)
    assert main(args) == 2  # exists: clear error, exit code 2
    assert main(args + ["--overwrite"]) == 0


def test_synth_with_own_model_file(tmp_path):
    from activepose.objects import builtin_part

    mesh = builtin_part("dsub").mesh.copy()
    mesh.apply_scale(1000.0)  # a user's CAD file in millimetres
    path = tmp_path / "part.stl"
    mesh.export(path)
    sym = json.dumps({"symmetries_discrete": [np.diag([-1.0, -1.0, 1.0, 1.0]).ravel().tolist()]})
    out = tmp_path / "ds"
    assert main(["synth", "--model", str(path), "--symmetry", sym, "--scenes", "1", "--views", "1",
                 "--parts", "2", "--width", "96", "--height", "72", "--out", str(out), "--quiet"]) == 0
    info = json.loads((out / "models" / "models_info.json").read_text())
    assert 20 <= info["1"]["diameter"] <= 100  # mm


def test_missing_model_file_is_a_clear_error(tmp_path, capsys):
    assert main(["synth", "--model", str(tmp_path / "nope.ply"), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "nope.ply" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("name", ["zigzag"])
def test_model_preview_writes_png(tmp_path, name):
    out = tmp_path / "p.png"
    assert main(["model", "preview", name, "--out", str(out), "--size", "64"]) == 0
    img = np.asarray(Image.open(out))
    assert img.shape == (64, 256, 3)
    assert img[:, 192:].max() == 255  # the edge-map tile has edges


def test_train_on_several_datasets_from_shipped_weights(tiny_dataset, tiny_gear_dataset, tmp_path, capsys):
    from activepose.net.checkpoint import shipped_weights
    from activepose.nn.checkpoint import atomic_save, load_file
    from activepose.nn.datasets import GENERIC_PART

    data = ["--data", str(tiny_dataset), str(tiny_gear_dataset)]
    assert main(["train", *data, "--out", str(tmp_path), "--init", "no_such_weights", "--quiet"]) == 2
    assert "no_such_weights" in capsys.readouterr().err
    assert main(["train", *data, "--out", str(tmp_path / "empty"), "--resume", "--quiet"]) == 2
    assert "holds no checkpoint to resume" in capsys.readouterr().err
    # The shipped weights by name, MEC-Net only (the shipped detector's input is 640×480, these are 160×128).
    assert main(["train", *data, "--out", str(tmp_path), "--net", "mecnet", "--init", "builtin",
                 "--max-steps", "1", "--mecnet-batch", "4", "--threads", "1", "--mecnet-loss-weights", "1,1,3",
                 "--vote-point", "centroid", "--box-jitter", "0.15", "--lr", "5e-4", "--quiet"]) == 0
    ck = load_file(tmp_path / "mecnet.pt")
    assert ck["train_config"]["lr"] == 5e-4
    assert ck["part"] == GENERIC_PART and ck["init"] == str(shipped_weights("builtin"))
    assert ck["loss_weights"] == [1.0, 1.0, 3.0] and ck["vote_point"] == "centroid" and ck["box_jitter"] == 0.15
    for flag, bad in (("--lr", "0"), ("--lr", "fast")):  # argparse: "expected a number > 0"
        with pytest.raises(SystemExit):
            main(["train", *data, "--out", str(tmp_path), flag, bad, "--quiet"])
    for bad in ("0.7", "-0.1", "wide"):  # argparse: "expected a share of the box size in [0, 0.5]"
        with pytest.raises(SystemExit):
            main(["train", *data, "--out", str(tmp_path), "--box-jitter", bad, "--quiet"])
    with pytest.raises(SystemExit):  # argparse: "expected three comma-separated numbers"
        main(["train", *data, "--out", str(tmp_path), "--mecnet-loss-weights", "1,3", "--quiet"])
    with pytest.raises(SystemExit):
        main(["train", *data, "--out", str(tmp_path), "--vote-point", "tip", "--quiet"])
    for bad in ("2,2,2", "2,0,2,2", "deep"):  # argparse: "expected four block counts >= 1"
        with pytest.raises(SystemExit):
            main(["train", *data, "--out", str(tmp_path), "--detector-layers", bad, "--quiet"])
    # Σ_u refitted on the held-out scenes of both parts (a run stopped before calibrating is mended so).
    del ck["cov_scale"]
    atomic_save(ck, tmp_path / "mecnet.pt")
    assert main(["train", *data, "--out", str(tmp_path), "--net", "calibrate", "--quiet"]) == 0
    assert load_file(tmp_path / "mecnet.pt")["cov_scale"] > 0


def test_camera_sigma_sets_the_calibration_accuracy_over_the_config_file(tmp_path):
    import argparse

    from activepose.cli._common import pipeline_config
    from activepose.estimate import EXACT_CAMERAS

    cfg = tmp_path / "cam.toml"
    cfg.write_text("[scene.camera]\nview_sigma_mm = 0.5\n")
    args = argparse.Namespace(config=str(cfg), threads=None, camera_sigma=(2.0, 0.3))
    cam = pipeline_config(args).scene.camera
    assert (cam.sigma_mm, cam.sigma_deg, cam.view_sigma_mm) == (2.0, 0.3, 0.5)
    assert pipeline_config(argparse.Namespace(config=None, threads=None, camera_sigma=(0.0, 0.0))).scene.camera \
        == EXACT_CAMERAS
    with pytest.raises(ValueError, match="--camera-sigma"):
        pipeline_config(argparse.Namespace(config=None, threads=None, camera_sigma=(1.0,)))


@pytest.mark.parametrize("argv", [["synth", "--part", "zigzag", "--out", "o", "--width"],
                                  ["synth", "--part", "zigzag", "--out", "o", "--workers"],
                                  ["train", "--data", "d", "--out", "o", "--threads"],
                                  ["estimate", "--dataset", "d", "--scene", "0", "--views", "0", "--out", "o",
                                   "--threads"],
                                  ["demo", "--threads"]])
@pytest.mark.parametrize("bad", ["0", "-1", "two"])
def test_counts_below_one_are_refused_naming_the_flag(argv, bad, capsys):
    with pytest.raises(SystemExit) as e:
        main([*argv, bad])
    assert e.value.code == 2
    assert f"argument {argv[-1]}: expected a whole number >= 1" in capsys.readouterr().err


def test_a_part_other_than_the_datasets_is_refused_unless_forced(tiny_dataset, tmp_path, capsys):
    import argparse

    from activepose.cli._common import add_part, dataset_model

    assert main(["estimate", "--dataset", str(tiny_dataset), "--scene", "0", "--views", "0,1", "--part", "gear",
                 "--out", str(tmp_path / "r.csv")]) == 2
    assert "its bins are of part 'zigzag'" in (err := capsys.readouterr().err) and "--force" in err
    assert not (tmp_path / "r.csv").exists()
    p = argparse.ArgumentParser()
    add_part(p)
    assert dataset_model(p.parse_args(["--part", "gear", "--force"]), tiny_dataset).name == "gear"
    assert dataset_model(p.parse_args(["--part", "zigzag"]), tiny_dataset).name == "zigzag"
    assert dataset_model(p.parse_args([]), tiny_dataset).name == "zigzag"


def test_outputs_of_the_wrong_kind_are_refused_before_any_work(tiny_dataset, tmp_path, capsys):
    (tmp_path / "dir.csv").mkdir()
    (tmp_path / "file").write_text("x")
    argv = ["estimate", "--dataset", str(tiny_dataset), "--scene", "0", "--views", "0,1"]
    assert main([*argv, "--out", str(tmp_path / "dir.csv")]) == 2
    assert "is a folder; give a file path" in capsys.readouterr().err
    assert main(["evaluate", "--dataset", str(tiny_dataset), "--out", str(tmp_path / "file")]) == 2
    assert "is a file; give a folder path" in capsys.readouterr().err


def test_a_bug_is_told_apart_from_bad_input(tmp_path, capsys, monkeypatch, caplog):
    """InputError and OS errors: one line, exit 2; anything else is a bug: its traceback, a request for a
    report, exit 1."""
    from activepose.errors import InputError
    from activepose.objects import ObjectModel

    mesh = tmp_path / "x.ply"
    mesh.write_text("ply")

    def bug(*a, **k):
        raise IndexError("index 3 is out of bounds")

    monkeypatch.setattr(ObjectModel, "from_file", bug)
    assert main(["model", "inspect", str(mesh)]) == 1
    assert "bug in activepose" in caplog.text and "IndexError" in caplog.text

    def bad(*a, **k):
        raise InputError("x.ply: vertex 3 has NaN coordinates\n(second line)")

    monkeypatch.setattr(ObjectModel, "from_file", bad)
    capsys.readouterr()
    assert main(["model", "inspect", str(mesh)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "vertex 3 has NaN" in err and "Traceback" not in err
    assert issubclass(InputError, ValueError)


def test_the_library_raises_input_error_for_bad_input():
    """One error type: no bare ValueError left in the library's checks."""
    from pathlib import Path

    src = Path(__file__).resolve().parents[1] / "src" / "activepose"
    bare = [f"{p.relative_to(src)}:{i + 1}" for p in src.rglob("*.py")
            for i, line in enumerate(p.read_text().splitlines()) if "raise ValueError(" in line]
    assert not bare, bare


@pytest.mark.parametrize("cmd", [
    ["estimate", "--dataset", "DATA", "--scene", "0", "--views", "0,1", "--out", "OUT/o.csv"],
    ["active", "--dataset", "DATA", "--scene", "0", "--out", "OUT/o.csv"],
    ["evaluate", "--dataset", "DATA", "--out", "OUT"],
    ["demo", "--out", "OUT"],
    ["train", "--data", "DATA", "--out", "OUT"],
])
def test_device_cuda_without_cuda_fails_before_any_work_in_one_line(tmp_path, capsys, monkeypatch, cmd):
    """No quiet fallback to the CPU: the run stops at once, naming --device, and writes nothing."""
    import torch

    import activepose.objects

    def no_work(*a, **k):
        raise AssertionError("work started before --device was checked")

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # this machine's case, on any machine
    monkeypatch.setattr(activepose.objects, "builtin_part", no_work)
    argv = [a.replace("DATA", str(tmp_path / "no_dataset")).replace("OUT", str(tmp_path / "out")) for a in cmd]
    assert main([*argv, "--device", "cuda"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--device cuda: CUDA is not available" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_device_auto_without_cuda_runs_on_the_cpu_and_says_so(tmp_path, capsys, monkeypatch, caplog):
    import logging

    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with caplog.at_level(logging.INFO, logger="activepose.nn.device"):
        rc = main(["estimate", "--dataset", str(tmp_path / "no_dataset"), "--scene", "0", "--views", "0",
                   "--out", str(tmp_path / "o.csv"), "--device", "auto"])
    assert "--device auto: cpu" in caplog.text
    assert rc == 2 and "no_dataset" in capsys.readouterr().err  # past the device, to the missing dataset


def test_train_narrows_mecnet_and_exports_with_the_init_detector(tiny_dataset, tmp_path):
    import torch

    from activepose.net.checkpoint import shipped_weights
    from activepose.nn.checkpoint import load_file

    out = tmp_path / "narrow.pt"
    assert main(["train", "--data", str(tiny_dataset), "--out", str(tmp_path / "run"), "--net", "mecnet",
                 "--init", "builtin", "--decoder-width", "8", "--max-steps", "1", "--mecnet-batch", "4",
                 "--threads", "1", "--export", str(out), "--quiet"]) == 0
    got, shipped = load_file(out), load_file(shipped_weights("builtin"))
    assert got["mecnet"]["arch"]["decoder_width"] == 8
    assert got["mecnet"]["state"]["head.weight"].shape[1] == 8
    assert got["detector"]["arch"] == shipped["detector"]["arch"]  # no detector trained: the init's is kept
    for k, v in shipped["detector"]["state"].items():
        assert torch.equal(got["detector"]["state"][k], v), k
    # resumed without the flag: the run's width, not the default
    assert main(["train", "--data", str(tiny_dataset), "--out", str(tmp_path / "run"), "--net", "mecnet",
                 "--resume", "--max-steps", "2", "--mecnet-batch", "4", "--threads", "1", "--quiet"]) == 0
    assert load_file(tmp_path / "run" / "mecnet.pt")["arch"]["decoder_width"] == 8


def test_train_zero_steps_writes_the_init_network_as_a_checkpoint(tiny_dataset, tmp_path):
    """``--max-steps 0``: the ``--init`` file's network as a training checkpoint, untrained (docs/training.md's
    recipes take the detector of a weights file so)."""
    import torch

    from activepose.net.checkpoint import shipped_weights
    from activepose.nn.checkpoint import load_file, unpack_state

    run = tmp_path / "run"
    assert main(["train", "--data", str(tiny_dataset), "--out", str(run), "--net", "mecnet", "--init", "builtin",
                 "--max-steps", "0", "--threads", "1", "--quiet"]) == 0
    got = load_file(run / "mecnet.pt")
    shipped = unpack_state(load_file(shipped_weights("builtin"))["mecnet"]["state"])
    assert got["progress"]["steps"] == 0
    for k, v in shipped.items():
        assert torch.equal(got["state"][k].float(), v), k
    with pytest.raises(SystemExit):  # argparse: "expected a whole number >= 0"
        main(["train", "--data", str(tiny_dataset), "--out", str(run), "--max-steps", "-1", "--quiet"])
