"""Headline benchmarks, each rebuilt by one command from its manifest ``benchmarks/manifests/NAME.toml``.

    python benchmarks/run.py --list                 # the manifests
    python benchmarks/run.py builtin16              # measure; write benchmarks/results/builtin16.md and .json
    python benchmarks/run.py builtin16 --check      # ... then exit 1 if a metric is outside its tolerance
    python benchmarks/run.py builtin16 --rewrite    # the .md again from the .json, without measuring
    python benchmarks/run.py builtin16 --import OLD.json --label LABEL   # rows of an earlier run, as the result
    python benchmarks/run.py --docs                 # docs/results.md from the results of every manifest

A manifest of kind ``parts`` names the data (parts, bins, seeds, weights), the measurements (fixed view
counts, 2 + 2 policies) and the pipeline's settings: its ``[pipeline]`` table is read with
:func:`activepose.config.from_dict` over ``PipelineConfig()``, so it states only what differs from the
defaults (NBV's measurement model too: ``[pipeline.information]``). The measuring is
``bench_parts.measure_part``. A manifest of kind ``script`` runs an existing ``benchmarks/bench_*.py`` with its
``args`` and keeps what it writes. ``[expected]``: metric = [value %, tolerance in points], checked by
``--check``.

Each result holds the metrics, the resolved config, the weights' sha256 (first 12 hex digits), the seeds,
the machine (platform, CPU count, torch threads), the git commit and the wall time.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))  # bench_parts, beside this file

import bench_parts  # noqa: E402

from activepose.cache import cache_dir  # noqa: E402
from activepose.config import ConfigError, from_dict, to_dict  # noqa: E402
from activepose.evaluate import bootstrap_difference, bootstrap_mean_rate, bootstrap_rate  # noqa: E402
from activepose.io import atomic_write_bytes, atomic_write_text  # noqa: E402
from activepose.nbv import POLICIES  # noqa: E402
from activepose.pipeline import PipelineConfig, paired_counts, scene_counts  # noqa: E402

MANIFESTS = HERE / "manifests"
RESULTS = HERE / "results"
DOCS = ROOT / "docs" / "results.md"
KINDS = ("parts", "script")
_TOP_KEYS = {"description", "kind", "data", "evaluation", "pipeline", "expected", "script", "args", "out"}


class ManifestError(ValueError):
    """A manifest that cannot be run: unknown key, wrong type, missing file."""


@dataclass(frozen=True)
class Data:
    """What a ``parts`` manifest measures on."""

    parts: tuple[str, ...] = ()
    """Part names (``bench_parts.available_parts``: the built-in parts and the shared CAD parts present)."""
    scenes: int = 16
    """Held-out bins per seed."""
    seeds: tuple[int, ...] = (901,)
    """Dataset seeds (never a training seed); the bins of several seeds are pooled per part."""
    weights: str = ""
    """Weights file: empty for what the pipeline loads for each part, ``cache:SUB/PATH`` under the activepose cache
    folder, else a path (relative: to the repository)."""
    measurements: Literal["learned", "simulated"] = "learned"
    """``learned``: the front end on the rendered views; ``simulated``: ground truth with the noise model."""


@dataclass(frozen=True)
class Evaluation:
    """What is measured per bin."""

    view_counts: tuple[int, ...] = (4, 8)
    """Fixed view counts (views spread over the view list)."""
    policies: tuple[str, ...] = ("nbv-occlusion", "random")
    """Policies of the 2 + 2 comparison (two initial views, two chosen)."""


@dataclass(frozen=True)
class Manifest:
    """One benchmark as its TOML file states it."""

    name: str
    """The file's stem: the result is ``benchmarks/results/<name>.md`` and ``.json``."""
    path: Path
    """The manifest file."""
    kind: str
    """``parts`` or ``script``."""
    description: str = ""
    """One line: what it measures."""
    data: Data = field(default_factory=Data)
    """Parts, bins, seeds, weights (``parts``)."""
    evaluation: Evaluation = field(default_factory=Evaluation)
    """View counts and policies (``parts``)."""
    pipeline: object = None
    """The resolved ``PipelineConfig`` (``parts``)."""
    expected: dict = field(default_factory=dict)
    """Metric name -> (value %, tolerance in points)."""
    script: str = ""
    """``bench_*.py`` beside this file (``script``)."""
    args: tuple[str, ...] = ()
    """Its arguments (``script``), ``--out`` aside: the runner gives it a folder of its own."""
    out: Literal["file", "dir"] = "file"
    """How the script takes ``--out``: the markdown file, or a folder (with ``--name``)."""


