"""``ActiveSession``: the active loop (paper §4.2) over a dataset scene or a live camera callback.

Start from the initial views, then repeatedly: pack the estimate (:func:`build_belief`), predict
visibility if the policy wants it, ask the policy, acquire the chosen view, update the
:class:`~activepose.estimate.SceneEstimator`, record entropy, the view and (with ground truth) accuracy;
stop at the view budget or the entropy threshold (:class:`StoppingRule`). The candidate set is the
scene's views; the initial views are the same for every policy (DESIGN §5).

``measurements="simulated"`` draws each view's measurements once, from ground truth with the
simulator's view-dependent :class:`~activepose.estimate.NoiseModel` (visible fractions from the
dataset), so every policy sees the same realisation of a view. ``"learned"`` runs the
:class:`~activepose.pipeline.LearnedFrontEnd` (detector + MEC-Net, LINE-2D on demand) on the scene's
images, once per view (cached, so policies and the rank-correlation check see the same measurements).
"""

from __future__ import annotations

import copy
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from activepose.errors import InputError
from activepose.estimate import (
    SIMULATED_SCENE,
    Measurements,
    NoiseModel,
    SceneConfig,
    SceneEstimator,
    ViewMeasurer,
    simulate_view,
)
from activepose.estimate.collision import part_volume
from activepose.estimate.confidence import confident as estimate_confident
from activepose.estimate.simulate import confusion_axes
from activepose.evaluate import EvalConfig, evaluate_scene
from activepose.geometry import se3
from activepose.io import atomic_write_texts

from .information import (
    EdgePoints,
    InformationConfig,
    SceneBelief,
    build_belief,
    current_entropy,
    predict_entropy,
)
from .policies import Decision, Policy, StoppingRule, scene_objective

__all__ = ["ActiveConfig", "Acquired", "StepRecord", "ActiveResult", "ActiveSession", "MEASUREMENTS",
           "simulated_acquisitions", "learned_acquire", "pack_belief", "scene_ground_truth", "write_results"]

_LOG = logging.getLogger(__name__)

MEASUREMENTS = ("simulated", "learned")

@dataclass(frozen=True)
class ActiveConfig:
    """Settings of an :class:`ActiveSession`."""

    init_views: tuple[int, ...] = (0, 1)
    """Candidate indices acquired first, the same for every policy."""
    stop: StoppingRule = field(default_factory=StoppingRule)
    """View budget and entropy threshold."""
    information: InformationConfig | None = None
    """Measurement models of the belief and of the entropies recorded; ``None``: the NBV policy's own (so that
    the past views it scores against are weighed as its predictions are), else the defaults."""
    scene: SceneConfig = SIMULATED_SCENE
    """The estimator's settings (the default: those of the simulated-measurement benchmarks; the learned
    pipeline's are ``PipelineConfig().scene``)."""

    def __post_init__(self):
        if len(self.init_views) < 1:
            raise InputError("ActiveConfig.init_views needs at least one view (the paper starts from 2)")
        if len(set(self.init_views)) != len(self.init_views):
            raise InputError(f"ActiveConfig.init_views has repeats: {self.init_views}")


@dataclass(frozen=True)
class Acquired:
    """One acquired view."""

    measurements: Measurements
    """What the front end reports."""
    intensity: np.ndarray | None = None
    """``(D,)`` edge-map intensity of each detection in [0, 1] (``Σ_m`` of past views); ``None``: 1."""
    measurer: ViewMeasurer | None = None
    """Measures the view further on demand (:class:`~activepose.estimate.ViewMeasurer`: orientations when the
    measurements carry none, edge maps for the pose refiner, probes of missed parts); ``None``: nothing more."""
    seconds: dict[str, float] | None = None
    """Front-end time per stage (e.g. ``detect``, ``mecnet``, ``orientation``), kept by reference."""

    @classmethod
    def from_frame(cls, frame) -> Acquired:
        """From a :class:`~activepose.pipeline.FrameMeasurement` of the learned front end (its own measurer)."""
        return cls(frame.measurements, frame.intensity, frame, frame.seconds)


