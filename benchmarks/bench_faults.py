"""Bad input, generated: damaged datasets, meshes, weights and settings files, bad CLI arguments and bad live-API
calls, each classified by what activepose did with it.

    python benchmarks/bench_faults.py [--cases 10000] [--seed 0] [--targets dataset,mesh,...] [--out DIR]

Each case starts from one valid input (a small synthetic dataset, a built-in part's mesh in four formats, the
shipped weights, a full settings file, a valid command line, a valid view of the live API), damages one thing
(truncation, stray bytes, an empty or missing file, NaN or infinity, a wrong type, a wrong length, a missing or
misspelt key, a value out of range) and reads it the way the pipeline does. Outcomes:

* ``error``: an :class:`~activepose.InputError` or OS error naming the file or argument (CLI: exit 2, one line);
* ``warning``: accepted with a warning (logged by activepose, or in ``est.warnings``);
* ``correct``: accepted, and what was read equals what the undamaged input gives (the damage hit something unused);
* ``unnamed``: an error of the right type whose message does not name the file or argument;
* ``traceback``: any other exception (CLI: exit 1), i.e. a bug;
* ``wrong``: accepted silently with a result that differs from the undamaged input's.

The targets: 0 ``traceback``, 0 ``wrong``, 0 ``unnamed``. Written atomically to ``<out>/faults.md`` and
``faults.json`` (``--name``; each case that missed, with its damage, for a rerun). ``tests/test_faults.py`` runs
the same cases, fewer of them, drawn by hypothesis. ``python benchmarks/run.py faults`` runs it from its manifest.
"""

from __future__ import annotations

import argparse
import contextlib
import gzip
import io
import json
import logging
import math
import platform
import signal
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
OUTCOMES = ("error", "warning", "correct", "unnamed", "traceback", "wrong")
BAD = ("unnamed", "traceback", "wrong")
TARGETS = ("dataset", "mesh", "weights", "config", "cli", "live")
SHARE = {"dataset": 0.3, "mesh": 0.1, "weights": 0.06, "config": 0.3, "cli": 0.04, "live": 0.1}
"""Share of the cases per target; what the CLI's table (a few hundred distinct command lines) cannot fill goes to
the settings and dataset files."""


@dataclass(frozen=True)
class Case:
    """One damaged input: ``target``, the file or argument damaged (``where``) and the damage."""

    target: str
    where: str
    damage: str
    seed: int


@dataclass(frozen=True)
class Result:
    case: Case
    outcome: str
    detail: str = ""


class _Timeout(Exception):
    pass


# ---------------------------------------------------------------------- damage of bytes and JSON


BYTE_DAMAGES = {"truncate": 0.35, "stray-bytes": 0.3, "zero-block": 0.15, "empty": 0.1, "missing": 0.1}


def damage_bytes(data: bytes, rng: np.random.Generator, kinds=tuple(BYTE_DAMAGES)) -> tuple[bytes | None, str]:
    """Truncated, stray bytes, zeroed, empty or missing (``None``): what a failed copy or disk does to a file.

    ``kinds``: those that make the file invalid. Stray bytes in a file without a checksum (JPEG, STL, a mesh's
    numbers) give another valid file, which no reader can tell from the truth."""
    p = np.array([BYTE_DAMAGES[k] for k in kinds])
    kind = rng.choice(list(kinds), p=p / p.sum())
    n = len(data)
    if kind == "truncate":
        return data[: int(rng.integers(0, max(n, 1)))], "truncate"
    if kind == "stray-bytes":
        b = bytearray(data)
        for i in rng.integers(0, max(n, 1), size=int(rng.integers(1, 9))):
            b[int(i) % max(n, 1)] = int(rng.integers(0, 256))
        return bytes(b), "stray-bytes"
    if kind == "zero-block":
        a = int(rng.integers(0, max(n, 1)))
        return data[:a] + bytes(min(256, n - a)) + data[a + 256:], "zero-block"
    return (b"" if kind == "empty" else None), str(kind)


def _leaves(obj, path=()) -> Iterator[tuple]:
    """Paths of every value in a JSON tree (containers included)."""
    yield path
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _leaves(v, (*path, i))


def _get(obj, path):
    for k in path:
        obj = obj[k]
    return obj


JSON_DAMAGES = ("nan", "inf", "string", "null", "bool", "empty-list", "object", "drop", "shorten", "lengthen",
                "negative")
"""What a careless edit or a buggy exporter does to a JSON or TOML value. Values that are wrong but valid (a pose
moved, a number off) are not among them: no reader can tell them from the truth."""


def damage_json(obj, rng: np.random.Generator, kinds: Callable[[tuple, object], tuple[str, ...]] | None = None):
    """A copy of ``obj`` with one value damaged; returns (copy, description). ``kinds(path, value)``: the damages
    that make the value at ``path`` invalid (default: all that apply to its type)."""
    obj = json.loads(json.dumps(obj))
    paths = [p for p in _leaves(obj) if p]
    while True:
        path = paths[int(rng.integers(len(paths)))]
        parent, key = _get(obj, path[:-1]), path[-1]
        value = parent[key]
        allowed = [k for k in (JSON_DAMAGES if kinds is None else kinds(path, value)) if _applies(k, value)]
        if allowed:
            break
    kind = str(rng.choice(allowed))
    if kind == "drop":
        if isinstance(parent, dict):
            del parent[key]
        else:
            parent.pop(key)
    else:
        parent[key] = {
            "nan": lambda: math.nan, "inf": lambda: math.inf, "null": lambda: None, "bool": lambda: True,
            "string": lambda: "abc" if not isinstance(value, str) else 12, "empty-list": lambda: [],
            "object": lambda: {"x": 1}, "shorten": lambda: value[:-1], "lengthen": lambda: [*value, value[-1]],
            "negative": lambda: -abs(value) - 1,
        }[kind]()
    return obj, f"{kind} at {'/'.join(map(str, path))}"


