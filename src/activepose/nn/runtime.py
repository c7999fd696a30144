"""Where a trained network runs its inference on the CPU: torch, or OpenVINO (the default where it is installed).

Measured side by side on a 2-core AVX2 CPU (``benchmarks/bench_runtimes.py``: MEC-Net on 1 to 16 crops of
128², the detector on one 640×480 frame), OpenVINO and onnxruntime took 1.2–1.6× less time than torch, OpenVINO
without an export step or another package; bf16 is emulated on such CPUs and slower. Torch stays the reference:
:func:`compile_network` with ``runtime="torch"`` returns the module itself, and the tests compare the two.

The network is converted from the torch module once (``openvino.convert_model``, a trace, seconds) and the result
kept under the cache folder, keyed by the weights and the versions (a later load reads it in well under a second).
GPU inference stays with torch.
"""

from __future__ import annotations

import hashlib
import logging
import os
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

from activepose.errors import InputError

if TYPE_CHECKING:
    import torch

__all__ = ["RUNTIMES", "resolve_runtime", "compile_network", "OpenVINONetwork"]

log = logging.getLogger(__name__)

RUNTIMES = ("auto", "torch", "openvino")
"""``auto``: OpenVINO on the CPU where it is installed, else torch; ``torch``; ``openvino`` (an error without it)."""


def _openvino_available() -> bool:
    try:
        import openvino  # noqa: F401
    except ImportError:
        return False
    return True


def resolve_runtime(runtime: str, device) -> str:
    """``"torch"`` or ``"openvino"`` for ``runtime`` (one of :data:`RUNTIMES`) on the torch ``device``: a GPU always
    runs torch; ``openvino`` without the package is an :class:`~activepose.errors.InputError`."""
    if runtime not in RUNTIMES:
        raise InputError(f"runtime: expected one of {', '.join(RUNTIMES)}, got {runtime!r}")
    if getattr(device, "type", str(device)) != "cpu":
        if runtime == "openvino":
            raise InputError(f"runtime openvino runs on the CPU, not on {device}; use runtime='torch' or 'auto'")
        return "torch"
    if runtime == "auto":
        return "openvino" if _openvino_available() else "torch"
    if runtime == "openvino" and not _openvino_available():
        raise InputError("runtime openvino: the openvino package is not installed (pip install openvino)")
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
                    dynamic_batch: bool = True):
    """``net`` itself (``runtime="torch"``), or an :class:`OpenVINONetwork` converted from it on ``example`` (a
    float tensor of the input's shape; its batch size stays free with ``dynamic_batch``), compiled for the CPU with
    ``threads`` (default: torch's). The converted model is cached by ``name``, the weights and the versions.
    Outputs: those of ``net`` as a tuple, or the fields of its output dataclass, in order."""
    if runtime == "torch":
        return net
    if runtime != "openvino":
        raise InputError(f"runtime: expected torch or openvino, got {runtime!r}")
    import openvino as ov
    import torch

    from activepose.cache import cache_dir

    net = net.eval()
    folder = cache_dir("openvino") / f"{name}_{_key(net, example, name)}"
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
        _save(ov, model, folder)
        log.info("%s: converted for OpenVINO (cached in %s)", name, folder)
    threads = threads or torch.get_num_threads()
    compiled = core.compile_model(model, "CPU", {"INFERENCE_NUM_THREADS": int(threads),
                                                 "PERFORMANCE_HINT": "LATENCY"})
    return OpenVINONetwork(compiled, n_outputs, net)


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