@dataclass(frozen=True)
class StepRecord:
    """The state after one step (step 0: the initial views)."""

    views: tuple[int, ...]
    """Candidate indices used so far, in acquisition order."""
    chosen: int | None
    """View added at this step (``None`` for the initial state)."""
    predicted_entropy: float
    """Scene objective (nats) predicted for ``chosen`` before acquiring it (NaN at step 0)."""
    entropy: float
    """Scene objective (nats, summed ``h_6D``) after the update."""
    entropy_same_parts: float
    """The objective after the update over the parts the prediction was made for (NaN at step 0)."""
    n_objects: int
    """Parts estimated."""
    add_rate: float
    """ADD* < 10 % diameter share of counted trials (NaN without ground truth)."""
    strict_rate: float
    """(5 mm, 10°) share (NaN without ground truth)."""
    reason: str
    """The policy's reason."""
    seconds: dict[str, float]
    """``belief``, ``visibility``, ``choose``, ``acquire``, ``update`` of this step."""
    n_trials: int = 0
    """Trials the rates count: (view used, part) pairs with the part visible > 75 % there (0 without ground
    truth)."""
    n_false: int = 0
    """Estimates matched to no part of the bin (within ADD* of one diameter, one to one; 0 without ground truth):
    wrong pairings of identical parts ("ghosts"), second estimates of a part, detections of nothing."""
    n_confident: int = 0
    """Estimates that :func:`~activepose.estimate.confident` keeps (support, fit, spread and room, with the session's
    part volume; what to pick from)."""
    n_false_confident: int = 0
    """False estimates among those."""
    n_correct_confident: int = 0
    """Confident estimates matched to a part with ADD* correct: the picks that would find their part where the
    estimate says."""


@dataclass(frozen=True)
class ActiveResult:
    """The whole run."""

    steps: tuple[StepRecord, ...]
    """One per step, the initial state first."""
    stop_reason: str
    """Why the loop ended."""
    estimator: SceneEstimator
    """The final estimate (``.objects()``)."""
    belief: SceneBelief
    """The final packed belief."""
    seconds: float
    """Wall time of the run."""

    @property
    def views(self) -> tuple[int, ...]:
        return self.steps[-1].views


def simulated_acquisitions(T_w_o: np.ndarray, T_w_c: np.ndarray, K: np.ndarray, visib: np.ndarray, model,
                           noise: NoiseModel | None = None, seed: int = 0) -> list[Acquired]:
    """Every candidate view's measurements, drawn once (``T_w_c (N, 4, 4)``, ``visib (N, G)``).

    The intensity of a detection is the true visible fraction of the part it comes from: the share
    of its edges the edge map would show (0.5 for a false detection).
    """
    noise = NoiseModel() if noise is None else noise
    rng = np.random.default_rng(seed)
    axes = confusion_axes(model.points, model.symmetries)
    K = np.broadcast_to(np.asarray(K, float), (len(T_w_c), 3, 3))
    out = []
    for v in range(len(T_w_c)):
        s = simulate_view(T_w_o, T_w_c[v], K[v], noise, rng, visib[v], model.symmetries, axes)
        inten = np.where(s.gt_index >= 0, visib[v][np.maximum(s.gt_index, 0)], 0.5)
        out.append(Acquired(s.measurements, inten))
    return out