def _applies(kind: str, value) -> bool:
    number = isinstance(value, int | float) and not isinstance(value, bool)
    if kind in ("shorten", "lengthen"):
        return isinstance(value, list) and len(value) > 0
    if kind == "negative":
        return number
    if kind == "bool":
        return not isinstance(value, bool)
    if kind in ("nan", "inf"):
        return not isinstance(value, bool | str)
    return True


def same(a, b) -> bool:
    """Deep equality of what readers return (arrays: exact or to 1e-12; NaN never equals)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        if a.shape != b.shape or a.dtype.kind != b.dtype.kind:
            return False
        if a.dtype.kind in "fc":
            return bool(np.allclose(a, b, rtol=1e-12, atol=1e-12))
        return bool(np.array_equal(a, b))
    if isinstance(a, float) and isinstance(b, float):
        return a == b or abs(a - b) <= 1e-12 * max(1.0, abs(a))
    return type(a) is type(b) and a == b


class _Warnings(logging.Handler):
    """Warnings activepose logged while a case ran."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.records: list[str] = []

    def emit(self, record):
        if record.name.startswith("activepose"):
            self.records.append(record.getMessage())


@contextlib.contextmanager
def _caught_warnings():
    h = _Warnings()
    log = logging.getLogger("activepose")
    level, propagate = log.level, log.propagate
    log.addHandler(h)
    log.setLevel(logging.WARNING)
    log.propagate = False  # thousands of expected warnings: counted, not printed
    try:
        yield h.records
    finally:
        log.removeHandler(h)
        log.setLevel(level)
        log.propagate = propagate


def classify(case: Case, read: Callable[[], object], expected, names: tuple[str, ...]) -> Result:
    """Run ``read`` and classify it against the undamaged input's ``expected`` result."""
    from activepose.errors import InputError

    with _caught_warnings() as warned:
        try:
            got = read()
        except (InputError, OSError) as e:
            msg = str(e)
            named = any(n in msg for n in names)
            return Result(case, "error" if named else "unnamed", f"{type(e).__name__}: {msg[:300]}")
        except Exception as e:  # noqa: BLE001 - a bug, which is what the suite looks for
            return Result(case, "traceback", f"{type(e).__name__}: {str(e)[:300]}")
    if same(got, expected):
        return Result(case, "correct")
    if warned:
        return Result(case, "warning", warned[0][:300])
    return Result(case, "wrong", "accepted, and the result differs from the undamaged input's")


# ---------------------------------------------------------------------- files: the fixtures


def _write(path: Path, data: bytes | None) -> None:
    if data is None:
        path.unlink(missing_ok=True)
    else:
        path.write_bytes(data)


@contextlib.contextmanager
def _damaged(path: Path, data: bytes | None):
    """``path`` holding ``data`` (``None``: missing) for the duration, then its own bytes again."""
    keep = path.read_bytes()
    _write(path, data)
    try:
        yield
    finally:
        path.write_bytes(keep)


OPTIONAL_FILES = ("scene_gt_info.json", "scene_gt_world.json", "dataset_info.json")
OPTIONAL_KEYS = ("bbox_visib", "visib_fract", "inst_id", "depth_scale", "cam_dist", "model", "model_hash")
"""A BOP dataset of another tool has none of these: without them the input is another valid one."""
SIGNED = ("cam_R", "cam_t", "T_w_o")
"""Dataset values of any sign: a negated pose entry is another valid pose."""


def _dataset_kinds(name: str):
    def kinds(path, value):
        if name == "dataset_info.json" and path[0] == "config":  # a record of how the data was made, not read
            return ()
        out = list(JSON_DAMAGES)
        if any(isinstance(k, str) and k.startswith(SIGNED) for k in path) or path[-2:] == ("cam_K", 1):
            out.remove("negative")  # a pose entry or K's skew: any sign is valid
        if path[-1] in OPTIONAL_KEYS:
            out = [k for k in out if k not in ("drop", "null")]
        if name == "scene_gt_world.json" and len(path) == 1:  # an instance left out: a smaller valid truth
            out.remove("drop")
        return tuple(out)
    return kinds