def list_manifests(folder: Path = MANIFESTS) -> list[Path]:
    return sorted(Path(folder).glob("*.toml"))


def load_manifest(path: Path) -> Manifest:
    """The manifest at ``path``, every table checked (errors name the file and the key) before any work."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ManifestError(f"{path}: manifest not found") from None
    except tomllib.TOMLDecodeError as e:
        raise ManifestError(f"{path}: not valid TOML ({e})") from None
    unknown = sorted(set(raw) - _TOP_KEYS)
    if unknown:
        raise ManifestError(f"{path}: unknown key '{unknown[0]}' (keys: {', '.join(sorted(_TOP_KEYS))})")
    kind = raw.get("kind")
    if kind not in KINDS:
        raise ManifestError(f"{path}: 'kind' must be one of {', '.join(KINDS)}, got {kind!r}")
    src = str(path)
    try:
        expected = _expected(raw.get("expected", {}), src)
        if kind == "script":
            extra = sorted({"data", "evaluation", "pipeline"} & set(raw))
            if extra:
                raise ManifestError(f"{path}: '{extra[0]}' is not a key of a script manifest")
            script = raw.get("script")
            if not isinstance(script, str) or not (HERE / script).is_file():
                raise ManifestError(f"{path}: 'script' must name a file in {HERE}, got {script!r}")
            args = raw.get("args", [])
            if not isinstance(args, list) or not all(isinstance(a, str) for a in args):
                raise ManifestError(f"{path}: 'args' must be a list of strings")
            out = raw.get("out", "file")
            if out not in ("file", "dir"):
                raise ManifestError(f"{path}: 'out' must be 'file' or 'dir', got {out!r}")
            return Manifest(path.stem, path, kind, str(raw.get("description", "")), expected=expected,
                            script=script, args=tuple(args), out=out)
        extra = sorted({"script", "args", "out"} & set(raw))
        if extra:
            raise ManifestError(f"{path}: '{extra[0]}' is not a key of a parts manifest")
        data = from_dict(Data, _table(raw, "data", src), source=f"{src} [data]")
        evaluation = from_dict(Evaluation, _table(raw, "evaluation", src), source=f"{src} [evaluation]")
        pipeline = from_dict(PipelineConfig, _table(raw, "pipeline", src), source=f"{src} [pipeline]")
    except ConfigError as e:
        raise ManifestError(str(e)) from None
    if not data.parts or not data.seeds or data.scenes < 1:
        raise ManifestError(f"{path}: [data] needs parts, seeds and scenes ≥ 1")
    unknown = [p for p in evaluation.policies if p not in POLICIES]
    if unknown or any(n < 1 for n in evaluation.view_counts):
        raise ManifestError(f"{path}: [evaluation] policies must be among {', '.join(POLICIES)} (got {unknown}) "
                            "and view counts ≥ 1")
    return Manifest(path.stem, path, kind, str(raw.get("description", "")), data, evaluation, pipeline, expected)


def _table(raw: dict, key: str, src: str) -> dict:
    value = raw.get(key, {})
    if not isinstance(value, dict):
        raise ManifestError(f"{src}: '{key}' must be a table")
    return value


def _expected(table, src: str) -> dict[str, tuple[float, float]]:
    if not isinstance(table, dict):
        raise ManifestError(f"{src}: 'expected' must be a table")
    out = {}
    for key, value in table.items():
        ok = (isinstance(value, list) and len(value) == 2
              and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value) and value[1] >= 0)
        if not ok:
            raise ManifestError(f"{src}: 'expected.{key}' must be [value, tolerance ≥ 0], got {value!r}")
        out[key] = (float(value[0]), float(value[1]))
    return out


# --------------------------------------------------------------------------------------------------- provenance


def sha12(path: Path) -> str:
    """The first 12 hex digits of the file's sha256."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:12]