def pack_belief(objs, T_w_c: np.ndarray, K: np.ndarray, intensity: list, edges: EdgePoints,
                config: InformationConfig | None = None) -> SceneBelief:
    """:func:`~activepose.nbv.information.build_belief` of estimator objects ``objs`` over the views used
    (``T_w_c (V, 4, 4)``, ``K (V, 3, 3)``), with ``intensity[k]`` the ``(D,)`` edge intensity of view ``k``'s
    detections (or ``None``: 1)."""
    det = {o.id: dict(zip(o.views, o.detections, strict=True)) for o in objs}

    def intensity_of(obj: int, k: int) -> float:
        a = intensity[k]
        d = det[obj].get(k)
        # Detections the estimator added by probing (ProbeConfig.enabled) are past the front end's list.
        return 1.0 if a is None or d is None or d >= len(a) else float(a[d])

    return build_belief(objs, T_w_c, K, edges, config or InformationConfig(), intensity_of)


def _acquired(got) -> Acquired:
    if isinstance(got, Acquired):
        return got
    if isinstance(got, Measurements):
        return Acquired(got)
    if hasattr(got, "measurements") and hasattr(got, "orient"):  # a FrameMeasurement (pipeline is above nbv)
        return Acquired.from_frame(got)
    raise TypeError(f"acquire() must return Acquired, Measurements or a FrameMeasurement, got {type(got).__name__}")


