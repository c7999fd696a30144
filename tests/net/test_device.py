"""resolve_device: cpu, cuda (an error without CUDA, never a quiet fallback), auto (falls back and says so).

CI has no GPU: the "CUDA is available" branch is tested with ``torch.cuda.is_available`` patched, and no network
runs on the device it returns.
"""

import logging

import pytest
import torch

from activepose.errors import InputError
from activepose.nn.device import DEVICES, resolve_device


@pytest.fixture
def no_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


@pytest.fixture
def two_gpus(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)


def test_cpu_is_the_cpu_whatever_the_machine():
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")
    assert resolve_device(" CPU ") == torch.device("cpu")
    assert resolve_device() == torch.device("cpu")  # the default


def test_auto_without_cuda_falls_back_to_the_cpu_and_says_so(no_cuda, caplog):
    with caplog.at_level(logging.INFO, logger="activepose.nn.device"):
        assert resolve_device("auto", "--device") == torch.device("cpu")
    [rec] = [r for r in caplog.records if r.name == "activepose.nn.device"]
    assert rec.levelno == logging.INFO and "--device auto: cpu" in rec.getMessage() and "no CUDA" in rec.getMessage()


def test_auto_on_this_machine_picks_what_is_there(caplog):
    with caplog.at_level(logging.INFO, logger="activepose.nn.device"):
        got = resolve_device("auto")
    assert got.type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert f"auto: {got.type}" in caplog.text


def test_cuda_without_cuda_is_an_error_naming_the_flag_and_the_way_out(no_cuda, monkeypatch):
    for name in ("cuda", "cuda:0", torch.device("cuda")):
        with pytest.raises(InputError, match="CUDA is not available on this machine") as e:
            resolve_device(name, "--device")
        msg = str(e.value)
        assert msg.startswith("--device cuda") and "--device cpu" in msg and "--device auto" in msg
    monkeypatch.setattr(torch.version, "cuda", None)
    with pytest.raises(InputError, match=r"\(torch \S+ is a CPU-only build\)"):
        resolve_device("cuda")
    monkeypatch.setattr(torch.version, "cuda", "12.1")
    with pytest.raises(InputError, match="built for CUDA 12.1 but finds no GPU"):
        resolve_device("cuda")


def test_cuda_on_this_machine_is_an_error_unless_it_has_cuda():
    if torch.cuda.is_available():
        assert resolve_device("cuda").type == "cuda"
    else:
        with pytest.raises(InputError, match="CUDA is not available"):
            resolve_device("cuda")


def test_cuda_where_cuda_is_available(two_gpus, caplog):
    assert resolve_device("cuda") == torch.device("cuda")
    assert resolve_device("cuda:1") == torch.device("cuda", 1)
    assert resolve_device(torch.device("cuda", 0)) == torch.device("cuda", 0)
    with caplog.at_level(logging.INFO, logger="activepose.nn.device"):
        assert resolve_device("auto") == torch.device("cuda")
    assert "auto: cuda" in caplog.text
    with pytest.raises(InputError, match=r"cuda:2: this machine has 2 CUDA devices \(cuda:0 to cuda:1\)"):
        resolve_device("cuda:2")


@pytest.mark.parametrize("bad", ["gpu", "tpu", "", "cuda:", "cuda:x", "cuda:-1", "cpu:0", 0, None])
def test_anything_else_is_an_error_naming_the_value_and_the_choices(bad):
    with pytest.raises(InputError) as e:
        resolve_device(bad, "--device")
    msg = str(e.value)
    assert msg.startswith("--device") and repr(bad) in msg and "auto, cpu, cuda" in msg


def test_every_network_command_offers_the_same_choices_defaulting_to_the_cpu():
    from activepose.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    for name in ("estimate", "active", "evaluate", "demo", "train"):
        action = next(a for a in sub.choices[name]._actions if a.dest == "device")
        assert tuple(action.choices) == DEVICES and action.default == "cpu", name


def test_train_config_takes_auto_and_refuses_cuda_without_it(no_cuda):
    from activepose.nn.train import TrainConfig

    assert TrainConfig(device="auto").device == "auto"  # resolved when training starts
    assert TrainConfig(device="cpu").device == "cpu"
    with pytest.raises(InputError, match="CUDA is not available"):
        TrainConfig(device="cuda")
    with pytest.raises(InputError, match="'gpu'"):
        TrainConfig(device="gpu")


def test_fit_on_auto_trains_on_the_cpu_here(no_cuda, tmp_path, caplog):
    from activepose.nn.train import TrainConfig, fit

    model = torch.nn.Conv2d(3, 1, 1)
    cfg = TrainConfig(device="auto", max_steps=2, threads=1, progress=False)

    def sample(gen):
        return torch.rand(2, 3, 4, 4, generator=gen), torch.zeros(2, 1, 4, 4)

    def loss_fn(out, target):
        return ((out - target) ** 2).mean(), {}

    with caplog.at_level(logging.INFO):
        got = fit(model, sample, loss_fn, cfg, tmp_path / "ck.pt", {"kind": "test"})
    assert got["steps"] == 2 and next(model.parameters()).device.type == "cpu"
    assert "auto: cpu" in caplog.text and "training on cpu" in caplog.text


def test_bf16_check_reads_any_cuda_device_as_cuda(monkeypatch):
    from activepose.nn.precision import bf16_is_native

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: True)
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False, raising=False)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: False, raising=False)
    for dev in ("cuda", "cuda:1", torch.device("cuda", 0)):
        assert bf16_is_native(dev) is True
    assert bf16_is_native(torch.device("cpu")) is False
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert bf16_is_native("cuda:0") is False