def git_commit(path: Path = ROOT) -> str:
    """HEAD's commit (``+dirty`` when tracked files differ from it), or ``""`` outside a repository."""
    try:
        head = subprocess.run(["git", "-C", str(path), "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(path), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""
    return head + ("+dirty" if dirty else "")


def file_commit(path: Path) -> tuple[str, str]:
    """The last commit that changed ``path`` and its date (``YYYY-MM-DD``); ``("", "")`` if untracked."""
    try:
        out = subprocess.run(["git", "-C", str(ROOT), "log", "-1", "--format=%H %cs", "--", str(path)],
                             capture_output=True, text=True, check=True).stdout.split()
    except (OSError, subprocess.CalledProcessError):
        return "", ""
    return (out[0], out[1]) if len(out) == 2 else ("", "")


def machine_info(threads: int | None = None, torch_default: bool = True) -> dict:
    """Platform, CPU count, torch threads (``threads``, else torch's default unless ``torch_default`` is off: a
    script sets its own) and Python."""
    if threads is None and torch_default:
        try:
            import torch

            threads = torch.get_num_threads()
        except ImportError:
            threads = None
    return {"platform": platform.platform(), "processor": platform.machine(), "node": platform.node(),
            "cpus": os.cpu_count(), "torch_threads": threads, "python": platform.python_version()}


def _now() -> str:
    return time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())


def resolve_weights(m: Manifest, part: str) -> Path:
    """The weights file of ``part`` under ``m`` (checked to exist: a missing file ends the run before any work)."""
    from activepose.net.checkpoint import default_weights

    w = m.data.weights
    if not w:
        path = Path(default_weights(part))
    elif w.startswith("cache:"):
        path = cache_dir() / w[len("cache:"):]
    else:
        path = Path(w) if Path(w).is_absolute() else ROOT / w
    if not path.is_file():
        raise ManifestError(f"{m.path}: weights of {part} not found: {path} (data.weights = {w!r}); train them "
                            "(see benchmarks/train_cad.sh) or copy them there")
    return path


# ------------------------------------------------------------------------------------------------------ metrics


def part_metrics(rows: list[dict], view_counts, policies) -> dict[str, dict]:
    """Per part (its seeds' bins pooled) and their mean: ``<part>.<metric>`` -> value, 95 % interval (in %) and
    bins. Metrics: ``add_<n>`` (ADD*) and ``strict_<n>`` ((5 mm, 10°)) at each fixed view count, ``add_<policy>``
    and ``strict_<policy>`` at the 2 + 2 runs' last view, ``add_<a>-<b>`` the first policy's lead over each other
    one in points (bins paired)."""
    def cell(iv, bins, difference=False):
        return {"value": round(100 * iv.estimate, 2), "low": round(100 * iv.low, 2), "high": round(100 * iv.high, 2),
                "bins": bins, **({"difference": True} if difference else {})}

    wanted = [("fixed", n, f"{m}_{n}", m) for n in view_counts for m in ("add", "strict")]
    wanted += [(p, bench_parts.MAX_VIEWS, f"{m}_{p}", m) for p in policies for m in ("add", "strict")]
    versus = [(policies[0], b) for b in policies[1:]]  # the first policy against each other one, paired per bin
    out: dict[str, dict] = {}
    groups: dict[str, list] = {}
    for part in dict.fromkeys(r["part"] for r in rows):
        recs = bench_parts.pooled_records([r for r in rows if r["part"] == part])
        for mode, n, key, metric in wanted:
            _, s, t = scene_counts(recs, mode, n, metric)
            if t.sum() > 0:
                out[f"{part}.{key}"] = cell(bootstrap_rate(s, t), len(t))
                groups.setdefault(key, []).append((s, t))
        for a, b in versus:
            for metric in ("add", "strict"):
                counts = paired_counts(recs, a, b, bench_parts.MAX_VIEWS, metric)
                if counts[1].sum() > 0 and counts[3].sum() > 0:
                    key = f"{metric}_{a}-{b}"
                    out[f"{part}.{key}"] = cell(bootstrap_difference(*counts), len(counts[1]), True)
                    groups.setdefault(key, []).append(counts)
    n_parts = len({r["part"] for r in rows})
    for key, g in groups.items():
        if n_parts > 1 and len(g) == n_parts:
            out[f"mean.{key}"] = cell(bootstrap_mean_rate(g), sum(len(c[1]) for c in g), len(g[0]) == 4)
    return out


def check(result: dict, expected: dict[str, tuple[float, float]]) -> list[str]:
    """One line per expected metric outside its tolerance (or missing from ``result``)."""
    bad = []
    for key, (value, tol) in expected.items():
        got = _lookup(result.get("metrics", {}), key)
        if got is None:
            bad.append(f"{key}: not in the result")
        elif abs(got - value) > tol + 1e-9:
            bad.append(f"{key}: {got:.2f}, expected {value:.2f} ± {tol:.2f}")
    return bad


def _lookup(metrics: dict, key: str):
    if key in metrics:
        v = metrics[key]
        return v["value"] if isinstance(v, dict) and "value" in v else v
    node = metrics  # a dotted path into a script's JSON output
    for k in key.split("."):
        if not isinstance(node, dict) or k not in node:
            return None
        node = node[k]
    return node if isinstance(node, int | float) and not isinstance(node, bool) else None


def expected_table(result: dict) -> str:
    """An ``[expected]`` table of a ``parts`` result: each metric at its value, with the 95 % interval's larger
    half-width as tolerance (a re-run within it agrees with this one), at least half a point (an interval of a
    rate at 100 % has no width)."""
    lines = ["[expected]  # metric = [value %, tolerance in points]: the 95 % interval's larger half-width"]
    for key, v in result["metrics"].items():
        tol = max(v["value"] - v["low"], v["high"] - v["value"], 0.5)
        lines.append(f'"{key}" = [{v["value"]:.2f}, {math.ceil(10 * tol) / 10:.1f}]')
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------------ running


def command_of(m: Manifest, default_dir: Path = MANIFESTS) -> str:
    where = "" if m.path.parent.resolve() == Path(default_dir).resolve() else f" --manifests {m.path.parent}"
    return f"python benchmarks/run.py{where} {m.name}"


def run_parts(m: Manifest, measure=None, save=None) -> dict:
    """Measure a ``parts`` manifest (``measure``: ``bench_parts.measure_part`` unless given) -> the result;
    ``save(result)`` after each row too (marked ``partial``), so that an interrupted run keeps what it measured."""
    measure = measure or bench_parts.measure_part
    available = bench_parts.available_parts()
    unknown = [p for p in m.data.parts if p not in available]
    if unknown:
        raise ManifestError(f"{m.path}: unknown parts {unknown} (available: {', '.join(available)})")
    learned = m.data.measurements == "learned"
    weights = {p: resolve_weights(m, p) for p in m.data.parts} if learned else {}
    hashes = {p: {"file": _rel(w), "sha256": sha12(w)} for p, w in weights.items()}
    t0 = time.perf_counter()
    rows = []
    for part in m.data.parts:
        model = available[part]()
        for seed in m.data.seeds:
            row = measure(model, str(weights[part]) if learned else None, m.data.scenes, seed, m.pipeline,
                          tuple(m.evaluation.policies), tuple(m.evaluation.view_counts), m.data.measurements)
            row["command"] = command_of(m)
            rows.append(row)
            if save and len(rows) < len(m.data.parts) * len(m.data.seeds):
                save(_parts_result(m, rows, hashes, time.perf_counter() - t0, partial=True))
    return _parts_result(m, rows, hashes, time.perf_counter() - t0)


def _parts_result(m: Manifest, rows: list[dict], weights: dict, wall: float, partial: bool = False) -> dict:
    return {
        "name": m.name, "kind": m.kind, "description": m.description, "manifest": _rel(m.path),
        "command": command_of(m), "date": _now(), "commit": git_commit(), "machine": machine_info(m.pipeline.threads),
        "wall_s": round(wall, 1), "seeds": list(m.data.seeds), "scenes": m.data.scenes,
        "measurements": m.data.measurements, "weights": weights,
        "config": {"pipeline": to_dict(m.pipeline), "evaluation": dataclasses.asdict(m.evaluation)},
        "metrics": part_metrics(rows, m.evaluation.view_counts, m.evaluation.policies),
        "imported": None, "partial": partial,
        "rows": list(rows),
    }


def import_rows(m: Manifest, files: list[Path], label: str, commit: str = "") -> dict:
    """The result of ``m`` from the rows of earlier ``bench_parts`` runs: those of ``files`` whose label contains
    ``label``, of the manifest's parts, seeds and bins. Rows of one (part, seed) from several files (fixed views
    in one, policies in another) are merged, the first file's records of a mode kept. A file outside git is
    dated by its modification time, with ``commit`` (the code that made it) when given."""
    merged: dict[tuple, dict] = {}
    sources = []
    for f in files:
        f = Path(f)
        try:
            rows = json.loads(f.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ManifestError(f"--import {f}: cannot read its rows ({e})") from None
        tracked, date = file_commit(f)
        if not tracked:
            date = time.strftime("%Y-%m-%d", time.gmtime(f.stat().st_mtime))
        sources.append({"file": _rel(f), "commit": tracked or commit, "tracked": bool(tracked), "date": date})
        for r in rows:
            if (label not in r.get("weights", "") or r["part"] not in m.data.parts or r.get("seed") not in m.data.seeds
                    or r.get("scenes") != m.data.scenes):
                continue
            key = (r["part"], r["seed"])
            if key in merged and merged[key]["weights"] != r["weights"]:
                raise ManifestError(f"--import: two labels match {label!r} for {key}: {merged[key]['weights']!r}, "
                                    f"{r['weights']!r}")
            if key in merged:  # the runs' other modes join it (a mode the row has already keeps its records)
                old = merged[key]
                have = {x["mode"] for x in old.get("records", [])}
                old["records"] = old.get("records", []) + [x for x in r.get("records", []) if x["mode"] not in have]
                old.update({k: v for k, v in r.items() if k not in old and k != "records"})
                old["command"] = f"{old.get('command', '?')}; {r.get('command', '?')}"
            else:
                merged[key] = dict(r)
    if not merged:
        raise ManifestError(f"--import: no rows labelled {label!r} of {', '.join(m.data.parts)} in "
                            f"{', '.join(map(str, files))}")
    order = {p: i for i, p in enumerate(m.data.parts)}
    rows = sorted(merged.values(), key=lambda r: (order[r["part"]], m.data.seeds.index(r["seed"])))
    weights = {}
    for part in dict.fromkeys(r["part"] for r in rows):
        try:
            w = resolve_weights(m, part)
            weights[part] = {"file": _rel(w), "sha256": sha12(w)}
        except ManifestError:
            weights[part] = {"file": m.data.weights or "?", "sha256": "missing"}
    dates = sorted(s["date"] for s in sources if s["date"])
    commits = [s["commit"] for s in sources if s["commit"]]
    return {
        "name": m.name, "kind": m.kind, "description": m.description, "manifest": _rel(m.path),
        "command": command_of(m), "date": dates[-1] if dates else "", "commit": commits[-1] if commits else "",
        "machine": None, "wall_s": round(sum(r.get("wall_s", 0.0) + r.get("setup_s", 0.0) for r in rows), 1),
        "seeds": sorted({r["seed"] for r in rows}, key=m.data.seeds.index), "scenes": m.data.scenes,
        "measurements": m.data.measurements, "weights": weights,
        "config": {"pipeline": to_dict(m.pipeline), "evaluation": dataclasses.asdict(m.evaluation)},
        "metrics": part_metrics(rows, m.evaluation.view_counts, m.evaluation.policies),
        "imported": {"label": label, "sources": sources,
                     "commands": list(dict.fromkeys(r.get("command", "?") for r in rows))},
        "rows": rows,
    }


def run_script(m: Manifest) -> tuple[dict, dict[str, bytes]]:
    """Run a ``script`` manifest's benchmark in a folder of its own -> the result and the files it wrote."""
    with tempfile.TemporaryDirectory(prefix=f"bench_{m.name}_") as tmp:
        out = Path(tmp)
        target = ["--out", str(out / f"{m.name}.md")] if m.out == "file" else ["--out", str(out), "--name", m.name]
        cmd = [sys.executable, str(HERE / m.script), *m.args, *target]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, cwd=ROOT)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise SystemExit(f"{m.name}: {m.script} exited with {proc.returncode}")
        files = {p.name: p.read_bytes() for p in sorted(out.iterdir()) if p.is_file()}
    md = files.pop(f"{m.name}.md", b"").decode()
    if not md:
        raise SystemExit(f"{m.name}: {m.script} wrote no {m.name}.md")
    output = json.loads(files.pop(f"{m.name}.json").decode()) if f"{m.name}.json" in files else None
    result = {
        "name": m.name, "kind": m.kind, "description": m.description, "manifest": _rel(m.path),
        "command": command_of(m), "script": " ".join(["python", f"benchmarks/{m.script}", *m.args]),
        "date": _now(), "commit": git_commit(), "machine": machine_info(torch_default=False), "wall_s": round(wall, 1),
        "metrics": output, "imported": None, "report": md,
    }
    return result, files


# ------------------------------------------------------------------------------------------------------ writing


def summary_table(result: dict) -> list[str]:
    """The headline table of a ``parts`` result: per part (and their mean), bins and each metric with its 95 %
    interval."""
    metrics = result["metrics"]
    ev = result["config"]["evaluation"]
    cols = [c for n in ev["view_counts"] for c in ((f"add_{n}", f"ADD* {n} v"), (f"strict_{n}", f"5/10 {n} v"))]
    cols += [c for p in ev["policies"] for c in ((f"add_{p}", f"2+2 {p} ADD*"), (f"strict_{p}", f"2+2 {p} 5/10"))]
    first = ev["policies"][:1]
    cols += [c for a in first for b in ev["policies"][1:]
             for c in ((f"add_{a}-{b}", f"{a} − {b} ADD* (points)"), (f"strict_{a}-{b}", f"{a} − {b} 5/10 (points)"))]
    names = list(dict.fromkeys(k.split(".", 1)[0] for k in metrics))
    names = [n for n in names if n != "mean"] + (["mean"] if "mean" in names else [])
    head = "| part | bins | " + " | ".join(h for _, h in cols) + " |"
    out = [head, "|" + "---|" * (len(cols) + 2)]
    for name in names:
        bins = max((v["bins"] for k, v in metrics.items() if k.startswith(name + ".")), default=0)
        cells = []
        for key, _ in cols:
            v = metrics.get(f"{name}.{key}")
            f = "+.1f" if v is not None and v.get("difference") else ".1f"
            cells.append("–" if v is None else f"{v['value']:{f}} [{v['low']:{f}}, {v['high']:{f}}]"
                         + ("" if v["bins"] == bins else f" ({v['bins']} bins)"))
        label = f"mean of {len(names) - 1} parts" if name == "mean" else name
        out.append(f"| {label} | {bins} | " + " | ".join(cells) + " |")
    return out


def provenance(result: dict) -> list[str]:
    """Bullet lines: the command, weights, commit, date, machine, wall time (and where an import came from)."""
    lines = [f"- command: `{result['command']}`"]
    if result.get("script"):
        lines.append(f"- runs: `{result['script']}`")
    if result.get("weights"):
        files = {}
        for w in result["weights"].values():
            files.setdefault((w["file"], w["sha256"]), None)
        lines.append("- weights: " + ", ".join(f"`{Path(f).name}` (sha256 `{h}`)" if h != "missing" else
                                               f"`{Path(f).name}` (not on the machine that wrote this: no hash)"
                                               for f, h in files))
    if result.get("seeds"):
        lines.append(f"- bins: {result['scenes']} per seed, seeds {', '.join(map(str, result['seeds']))}; "
                     f"{result.get('measurements', 'learned')} measurements")
    if result.get("config"):
        changes = bench_parts.config_changes(result["config"]["pipeline"], to_dict(PipelineConfig()))
        lines.append("- settings: " + (", ".join(f"`{c}`" for c in changes) if changes else "the defaults")
                     + " (the resolved config is in the JSON)")
    if result.get("partial"):
        done = ", ".join(dict.fromkeys(f"{r['part']} ({r['seed']})" for r in result["rows"]))
        lines.append(f"- **partial**: the run was stopped or is still running; measured so far: {done}")
    if not result.get("imported"):  # an import names the commit and date of each of its sources
        commit = result.get("commit") or "?"
        lines.append(f"- commit `{commit[:12]}{'+dirty' if commit.endswith('+dirty') else ''}`, "
                     f"{result.get('date', '?')}")
    mach = result.get("machine")
    if mach:
        threads = f"{mach['torch_threads']} torch threads" if mach.get("torch_threads") else "the script's threads"
        lines.append(f"- machine: {mach['platform']}, {mach['cpus']} CPUs, {threads}; "
                     f"wall time {result['wall_s']:.0f} s")
    imp = result.get("imported")
    if imp:
        src = "; ".join(f"`{s['file']}`" + ("" if s.get("tracked", True) else " (not in git)")
                        + (f" at commit `{s['commit'][:12]}`" if s.get("commit") else "")
                        + (f" of {s['date']}" if s.get("date") else "") for s in imp["sources"])
        lines.append(f"- **imported from an earlier run**, until it is re-run with the command above: the rows "
                     f"labelled “{imp['label']}” of {src} (files no longer in the tree are in git history)")
        lines += [f"  - made by `{c}`" for c in imp["commands"]]
    return lines


def write_result(result: dict, out: Path = RESULTS, files: dict[str, bytes] | None = None) -> Path:
    """``<out>/<name>.json`` and ``<name>.md`` (atomically), and any other files the benchmark wrote."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for name, data in (files or {}).items():
        atomic_write_bytes(out / name, data)
    atomic_write_text(out / f"{result['name']}.json", json.dumps(result, indent=1, ensure_ascii=False) + "\n")
    atomic_write_text(out / f"{result['name']}.md", result_markdown(result))
    return out / f"{result['name']}.md"


def result_markdown(result: dict) -> str:
    if result["kind"] == "script":
        body = result["report"].splitlines()
        title = body[0].lstrip("# ").strip() if body and body[0].startswith("# ") else result["name"]
        rest = body[1:] if body and body[0].startswith("# ") else body
        while rest and not rest[0].strip():
            rest = rest[1:]
        return "\n".join([f"# {title}", "", *provenance(result), "", *rest]).rstrip() + "\n"
    how = "\n".join([*provenance(result), "", "## Summary (%, 95 % interval over bins)", "", *summary_table(result),
                     "", "## Rows"])
    return bench_parts.report(result["rows"], how, title=f"{result['name']}: {result['description']}")


def docs_markdown(results_dir: Path = RESULTS, manifests: Path = MANIFESTS) -> str:
    """docs/results.md: one section per manifest, from its result in ``results_dir``."""
    lines = ["# Results", "",
             "Generated by `python benchmarks/run.py --docs` from `benchmarks/results/*.json`; do not edit it by hand. "
             "Each section is one manifest of `benchmarks/manifests/`, rebuilt by the command it names. Accuracies "
             "in %: ADD* (error below 10 % of the part's diameter) and 5/10 ((5 mm, 10°)), over the (view, part) "
             "pairs with the part visible > 75 %; intervals are 95 % over bins (bins resampled). 2 + 2: two initial "
             "views, then two chosen by the policy (Random: the mean of two draws per bin).", ""]
    loaded = [load_manifest(path) for path in list_manifests(manifests)]
    for m in sorted(loaded, key=lambda m: (m.kind != "parts", m.name)):  # the headline accuracy first
        lines += [f"## {m.name}: {m.description}", ""]
        store = Path(results_dir) / f"{m.name}.json"
        result = json.loads(store.read_text()) if store.is_file() else None
        if m.kind == "parts":
            if result is None:
                lines += [f"Not measured yet: `{command_of(m, manifests)}`.", ""]
                continue
            table = summary_table(result)
            gaps = result.get("imported") and any("| – |" in x for x in table)
            gaps = " (–: not in the imported rows)" if gaps else ""
            lines += [*provenance(result), "", *table, "",
                      f"Per-row tables, intervals and policy differences: `benchmarks/results/{m.name}.md`{gaps}.", ""]
            continue
        if result is not None and result.get("kind") == "script":
            body = result["report"].splitlines()
            lines += [*provenance(result), ""]
        else:
            md = Path(results_dir) / f"{m.name}.md"
            if not md.is_file():
                lines += [f"Not measured yet: `{command_of(m, manifests)}`.", ""]
                continue
            commit, date = file_commit(md)
            body = md.read_text().splitlines()
            lines += [f"- command: `{command_of(m, manifests)}`",
                      f"- **imported from an earlier run**: `benchmarks/results/{m.name}.md` as of commit "
                      f"`{commit[:12] or '?'}` ({date or '?'}), made by `benchmarks/{m.script}` directly "
                      "(its command is in its text); until it is re-run with the command above", ""]
        if body and body[0].startswith("# "):
            body = body[1:]
        while body and not body[0].strip():
            body = body[1:]
        # its pictures as docs/ sees them
        body = [re.sub(r"\]\((?![a-z]+:|/)([^)]+\.png)\)", r"](../benchmarks/results/\1)", x) for x in body]
        lines += [_demote(x) for x in body] + [""]
    return "\n".join(lines).rstrip() + "\n"


def _demote(line: str) -> str:
    """A heading of a benchmark's own markdown, below the section's (level 3 or deeper)."""
    level = len(line) - len(line.lstrip("#"))
    if not level or not line[level:].startswith(" "):
        return line
    return "#" * max(level + 1, 3) + line[level:]


def _rel(path) -> str:
    path = Path(path).resolve()
    try:
        return str(path.relative_to(ROOT))
    except ValueError:
        return str(path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("name", nargs="?", help="the manifest's name (benchmarks/manifests/NAME.toml)")
    ap.add_argument("--list", action="store_true", help="list the manifests")
    ap.add_argument("--check", action="store_true", help="exit 1 if a metric is outside the manifest's tolerance")
    ap.add_argument("--rewrite", action="store_true", help="rewrite NAME.md from NAME.json without measuring")
    ap.add_argument("--import", dest="import_", nargs="+", type=Path, metavar="ROWS.json",
                    help="make the result from the rows of earlier bench_parts runs (with --label), without measuring")
    ap.add_argument("--label", help="with --import: the rows whose label contains this")
    ap.add_argument("--commit", default="", help="with --import: the commit that made the files outside git")
    ap.add_argument("--expected", action="store_true", help="print an [expected] table of the stored result")
    ap.add_argument("--docs", action="store_true", help="write docs/results.md from the results")
    ap.add_argument("--manifests", type=Path, default=MANIFESTS, help="manifest folder")
    ap.add_argument("--out", type=Path, default=RESULTS, help="results folder")
    ap.add_argument("--docs-out", type=Path, default=DOCS, help="where --docs writes")
    args = ap.parse_args(argv)
    try:
        return _main(args)
    except ManifestError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


def _main(args) -> int:
    if args.list:
        for path in list_manifests(args.manifests):
            m = load_manifest(path)
            print(f"{m.name:12s} {m.kind:7s} {m.description}")
        return 0
    if args.docs:
        args.docs_out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.docs_out, docs_markdown(args.out, args.manifests))
        print(f"wrote {args.docs_out}")
        return 0
    if not args.name:
        raise ManifestError("name a manifest (--list lists them)")
    m = load_manifest(args.manifests / f"{args.name}.toml")
    store = args.out / f"{m.name}.json"
    if args.import_:
        if m.kind != "parts" or not args.label:
            raise ManifestError("--import needs a parts manifest and --label")
        result = import_rows(m, args.import_, args.label, args.commit)
        write_result(result, args.out)
    elif args.rewrite or args.expected:
        if not store.is_file():
            raise ManifestError(f"{store}: no result yet (python benchmarks/run.py {m.name})")
        result = json.loads(store.read_text())
        if not isinstance(result, dict) or result.get("name") != m.name or "kind" not in result:
            raise ManifestError(f"{store}: not written by benchmarks/run.py (python benchmarks/run.py {m.name})")
        if args.rewrite:
            write_result(result, args.out)
        if args.expected:
            print(expected_table(result))
    elif m.kind == "parts":
        result = run_parts(m, save=lambda r: write_result(r, args.out))
        write_result(result, args.out)
    else:
        result, files = run_script(m)
        write_result(result, args.out, files)
    bad = check(result, m.expected)
    for line in bad:
        print(f"{m.name}: outside tolerance: {line}", file=sys.stderr)
    if m.expected and not bad:
        print(f"{m.name}: {len(m.expected)} expected metrics within tolerance")
    return 1 if args.check and bad else 0


if __name__ == "__main__":
    sys.exit(main())