class ActiveSession:
    """The active loop's state: candidates, the estimator, the views used and the record.

    >>> s = ActiveSession.from_scene(scene, model, policy, edges)      # doctest: +SKIP
    >>> res = s.run(); [(r.chosen, r.entropy, r.strict_rate) for r in res.steps]  # doctest: +SKIP
    """

    def __init__(self, candidates: np.ndarray, K: np.ndarray, acquire: Callable[[int], Acquired | Measurements],
                 model, policy: Policy, edges: EdgePoints, config: ActiveConfig = ActiveConfig(),
                 visibility=None, ground_truth: tuple[np.ndarray, np.ndarray] | None = None, pose_refiner=None,
                 center_o: np.ndarray | None = None, recorder=None):
        """``candidates (N, 4, 4)`` camera poses, ``K (3, 3)`` or ``(N, 3, 3)``; ``acquire(index)`` moves
        the camera there and returns its measurements (a live camera, or a dataset); ``visibility``:
        a :class:`~activepose.nbv.visibility.VisibilityPredictor` for policies that need it;
        ``ground_truth``: ``(T_w_o (G, 4, 4), visib (N, G))`` to record accuracy; ``pose_refiner``: the
        estimator's multi-view pose refiner (:meth:`~activepose.pipeline.LearnedFrontEnd.pose_aligner`);
        ``center_o (3,)``: the point of the part whose images the centres are (the learned front end's
        :attr:`~activepose.pipeline.LearnedFrontEnd.center_o`; default the origin); ``recorder``: a
        :class:`~activepose.pipeline.RerunRecorder` that logs each view added, the estimates of each step and each
        choice with the candidates' scores."""
        self.candidates = se3.check_T(np.asarray(candidates, float).reshape(-1, 4, 4), "candidates")
        N = len(self.candidates)
        self.K = np.array(np.broadcast_to(np.asarray(K, float), (N, 3, 3)))
        bad = [v for v in config.init_views if not 0 <= v < N]
        if bad:
            raise InputError(f"initial views {bad} are not among the {N} candidates")
        self.acquire = acquire
        self.model = model
        self.policy = policy
        self.edges = edges
        self.config = config
        self.information = config.information or getattr(getattr(policy, "config", None), "information", None) \
            or InformationConfig()
        """The measurement models in use (see :attr:`ActiveConfig.information`)."""
        self.visibility = visibility
        self.ground_truth = ground_truth
        self.estimator = SceneEstimator(model, config.scene, pose_refiner, center_o=center_o)
        self.volume = part_volume(model)
        """The part's inside, for :func:`~activepose.estimate.confident`'s interpenetration test (``None`` without
        a usable mesh)."""
        self.views: list[int] = []
        self._intensity: list[np.ndarray | None] = []
        self.reports: list = []
        """One :class:`~activepose.estimate.ViewReport` per view added (the estimator's stage timings)."""
        self.acquired: list[Acquired] = []
        """What was acquired, per view added (front-end timings in ``.seconds``)."""
        self.recorder = recorder

    @classmethod
    def from_scene(cls, scene, model, policy: Policy, edges: EdgePoints, config: ActiveConfig = ActiveConfig(),
                   measurements: str = "simulated", noise: NoiseModel | None = None, seed: int = 0,
                   visibility=None, frontend=None, recorder=None) -> ActiveSession:
        """A dataset scene (``activepose.data.bop.BopScene``): its views are the candidates.

        ``measurements="learned"`` needs ``frontend`` (a :class:`~activepose.pipeline.LearnedFrontEnd`);
        ground truth, when the scene has it, is only used to record accuracy."""
        if measurements not in MEASUREMENTS:
            raise InputError(f"unknown measurements {measurements!r}; choose one of {', '.join(MEASUREMENTS)}")
        if measurements == "learned":
            if frontend is None:
                raise InputError("measurements='learned' needs a frontend (LearnedFrontEnd)")
            gt = None
            if scene.gt and scene.gt[0]:
                gt = scene_ground_truth(scene)
            return cls(scene.T_w_c, scene.K, learned_acquire(scene, frontend), model, policy, edges, config,
                       visibility, gt, frontend.pose_aligner(model), frontend.center_o, recorder=recorder)
        T_w_o, visib = scene_ground_truth(scene)
        return cls.simulated(scene.T_w_c, scene.K, T_w_o, visib, model, policy, edges, config, noise, seed, visibility,
                             recorder=recorder)

    @classmethod
    def simulated(cls, T_w_c: np.ndarray, K: np.ndarray, T_w_o: np.ndarray, visib: np.ndarray, model,
                  policy: Policy, edges: EdgePoints, config: ActiveConfig = ActiveConfig(),
                  noise: NoiseModel | None = None, seed: int = 0, visibility=None, recorder=None) -> ActiveSession:
        """Candidates ``T_w_c (N, 4, 4)`` over parts ``T_w_o (G, 4, 4)`` with visible fractions ``visib (N, G)``;
        measurements drawn once per view (:func:`simulated_acquisitions`)."""
        acq = simulated_acquisitions(T_w_o, T_w_c, K, visib, model, noise, seed)
        return cls(T_w_c, K, lambda v: acq[v], model, policy, edges, config, visibility, (T_w_o, visib),
                   recorder=recorder)

    # -- state ---------------------------------------------------------------------

    def _add(self, v: int) -> float:
        t0 = time.perf_counter()
        got = _acquired(self.acquire(int(v)))
        dt = time.perf_counter() - t0
        report = self.estimator.add_view(got.measurements, self.candidates[v], self.K[v], got.measurer)
        self.views.append(int(v))
        self._intensity.append(got.intensity)
        self.reports.append(report)
        self.acquired.append(got)
        if self.recorder is not None:
            frame = got.measurer if hasattr(got.measurer, "boxes") else None  # the learned front end's frame
            self.recorder.log_view(len(self.views) - 1, self.candidates[v], self.K[v], frame=frame,
                                   measurements=got.measurements, label=f"candidate {int(v)}")
        return dt

    def belief(self, estimator: SceneEstimator | None = None, views: list[int] | None = None,
               intensity: list | None = None, information: InformationConfig | None = None) -> SceneBelief:
        """The current estimate packed for scoring (estimator view ``k`` is candidate ``views[k]``), its past
        views weighed by ``information`` (default: :attr:`information`); the poses before the rescue
        (``SceneEstimator.objects(rescue=False)``), as the live estimator's."""
        est = self.estimator if estimator is None else estimator
        views = self.views if views is None else views
        inten = self._intensity if intensity is None else intensity
        return pack_belief(est.objects(rescue=False), self.candidates[views], self.K[views], inten, self.edges,
                           information or self.information)

    def objective(self, belief: SceneBelief, ids: np.ndarray | None = None) -> float:
        """The policy's objective (summed ``h_6D``, or its target part's) of ``belief``, over the parts
        with ``ids`` if given (to compare beliefs that know different parts)."""
        h = current_entropy(belief, self.information).h_6d[0]
        keep = np.ones(len(belief), bool) if ids is None else np.isin(belief.ids, ids)
        target = getattr(getattr(self.policy, "config", None), "target", None)
        return float(scene_objective(h[keep], belief.ids[keep], target))

    def evaluation(self):
        """:class:`~activepose.evaluate.SceneEvaluation` of the current estimate over the ground truth
        visible > 75 % in the views used (``None`` without ground truth)."""
        return self.evaluation_of(self.estimator, self.views)

    def accuracy(self) -> tuple[float, float]:
        """ADD* and (5 mm, 10°) rates over the ground truth visible > 75 % in the views used."""
        ev = self.evaluation()
        return (float("nan"), float("nan")) if ev is None else (ev.add_rate, ev.strict_rate)

    def decision(self, belief: SceneBelief) -> tuple[Decision, float]:
        remaining = np.setdiff1d(np.arange(len(self.candidates)), self.views)
        t0 = time.perf_counter()
        visib = None
        if self.policy.needs_visibility and self.visibility is not None and len(belief) and len(remaining):
            T_w_o = np.tile(np.eye(4), (len(belief), 1, 1))
            T_w_o[:, :3, :3] = belief.R[np.arange(len(belief)), np.argmax(belief.w, axis=1)]
            T_w_o[:, :3, 3] = belief.t
            visib = np.zeros((len(self.candidates), len(belief)))
            try:
                visib[remaining] = self.visibility.predict(T_w_o, self.candidates[remaining], self.K[remaining])
            except Exception as exc:  # a renderer failure must not stop the robot: score without it
                _LOG.warning("visibility prediction failed (%s); scoring with full visibility", exc)
                visib = None
        return Decision(belief, self.candidates, self.K, remaining, self.candidates[self.views], visib), \
            time.perf_counter() - t0

    def predicted(self, belief: SceneBelief, v: int, visib=None) -> float:
        """Objective predicted after candidate ``v`` (constant measurement quality, or with ``visib (M,)``)."""
        pe = predict_entropy(belief, self.candidates[v : v + 1], self.K[v : v + 1], self.edges,
                             self.information, None if visib is None else visib[None])
        target = getattr(getattr(self.policy, "config", None), "target", None)
        return float(scene_objective(pe.h_6d, belief.ids, target)[0])

    def outcomes(self, candidates: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """For each candidate (default: all remaining) the objective actually reached by acquiring it next,
        over the parts believed now, and the ids of those parts. Copies the estimator per candidate:
        for evaluating the prediction, not for the loop."""
        belief = self.belief()
        if candidates is None:
            candidates = np.setdiff1d(np.arange(len(self.candidates)), self.views)
        out = np.full(len(candidates), np.nan)
        for i, v in enumerate(candidates):
            est, got = self.estimator_with(int(v))
            b = self.belief(est, self.views + [int(v)], self._intensity + [got.intensity])
            out[i] = self.objective(b, belief.ids)
        return out, belief.ids

    def estimator_with(self, v: int) -> tuple[SceneEstimator, Acquired]:
        """A copy of the estimator updated with candidate ``v`` as the loop would (probing included), and what
        was acquired there; the session itself is unchanged. For evaluating choices (``outcomes``, the NBV
        oracle benchmark), not for the loop."""
        est = copy.deepcopy(self.estimator)
        got = _acquired(self.acquire(int(v)))
        est.add_view(got.measurements, self.candidates[v], self.K[v], got.measurer)
        return est, got

    def evaluation_of(self, estimator: SceneEstimator, views: list[int]):
        """:class:`~activepose.evaluate.SceneEvaluation` of ``estimator``'s objects over the ground truth visible
        > 75 % in ``views`` (candidate indices), as :meth:`evaluation` (``None`` without ground truth)."""
        return None if self.ground_truth is None else self._evaluate(estimator.objects(), views)

    def _evaluate(self, objs, views: list[int]):
        T_gt, visib = self.ground_truth
        T = np.stack([o.T_w_o for o in objs]) if objs else np.zeros((0, 4, 4))
        return evaluate_scene(T, T_gt, self.model.points, self.model, self.model.diameter, visib[list(views)],
                              config=EvalConfig())

    def timings_ms(self) -> dict[str, float]:
        """Mean milliseconds per view of each stage: the front end's (``detect``, ``mecnet`` for learned
        measurements) and the estimator's (``associate``, ``translation``, ``create``, ``orientation``,
        which holds LINE-2D for learned measurements; ``align``: the multi-view pose refinement)."""
        tot: dict[str, float] = {}
        for got, rep in zip(self.acquired, self.reports, strict=True):
            for k, v in (got.seconds or {}).items():
                if k != "orientation":  # LINE-2D runs inside the estimator's orientation stage, counted there
                    tot[k] = tot.get(k, 0.0) + v
            for k in ("associate", "translation", "create", "orientation"):
                tot[k] = tot.get(k, 0.0) + rep.seconds.get(k, 0.0)
        if self.estimator.pose_refiner is not None:
            tot["align"] = self.estimator.refine_seconds
        n = max(len(self.reports), 1)
        return {k: 1000.0 * v / n for k, v in tot.items()}

    # -- the loop ------------------------------------------------------------------

    def _record(self, chosen, predicted, entropy_same, reason, seconds, belief) -> StepRecord:
        if self.ground_truth is None:
            return StepRecord(tuple(self.views), chosen, predicted, self.objective(belief), entropy_same,
                              len(belief), float("nan"), float("nan"), reason, seconds)
        objs = self.estimator.objects()
        ev = self._evaluate(objs, self.views)
        confident = estimate_confident(objs, volume=self.volume)
        correct = np.zeros(len(objs), dtype=bool)
        correct[ev.match[(ev.match >= 0) & ev.add_ok]] = True
        return StepRecord(tuple(self.views), chosen, predicted, self.objective(belief), entropy_same, len(belief),
                          ev.add_rate, ev.strict_rate, reason, seconds, ev.n_trials, ev.n_false,
                          int(confident.sum()), int((ev.false_est & confident).sum()), int((correct & confident).sum()))

    def _log_step(self, r: StepRecord) -> None:
        if self.recorder is not None:
            k = len(self.views) - 1
            self.recorder.log_estimates(k, self.estimator.objects(rescue=False), self.model, r.entropy)

    def run(self, progress: Callable[[StepRecord], None] | None = None) -> ActiveResult:
        """Initial views, then policy-chosen views until the stopping rule; never raises on bad candidates."""
        t_start = time.perf_counter()
        steps: list[StepRecord] = []
        if not self.views:
            t0 = time.perf_counter()
            t_acq = sum(self._add(v) for v in self.config.init_views)
            t_upd = time.perf_counter() - t0 - t_acq
            t0 = time.perf_counter()
            belief = self.belief()
            steps.append(self._record(None, float("nan"), float("nan"), "initial views",
                                      {"acquire": t_acq, "update": t_upd, "belief": time.perf_counter() - t0}, belief))
            self._log_step(steps[-1])
            if progress:
                progress(steps[-1])
        else:
            belief = self.belief()
        stop = None
        while True:
            stop = self.config.stop.reason(len(self.views), self.objective(belief))
            if stop:
                break
            dec, t_vis = self.decision(belief)
            t0 = time.perf_counter()
            choice = self.policy.choose(dec)
            t_choose = time.perf_counter() - t0
            if self.recorder is not None:
                self.recorder.log_candidates(len(self.views) - 1, self.candidates, choice.scores, choice.index, self.K,
                                             choice.reason)
            if choice.index is None:
                stop = f"no view chosen: {choice.reason}"
                break
            v = int(choice.index)
            pred = self.predicted(belief, v)
            ids = belief.ids
            t0 = time.perf_counter()
            t_acq = self._add(v)
            t_upd = time.perf_counter() - t0 - t_acq
            t0 = time.perf_counter()
            belief = self.belief()
            t_bel = time.perf_counter() - t0
            same = self.objective(belief, ids)
            steps.append(self._record(v, pred, same, choice.reason,
                                      {"visibility": t_vis, "choose": t_choose, "acquire": t_acq, "update": t_upd,
                                       "belief": t_bel}, belief))
            self._log_step(steps[-1])
            if progress:
                progress(steps[-1])
        _LOG.info("active loop stopped: %s", stop)
        if self.recorder is not None and self.views:  # the final poses, the rescue's included: what is reported
            self.recorder.log_estimates(len(self.views) - 1, self.estimator.objects(), self.model,
                                        steps[-1].entropy if steps else None)
        return ActiveResult(tuple(steps), stop, self.estimator, belief, time.perf_counter() - t_start)


class learned_acquire:  # noqa: N801 - used like a function: acquire = learned_acquire(scene, frontend)
    """``acquire(view)`` over a dataset scene's images through the learned front end, each view measured
    once (undistorted first where the scene has a lens distortion, ``scene.dist``); ``.cache`` maps the views
    measured so far to their :class:`Acquired`.

    A view whose image is missing, unreadable or disagrees with its K is logged (naming the file and the
    problem), recorded in ``.failed`` and acquired as a view without detections, so the loop goes on."""

    def __init__(self, scene, frontend):
        self.scene = scene
        self.frontend = frontend
        self.cache: dict[int, Acquired] = {}
        self.failed: dict[int, str] = {}

    def __call__(self, v: int) -> Acquired:
        if v not in self.cache:
            sc = self.scene
            where = f"{sc.path} view {sc.im_ids[v]}"
            dist = getattr(sc, "dist", None)  # (V, 5) or None; loaders without it give pinhole images
            extra = {} if dist is None else {"dist": dist[v]}
            try:
                self.cache[v] = Acquired.from_frame(self.frontend.measure(sc.rgb(v), sc.K[v], where, **extra))
            except (OSError, ValueError) as exc:  # FileNotFoundError, PIL's decode errors, size checks
                _LOG.error("%s: skipped (%s)", where, exc)
                self.failed[v] = str(exc)
                self.cache[v] = Acquired(Measurements(np.zeros((0, 2)), np.zeros((0, 2, 2))))
        return self.cache[v]


def scene_ground_truth(scene) -> tuple[np.ndarray, np.ndarray]:
    """``T_w_o (G, 4, 4)`` and ``visib (V, G)`` of a ``BopScene`` (instances in ``scene_gt`` order)."""
    if not scene.gt or not scene.gt[0]:
        raise InputError(f"{scene.path}: no ground truth in view 0; simulated measurements need it")
    if scene.T_w_o is not None:
        T_w_o = scene.T_w_o
    else:
        T_w_o = np.array([scene.T_w_c[0] @ g["T_c_o"] for g in scene.gt[0]])
    G = len(T_w_o)
    visib = np.zeros((len(scene.gt), G))
    for v, view in enumerate(scene.gt):
        for g in view[:G]:
            visib[v, g["gt_id"]] = g["visib_fract"]
    return T_w_o, visib


def write_results(result: ActiveResult, scene, scene_id: int, csv_path, json_path=None, obj_id: int = 1,
                  policy: str = "", timings_ms: dict[str, float] | None = None, measurements: str = "",
                  skipped: dict[int, str] | None = None) -> None:
    """BOP results CSV (``scene_id,im_id,obj_id,score,R,t,time``, mm; one row per estimated part for each
    view used, the pose in that view's camera frame) and a JSON with world poses, covariances,
    entropies, the views chosen in order (DESIGN §5), ``timings_ms`` (mean ms per view and stage) and the views
    ``skipped`` (view index → why: an image that could not be read; they count as views without detections).
    Both written atomically and together (neither is replaced if the other cannot be written)."""
    import json
    from dataclasses import asdict
    from pathlib import Path

    csv_path = Path(csv_path)
    json_path = csv_path.with_suffix(".json") if json_path is None else Path(json_path)
    objs = result.estimator.objects()
    # each view's camera as the estimator corrected it (CameraConfig): the part in that camera's frame is then
    # free of the scene's common offset from the stated world frame
    T_w_c = result.estimator.T_w_c
    lines = ["scene_id,im_id,obj_id,score,R,t,time"]
    for k, v in enumerate(result.views):
        for o in objs:
            T = se3.inv_T(T_w_c[k]) @ o.T_w_o
            R = " ".join(f"{x:.8f}" for x in T[:3, :3].ravel())
            t = " ".join(f"{x:.4f}" for x in 1000.0 * T[:3, 3])
            lines.append(f"{scene_id},{scene.im_ids[v]},{obj_id},{o.support:.4f},{R},{t},{result.seconds:.4f}")
    doc = {
        "scene_id": scene_id,
        "policy": policy,
        "measurements": measurements,
        "timings_ms_per_view": timings_ms or {},
        "seconds": result.seconds,
        "units": {"t_w_o": "mm", "cov_t": "m^2", "cov_R": "rad^2 (world-frame tangent)", "entropy": "nats"},
        "views_chosen": [int(scene.im_ids[v]) for v in result.views],
        "stop_reason": result.stop_reason,
        "warnings": list(result.estimator.warnings),
        "views_skipped": [{"view": int(scene.im_ids[v]), "why": why} for v, why in sorted((skipped or {}).items())],
        "cameras_in_use": [{"view": int(scene.im_ids[v]), "R_w_c": T_w_c[k, :3, :3].tolist(),
                            "t_w_c": (1000.0 * T_w_c[k, :3, 3]).tolist()} for k, v in enumerate(result.views)],
        "view_residuals": [{**{k: _num(x) if isinstance(x, float) else x for k, x in asdict(r).items()},
                            "view": int(scene.im_ids[result.views[r.view]])}
                           for r in result.estimator.view_residuals],
        "objects": [{
            "id": o.id, "R_w_o": o.T_w_o[:3, :3].tolist(), "t_w_o": (1000.0 * o.t_w_o).tolist(),
            "cov_t": o.cov_t.tolist(), "cov_R": None if o.cov_R is None else o.cov_R.tolist(),
            "entropy_t": o.entropy_t, "entropy_R": None if np.isnan(o.entropy_R) else o.entropy_R,
            "entropy_6d": o.entropy_6d, "views": [int(scene.im_ids[v]) for v in (result.views[k] for k in o.views)],
            "support": o.support, "alignment_cost": _num(o.alignment_cost)} for o in objs],
        "nbv_entropy": {int(i): float(h) for i, h in zip(result.belief.ids, current_entropy(result.belief).h_6d[0],
                                                         strict=True)},
        "steps": [{"views": [int(scene.im_ids[v]) for v in r.views],
                   "chosen": None if r.chosen is None else int(scene.im_ids[r.chosen]),
                   "predicted_entropy": _num(r.predicted_entropy), "entropy": _num(r.entropy),
                   "n_objects": r.n_objects, "add_rate": _num(r.add_rate), "strict_rate": _num(r.strict_rate),
                   "reason": r.reason} for r in result.steps],
    }
    # together: a CSV is never left beside the JSON of another run
    atomic_write_texts({csv_path: "\n".join(lines) + "\n", json_path: json.dumps(doc, indent=1)})


def _num(x: float):
    return None if x is None or not np.isfinite(x) else float(x)
