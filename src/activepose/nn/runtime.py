"""Where a trained network runs its inference on the CPU: torch, or OpenVINO in int8 or fp32.

Measured side by side on a 2-core AVX2 CPU (``benchmarks/bench_runtimes.py``: MEC-Net on 1 to 16 crops of
128², the detector on one 640×480 frame), OpenVINO and onnxruntime took 1.2–1.6× less time than torch, OpenVINO
without an export step or another package; bf16 is emulated on such CPUs and slower. MEC-Net in OpenVINO int8,
quantized after training with NNCF on frames of the part's own rendered bins, takes 0.5–0.7× fp32's time (fp32
is at the roofline of two AVX2 cores, ~1 GFLOP a crop) at the accuracy of fp32 on held-out bins; the detector
stays fp32 (its heatmap's peaks did not survive int8).
Torch stays the reference: :func:`compile_network` with ``runtime="torch"`` returns the module itself, and the
tests compare the others with it.

The network is converted from the torch module once (``openvino.convert_model``, a trace, seconds; int8: NNCF's
post-training quantization on the calibration inputs, tens of seconds) and the result kept under the cache
folder, keyed by the weights, the calibration inputs' key and the versions (a later load reads it in well under a
second). GPU inference stays with torch.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import importlib.util
import logging
import os
import shutil
import tempfile
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from activepose.errors import InputError

if TYPE_CHECKING:
    import torch

__all__ = ["RUNTIMES", "Calibration", "resolve_runtime", "compile_network", "OpenVINONetwork"]

log = logging.getLogger(__name__)

RUNTIMES = ("auto", "torch", "openvino", "int8")
"""``auto``: OpenVINO int8 on the CPU where NNCF is installed and calibration inputs are given, else OpenVINO fp32
where it is installed, else torch; ``torch``; ``openvino`` (fp32); ``int8`` (an error without OpenVINO or NNCF)."""


@dataclass(frozen=True)
class Calibration:
    """What an int8 network is calibrated on: ``make()`` returns the inputs (a list of float arrays, each of the
    network's input shape with a batch of 1), called only when the quantized network is not cached; ``key``
    names them in the cache (the same key must mean the same inputs)."""

    key: str
    make: Callable[[], list]


def _available(module: str) -> bool:
    # found, not imported: importing NNCF changes process-wide state (it runs in a child process, _quantize)
    return importlib.util.find_spec(module) is not None


def _openvino_available() -> bool:
    return _available("openvino")


def resolve_runtime(runtime: str, device) -> str:
    """``"torch"``, ``"openvino"`` or ``"int8"`` for ``runtime`` (one of :data:`RUNTIMES`) on the torch ``device``:
    a GPU always runs torch; ``auto`` is int8 where OpenVINO and NNCF are installed (the caller falls back to
    ``openvino`` where it has no calibration inputs); ``openvino`` or ``int8`` without the packages is an
    :class:`~activepose.errors.InputError`."""
    if runtime not in RUNTIMES:
        raise InputError(f"runtime: expected one of {', '.join(RUNTIMES)}, got {runtime!r}")
    if getattr(device, "type", str(device)) != "cpu":
        if runtime in ("openvino", "int8"):
            raise InputError(f"runtime {runtime} runs on the CPU, not on {device}; use runtime='torch' or 'auto'")
        return "torch"
    if runtime == "auto":
        if not _openvino_available():
            return "torch"
        return "int8" if _available("nncf") else "openvino"
    if runtime in ("openvino", "int8") and not _openvino_available():
        raise InputError(f"runtime {runtime}: the openvino package is not installed (pip install openvino)")
    if runtime == "int8" and not _available("nncf"):
        raise InputError("runtime int8: the nncf package is not installed (pip install nncf)")
    return runtime


def _key(net: torch.nn.Module, example: torch.Tensor, name: str) -> str:
    import openvino
    import torch

    h = hashlib.sha256()
    h.update(f"{name} {openvino.__version__} {torch.__version__} {tuple(example.shape[1:])}".encode())
    for k, v in net.state_dict().items():
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:20]


class OpenVINONetwork:
    """A compiled OpenVINO model that is called like the torch module it came from: ``net(x)`` with a float
    tensor ``x (B, ...)`` returns the module's outputs as CPU tensors (a tuple where it returned several)."""

    def __init__(self, compiled, n_outputs: int, source: torch.nn.Module):
        self._compiled = compiled
        self._n = n_outputs
        self.cfg = getattr(source, "cfg", None)
        """The source module's architecture config (callers read ``cfg.crop``, ``cfg.image_size``)."""
        self.device = "cpu"

    def __call__(self, x: torch.Tensor):
        import numpy as np
        import torch

        # One request per call: the estimator may run several frames' networks from several threads.
        out = self._compiled.create_infer_request().infer({0: np.ascontiguousarray(x.detach().numpy())})
        t = tuple(torch.from_numpy(np.asarray(out[i])) for i in range(self._n))
        return t if self._n > 1 else t[0]

    def eval(self):
        return self


class _Tupled:
    """A module whose output is a tuple of tensors (what OpenVINO's conversion takes), from one whose output is
    a dataclass of tensors (``MECNetOutput``)."""

    def __new__(cls, net):
        import torch

        class Tupled(torch.nn.Module):
            def __init__(self, inner):
                super().__init__()
                self.inner = inner

            def forward(self, x):
                o = self.inner(x)
                return tuple(o) if isinstance(o, tuple | list) else tuple(vars(o).values())

        return Tupled(net).eval()


def compile_network(net: torch.nn.Module, example: torch.Tensor, runtime: str, name: str, threads: int | None = None,
                    dynamic_batch: bool = True, calibration: Calibration | None = None):
    """``net`` itself (``runtime="torch"``), or an :class:`OpenVINONetwork` converted from it on ``example`` (a
    float tensor of the input's shape; its batch size stays free with ``dynamic_batch``), compiled for the CPU with
    ``threads`` (default: torch's); ``runtime="int8"``: quantized with NNCF on ``calibration``'s inputs (required).
    The converted model is cached by ``name``, the weights, the calibration's key and the versions. Outputs: those
    of ``net`` as a tuple, or the fields of its output dataclass, in order."""
    if runtime == "torch":
        return net
    if runtime not in ("openvino", "int8"):
        raise InputError(f"runtime: expected torch, openvino or int8, got {runtime!r}")
    if runtime == "int8" and calibration is None:
        raise InputError(f"{name}: runtime int8 needs calibration inputs")
    import openvino as ov
    import torch

    from activepose.cache import cache_dir

    net = net.eval()
    key = _key(net, example, name)
    if runtime == "int8":
        nncf_version = importlib.metadata.version("nncf")
        key = hashlib.sha256(f"{key} int8 {nncf_version} {calibration.key}".encode()).hexdigest()[:20]
    folder = cache_dir("openvino") / f"{name}{'_int8' if runtime == 'int8' else ''}_{key}"
    xml = folder / "model.xml"
    core = ov.Core()
    wrapped = _Tupled(net)
    with torch.no_grad():
        n_outputs = len(wrapped(example))
    if xml.exists():
        model = core.read_model(xml)
    else:
        shape = [-1 if (i == 0 and dynamic_batch) else int(s) for i, s in enumerate(example.shape)]
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", torch.jit.TracerWarning)  # shape checks, constant in a trace
            model = ov.convert_model(wrapped, example_input=example, input=[ov.PartialShape(shape)])
        if runtime == "int8":
            model = _quantize(model, calibration, name)
        _save(ov, model, folder)
        log.info("%s: converted for OpenVINO%s (cached in %s)", name, " int8" if runtime == "int8" else "", folder)
    threads = threads or torch.get_num_threads()
    compiled = core.compile_model(model, "CPU", {"INFERENCE_NUM_THREADS": int(threads),
                                                 "PERFORMANCE_HINT": "LATENCY"})
    return OpenVINONetwork(compiled, n_outputs, net)


_QUANTIZE = """
import logging, sys, warnings
import numpy as np, nncf, openvino as ov
nncf.set_log_level(logging.ERROR)
warnings.simplefilter("ignore")
folder = sys.argv[1]
data = np.load(folder + "/inputs.npy")
model = ov.Core().read_model(folder + "/fp32.xml")
q = nncf.quantize(model, nncf.Dataset([x[None] for x in data]), subset_size=len(data))
ov.save_model(q, folder + "/int8.xml", compress_to_fp16=False)
"""


def _quantize(model, calibration: Calibration, name: str):
    """``model`` (an OpenVINO model) quantized to int8 by NNCF's post-training quantization on ``calibration``, in
    a child process: NNCF changes process-wide state (logging among it) that the caller's process should not
    inherit, and draws its own progress bars."""
    import subprocess
    import sys

    import numpy as np
    import openvino as ov

    inputs = calibration.make()
    if not inputs:
        raise InputError(f"{name}: no calibration inputs ({calibration.key})")
    log.info("%s: quantizing to int8 on %d calibration inputs (once; cached)", name, len(inputs))
    with tempfile.TemporaryDirectory(prefix="activepose-int8-") as tmp:
        np.save(Path(tmp) / "inputs.npy", np.concatenate([np.asarray(x, np.float32) for x in inputs]))
        ov.save_model(model, Path(tmp) / "fp32.xml", compress_to_fp16=False)
        done = subprocess.run([sys.executable, "-c", _QUANTIZE, tmp], capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"{name}: int8 quantization failed:\n{done.stderr[-2000:]}")
        return ov.Core().read_model(Path(tmp) / "int8.xml")


def _save(ov, model, folder: Path) -> None:
    """The model's IR written to a sibling temporary folder and renamed into place: a reader never sees half a
    model, and two processes converting at once both end with a whole one."""
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.{os.getpid()}.", dir=folder.parent))
    try:
        ov.save_model(model, tmp / "model.xml", compress_to_fp16=False)
        try:
            os.replace(tmp, folder)
        except OSError:  # another process put it there first
            if not (folder / "model.xml").exists():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
