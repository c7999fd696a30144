"""The networks' CPU runtimes: OpenVINO against the torch reference on the shipped weights and a rendered bin;
the converted model's cache."""

import importlib.util

import numpy as np
import pytest

from activepose.errors import InputError
from activepose.net.checkpoint import default_weights
from activepose.objects import DEFAULT_PART

ov = pytest.importorskip("openvino")
needs_weights = pytest.mark.skipif(not default_weights(DEFAULT_PART).exists(), reason="shipped weights file absent")


@pytest.fixture(scope="module")
def image():
    from activepose.objects import builtin_part
    from activepose.synth import SynthConfig, render_scene

    r = render_scene(builtin_part(DEFAULT_PART), SynthConfig(views=1, parts=(12, 16), seed=4244), 0, None)
    return r["arrays"][0]["rgb"]


def test_runtime_names_and_devices():
    import torch

    from activepose.nn.runtime import resolve_runtime

    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert resolve_runtime("auto", cpu) == ("int8" if importlib.util.find_spec("nncf") else "openvino")
    assert resolve_runtime("openvino", cpu) == "openvino"
    assert resolve_runtime("torch", cpu) == "torch"
    assert resolve_runtime("auto", cuda) == "torch"  # a GPU runs torch
    with pytest.raises(InputError, match="runs on the CPU"):
        resolve_runtime("openvino", cuda)
    with pytest.raises(InputError, match="expected one of auto, torch, openvino"):
        resolve_runtime("onnx", cpu)


@needs_weights
def test_openvino_finds_what_torch_finds(image, tmp_path, monkeypatch):
    """Same detections, centres, covariances and maps as the torch reference, to float32 rounding."""
    from activepose.net import FramePredictor

    monkeypatch.setenv("ACTIVEPOSE_CACHE", str(tmp_path))
    ref = FramePredictor.load(runtime="torch")
    fast = FramePredictor.load(runtime="openvino")
    assert (ref.runtime, fast.runtime) == ("torch", "openvino")
    a, b = ref(image), fast(image)
    assert len(a) == len(b) >= 5
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x.box, y.box, atol=0.05)
        np.testing.assert_allclose(x.center, y.center, atol=0.01)
        np.testing.assert_allclose(x.cov, y.cov, rtol=1e-2, atol=1e-3)
        assert np.abs(x.edge - y.edge).max() < 1e-3 and np.abs(x.mask - y.mask).max() < 1e-3
    # The converted models are kept: a second load reads them and converts nothing.
    assert len(list((tmp_path / "openvino").glob("*/model.xml"))) == 2

    def no_conversion(*a, **k):
        raise AssertionError("converted again")

    monkeypatch.setattr(ov, "convert_model", no_conversion)
    again = FramePredictor.load(runtime="openvino")
    assert len(again(image)) == len(b)
    assert not list((tmp_path / "openvino").glob(".*"))  # no temporary folder left


@needs_weights
def test_int8_finds_what_torch_finds(image):
    """The int8 networks (NNCF, calibrated on the part's own rendered bins) find the parts the torch reference finds,
    their centres to a pixel and their masks nearly the same; without calibration frames ``auto`` runs fp32 and
    ``int8`` says what it needs."""
    pytest.importorskip("nncf")
    from activepose.net import FramePredictor
    from activepose.objects import builtin_part
    from activepose.pipeline import PipelineConfig, load_frontend

    ref = FramePredictor.load(runtime="torch")
    fast = load_frontend(builtin_part(DEFAULT_PART), None, PipelineConfig()).predictor
    assert fast.runtime == "int8"
    a, b = ref(image), fast(image)
    assert len(a) >= 5 and abs(len(a) - len(b)) <= 1
    errs, ious = [], []
    for x in a:
        y = min(b, key=lambda d: np.linalg.norm(d.center - x.center))
        errs.append(np.linalg.norm(y.center - x.center))
        mx, my = x.mask > 0.5, y.mask > 0.5
        ious.append((mx & my).sum() / max((mx | my).sum(), 1))
    assert np.median(errs) < 1.0 and np.median(ious) > 0.9
    assert FramePredictor.load(runtime="auto").runtime == "openvino"  # no frames to calibrate on
    with pytest.raises(InputError, match="calibrated on images"):
        FramePredictor.load(runtime="int8")