class DatasetTarget:
    """A synthetic dataset of one bin, two 96×80 views, read as ``estimate`` / ``evaluate`` / ``train`` read it."""

    name = "dataset"

    def __init__(self, work: Path):
        from activepose.objects import builtin_part
        from activepose.synth import SynthConfig, generate_dataset

        self.root = work / "ds"
        cfg = SynthConfig(scenes=1, views=2, width=96, height=80, parts=(3, 4), seed=3, material="matte")
        generate_dataset(builtin_part("zigzag"), self.root, cfg, workers=1, progress=False)
        self.scene = self.root / "000000"
        self.json_files = [self.root / "dataset_info.json", *(self.scene / n for n in (
            "scene_camera.json", "scene_gt.json", "scene_gt_info.json", "scene_gt_world.json"))]
        self.images = [*sorted((self.scene / "rgb").iterdir()), *sorted((self.scene / "mask_visib").iterdir())[:2],
                       *sorted((self.scene / "edge").iterdir())[:2]]
        self.expected = self.read()

    def read(self):
        from activepose.data.bop import load_scene
        from activepose.net import dataset_part

        part = dataset_part(self.root)
        sc = load_scene(self.scene)
        views = []
        for i in range(len(sc.im_ids)):
            gts = [(g["obj_id"], g["T_c_o"], g["visib_fract"], g["bbox_visib"]) for g in sc.gt[i]]
            views.append((sc.rgb(i), gts, [sc.mask_visib(i, g["gt_id"]) for g in sc.gt[i][:2]],
                          [sc.edge(i, g["gt_id"]) for g in sc.gt[i][:2]]))
        return {"part": part, "im_ids": sc.im_ids, "K": sc.K, "T_w_c": sc.T_w_c, "dist": sc.dist, "T_w_o": sc.T_w_o,
                "views": views}

    def run(self, case: Case) -> Result:
        rng = np.random.default_rng(case.seed)
        path = Path(case.where)
        if path.suffix == ".json" and rng.random() < 0.75:
            bad, what = damage_json(json.loads(path.read_text()), rng, _dataset_kinds(path.name))
            data = json.dumps(bad).encode()
        else:
            # JSON and JPEG carry no checksum: stray bytes there can make another valid file
            kinds = [k for k in BYTE_DAMAGES if not (path.suffix == ".jpg" and k in ("stray-bytes", "zero-block"))
                     and not (path.suffix == ".json" and k == "stray-bytes")
                     and not (path.name in OPTIONAL_FILES and k == "missing")]
            data, what = damage_bytes(path.read_bytes(), rng, kinds)
        case = Case(case.target, case.where, what, case.seed)
        with _damaged(path, data):
            return classify(case, self.read, self.expected, (path.name, f"image {path.stem}"))

    def cases(self, n: int, rng: np.random.Generator) -> list[Case]:
        files = [*self.json_files, *self.images]
        p = np.array([4.0] * len(self.json_files) + [1.0] * len(self.images))
        picks = rng.choice(len(files), size=n, p=p / p.sum())
        return [Case(self.name, str(files[i]), "", int(rng.integers(2**31))) for i in picks]


def _mesh_texts(mesh) -> dict[str, bytes]:
    return {ext: mesh.export(file_type=ext) if ext != "ply-ascii" else mesh.export(file_type="ply", encoding="ascii")
            for ext in ("ply-ascii", "ply", "obj", "stl")}


class MeshTarget:
    """A built-in part's mesh (mm) as ASCII PLY, binary PLY, OBJ and STL, read by ``ObjectModel.from_file``."""

    name = "mesh"

    def __init__(self, work: Path):
        from activepose.objects import builtin_part

        self.mesh = builtin_part("zigzag").mesh.copy()
        self.mesh.apply_scale(1000.0)  # files of CAD parts are in millimetres
        self.files = {}
        for fmt, data in _mesh_texts(self.mesh).items():
            p = work / f"part_{fmt}.{fmt.split('-')[0]}"
            p.write_bytes(data if isinstance(data, bytes) else data.encode())
            self.files[fmt] = p
        self.expected = {f: self.read(p) for f, p in self.files.items()}

    @staticmethod
    def read(path: Path):
        from activepose.objects import ObjectModel

        m = ObjectModel.from_file(path)
        return {"vertices": np.asarray(m.mesh.vertices), "faces": np.asarray(m.mesh.faces), "sym": m.n_symmetries}

    def _text_damage(self, text: str, rng) -> tuple[str, str]:
        lines = text.split("\n")
        kind = str(rng.choice(["nan", "word", "drop-line", "scale-1000", "scale-in", "second-body", "bad-index"]))
        is_v = [i for i, ln in enumerate(lines) if _is_vertex_line(ln, lines)]
        if kind in ("nan", "word"):
            i = is_v[int(rng.integers(len(is_v)))]
            parts = lines[i].split()
            j = int(rng.integers(1 if parts[0] == "v" else 0, 3 + (parts[0] == "v")))
            parts[j] = "nan" if kind == "nan" else "abc"
            lines[i] = " ".join(parts)
        elif kind == "drop-line":
            lines.pop(int(rng.integers(len(lines))))
        elif kind in ("scale-1000", "scale-in"):
            s = 1000.0 if kind == "scale-1000" else 25.4
            for i in is_v:
                parts = lines[i].split()
                o = 1 if parts[0] == "v" else 0
                parts[o:o + 3] = [repr(float(x) * s) for x in parts[o:o + 3]]
                lines[i] = " ".join(parts)
        elif kind == "second-body":
            return text, "second-body"  # built from the mesh, see run()
        else:  # a face that names a vertex past the end
            f = [i for i, ln in enumerate(lines) if ln.startswith("f ") or (ln.startswith("3 ") and i not in is_v)]
            if not f:
                return text, "bad-index (none)"
            i = f[int(rng.integers(len(f)))]
            parts = lines[i].split()
            parts[-1] = "999999"
            lines[i] = " ".join(parts)
        return "\n".join(lines), kind

    def run(self, case: Case) -> Result:
        rng = np.random.default_rng(case.seed)
        fmt = case.where
        path = self.files[fmt]
        if fmt in ("ply-ascii", "obj") and rng.random() < 0.7:
            text, what = self._text_damage(path.read_text(), rng)
            if what == "second-body":
                import trimesh

                two = trimesh.util.concatenate([self.mesh, self.mesh.copy().apply_translation([200.0, 0, 0])])
                data = _mesh_texts(two)[fmt]
                data = data if isinstance(data, bytes) else data.encode()
            else:
                data = text.encode()
        else:
            data, what = damage_bytes(path.read_bytes(), rng, ("truncate", "empty", "missing"))
        case = Case(case.target, fmt, what, case.seed)
        with _damaged(path, data):
            return classify(case, lambda: self.read(path), self.expected[fmt], (path.name,))

    def cases(self, n: int, rng: np.random.Generator) -> list[Case]:
        fmts = list(self.files)
        return [Case(self.name, fmts[int(rng.integers(len(fmts)))], "", int(rng.integers(2**31))) for _ in range(n)]


