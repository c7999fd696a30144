"""kill -9 at random times: ``synth``, ``evaluate`` and ``train`` resume to the output of an uninterrupted run,
leave no orphan process and no leftover files.

    python benchmarks/bench_kill.py [--kills 20] [--commands synth,evaluate,train] [--seed 0] [--out DIR]

Per command: one uninterrupted run gives the reference output and its wall time T. Then, ``--kills`` times: the same
command line in a fresh folder, SIGKILL to the command's process (not its group: its workers must notice their parent
is gone) after a time drawn uniformly in [0.1 T, 0.9 T], then a look for live processes that carry the trial's mark in
their environment (orphans, 30 s allowed), then the same command line again to the end (train: with ``--resume`` once
it wrote a checkpoint) and a comparison with the reference (synth: every file's bytes, timings aside; evaluate: the
CSV tables, timings aside; train: every tensor of the final checkpoint), then a look for leftovers beside the output
(partial folders, locks, temporary files).
Written atomically to ``<out>/kill.md`` and ``kill.json``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = ("synth", "evaluate", "train")


def _argv(command: str, out: Path, data: Path) -> list[str]:
    cli = [sys.executable, "-m", "activepose.cli"]
    if command == "synth":
        return [*cli, "synth", "--part", "zigzag", "--out", str(out), "--scenes", "12", "--views", "3", "--width",
                "320", "--height", "240", "--parts", "3-5", "--seed", "11", "--workers", "2", "--quiet"]
    if command == "evaluate":
        return [*cli, "evaluate", "--dataset", str(data), "--out", str(out), "--measurements", "simulated",
                "--view-counts", "2,4", "--policies", "random,nbv", "--max-views", "4", "--seeds", "1"]
    return [*cli, "train", "--data", str(data), "--out", str(out), "--net", "mecnet", "--max-steps", "30",
            "--mecnet-batch", "4", "--threads", "1", "--checkpoint-every", "1", "--quiet"]


def fingerprint(command: str, out: Path) -> dict[str, str]:
    """What must be the same after a resume: file → digest."""
    if command == "synth":
        files = [p for p in sorted(out.rglob("*")) if p.is_file() and p.name != "dataset_info.json"]
        got = {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest() for p in files}
        info = json.loads((out / "dataset_info.json").read_text())
        info.pop("summary")  # its timings
        got["dataset_info.json"] = hashlib.sha256(json.dumps(info, sort_keys=True).encode()).hexdigest()
        return got
    if command == "evaluate":
        got = {}
        for p in sorted(out.glob("*.csv")):
            rows = [line.split(",") for line in p.read_text().splitlines()]
            drop = {i for i, name in enumerate(rows[0]) if "seconds" in name} if rows else set()
            kept = "\n".join(",".join(v for i, v in enumerate(r) if i not in drop) for r in rows)
            got[p.name] = hashlib.sha256(kept.encode()).hexdigest()
        return got
    import torch

    from activepose.nn.checkpoint import load_file

    got = {}
    for p in sorted(out.glob("*.pt")):
        state = load_file(p)["state"]
        h = hashlib.sha256()
        for k in sorted(state):
            h.update(k.encode())
            h.update(state[k].detach().to(torch.float64).numpy().tobytes())
        got[p.name] = h.hexdigest()
    return got


def leftovers(folder: Path, out: Path) -> list[str]:
    """Files or folders beside or in ``out`` that a finished run does not leave: partial folders, locks,
    temporary files."""
    found = [p for p in folder.iterdir() if p != out and p.name.startswith(f".{out.name}")]
    if out.exists():
        found += [p for p in out.rglob("*") if p.name.endswith((".tmp", ".part", ".lock")) or ".partial" in p.name]
    return sorted(str(p.relative_to(folder)) for p in found)


def marked(mark: str) -> list[str]:
    """Command lines of the live processes whose environment holds ``mark``."""
    found = []
    for p in Path("/proc").iterdir():
        try:
            if p.name.isdigit() and mark.encode() in (p / "environ").read_bytes():
                if (p / "stat").read_text().rsplit(")", 1)[1].split()[0] not in ("Z", "X"):
                    found.append((p / "cmdline").read_bytes().replace(b"\0", b" ").decode()[:120])
        except OSError:
            continue
    return found


def _run(argv: list[str], mark: str, timeout: float = 900) -> float:
    t0 = time.perf_counter()
    subprocess.run(argv, env={**os.environ, "ACTIVEPOSE_TEST_MARK": mark}, check=True, timeout=timeout,
                   stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    return time.perf_counter() - t0


def trial(command: str, work: Path, data: Path, reference: dict, wall: float, rng) -> dict:
    folder = Path(tempfile.mkdtemp(dir=work, prefix=f"{command}-"))
    out = folder / "out"
    argv = _argv(command, out, data)
    mark = f"kill-{command}-{folder.name}-{time.monotonic_ns()}"
    delay = float(rng.uniform(0.1, 0.9) * wall)
    proc = subprocess.Popen(argv, env={**os.environ, "ACTIVEPOSE_TEST_MARK": mark}, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    time.sleep(delay)
    finished = proc.poll() is not None
    if not finished:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    deadline = time.monotonic() + 30
    while marked(mark) and time.monotonic() < deadline:
        time.sleep(0.2)
    orphans = marked(mark)
    for line in orphans:  # do not let them disturb the next trials
        subprocess.run(["pkill", "-9", "-f", line.split()[-1]], check=False)
    if command == "train" and not finished and any(out.glob("*.pt")):  # killed before its first checkpoint:
        argv = [*argv, "--resume"]                                     # a fresh start (--resume refuses)
    try:
        if not (command == "synth" and out.exists()):  # killed after its rename: the dataset is whole (a rerun
            _run(argv, mark + "-resume")                # would refuse to replace it)
        same = fingerprint(command, out) == reference
        error = ""
    except subprocess.CalledProcessError as e:
        same, error = False, e.stderr.decode(errors="replace").strip().splitlines()[-1:] or [""]
        error = error[0][:200]
    return {"command": command, "delay_s": round(delay, 2), "killed": not finished, "orphans": len(orphans),
            "identical": bool(same), "leftovers": leftovers(folder, out), "error": error}


def _data(work: Path) -> Path:
    """A small dataset for evaluate and train (the built-in part, 640×480 as the shipped detector reads)."""
    from activepose.objects import builtin_part
    from activepose.synth import SynthConfig, generate_dataset

    data = work / "data"
    cfg = SynthConfig(scenes=3, views=4, width=640, height=480, parts=(4, 6), seed=21, material="matte")
    generate_dataset(builtin_part("zigzag"), data, cfg, workers=1, progress=False)
    return data


def _table(rows: list[dict], args, walls: dict) -> str:
    lines = ["# kill -9 and resume", "",
             f"`python benchmarks/bench_kill.py --kills {args.kills} --seed {args.seed}` on {platform.platform()}, "
             f"{os.cpu_count()} CPUs. Each trial kills the command's process at a random time in [0.1, 0.9] × the "
             "uninterrupted run's wall time, then runs the same command line again (train: with --resume once a "
             "checkpoint was written). "
             "Target: every trial identical, 0 orphans, 0 leftovers.", "",
             "| command | uninterrupted (s) | trials | killed | identical | orphans | with leftovers |",
             "|---|---|---|---|---|---|---|"]
    for c in COMMANDS:
        rs = [r for r in rows if r["command"] == c]
        if rs:
            lines.append(f"| {c} | {walls[c]:.1f} | {len(rs)} | {sum(r['killed'] for r in rs)} | "
                         f"{sum(r['identical'] for r in rs)} | {sum(r['orphans'] for r in rs)} | "
                         f"{sum(bool(r['leftovers']) for r in rs)} |")
    bad = [r for r in rows if not r["identical"] or r["orphans"] or r["leftovers"]]
    if bad:
        lines += ["", "| command | delay (s) | identical | orphans | leftovers | error |", "|---|---|---|---|---|---|"]
        lines += [f"| {r['command']} | {r['delay_s']} | {r['identical']} | {r['orphans']} | "
                  f"{', '.join(r['leftovers'])[:80]} | {r['error']} |" for r in bad]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from activepose.io import atomic_write_text

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--kills", type=int, default=20)
    p.add_argument("--commands", default=",".join(COMMANDS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"), help="folder of <name>.md and .json")
    p.add_argument("--name", default="kill")
    args = p.parse_args(argv)
    commands = [c for c in args.commands.split(",") if c]
    if unknown := [c for c in commands if c not in COMMANDS]:
        raise SystemExit(f"unknown commands {unknown}; choose from {', '.join(COMMANDS)}")
    rng = np.random.default_rng(args.seed)
    rows, walls = [], {}
    with tempfile.TemporaryDirectory(prefix="kill-") as tmp:
        work = Path(tmp)
        data = _data(work)
        for c in commands:
            ref = work / f"{c}-reference" / "out"
            ref.parent.mkdir()
            walls[c] = _run(_argv(c, ref, data), f"kill-{c}-reference")
            reference = fingerprint(c, ref)
            for k in range(args.kills):
                rows.append(trial(c, work, data, reference, walls[c], rng))
                r = rows[-1]
                print(f"{c} {k + 1}/{args.kills}: killed at {r['delay_s']} s, identical {r['identical']}, "
                      f"orphans {r['orphans']}, leftovers {len(r['leftovers'])} {r['error']}", flush=True)
    out = Path(args.out)
    atomic_write_text(out / f"{args.name}.md", _table(rows, args, walls))
    atomic_write_text(out / f"{args.name}.json", json.dumps({"rows": rows, "walls_s": walls}, indent=1))
    print(_table(rows, args, walls))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
