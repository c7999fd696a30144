"""The networks' CPU inference side by side: torch (plain, channels-last, TorchScript-frozen), onnxruntime and
OpenVINO (fp32, and int8 for MEC-Net), on the shipped weights of the default part, in one process and one run.

    pip install onnxruntime onnx        # only for this comparison; OpenVINO is a dependency of activepose
    python benchmarks/bench_runtimes.py  # benchmarks/results/runtimes.md

MEC-Net on B crops of 128² (B = 1, 4, 16: a bin's detections come in one batch), the detector on one 640×480
frame. Median of 15 calls after 3 warm-up calls, with the same thread count for every runtime; each runtime's
largest output difference from plain torch is reported.
"""

from __future__ import annotations

import argparse
import io
import os
import platform
import time
from pathlib import Path

import numpy as np
import torch

from activepose.io import atomic_write_text
from activepose.net import FramePredictor
from activepose.nn.runtime import _Tupled  # the module OpenVINO converts: outputs as a tuple

ROOT = Path(__file__).resolve().parents[1]


def median_ms(f, n: int = 15) -> float:
    for _ in range(3):
        f()
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t0)
    return 1000 * float(np.median(ts))


def runtimes(net: torch.nn.Module, example: torch.Tensor, threads: int) -> dict:
    """name -> callable(x numpy) -> tuple of numpy outputs."""
    net = _Tupled(net)
    out = {}

    def torch_plain(x):
        with torch.no_grad():
            return [t.numpy() for t in net(torch.from_numpy(x))]

    def torch_cl(x):
        with torch.no_grad():
            return [t.numpy() for t in net(torch.from_numpy(x).contiguous(memory_format=torch.channels_last))]

    out["torch"] = torch_plain
    out["torch channels-last"] = torch_cl
    with torch.no_grad():
        frozen = torch.jit.freeze(torch.jit.trace(net, example, check_trace=False).eval())

    def torch_jit(x):
        with torch.no_grad():
            return [t.numpy() for t in frozen(torch.from_numpy(x))]

    out["TorchScript frozen"] = torch_jit
    buf = io.BytesIO()
    try:
        import onnxruntime as ort

        torch.onnx.export(net, (example,), buf, input_names=["x"], dynamic_axes={"x": {0: "b"}}, opset_version=17,
                          dynamo=False)
        so = ort.SessionOptions()
        so.intra_op_num_threads, so.inter_op_num_threads = threads, 1
        sess = ort.InferenceSession(buf.getvalue(), so, providers=["CPUExecutionProvider"])
        out["onnxruntime"] = lambda x: sess.run(None, {"x": x})
    except ImportError:
        pass
    import openvino as ov

    with torch.no_grad():
        model = ov.convert_model(net, example_input=example,
                                 input=[ov.PartialShape([-1, *example.shape[1:]])])
    compiled = ov.Core().compile_model(model, "CPU", {"INFERENCE_NUM_THREADS": threads, "PERFORMANCE_HINT": "LATENCY"})
    out["OpenVINO"] = lambda x: [np.asarray(v) for v in compiled.create_infer_request().infer({0: x}).values()]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=os.cpu_count())
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "runtimes.md"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    p = FramePredictor.load(runtime="torch")
    rows = []
    S = p.mecnet.cfg.crop
    cases = [(f"MEC-Net, {B} crops", p.mecnet, torch.randn(B, 3, S, S)) for B in (1, 4, 16)]
    W, H = p.detector.cfg.image_size
    from activepose.detect.centernet import prepare_frames

    frame = prepare_frames(np.random.default_rng(0).integers(0, 255, (1, H, W, 3), dtype=np.uint8), p.detector.cfg)
    cases.append((f"detector, one {W}×{H} frame", p.detector.net, (frame.float() / 255 - 0.5) / 0.25))
    # OpenVINO int8 of MEC-Net as the pipeline loads it (NNCF, calibrated on the part's rendered bins; cached); the
    # detector stays fp32 there
    from activepose.objects import DEFAULT_PART, builtin_part
    from activepose.pipeline import PipelineConfig, load_frontend

    int8 = load_frontend(builtin_part(DEFAULT_PART), None, PipelineConfig(threads=args.threads),
                         runtime="int8").predictor._mecnet_rt
    built = {}
    for label, net, x in cases:
        key = id(net)
        if key not in built:
            built[key] = runtimes(net, x[:1].contiguous(), args.threads)
            if net is p.mecnet:
                built[key]["OpenVINO int8"] = lambda x: [t.numpy() for t in int8(torch.from_numpy(x))]
        fns = built[key]
        xn = x.numpy()
        ref = fns["torch"](xn)
        row = {"case": label}
        for name, f in fns.items():
            got = f(xn)
            diff = max(float(np.abs(a - b).max()) for a, b in zip(got, ref, strict=True))
            row[name] = (median_ms(lambda f=f, xn=xn: f(xn)), diff)
        rows.append(row)
        print(row, flush=True)
    names = [n for n in rows[0] if n != "case"]
    lines = [f"# Networks' CPU inference, side by side ({platform.machine()}, {os.cpu_count()} cores, "
             f"{args.threads} threads)", "",
             "`python benchmarks/bench_runtimes.py`: ms, median of 15 calls; in brackets the largest difference of "
             "any output from plain torch; × the speed-up over plain torch, same run. OpenVINO int8: MEC-Net as the "
             "pipeline runs it (the detector stays fp32).", "",
             "| case | " + " | ".join(names) + " |", "|" + "---|" * (len(names) + 1)]
    for r in rows:
        base = r["torch"][0]
        lines.append(f"| {r['case']} | " + " | ".join(
            f"{r[n][0]:.1f} ({r[n][1]:.0e}) ×{base / r[n][0]:.2f}" if n in r else "—" for n in names) + " |")
    atomic_write_text(Path(args.out), "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