def _is_vertex_line(line: str, lines: list[str]) -> bool:
    if line.startswith("v "):
        return True
    parts = line.split()
    # ASCII PLY vertex rows: three floats (faces start with their count, an int, and have 4 fields)
    return len(parts) == 3 and all(_float(x) for x in parts)


def _float(x: str) -> bool:
    try:
        float(x)
    except ValueError:
        return False
    return True


class WeightsTarget:
    """The shipped weights of the default part, read by ``FramePredictor.load``."""

    name = "weights"

    def __init__(self, work: Path):
        import torch

        from activepose.net.checkpoint import default_weights
        from activepose.nn.checkpoint import load_file
        from activepose.objects import DEFAULT_PART

        self.src = default_weights(DEFAULT_PART)
        self.obj = load_file(self.src)
        self.path = work / "weights.pt"
        self.path.write_bytes(self.src.read_bytes())
        self.torch = torch
        self.expected = self.read()

    def read(self):
        from activepose.net.predictor import FramePredictor

        p = FramePredictor.load(self.path)
        state = {f"d.{k}": v.numpy() for k, v in p.detector.net.state_dict().items()}
        state.update({f"m.{k}": v.numpy() for k, v in p.mecnet.state_dict().items()})
        return {"state": state, "cov": float(p.cov_scale), "vote": p.vote_point, "part": p.part,
                "edge_r": p.edge_dense_radius_px}

    def _structural(self, rng) -> tuple[bytes, str]:
        import copy

        w = copy.deepcopy(self.obj)
        net = str(rng.choice(["detector", "mecnet"]))
        kind = str(rng.choice(["nan-weight", "inf-weight", "shape", "drop-tensor", "arch-type", "drop-key",
                               "cov-nan", "cov-type", "part-type", "dtype"]))
        state = w[net]["state"]
        tensors = [k for k, v in state.items() if isinstance(v, self.torch.Tensor) and v.is_floating_point()]
        key = tensors[int(rng.integers(len(tensors)))] if tensors else None
        if kind in ("nan-weight", "inf-weight") and key is not None:
            t = state[key].clone()
            t.view(-1)[int(rng.integers(t.numel()))] = math.nan if kind == "nan-weight" else math.inf
            state[key] = t
        elif kind == "shape" and key is not None:
            state[key] = state[key].reshape(-1)[: max(1, state[key].numel() - 1)].clone()
        elif kind == "drop-tensor" and key is not None:
            del state[key]
        elif kind == "dtype" and key is not None:
            state[key] = state[key].to(self.torch.int64)
        elif kind == "arch-type":
            arch = w[net]["arch"]
            k = sorted(arch)[int(rng.integers(len(arch)))]
            arch[k] = "abc"
        elif kind == "drop-key":
            del w[str(rng.choice(["detector", "mecnet", "part", "format", "kind"]))]
        elif kind in ("cov-nan", "cov-type"):
            w["mecnet"]["cov_scale"] = math.nan if kind == "cov-nan" else "abc"
        else:
            w["part"] = 12
        buf = io.BytesIO()
        self.torch.save(w, buf)
        return gzip.compress(buf.getvalue(), compresslevel=1), f"{kind} in {net}" + (f" {key}" if key else "")

    def run(self, case: Case) -> Result:
        rng = np.random.default_rng(case.seed)
        if rng.random() < 0.6:
            data, what = self._structural(rng)
        else:
            data, what = damage_bytes(self.path.read_bytes(), rng)
        case = Case(case.target, self.path.name, what, case.seed)
        with _damaged(self.path, data):
            return classify(case, self.read, self.expected, (self.path.name,))

    def cases(self, n: int, rng: np.random.Generator) -> list[Case]:
        return [Case(self.name, "weights.pt", "", int(rng.integers(2**31))) for _ in range(n)]


def _toml(d: dict, prefix: str = "") -> str:
    """A TOML text of nested dicts of scalars and lists (the settings' :func:`~activepose.config.to_dict`)."""
    def val(v):
        if v is None:  # TOML has no null: a value left out, as a careless edit leaves it (not valid TOML)
            return ""
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, float):
            return "nan" if math.isnan(v) else ("inf" if v == math.inf else "-inf" if v == -math.inf else repr(v))
        if isinstance(v, int):
            return str(v)
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list | tuple):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{" + ", ".join(f"{k} = {val(x)}" for k, x in v.items()) + "}"
        raise TypeError(type(v))

    scalars = [f"{k} = {val(v)}" for k, v in d.items() if not isinstance(v, dict)]
    out = ([f"[{prefix}]"] if prefix and scalars else []) + scalars
    for k, v in d.items():
        if isinstance(v, dict):
            out.append(_toml(v, f"{prefix}.{k}" if prefix else k))
    return "\n".join(out) + "\n"


