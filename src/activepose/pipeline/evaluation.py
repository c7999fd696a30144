"""Dataset evaluation: the paper's tables (per part ADD* and (5 mm, 10°) at fixed view counts; 2 + 2 NBV
against the baselines) and accuracy-against-views curves, with learned or simulated measurements.

Each scene's views are measured once (the learned front end is the expensive part) and shared by
every view count and every policy, so the comparison between policies is on the same images.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from activepose.config import check_fields
from activepose.errors import InputError

from .records import paired_counts, scene_counts

if TYPE_CHECKING:
    from activepose.nbv import InformationConfig

__all__ = ["EvaluationConfig", "SceneRecord", "EvaluationResult", "fixed_views", "evaluate_dataset",
           "scene_counts", "paired_counts"]

_LOG = logging.getLogger(__name__)


@dataclass(frozen=True)
class EvaluationConfig:
    """What :func:`evaluate_dataset` measures."""

    view_counts: tuple[int, ...] = (4, 8)
    """Fixed view counts of the accuracy table (views spread evenly over the scene's view list)."""
    policies: tuple[str, ...] = ("nbv-occlusion", "nbv", "random", "max-distance")
    """Policies of the active comparison (empty: no active runs): ours (occlusion-aware), the paper's NBV
    and its two baselines."""
    init_views: int = 2
    """Initial views of the active runs (the scene's first ones, the same for every policy)."""
    max_views: int = 8
    """View budget of the active runs (the curves go up to it)."""
    seeds: int = 1
    """Random-policy runs per scene (the other policies are deterministic). Run ``s`` of the ``k``-th scene
    draws with seed ``1000 k + s``: the candidate sets of synthetic bins are alike, so one seed for every
    scene would make "Random" the same few views in every bin."""
    measurements: str = "learned"
    """``learned`` (front end) or ``simulated`` (ground truth + the view-dependent noise model)."""
    methods: tuple[str, ...] = ()
    """Comparison methods (:data:`~activepose.baselines.METHODS`, ``ours`` aside: it is the ``fixed`` run) run at
    each of ``view_counts`` on the same views and the same front-end measurements; learned measurements only."""
    ablations: tuple[str, ...] = ()
    """Our method again with one switch of :data:`~activepose.pipeline.ABLATIONS` flipped, each at
    ``view_counts`` (records of mode ``ablation-NAME``; learned measurements, the same images)."""
    depth_sensor: str | None = "ensenso"
    """The depth the RGB-D methods read: a sensor's (``synth --sensors``: ``ensenso``, ``realsense``) or ``None``,
    the renderer's exact ``depth/``."""
    pvnet_weights: str | None = None
    """The part's PVNet weights file (``export_pvnet_weights``), which method ``cosypose-pvnet`` needs: none are
    shipped (docs/training.md, "PVNet baseline")."""

    def __post_init__(self):
        from activepose.baselines import OURS, check_methods
        from activepose.nbv import POLICIES

        check_fields(self, view_counts="count", init_views="count", max_views="count", seeds="count")
        if OURS in check_methods(self.methods):
            raise InputError("EvaluationConfig.methods: 'ours' is the fixed run and always measured; list baselines")
        if self.methods and self.measurements != "learned":
            raise InputError("EvaluationConfig.methods: the baselines read the learned front end's edge maps; "
                             f"measurements={self.measurements!r} gives none")
        if self.ablations:
            from .ablations import ABLATIONS

            unknown = [a for a in self.ablations if not all(x in ABLATIONS for x in a.split("+"))]
            if unknown or len(set(self.ablations)) != len(self.ablations):
                raise InputError(f"EvaluationConfig.ablations: expected distinct names from {', '.join(ABLATIONS)}, "
                                 f"got {', '.join(self.ablations)}")
        if self.pvnet_weights is not None:  # a str: the resume key and the report keep the config as JSON
            object.__setattr__(self, "pvnet_weights", str(self.pvnet_weights))
        if self.depth_sensor not in (None, "ensenso", "realsense"):
            raise InputError(f"EvaluationConfig.depth_sensor must be None, 'ensenso' or 'realsense', got "
                             f"{self.depth_sensor!r}")

        unknown = [p for p in self.policies if p not in POLICIES]
        if unknown:
            raise InputError(f"EvaluationConfig.policies: unknown {unknown}; choose from {', '.join(POLICIES)}")


@dataclass(frozen=True)
class SceneRecord:
    """Accuracy of one run on one scene."""

    scene: str
    """Scene folder name."""
    mode: str
    """``fixed`` or a policy name (``random#seed`` for seeded random runs)."""
    n_views: tuple[int, ...]
    """View counts of the curve (one entry for a fixed run)."""
    add: tuple[float, ...]
    """ADD* rate after each count."""
    strict: tuple[float, ...]
    """(5 mm, 10°) rate after each count."""
    trials: tuple[int, ...]
    """Trials counted at each count (weights of the pooled rate)."""
    entropy: tuple[float, ...] = ()
    """Summed entropy (nats) after each count (active runs)."""
    views: tuple[int, ...] = ()
    """Views used, in order (indices into the scene's view list)."""
    seconds: float = 0.0
    """Wall time of the run (front-end time of views measured for the first time included)."""
    estimates: tuple[int, ...] = ()
    """Estimates after each count."""
    false: tuple[int, ...] = ()
    """False estimates after each count: matched to no part of the bin (ghosts, doubles, detections of nothing)."""
    confident: tuple[int, ...] = ()
    """Estimates :func:`~activepose.estimate.confident` keeps after each count (support >= 0.5, fit <= 1.3 ×
    the bin's median, translation σ <= 2 × the bin's median, no more than 5 % of the volume inside a
    better-fitting estimate)."""
    false_confident: tuple[int, ...] = ()
    """False estimates among those."""
    correct_confident: tuple[int, ...] = ()
    """Confident estimates with ADD* correct (matched to a part within 10 % of its diameter)."""
    orientation_ms: float = float("nan")
    """Orientation time per object and view (ms): LINE-2D and what it needs, the per-frame cost the paper's
    ablation table compares (ours: the estimator's orientation stage per observation measured; a baseline: its
    single-view estimates per detection). NaN where not measured."""

    @classmethod
    def of_steps(cls, scene: str, mode: str, steps, seconds: float, entropy=(), views=()) -> SceneRecord:
        """From an active run's :class:`~activepose.nbv.StepRecord` list."""
        return cls(scene, mode, tuple(len(r.views) for r in steps), tuple(r.add_rate for r in steps),
                   tuple(r.strict_rate for r in steps), tuple(r.n_trials for r in steps), tuple(entropy),
                   tuple(views), seconds,
                   tuple(r.n_objects for r in steps), tuple(r.n_false for r in steps),
                   tuple(r.n_confident for r in steps), tuple(r.n_false_confident for r in steps),
                   tuple(r.n_correct_confident for r in steps))


@dataclass
class EvaluationResult:
    """Everything :func:`evaluate_dataset` measured."""

    part: str
    config: EvaluationConfig
    records: list[SceneRecord] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    """Summed seconds per stage over every view measured (learned: detect, mecnet, orientation)."""
    views_measured: int = 0
    update_timings: dict[str, float] = field(default_factory=dict)
    """Summed seconds per estimator stage (associate, translation, create, orientation incl. LINE-2D, align:
    the multi-view pose refinement)."""
    views_updated: int = 0
    """Views added to an estimator, over every run."""
    information: InformationConfig | None = None
    """NBV's measurement model in use: the pipeline's ``information``, with the front end's resolution for
    learned measurements."""

    def add_updates(self, session) -> None:
        for rep in session.reports:
            self.views_updated += 1
            for k in ("associate", "translation", "create", "orientation"):
                self.update_timings[k] = self.update_timings.get(k, 0.0) + rep.seconds.get(k, 0.0)
        if session.estimator.pose_refiner is not None:
            self.update_timings["align"] = self.update_timings.get("align", 0.0) + session.estimator.refine_seconds

    def pooled(self, mode: str, n: int) -> tuple[float, float, int]:
        """``(ADD*, (5 mm, 10°), trials)`` pooled over scenes (trial-weighted) for runs of ``mode`` at ``n`` views."""
        a = s = t = 0.0
        for r in self.records:
            if r.mode.split("#")[0] != mode or n not in r.n_views:
                continue
            k = r.n_views.index(n)
            if not np.isfinite(r.add[k]):
                continue
            a += r.add[k] * r.trials[k]
            s += r.strict[k] * r.trials[k]
            t += r.trials[k]
        return (a / t, s / t, int(t)) if t else (float("nan"), float("nan"), 0)

    def false_share(self, mode: str, n: int) -> tuple[float, float, int, int]:
        """``(false share of all estimates, false share of the confident ones, estimates, confident estimates)``
        pooled over scenes for runs of ``mode`` at ``n`` views (NaN where there are none)."""
        e = f = c = fc = 0
        for r in self.records:
            if r.mode.split("#")[0] != mode or n not in r.n_views or not r.estimates:
                continue
            k = r.n_views.index(n)
            e, f, c, fc = e + r.estimates[k], f + r.false[k], c + r.confident[k], fc + r.false_confident[k]
        return (f / e if e else float("nan"), fc / c if c else float("nan"), e, c)

    def correct_share_confident(self, mode: str, n: int) -> float:
        """Share of the confident estimates with ADD* correct, pooled over scenes for runs of ``mode`` at ``n``
        views: of the parts a robot would pick, those it would find where the estimate says (NaN if none)."""
        c = ok = 0
        for r in self.records:
            if r.mode.split("#")[0] != mode or n not in r.n_views or not r.correct_confident:
                continue
            k = r.n_views.index(n)
            c, ok = c + r.confident[k], ok + r.correct_confident[k]
        return ok / c if c else float("nan")

    def interval(self, mode: str, n: int, metric: str = "strict", level: float = 0.95):
        """:class:`~activepose.evaluate.RateInterval` of :meth:`pooled`'s ``metric`` (``"add"`` or ``"strict"``)
        for ``mode`` at ``n`` views, bins resampled (:func:`~activepose.evaluate.bootstrap_rate`)."""
        from activepose.evaluate.intervals import bootstrap_rate

        _, s, t = scene_counts(self.records, mode, n, metric)
        return bootstrap_rate(s, t, level=level)

    def difference(self, mode_a: str, mode_b: str, n: int, metric: str = "strict", level: float = 0.95):
        """``mode_a``'s rate minus ``mode_b``'s at ``n`` views on the bins both ran, bins resampled jointly
        (:func:`~activepose.evaluate.bootstrap_difference`): is NBV's lead over Random more than luck?"""
        from activepose.evaluate.intervals import bootstrap_difference

        return bootstrap_difference(*paired_counts(self.records, mode_a, mode_b, n, metric), level=level)

    def curve(self, mode: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``n_views (n,)`` and per-scene ``strict``, ``add`` ``(runs, n)`` curves of ``mode``."""
        rs = [r for r in self.records if r.mode.split("#")[0] == mode]
        if not rs:
            return np.zeros(0, int), np.zeros((0, 0)), np.zeros((0, 0))
        n = min(len(r.n_views) for r in rs)
        return (np.array(rs[0].n_views[:n]), np.array([r.strict[:n] for r in rs]), np.array([r.add[:n] for r in rs]))


def fixed_views(n_available: int, n: int) -> list[int]:
    """``n`` view indices spread evenly over ``n_available`` (all of them when ``n >= n_available``)."""
    if n >= n_available:
        return list(range(n_available))
    return sorted({int(round(x)) for x in np.linspace(0, n_available - 1, n)})


def _record_of(d: dict) -> SceneRecord:
    return SceneRecord(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def _run_key(dataset, model, config, pipeline, paths, extra) -> dict:
    """What a stopped evaluation must have had for its finished scenes to be kept."""
    from dataclasses import asdict

    return {"dataset": str(dataset), "model": model.model_hash, "config": asdict(config),
            "pipeline": asdict(pipeline), "scenes": [str(p) for p in paths], "extra": extra}


_FRONTENDS: dict[str, object] = {}  # a Ray worker's front end, made once by its recipe (the last one only)


def _worker_frontend(key: str, recipe: Callable):
    if key not in _FRONTENDS:
        _FRONTENDS.clear()
        _FRONTENDS[key] = recipe()
    return _FRONTENDS[key]


@dataclass(eq=False)
class _BinWork:
    """What every bin's evaluation shares: built once, shipped once to Ray workers, without the renderers (they
    hold a GL context: each process makes its own) and, given a recipe, without the front end (its compiled
    networks do not pickle: each worker makes its own once)."""

    model: object
    config: EvaluationConfig
    frontend: object
    loader: Callable
    scene_cfg: object
    information: object
    nbv: object
    edges: object
    aligner: object
    center_o: object
    bin_spec: object
    frontend_recipe: Callable | None = None
    frontend_key: str = ""
    renderers: dict = field(default_factory=dict)
    methods: object = None  # the baselines' MethodFactory, made on first use (per process)

    def __getstate__(self):
        state = {**self.__dict__, "renderers": {}, "methods": None}
        if self.frontend_recipe is not None:
            state.update(frontend=None, aligner=None)
        return state

    def ensure_frontend(self) -> None:
        """In a worker: the front end of the recipe (and its pose aligner), made once per process."""
        if self.frontend is None and self.frontend_recipe is not None:
            self.frontend = _worker_frontend(self.frontend_key, self.frontend_recipe)
            self.aligner = self.frontend.pose_aligner(self.model)

    def method(self, name: str, K: np.ndarray):
        """The comparison method ``name`` for images with ``K``, built once
        (:class:`~activepose.baselines.MethodFactory`)."""
        if self.methods is None:
            from activepose.baselines import MethodFactory

            self.methods = MethodFactory(self.model, self.frontend, self.config.pvnet_weights)
        return self.methods(name, K)

    def visibility(self, scene, policy):
        """The occlusion-aware policy's renderer of the estimated bin, one per image size (a GL context)."""
        if not policy.needs_visibility:
            return None
        from activepose.nbv import VisibilityConfig, VisibilityPredictor
        from activepose.nbv.visibility import scene_image_size

        W, H = scene_image_size(scene)
        if (W, H) not in self.renderers:
            # The bin is an occluder only where it is known: the datasets of `activepose synth` record it.
            self.renderers[(W, H)] = VisibilityPredictor(self.model, VisibilityConfig(width=W, height=H,
                                                                                      bin=self.bin_spec))
        return self.renderers[(W, H)]

    def session(self, scene, acquire, gt, init, max_views, policy):
        from activepose.nbv import ActiveConfig, ActiveSession, StoppingRule

        # every policy's belief and entropies with NBV's measurement model, so that the curves compare
        cfg = ActiveConfig(init_views=tuple(init), stop=StoppingRule(max_views), information=self.information,
                           scene=self.scene_cfg)
        return ActiveSession(scene.T_w_c, scene.K, acquire, self.model, policy, self.edges, cfg,
                             self.visibility(scene, policy), gt, self.aligner, self.center_o)

    def release(self) -> None:
        for r in self.renderers.values():
            r.release()
        self.renderers.clear()


def _evaluate_bin(k: int, path, work: _BinWork) -> dict:
    """Every run of the ``k``-th bin (folder ``path``): its records, views measured and updated, and summed stage
    timings, as a JSON-ready dict (what a stopped run keeps per bin). Depends on ``k`` and the bin only, so bins
    can run in any order, or in other processes."""
    from dataclasses import asdict

    from activepose.nbv import learned_acquire, make_policy, scene_ground_truth, simulated_acquisitions

    config, model = work.config, work.model
    part = EvaluationResult(part=model.name, config=config)
    scene = work.loader(path)
    gt = scene_ground_truth(scene)
    V = len(scene.im_ids)
    if config.measurements == "learned":
        acquire = learned_acquire(scene, work.frontend)
    else:
        acq = simulated_acquisitions(gt[0], scene.T_w_c, scene.K, gt[1], model, seed=0)
        acquire = acq.__getitem__
    for n in config.view_counts:
        if n > V:
            _LOG.warning("%s: %d views asked, the scene has %d; skipped", path, n, V)
            continue
        views = fixed_views(V, n)
        t0 = time.perf_counter()
        s = work.session(scene, acquire, gt, views, len(views), make_policy("random"))
        last = s.run().steps[-1]
        part.add_updates(s)
        rec = SceneRecord.of_steps(Path(path).name, "fixed", [last], time.perf_counter() - t0, views=tuple(views))
        part.records.append(replace(rec, orientation_ms=_orientation_ms(s)))
        for name in config.methods:
            part.records.append(_method_record(work, name, scene, path, acquire, gt, views))
    if config.policies and V > config.init_views:
        init = list(range(config.init_views))
        for name in config.policies:
            for seed in range(config.seeds if name == "random" else 1):
                t0 = time.perf_counter()
                s = work.session(scene, acquire, gt, init, min(config.max_views, V),
                                 make_policy(name, work.edges, work.nbv, seed=1000 * k + seed))
                res = s.run()
                part.add_updates(s)
                mode = f"random#{seed}" if name == "random" else name
                part.records.append(SceneRecord.of_steps(
                    Path(path).name, mode, res.steps, time.perf_counter() - t0,
                    tuple(r.entropy for r in res.steps), res.views))
    if config.measurements == "learned":
        for got in acquire.cache.values():
            if got.seconds is None:  # a view that could not be read
                continue
            part.views_measured += 1
            for name, x in (got.seconds or {}).items():
                part.timings[name] = part.timings.get(name, 0.0) + x
    return {"records": [asdict(r) for r in part.records], "views_measured": part.views_measured,
            "views_updated": part.views_updated, "timings": part.timings, "update_timings": part.update_timings}


def _orientation_ms(session) -> float:
    """The estimator's orientation stage (LINE-2D included) per (object, view) observation measured, ms."""
    seconds = sum(rep.seconds.get("orientation", 0.0) for rep in session.reports)
    n = int(session.estimator.obs.tried.sum())
    return 1000.0 * seconds / n if n else float("nan")


def _depth(scene, i: int, sensor: str | None, method: str):
    try:
        return scene.depth(i, sensor=sensor) if sensor is not None else scene.depth(i)
    except (OSError, InputError) as exc:
        raise InputError(f"{method} reads depth and {scene.path} has none: {exc}") from None


def _method_record(work: _BinWork, name: str, scene, path, acquire, gt, views: list[int]) -> SceneRecord:
    """A comparison method's record of one bin on ``views``, from the measurements ``acquire`` shares with ours."""
    from activepose.baselines import ViewInput, run_method
    from activepose.evaluate import EvalConfig, evaluate_scene

    method = work.method(name, scene.K[views[0]])
    inputs = []
    for v in views:
        frame = acquire(v).measurer
        if frame is None:  # a view that could not be read: nothing for the method there either
            continue
        depth = _depth(scene, v, work.config.depth_sensor, name) if method.needs_depth else None
        inputs.append(ViewInput(scene.T_w_c[v], scene.K[v], frame, depth))
    got = run_method(method, inputs)
    T = np.stack([p.T_w_o for p in got.poses]) if got.poses else np.zeros((0, 4, 4))
    model = work.model
    ev = evaluate_scene(T, gt[0], model.points, model, model.diameter, gt[1][list(views)], config=EvalConfig())
    ms = 1000.0 * got.single_view_seconds / got.detections if got.detections else float("nan")
    return SceneRecord(Path(path).name, name, (len(views),), (ev.add_rate,), (ev.strict_rate,), (ev.n_trials,),
                       views=tuple(views), seconds=got.seconds, estimates=(len(T),), false=(ev.n_false,),
                       confident=(0,), false_confident=(0,), correct_confident=(0,), orientation_ms=ms)


def _ray_bin(item, work: _BinWork) -> dict:
    """A Ray task: :func:`_evaluate_bin` of ``item = (k, path)``, its renderers released after."""
    work.ensure_frontend()
    try:
        return _evaluate_bin(*item, work)
    finally:
        work.release()


def _merge(result: EvaluationResult, d: dict) -> None:
    """Add one bin's :func:`_evaluate_bin` dict to ``result``."""
    result.records += [_record_of(r) for r in d["records"]]
    result.views_measured += d["views_measured"]
    result.views_updated += d["views_updated"]
    for name, acc in (("timings", result.timings), ("update_timings", result.update_timings)):
        for key_, x in d[name].items():
            acc[key_] = acc.get(key_, 0.0) + x


def evaluate_dataset(dataset, model, config: EvaluationConfig = EvaluationConfig(), frontend=None,
                     scenes: list | None = None, loader: Callable | None = None,
                     progress: bool = True, pipeline=None, resume_dir=None, resume_key=None,
                     ray: str | None = None, frontend_recipe: Callable | None = None) -> EvaluationResult:
    """Evaluate every scene (or ``scenes``, folder paths) of a BOP-layout ``dataset`` folder.

    ``frontend``: a :class:`~activepose.pipeline.LearnedFrontEnd` for ``measurements="learned"``;
    ``loader(path) -> scene`` reads a scene (default :func:`activepose.data.bop.load_scene`; the ROBI
    reader for ROBI); ``pipeline``: the :class:`~activepose.pipeline.PipelineConfig` of the estimator
    (default: its defaults).

    ``resume_dir``: a folder where each finished scene's records are kept; a later call with the same settings
    (``resume_key``: what else must be equal, e.g. the weights file) takes those scenes from there instead of
    measuring them again, with the same result (the scenes' runs are seeded by their index). Other settings
    empty it first.

    ``ray``: spread the bins over the Ray cluster at that address (``"auto"`` or ``"HOST:PORT"``,
    :func:`activepose.cluster.connect`), one task per bin (with a GPU where the front end runs on CUDA); the
    results are merged in bin order, the same as a serial run's but for the timings. Every worker must be able to
    read the bins (a shared folder) and ``loader`` must pickle. ``frontend_recipe``: how a worker makes its own
    ``frontend``, once (a picklable callable, e.g. ``functools.partial(load_frontend, model, weights, config,
    device=device)``); without it the front end itself is shipped, which a compiled (OpenVINO) one cannot be.
    """
    import json

    from activepose.data.bop import list_scenes, load_scene
    from activepose.io import atomic_write_json, resume_folder
    from activepose.match import TemplateBank
    from activepose.nbv import EdgePoints, NBVConfig
    from activepose.synth import recorded_bin

    from .estimator import PipelineConfig

    if config.measurements == "learned" and frontend is None:
        raise InputError("learned measurements need a frontend (LearnedFrontEnd)")
    if ray is not None:  # an address that does not answer fails before any work
        from activepose.cluster import connect

        connect(ray)
    pipeline = PipelineConfig() if pipeline is None else pipeline
    information = pipeline.information
    if config.measurements == "learned":  # NBV's measurement model: the front end's resolution
        information = frontend.information(information)
    paths = list(scenes) if scenes is not None else list_scenes(dataset)
    if not paths:
        raise FileNotFoundError(f"{dataset}: no scenes to evaluate")
    from activepose.baselines.methods import require

    require(config.methods, model, config.pvnet_weights)
    if "cosypose-line2d-depth" in config.methods:  # a dataset without that depth fails before any work
        _depth((loader or load_scene)(paths[0]), 0, config.depth_sensor, "cosypose-line2d-depth")
    bank = frontend.bank if frontend is not None else TemplateBank.cached(model)
    learned = config.measurements == "learned"
    work = _BinWork(model=model, config=config, frontend=frontend, loader=loader or load_scene,
                    scene_cfg=pipeline.scene, information=information, nbv=NBVConfig(information=information),
                    edges=EdgePoints.from_bank(bank, pipeline.edge_points, model.symmetries),
                    aligner=frontend.pose_aligner(model) if learned else None,
                    center_o=frontend.center_o if learned else None,
                    bin_spec=(recorded_bin(dataset) if dataset is not None else None) or False)
    if ray is not None and learned and frontend_recipe is not None:
        import hashlib
        import pickle

        work.frontend_recipe = frontend_recipe
        work.frontend_key = hashlib.sha1(pickle.dumps(frontend_recipe)).hexdigest()
    result = EvaluationResult(part=model.name, config=config, information=information)

    done: dict[int, dict] = {}
    if resume_dir is not None:
        resume_dir = Path(resume_dir)
        resume_folder(resume_dir, _run_key(dataset, model, config, pipeline, paths, resume_key))
        for k in range(len(paths)):
            try:
                done[k] = json.loads((resume_dir / f"scene_{k:05d}.json").read_text())
            except (OSError, ValueError):
                continue
        if done:
            _LOG.info("resuming: %d of %d scenes done", len(done), len(paths))

    def finished(k: int, d: dict) -> None:
        if resume_dir is not None:
            atomic_write_json(resume_dir / f"scene_{k:05d}.json", d)
        done[k] = d

    from rich.progress import Progress

    with Progress(disable=not progress, transient=True) as bar:
        task = bar.add_task(f"evaluating {model.name}", total=len(paths), completed=len(done))
        todo = [(k, path) for k, path in enumerate(paths) if k not in done]
        try:
            if ray is not None and todo:
                from activepose.cluster import ray_imap, task_gpus

                gpus = task_gpus(getattr(getattr(frontend, "predictor", None), "device", "cpu")) if learned else 0.0
                for i, d in ray_imap(_ray_bin, todo, address=ray, args=(work,), num_gpus=gpus):
                    finished(todo[i][0], d)
                    bar.advance(task)
            else:
                for k, path in todo:
                    finished(k, _evaluate_bin(k, path, work))
                    bar.advance(task)
        finally:
            work.release()
    for k in range(len(paths)):  # in bin order, whatever order they finished in
        _merge(result, done[k])
    for name in config.ablations:
        result.records += _ablation_records(name, dataset, model, config, frontend, paths, loader, progress,
                                            pipeline, resume_dir, resume_key, ray, frontend_recipe)
    return result


def _ablation_records(name, dataset, model, config, frontend, paths, loader, progress, pipeline, resume_dir,
                      resume_key, ray, frontend_recipe) -> list[SceneRecord]:
    """The fixed runs of our method with ablation ``name``, on the same scenes (images measured again by a front end
    with the ablated settings: the detections are the same), as records of mode ``ablation-NAME``."""
    from .ablations import ABLATION_PREFIX, ablate
    from .frontend import LearnedFrontEnd

    abl = ablate(pipeline, name)
    fe = frontend
    if frontend is not None and abl.frontend != pipeline.frontend:
        fe = LearnedFrontEnd(frontend.predictor, frontend.bank, abl.frontend, model)
    recipe = None
    if frontend_recipe is not None:
        import functools

        recipe = functools.partial(_ablated_frontend, frontend_recipe, name, model)
    sub = evaluate_dataset(dataset, model, replace(config, policies=(), methods=(), ablations=()), fe, scenes=paths,
                           loader=loader, progress=progress, pipeline=abl,
                           resume_dir=None if resume_dir is None else Path(resume_dir) / f"{ABLATION_PREFIX}{name}",
                           resume_key=resume_key, ray=ray, frontend_recipe=recipe)
    return [replace(r, mode=f"{ABLATION_PREFIX}{name}") for r in sub.records if r.mode == "fixed"]


def _ablated_frontend(recipe: Callable, name: str, model):
    """A Ray worker's front end of ``recipe`` with ablation ``name``'s front-end settings."""
    from .ablations import ablate
    from .estimator import PipelineConfig
    from .frontend import LearnedFrontEnd

    fe = recipe()
    cfg = ablate(replace(PipelineConfig(), frontend=fe.config), name)
    return LearnedFrontEnd(fe.predictor, fe.bank, cfg.frontend, model)
