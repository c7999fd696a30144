"""Cost per call of ``OrientationMixture.add`` as measurements accumulate, against the bank-backed reference.

    python benchmarks/bench_mixture.py [--calls 2000] [--window 11] [--seed 0]

Two sequences of ``--calls`` measurements of one object (no symmetry), each from a random camera with a
random score in [0.5, 1]: *near-identical* (one pose, 1° of noise: one component that every call refits) and
*scattered* (uniformly random rotations: a few hundred components). Each call is fed to the fast
``OrientationMixture`` and to ``mixture._ReferenceMixture`` (the one-object ``MixtureBank``, as
``OrientationMixture`` was before) in one run: the fast path over the whole sequence, then the reference, then
the fast path again (its times are the two passes together, so that both implementations share the machine's
load; calls are not interleaved, which would let the reference's large arrays evict the fast path's).
Reported: the median ms per call over a window of ``--window`` calls around calls 10, 100, 1,000 and the
last, the first read after the last call (``components``: the fast path refits there what it moved by single
steps), and whether the two ended with the same components. One thread for numpy. Not run by CI.

Writes benchmarks/results/mixture.md (atomically).
"""

from __future__ import annotations

import os

# One core, one thread: set before numpy loads its thread pools.
for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from activepose.estimate import mixture  # noqa: E402
from activepose.geometry import se3, so3  # noqa: E402
from activepose.io import atomic_write_text  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
AT = (10, 100, 1000)


def sequence(kind: str, n: int, rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """``n`` calls ``(R_c_o (3, 3), T_w_c (4, 4), score)`` of one object."""
    if kind == "near-identical":
        R_w_o = so3.exp(np.radians(1.0) * rng.normal(size=(n, 3))) @ so3.random_rotation(rng)
    else:
        R_w_o = so3.random_rotation(rng, n)
    cams = so3.random_rotation(rng, n)
    T = se3.make_T(cams, rng.normal(size=(n, 3)))
    scores = rng.uniform(0.5, 1.0, n)
    return [(C.T @ R, T_k, float(s)) for R, C, T_k, s in zip(R_w_o, cams, T, scores, strict=True)]


def same_components(a, b) -> str:
    """Whether two mixtures hold the same components, and the largest differences of means and covariances."""
    ca, cb = a.components, b.components
    if [c.measurements for c in ca] != [c.measurements for c in cb]:
        return "**no** (members differ)"
    dR = max((float(so3.angle_between(x.R_w_o, y.R_w_o)) for x, y in zip(ca, cb, strict=True)), default=0.0)
    dC = max((float(np.abs(x.cov - y.cov).max() / np.abs(y.cov).max()) for x, y in zip(ca, cb, strict=True)),
             default=0.0)
    dw = max((abs(x.weight - y.weight) for x, y in zip(ca, cb, strict=True)), default=0.0)
    return f"yes (means {dR:.0e} rad, covariances {dC:.0e} rel., weights {dw:.0e})"


def window_median(ms: np.ndarray, call: int, window: int) -> float:
    """Median ms over ``window`` calls around call ``call`` (1-based), kept inside the run; ``ms (passes, calls)``."""
    lo = min(max(call - 1 - window // 2, 0), ms.shape[1] - window)
    return float(np.median(ms[:, lo: lo + window]))


def timed_run(mix, calls) -> np.ndarray:
    """ms of each ``mix.add`` over ``calls``, ``(len(calls),)``."""
    ms = np.empty(len(calls))
    for k, (R, T, s) in enumerate(calls):
        t0 = time.perf_counter()
        mix.add(R, T, s)
        ms[k] = 1e3 * (time.perf_counter() - t0)
    return ms


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--calls", type=int, default=2000)
    ap.add_argument("--window", type=int, default=11, help="calls per median (default 11)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "mixture.md")
    args = ap.parse_args()
    if args.calls < max(AT) + args.window:
        ap.error(f"--calls must be at least {max(AT) + args.window}")

    # Compile or load the kernels before any call is timed.
    warm = mixture.OrientationMixture(np.eye(3)[None])
    for R, T, s in sequence("scattered", 20, np.random.default_rng(1)):
        warm.add(R, T, s)

    t_start = time.perf_counter()
    at = (*AT, args.calls)
    rows, checks = [], []
    for kind in ("near-identical", "scattered"):
        calls = sequence(kind, args.calls, np.random.default_rng(args.seed))
        mixes = {"fast": mixture.OrientationMixture(np.eye(3)[None]),
                 "reference": mixture._ReferenceMixture(np.eye(3)[None])}
        ms = {"fast": [timed_run(mixes["fast"], calls)], "reference": [timed_run(mixes["reference"], calls)]}
        again = mixture.OrientationMixture(np.eye(3)[None])
        ms["fast"].append(timed_run(again, calls))
        read_ms = {}
        for name, mix in (("fast", again), ("reference", mixes["reference"])):
            t0 = time.perf_counter()
            mix.components  # noqa: B018 - the read is what is timed
            read_ms[name] = 1e3 * (time.perf_counter() - t0)
        ms = {name: np.stack(v) for name, v in ms.items()}
        med = {name: [window_median(v, c, args.window) for c in at] for name, v in ms.items()}
        n_comp = len(mixes["fast"].components)
        for name in mixes:
            m = med[name]
            rows.append(f"| {kind} | {name} | " + " | ".join(f"{x:.3f}" for x in m)
                        + f" | {m[-1] / m[0]:.1f}× | {read_ms[name]:.2f} | {n_comp} |")
        ratio = [r / f for r, f in zip(med["reference"], med["fast"], strict=True)]
        rows.append(f"| {kind} | reference / fast | " + " | ".join(f"{x:.0f}×" for x in ratio) + " | | | |")
        checks.append(f"* {kind}: same components at the end: {same_components(mixes['fast'], mixes['reference'])}.")
        print(rows[-3], rows[-2], rows[-1], checks[-1], sep="\n", file=sys.stderr)

    command = "python benchmarks/bench_mixture.py " + " ".join(sys.argv[1:])
    lines = [
        f"# OrientationMixture.add per call ({platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}, numpy {np.__version__}, {time.strftime('%Y-%m-%d')})",
        "",
        f"`{command.strip()}` — {time.perf_counter() - t_start:.0f} s in all.",
        "",
        f"Median ms per call over {args.window} calls around each call number, in one run: the fast path over the "
        "whole sequence, the reference (`mixture._ReferenceMixture`, the one-object `MixtureBank` that "
        "`OrientationMixture` used to be), then the fast path again (both of its passes in its medians); the first "
        "read: `components` once after the last call (the second fast pass's; the fast path refits there the "
        "components it moved by single Gauss-Newton steps). "
        "Near-identical: one pose with 1° of noise; scattered: uniformly random rotations; no symmetry, random "
        f"cameras, scores in [0.5, 1], seed {args.seed}. Other work ran on the machine: compare within a row and "
        "the ratios, not across runs.",
        "",
        "| sequence | implementation | " + " | ".join(f"call {c:,}" for c in at)
        + f" | {at[-1]:,} / 10 | first read ms | components |",
        "|---|---|" + "---|" * len(at) + "---|---|---|",
        *rows,
        "",
        *checks,
    ]
    text = "\n".join(lines) + "\n"
    atomic_write_text(args.out, text)
    print(text)


if __name__ == "__main__":
    main()