def _drop_none(d):
    return {k: _drop_none(v) for k, v in d.items() if v is not None} if isinstance(d, dict) else d


def _variable_tuples(cls, prefix: tuple = ()) -> set[tuple]:
    """Paths of the settings that are lists of any length (``tuple[X, ...]``)."""
    import dataclasses
    import typing

    out = set()
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        arms = typing.get_args(tp) if typing.get_origin(tp) in (typing.Union, __import__("types").UnionType) else (tp,)
        for a in arms:
            if dataclasses.is_dataclass(a):
                out |= _variable_tuples(a, (*prefix, f.name))
            elif typing.get_origin(a) is tuple and typing.get_args(a)[-1:] == (Ellipsis,):
                out.add((*prefix, f.name))
    return out


SIGNED_SETTINGS = ("workspace", "offsets")
"""Settings of either sign (a workspace corner, offsets along an axis)."""


def _config_kinds(cls):
    variable = _variable_tuples(cls)

    def kinds(path, value):
        out = list(JSON_DAMAGES)
        names = [k for k in path if isinstance(k, str)]
        if any(n in SIGNED_SETTINGS for n in names):
            out.remove("negative")
        # a list of any length stays valid without an entry, empty, or with one more of the same
        # (``[4, ]``, a value left out, is TOML for ``[4]``)
        if tuple(path) in variable:
            out = [k for k in out if k not in ("shorten", "lengthen", "empty-list")]
        if tuple(path[:-1]) in variable:
            out = [k for k in out if k not in ("drop", "null")]
        if value == "none":  # an optional setting left unset: any value of its type is valid
            out = [k for k in out if k != "string"]
        return tuple(out)
    return kinds


class ConfigTarget:
    """Full settings files of the pipeline, the synthesiser and the evaluation, read by ``load_config``."""

    name = "config"

    def __init__(self, work: Path):
        from activepose.config import to_dict
        from activepose.pipeline import EvaluationConfig, PipelineConfig
        from activepose.synth import SynthConfig

        self.classes = {"pipeline.toml": PipelineConfig, "synth.toml": SynthConfig, "evaluation.toml": EvaluationConfig}
        self.data = {n: _drop_none(to_dict(c())) for n, c in self.classes.items()}
        self.paths = {}
        for n, d in self.data.items():
            self.paths[n] = work / n
            self.paths[n].write_text(_toml(d))
        self.expected = {n: self.read(n) for n in self.classes}
        self.kinds = {n: _config_kinds(c) for n, c in self.classes.items()}

    def read(self, name: str):
        from activepose.config import load_config, to_dict

        return to_dict(load_config(self.classes[name], self.paths[name]))

    def run(self, case: Case) -> Result:
        rng = np.random.default_rng(case.seed)
        name = case.where
        path = self.paths[name]
        r = rng.random()
        if r < 0.7:
            bad, what = damage_json(self.data[name], rng, self.kinds[name])
            data = _toml(bad).encode()
        elif r < 0.85:  # a misspelt key
            d = json.loads(json.dumps(self.data[name]))
            paths = [p for p in _leaves(d) if p and isinstance(p[-1], str)]
            p = paths[int(rng.integers(len(paths)))]
            parent = _get(d, p[:-1])
            parent[p[-1] + "x"] = parent.pop(p[-1])
            data, what = _toml(d).encode(), f"misspelt {'/'.join(map(str, p))}"
        else:
            # not cut: TOML cut inside its last number is another valid file
            data, what = damage_bytes(path.read_bytes(), rng, ("zero-block", "empty", "missing"))
        case = Case(case.target, name, what, case.seed)
        with _damaged(path, data):
            return classify(case, lambda: self.read(name), self.expected[name], (path.name,))

    def cases(self, n: int, rng: np.random.Generator) -> list[Case]:
        names = list(self.classes)
        return [Case(self.name, names[int(rng.integers(len(names)))], "", int(rng.integers(2**31))) for _ in range(n)]


# ---------------------------------------------------------------------- the CLI


class CliTarget:
    """Command lines with one bad argument, run in this process by ``activepose.cli.main``; each must fail with
    exit code 2 and one line naming the argument, before any work."""

    name = "cli"

    def __init__(self, work: Path, dataset: Path, mesh: Path):
        self.work, self.ds, self.mesh = work, dataset, mesh
        (work / "a_file").write_text("x")
        (work / "a_dir").mkdir(exist_ok=True)
        self.table = self._table()

    def _table(self) -> list[tuple[list[str], str, list[str]]]:
        """(valid argv, flag, bad values). The argv run with a good value would work (and take time)."""
        ds, w, mesh = str(self.ds), self.work, str(self.mesh)
        missing, a_file, a_dir = str(w / "missing" / "x"), str(w / "a_file"), str(w / "a_dir")
        ints = ["-1", "abc", "1.5", "nan", "", "1e400"]
        pos = [*ints, "0"]
        floats = ["abc", "nan", "inf", "-inf", ""]
        est = ["estimate", "--dataset", ds, "--scene", "0", "--views", "0,1", "--out", str(w / "e" / "r.csv")]
        syn = ["synth", "--part", "zigzag", "--out", str(w / "s"), "--scenes", "1", "--views", "2", "--width", "96",
               "--height", "80", "--parts", "3-4", "--quiet"]
        evl = ["evaluate", "--dataset", ds, "--out", str(w / "ev"), "--view-counts", "2", "--policies", "random",
               "--seeds", "1", "--scenes", "1", "--max-views", "2", "--init-views", "1"]
        act = ["active", "--dataset", ds, "--scene", "0", "--out", str(w / "a" / "r.csv"), "--max-views", "2",
               "--init-views", "1"]
        trn = ["train", "--data", ds, "--out", str(w / "t"), "--net", "mecnet", "--max-steps", "1",
               "--detector-minutes", "0.01", "--mecnet-minutes", "0.01", "--quiet"]
        tpl = ["templates", "--part", "zigzag", "--out", str(w / "b.npz"), "--views", "4", "--inplane", "2"]
        ins = ["model", "inspect", mesh]
        return [
            (est, "--scene", [*ints, "7"]), (est, "--views", ["0,,1", "a,b", "-1", "0,9", "", "0,0"]),
            (est, "--dataset", [missing, a_file]), (est, "--out", [a_dir, str(w / "a_file" / "x")]),
            (est, "--threads", pos), (est, "--camera-sigma", ["1", "a,b", "-1,0.1", "nan,0.1", "1,2,3"]),
            (est, "--weights", [missing, a_file, a_dir]), (est, "--config", [missing, a_file, a_dir]),
            (est, "--part", ["nosuchpart", ""]), (est, "--model", [missing, a_file, a_dir]),
            (est, "--measurements", ["bogus"]), (est, "--renderer", ["bogus"]), (est, "--units", ["feet"]),
            (est, "--seed", ["abc", "1.5"]), (est, "--json", [a_dir]),
            (syn, "--scenes", pos), (syn, "--views", pos), (syn, "--width", pos), (syn, "--height", pos),
            (syn, "--parts", ["0", "-1", "5-3", "a-b", "3-", ""]), (syn, "--material", ["bogus"]),
            (syn, "--workers", pos), (syn, "--seed", ["abc", "1.5"]), (syn, "--roll-deg", [*floats, "-5"]),
            (syn, "--aim-offset", [*floats, "-0.1"]), (syn, "--out", [a_file]), (syn, "--model", [missing, a_file]),
            (syn, "--units", ["feet"]), (syn, "--config", [missing, a_file]),
            (evl, "--scenes", ints), (evl, "--view-counts", ["0", "-1", "a", "2,,4", "4,4"]),
            (evl, "--policies", ["bogus", "random,bogus", "random,"]), (evl, "--init-views", ints),
            (evl, "--max-views", ints), (evl, "--seeds", [*ints, "0"]), (evl, "--out", [a_file]),
            (evl, "--dataset", [missing, a_file]), (evl, "--sensor", ["bogus"]),
            (act, "--max-views", ints), (act, "--init-views", ints), (act, "--policy", ["bogus"]),
            (act, "--target", ["abc", "-1"]), (act, "--entropy-threshold", [*floats, "-1"]),
            (trn, "--detector-batch", pos), (trn, "--mecnet-batch", pos), (trn, "--threads", pos),
            (trn, "--detector-minutes", [*floats, "-1"]), (trn, "--mecnet-minutes", [*floats, "-1"]),
            (trn, "--lr", [*floats, "-1", "0"]), (trn, "--max-steps", ints),
            (trn, "--detector-crop", [*ints, "0", "33"]), (trn, "--detector-scale", [*floats, "-1", "0"]),
            (trn, "--detector-width", [*ints, "0"]), (trn, "--width", [*ints, "0"]),
            (trn, "--detector-layers", ["1,1,1", "a,b,c,d", "0,0,0,0", "-1,1,1,1"]),
            (trn, "--mecnet-loss-weights", ["1,1", "nan,1,1", "-1,1,1", "a,b,c"]), (trn, "--box-jitter", floats),
            (trn, "--net", ["bogus"]), (trn, "--vote-point", ["bogus"]), (trn, "--device", ["tpu"]),
            (trn, "--data", [missing, a_file]), (trn, "--init", [missing, a_file]), (trn, "--out", [a_file]),
            (tpl, "--views", [*ints, "0"]), (tpl, "--inplane", [*ints, "0"]), (tpl, "--features", [*ints, "0"]),
            (tpl, "--z-r", [*floats, "-1", "0"]), (tpl, "--roi-size", [*ints, "0"]), (tpl, "--out", [a_dir]),
            (ins, "file", [missing, a_file, a_dir]), (ins, "--units", ["feet"]), (ins, "--write-info", [a_dir]),
        ]

    def cases(self, n: int, rng: np.random.Generator) -> list[Case]:
        every = [(i, v) for i, (_, _, vals) in enumerate(self.table) for v in vals]
        order = rng.permutation(len(every))[:n]
        return [Case(self.name, str(every[j][0]), every[j][1], int(j)) for j in order]

    def run(self, case: Case) -> Result:
        from activepose.cli import main

        argv, flag, _ = self.table[int(case.where)]
        argv = list(argv)
        if flag == "file":
            argv[-1] = case.damage
        elif flag in argv:
            argv[argv.index(flag) + 1] = case.damage
        else:
            argv += [flag, case.damage]
        case = Case(case.target, f"{argv[0]} {flag}", case.damage, case.seed)
        err = io.StringIO()
        old = signal.signal(signal.SIGALRM, _alarm)
        signal.alarm(60)
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()), _quiet_logs():
                rc = main(argv)
        except SystemExit as e:  # argparse: exit 2 with usage and one error line naming the flag
            rc = e.code
        except _Timeout:
            return Result(case, "wrong", "accepted: ran for 60 s")
        except Exception as e:  # noqa: BLE001
            return Result(case, "traceback", f"{type(e).__name__}: {e}")
        finally:
            signal.alarm(0)
            signal.signal(signal.SIGALRM, old)
        text = err.getvalue().strip()
        last = text.splitlines()[-1] if text else ""
        if rc == 2:
            named = flag in last or (flag == "file" and case.damage in last) or (case.damage and case.damage in last)
            return Result(case, "error" if named else "unnamed", last[:300])
        if rc == 0:
            return Result(case, "wrong", "accepted (exit 0)")
        return Result(case, "traceback", f"exit {rc}: {last[:300]}")


def _alarm(*_):
    raise _Timeout()


@contextlib.contextmanager
def _quiet_logs():
    """The CLI installs a rich handler on the root logger; keep it from piling up over thousands of calls."""
    root = logging.getLogger()
    before = list(root.handlers)
    try:
        yield
    finally:
        root.handlers[:] = before


# ---------------------------------------------------------------------- the live API


class LiveTarget:
    """``ActivePoseEstimator.add_view`` / ``next_best_view`` / ``poses`` with one bad argument: an
    ``InputError`` naming the argument, and the estimator's state as before the call."""

    name = "live"

    def __init__(self, work: Path):
        from activepose.data.bop import load_scene, scene_dir
        from activepose.objects import builtin_part
        from activepose.pipeline import ActivePoseEstimator
        from activepose.synth import SynthConfig, generate_dataset

        # the shipped detector reads 640×480 frames
        cfg = SynthConfig(scenes=1, views=2, width=640, height=480, parts=(3, 4), seed=3, material="matte")
        generate_dataset(builtin_part("zigzag"), work / "ds", cfg, workers=1, progress=False)
        self.scene = load_scene(scene_dir(work / "ds", 0))
        self.est = ActivePoseEstimator("zigzag", self.scene.K[0])
        self.est.add_view(self.scene.rgb(0), self.scene.T_w_c[0])

    def _state(self):
        e = self.est
        return (e.estimator.n_views, len(e.frames), [p.T_w_o.tobytes() for p in e.poses()], len(e.warnings))

    def _bad(self, rng) -> tuple[str, Callable[[], object], tuple[str, ...]]:
        sc = self.scene
        img, T, K = sc.rgb(1).copy(), sc.T_w_c[1].copy(), sc.K[1].copy()
        kind = str(rng.choice(["image", "T_w_c", "K", "dist", "candidates", "poses"]))
        # what is valid for an argument is not among its damages: None for K and dist (the camera's), 4 or 5
        # distortion coefficients, another focal length
        bads = {"K": ("nan", "inf", "shape", "dtype", "list", "string"),
                "dist": ("nan", "inf", "dtype", "string")}.get(
            kind, ("nan", "inf", "shape", "dtype", "list", "none", "scale", "string"))
        bad = str(rng.choice(bads))

        def damaged(a):
            a = np.array(a, dtype=float if a.dtype.kind == "f" else a.dtype)
            if bad in ("nan", "inf"):
                a = a.astype(float)
                a.reshape(-1)[int(rng.integers(a.size))] = math.nan if bad == "nan" else math.inf
                return a
            if bad == "shape":
                return a[..., :-1] if rng.random() < 0.5 else a[None]
            if bad == "dtype":
                return a.astype(np.complex128) if a.dtype.kind == "f" else a.astype(np.float64) * 300.0
            if bad == "list":
                return a.tolist()[:-1]
            if bad == "none":
                return None
            if bad == "string":
                return "abc"
            a = a.astype(float)
            a[..., :2, :2] *= 1.5  # scaled: not a rotation, not a pinhole K, an image out of range
            return a

        if kind == "image":
            return f"image {bad}", lambda: self.est.add_view(damaged(img), T), ("image",)
        if kind == "T_w_c":
            return f"T_w_c {bad}", lambda: self.est.add_view(img, damaged(T)), ("T_w_c",)
        if kind == "K":
            return f"K {bad}", lambda: self.est.add_view(img, T, K=damaged(K)), ("K",)
        if kind == "dist":
            d = np.array([-0.1, 0.01, 0.0, 0.0, 0.0])
            return f"dist {bad}", lambda: self.est.add_view(img, T, dist=damaged(d)), ("dist",)
        if kind == "candidates":
            C = np.stack([T, sc.T_w_c[0]])
            return f"candidates {bad}", lambda: self.est.next_best_view(damaged(C)), ("candidate",)
        v = {"nan": math.nan, "inf": math.inf, "string": "abc", "none": None}.get(bad, -1.0)
        arg = str(rng.choice(["min_support", "min_views"]))
        return f"poses {arg}={v}", lambda: self.est.poses(**{arg: v}), (arg,)

    def cases(self, n: int, rng: np.random.Generator) -> list[Case]:
        return [Case(self.name, "", "", int(rng.integers(2**31))) for _ in range(n)]

    def run(self, case: Case) -> Result:
        rng = np.random.default_rng(case.seed)
        what, call, names = self._bad(rng)
        case = Case(case.target, what.split()[0], what, case.seed)
        before = self._state()
        # a valid-looking result of a damaged call is wrong; the state must not move
        r = classify(case, call, object(), names)
        after = self._state()
        if after[:3] != before[:3]:
            return Result(case, "wrong", f"the state changed ({r.outcome}: {r.detail})")
        if r.outcome == "wrong" and after[3] > before[3]:
            return Result(case, "warning", self.est.warnings[-1][:300])
        return r


# ---------------------------------------------------------------------- running


def build_targets(work: Path, names: tuple[str, ...] = TARGETS) -> dict[str, object]:
    """The targets' valid fixtures under ``work`` (a few seconds; ``live`` loads the shipped networks)."""
    out: dict[str, object] = {}
    for n in TARGETS:
        (work / n).mkdir(parents=True, exist_ok=True)
    ds = DatasetTarget(work / "dataset") if {"dataset", "cli"} & set(names) else None
    if "dataset" in names:
        out["dataset"] = ds
    if "mesh" in names or "cli" in names:
        mesh = MeshTarget(work / "mesh")
        if "mesh" in names:
            out["mesh"] = mesh
    if "weights" in names:
        out["weights"] = WeightsTarget(work / "weights")
    if "config" in names:
        out["config"] = ConfigTarget(work / "config")
    if "cli" in names:
        out["cli"] = CliTarget(work / "cli", ds.root, mesh.files["ply"])
    if "live" in names:
        out["live"] = LiveTarget(work / "live")
    return out


def run_cases(targets: dict, n: int, seed: int, progress: bool = False) -> list[Result]:
    """``n`` cases shared among ``targets`` by :data:`SHARE`, drawn with ``seed``."""
    rng = np.random.default_rng(seed)
    share = {t: SHARE[t] for t in targets}
    total = sum(share.values())
    counts = {t: int(n * s / total) for t, s in share.items()}
    counts[max(counts, key=lambda t: share[t])] += n - sum(counts.values())
    cases = [c for t, k in counts.items() for c in targets[t].cases(k, rng)]
    # the CLI's table holds a few hundred distinct cases: the files' targets make up the rest
    fill = [t for t in ("config", "dataset") if t in targets]
    while len(cases) < n and fill:
        cases += targets[fill[len(cases) % len(fill)]].cases(min(100, n - len(cases)), rng)
    results = []
    it = cases
    if progress:
        from rich.progress import track

        it = track(cases, description="faults")
    for c in it:
        results.append(targets[c.target].run(c))
    return results


def summary(results: list[Result]) -> dict[str, dict[str, int]]:
    """Outcome counts per target."""
    out: dict[str, dict[str, int]] = {}
    for r in results:
        out.setdefault(r.case.target, dict.fromkeys(OUTCOMES, 0))[r.outcome] += 1
    return out


def _table(results: list[Result], args, wall_s: float) -> str:
    s = summary(results)
    lines = ["# Bad input: generated faults", "",
             f"`python benchmarks/bench_faults.py --cases {args.cases} --seed {args.seed}` on {platform.platform()}, "
             f"{len(results)} cases in {wall_s:.0f} s. Outcomes: `error` (an error naming the file or argument), "
             "`warning`, `correct` (the damage hit nothing that is read), `unnamed` (the right error type, the file "
             "or argument not named), `traceback` (any other exception: a bug), `wrong` (accepted silently with a "
             "result other than the undamaged input's). Target: 0 unnamed, 0 traceback, 0 wrong.", "",
             "| target | cases | " + " | ".join(OUTCOMES) + " |", "|---|---|" + "---|" * len(OUTCOMES)]
    tot = Counter()
    for t in TARGETS:
        if t in s:
            tot.update(s[t])
            lines.append(f"| {t} | {sum(s[t].values())} | " + " | ".join(str(s[t][o]) for o in OUTCOMES) + " |")
    lines.append(f"| all | {sum(tot.values())} | " + " | ".join(str(tot[o]) for o in OUTCOMES) + " |")
    missed = [r for r in results if r.outcome in BAD]
    if missed:
        lines += ["", "## Missed", "", "| target | where | damage | outcome | detail |", "|---|---|---|---|---|"]
        for r in missed[:60]:
            lines.append(f"| {r.case.target} | {r.case.where} | {r.case.damage} | {r.outcome} | "
                         f"{r.detail.replace('|', '/')[:160]} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from activepose.io import atomic_write_text

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cases", type=int, default=10_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--targets", default=",".join(TARGETS))
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results"), help="folder of <name>.md and .json")
    p.add_argument("--name", default="faults")
    args = p.parse_args(argv)
    names = tuple(t for t in args.targets.split(",") if t)
    if unknown := [t for t in names if t not in TARGETS]:
        raise SystemExit(f"unknown targets {unknown}; choose from {', '.join(TARGETS)}")
    logging.basicConfig(level=logging.ERROR)
    t0 = time.time()
    with tempfile.TemporaryDirectory(prefix="faults-") as work:
        targets = build_targets(Path(work), names)
        results = run_cases(targets, args.cases, args.seed, progress=sys.stderr.isatty())
    wall = time.time() - t0
    out = Path(args.out)
    atomic_write_text(out / f"{args.name}.md", _table(results, args, wall))
    atomic_write_text(out / f"{args.name}.json", json.dumps({
        "cases": len(results), "seed": args.seed, "wall_s": round(wall, 1), "summary": summary(results),
        "missed": [{"target": r.case.target, "where": r.case.where, "damage": r.case.damage, "seed": r.case.seed,
                    "outcome": r.outcome, "detail": r.detail} for r in results if r.outcome in BAD]}, indent=1))
    print(_table(results, args, wall).split("## Missed")[0])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
