"""``ActivePoseEstimator``: the live API a robot program calls (e.g. from a ROS node).

>>> est = ActivePoseEstimator("zigzag", K)                 # built-in part, its shipped weights  # doctest: +SKIP
>>> est.add_view(image, T_w_c)                              # (H, W, 3) uint8, camera-to-world (4, 4)  # doctest: +SKIP
>>> nxt = est.next_best_view(candidate_T_w_c)               # (N, 4, 4)  # doctest: +SKIP
>>> robot.move_camera_to(nxt.T_w_c); est.add_view(robot.grab(), nxt.T_w_c)  # doctest: +SKIP
>>> for p in est.poses(): p.T_w_o, p.cov_t, p.cov_R, p.entropy_6d  # doctest: +SKIP

A view that fails validation (image size against K, a non-rigid camera pose, NaNs) raises a
``InputError`` naming the problem and leaves the state as it was; a view without detections is
accepted (it is evidence of absence) and logged.
"""

from __future__ import annotations

import hashlib
import itertools
import logging
import time
from dataclasses import dataclass, field

import numpy as np

from activepose.config import check_fields
from activepose.errors import InputError, real_array
from activepose.estimate import SceneConfig, SceneEstimator, ViewReport, part_volume
from activepose.estimate import confident as keep_confident
from activepose.geometry import camera, se3
from activepose.geometry.distortion import check_dist
from activepose.nbv import InformationConfig

from .frontend import FrameMeasurement, FrontEndConfig, LearnedFrontEnd

__all__ = ["PipelineConfig", "PartPose", "NextView", "ActivePoseEstimator", "load_part", "load_frontend"]

_LOG = logging.getLogger(__name__)


@dataclass(frozen=True)
class PipelineConfig:
    """Settings of the learned pipeline (front end, estimator, NBV)."""

    detector_threshold: float = 0.25
    """Detector score cut, below the single-image optimum (0.4): the multi-view estimator rejects false
    detections that do not triangulate, while a missed part cannot be recovered."""
    detector_flip: bool = False
    """The built-in detector also reads each frame mirrored and averages the two outputs (test-time flip,
    :func:`~activepose.detect.centernet.flip_average`): twice the detector's time per frame."""
    frontend: FrontEndConfig = field(default_factory=FrontEndConfig)
    """Per-frame settings (Σ_u floor, edge ridges, hypotheses per detection)."""
    scene: SceneConfig = field(default_factory=SceneConfig)
    """The multi-view estimator's settings (its ``association.workspace`` should be your bin; the default is the
    synthetic bin)."""
    occluder_bin: object | None = None
    """``BinSpec`` of your bin (world frame as :class:`~activepose.synth.BinSpec`), rendered as an occluder by
    the ``nbv-occlusion`` policy of :meth:`ActivePoseEstimator.next_best_view`; ``None``: only the estimated
    parts occlude each other."""
    information: InformationConfig = field(default_factory=InformationConfig)
    """NBV's measurement model (the front end's resolution is added where its ``resolution_px`` is unset and
    ``frontend.nbv_resolution`` is on)."""
    edge_points: int = 32
    """Template edge points per part and view for the orientation Fisher information."""
    threads: int | None = None
    """torch CPU threads (``None``: torch's default)."""

    def __post_init__(self):
        check_fields(self, detector_threshold="fraction", edge_points="count", threads="count")


@dataclass(frozen=True)
class PartPose:
    """One part's estimate, world frame."""

    id: int
    """Stable identifier."""
    T_w_o: np.ndarray
    """``(4, 4)`` pose: the orientation hypothesis that fits the edges of all its views best, after a joint
    refinement (``PipelineConfig.frontend.multiview``; else the heaviest orientation component and the
    centres' translation); identity rotation before any orientation."""
    cov_t: np.ndarray
    """``(3, 3)`` translation covariance (m², from the centres)."""
    cov_R: np.ndarray | None
    """``(3, 3)`` orientation covariance (rad², world-frame tangent) or ``None``."""
    entropy_t: float
    """Translation differential entropy (nats)."""
    entropy_R: float
    """Orientation mixture entropy bound (nats; NaN without orientation)."""
    entropy_6d: float
    """``h_6D`` (nats)."""
    n_views: int
    """Views whose detection is in the estimate."""
    support: float
    """``n_views / (n_views + views that should have seen it)``: a confidence for ranking picks."""
    alignment_cost: float = float("nan")
    """Mean truncated chamfer cost of the pose against its views' edges (0: every edge in place; NaN when
    not refined): a second confidence, high for a wrong pairing of two parts ("ghost")."""

    @classmethod
    def of(cls, o) -> PartPose:
        """From the estimator's :class:`~activepose.estimate.ObjectEstimate`."""
        return cls(o.id, o.T_w_o, o.cov_t, o.cov_R, o.entropy_t, o.entropy_R, o.entropy_6d, o.n_views, o.support,
                   o.alignment_cost)

    @property
    def sigma_t_mm(self) -> float:
        """1-σ translation uncertainty (mm): square root of the largest eigenvalue of ``cov_t``."""
        return float(1000.0 * np.sqrt(max(np.linalg.eigvalsh(self.cov_t)[-1], 0.0)))

    @property
    def sigma_R_deg(self) -> float:
        """1-σ rotation uncertainty (degrees), NaN without orientation."""
        if self.cov_R is None:
            return float("nan")
        return float(np.degrees(np.sqrt(max(np.linalg.eigvalsh(self.cov_R)[-1], 0.0))))


@dataclass(frozen=True)
class NextView:
    """The answer of :meth:`ActivePoseEstimator.next_best_view`."""

    index: int | None
    """Chosen candidate (``None``: no candidate)."""
    T_w_c: np.ndarray | None
    """``(4, 4)`` its pose."""
    predicted_entropy: np.ndarray
    """``(N,)`` predicted scene entropy (nats) after each candidate (NaN where not scored)."""
    ranking: np.ndarray
    """``(N,)`` candidate indices, best first (finite scores only)."""
    reason: str
    """The policy's reason (fallbacks say so)."""


def load_part(model):
    """An ``ObjectModel``, a built-in part name or a mesh path → ``ObjectModel``."""
    from activepose.objects import BUILTIN_PARTS, ObjectModel, builtin_part

    if isinstance(model, ObjectModel):
        return model
    if isinstance(model, str) and model in BUILTIN_PARTS:
        return builtin_part(model)
    return ObjectModel.from_file(model)


CALIBRATION_SEED = 7001
"""Seed of the bins the int8 networks are calibrated on (not one the benchmarks hold out)."""


def calibration_frames(model, views: int = 3):
    """What the int8 networks of ``model``'s weights are calibrated on (:class:`~activepose.nn.runtime.Calibration`):
    ``(image, boxes)`` of ``views`` views of six bins of the part rendered by ``synth``: each material (matte,
    metal, transparent) as the networks were trained on, and again under ``randomise="world"`` (other trays,
    lights, cameras, degradations), so that the int8 ranges hold for every look the networks know; the boxes are
    the parts' visible boxes. Rendered only where the quantized networks are not cached."""
    from activepose.nn.runtime import Calibration

    def make():
        from activepose.synth import SynthConfig, render_scene

        out = []
        for scene, (randomise, material) in enumerate(itertools.product(("basic", "world"),
                                                                        ("matte", "metal", "transparent"))):
            cfg = SynthConfig(views=views, parts=(8, 16), seed=CALIBRATION_SEED, randomise=randomise,
                              material=material)
            r = render_scene(model, cfg, scene, None)
            for v, arrays in enumerate(r["arrays"]):
                boxes = [[x, y, x + w, y + h] for g in r["info"][str(v)] if g["visib_fract"] > 0.3
                         for x, y, w, h in [g["bbox_visib"]]]
                out.append((arrays["rgb"], np.array(boxes, float).reshape(-1, 4)))
        return out

    return Calibration(f"{model.model_hash[:16]}_synth{CALIBRATION_SEED}x6x{views}", make)

def load_frontend(model, weights=None, config: PipelineConfig = PipelineConfig(), bank=None,
                  progress: bool = False, device="cpu", runtime: str = "auto") -> LearnedFrontEnd:
    """The learned front end of ``model``: ``weights`` (``None``: the shipped weights of the built-in part of
    that name, else the shipped generic ones) at ``config``'s detector threshold and threads, and the part's
    cached template bank. ``device``: where the networks run, ``"cpu"`` (default), ``"cuda"`` or ``"auto"``
    (:func:`~activepose.nn.device.resolve_device`); the template matching stays on the CPU. ``runtime``: what runs
    the networks' CPU inference (:mod:`activepose.nn.runtime`: ``auto``, ``torch``, ``openvino``, ``int8``; int8 is
    calibrated on :func:`calibration_frames` of ``model``)."""
    from activepose.match import TemplateBank
    from activepose.net import FramePredictor
    from activepose.nn.datasets import GENERIC_PART

    predictor = FramePredictor.load(weights, part=None if weights is not None else model.name,
                                    threshold=config.detector_threshold, threads=config.threads,
                                    flip=config.detector_flip, device=device, runtime=runtime,
                                    frames=calibration_frames(model))
    if weights is not None and predictor.part not in (model.name, GENERIC_PART):
        _LOG.warning("weights %s are for part %r, the model is %r", weights, predictor.part, model.name)
    bank = TemplateBank.cached(model, progress=progress) if bank is None else bank
    return LearnedFrontEnd(predictor, bank, config.frontend, model)


class ActivePoseEstimator:
    """Poses of every instance of one part in a bin, view by view, and where to look next."""

    def __init__(self, model="zigzag", K: np.ndarray | None = None, weights=None,
                 config: PipelineConfig = PipelineConfig(), bank=None, predictor=None, dist=None, device="cpu",
                 recorder=None):
        """``model``: ``ObjectModel``, built-in part name or mesh path; ``K (3, 3)``: the camera's intrinsics
        (or give ``K`` per view); ``weights``: a weights file from ``activepose train --export`` (``None``:
        the weights shipped for a built-in part); ``bank``/``predictor``: prebuilt ones to share; ``dist``: the
        camera's lens distortion, OpenCV's ``k1, k2, p1, p2[, k3]`` (``None``: a pinhole camera; or give it per
        view): each image is undistorted to the pinhole camera ``K`` before the front end; ``device``: where the
        networks run, ``"cpu"`` (default), ``"cuda"`` (an ``InputError`` where CUDA is not available) or
        ``"auto"`` (CUDA where available, else the CPU, logged); a given ``predictor`` runs where it was loaded.
        A property of the machine, not of the method: not a :class:`PipelineConfig` field. ``recorder``: a
        :class:`~activepose.pipeline.RerunRecorder` (``pip install activepose[viewer]``) that logs each view, the
        estimates after it and each next-best-view choice; closing it is the caller's."""
        from activepose.match import TemplateBank
        from activepose.nbv import EdgePoints
        from activepose.nn.device import resolve_device

        device = resolve_device(device)  # before the weights and the template bank: no CUDA fails at once
        self.model = load_part(model)
        self.K = None
        self.K = None if K is None else self._K(K)
        self.dist = check_dist(dist, "ActivePoseEstimator: dist")
        """``(5,)`` the camera's lens distortion, or ``None``."""
        self.config = config
        if predictor is None:
            self.frontend = load_frontend(self.model, weights, config, bank, device=device)
        elif weights is not None:
            raise InputError("give weights or a predictor, not both")
        elif getattr(predictor, "device", device).type != device.type:
            raise InputError(f"device {device}: the given predictor runs on {predictor.device}; load it on "
                             f"{device} (FramePredictor.load(device=...)) or pass device={str(predictor.device)!r}")
        else:
            self.frontend = LearnedFrontEnd(predictor, TemplateBank.cached(self.model) if bank is None else bank,
                                            config.frontend, self.model)
        self.bank = self.frontend.bank
        self.edges = EdgePoints.from_bank(self.bank, config.edge_points, self.model.symmetries)
        self.estimator = SceneEstimator(self.model, config.scene, self.frontend.pose_aligner(self.model),
                                        center_o=self.frontend.center_o)
        self.volume = part_volume(self.model)
        """The part's inside (:class:`~activepose.estimate.PartVolume`; ``None`` for an open mesh): what
        ``poses(confident=True)`` checks interpenetration with."""
        self.frames: list[FrameMeasurement] = []
        """What the front end made of each view added."""
        self.reports: list[ViewReport] = []
        """What the estimator did with each view."""
        self._vis = None  # the nbv-occlusion policy's renderer, made on first use
        self.timings: list[dict[str, float]] = []
        """Seconds per stage of each view: detect, mecnet, associate, translation, create, orientation, total."""
        self._seen: dict[bytes, int] = {}  # image digest -> the view it was added as
        self.frames_T_w_c: list[np.ndarray] = []
        """The camera pose each view was added with (as stated)."""
        self._notes: list[str] = []
        self.recorder = recorder
        """Logs views, estimates and choices (a :class:`~activepose.pipeline.RerunRecorder`), or ``None``."""

    @property
    def T_w_c(self) -> np.ndarray:
        """``(V, 4, 4)`` the camera poses in use: as added, or as corrected (``CameraConfig``)."""
        return self.estimator.T_w_c

    @property
    def view_residuals(self):
        """How each view's stated camera pose agrees with the others
        (:class:`~activepose.estimate.ViewResidual` per view: its correction, residual, whether it is left out)."""
        return self.estimator.view_residuals

    @property
    def warnings(self) -> list[str]:
        """What the estimator found wrong with the input (views left out, camera errors unlike the stated, images
        added twice, poses that repeat)."""
        return self._notes + list(self.estimator.warnings)

    def _note(self, text: str) -> None:
        if text not in self._notes:
            self._notes.append(text)
            _LOG.warning(text)

    def _K(self, K) -> np.ndarray:
        if K is None:
            if self.K is None:
                raise InputError("no intrinsics: pass K to ActivePoseEstimator(...) or to add_view")
            return self.K
        K = camera.check_K(real_array(K, "K"))
        if K.shape != (3, 3):
            raise InputError(f"K must have shape (3, 3), got {K.shape}")
        return K

    def add_view(self, image: np.ndarray, T_w_c: np.ndarray, K: np.ndarray | None = None, dist=None) -> ViewReport:
        """Add one view: ``image (H, W, 3)`` or ``(H, W)`` uint8 from a camera at ``T_w_c (4, 4)`` (camera-to-world,
        metres). ``K``, ``dist``: this view's intrinsics and lens distortion where they differ from the camera's
        (``dist`` zeros: a pinhole view). Raises ``InputError`` for invalid input, a camera more than 10 m from
        the origin included (a pose in millimetres); the state is unchanged then. An image already added is not
        added again: a warning (:attr:`warnings`) names the view, and its earlier report is returned."""
        t0 = time.perf_counter()
        where = f"view {len(self.frames)}"
        T_w_c = real_array(T_w_c, f"{where}: T_w_c")
        if T_w_c.shape != (4, 4):
            raise InputError(f"{where}: T_w_c must have shape (4, 4), got {T_w_c.shape}")
        se3.check_T(T_w_c, f"{where}: T_w_c")
        if np.linalg.norm(T_w_c[:3, 3]) > 10.0:  # no robot cell is that large: a pose in millimetres
            raise InputError(f"{where}: T_w_c puts the camera {np.linalg.norm(T_w_c[:3, 3]):.0f} m from the world "
                             "origin; poses are in metres (millimetres given?)")
        K = self._K(K)
        dist = self.dist if dist is None else check_dist(dist, f"{where}: dist")
        digest = hashlib.blake2b(np.ascontiguousarray(image).tobytes(), digest_size=16).digest()
        if digest in self._seen:  # a stale frame or a repeated call: it holds nothing new, and would count twice
            k = self._seen[digest]
            same = np.allclose(T_w_c, self.frames_T_w_c[k], atol=1e-9)
            self._note(f"{where}: the image is view {k}'s again" + ("" if same else ", with another camera pose (a "
                       "stale frame?)") + "; not added")
            return self.reports[k]
        for k, T in enumerate(self.frames_T_w_c):
            if np.allclose(T_w_c, T, atol=1e-6):
                self._note(f"{where}: the same camera pose as view {k} with another image (the bin changed, or the "
                           "pose is stale?)")
                break
        # A pinhole view keeps the front end's three-argument call (wrapped or substitute front ends).
        frame = (self.frontend.measure(image, K, where) if dist is None
                 else self.frontend.measure(image, K, where, dist=dist))
        if len(frame) == 0:
            _LOG.info("%s: no detections", where)
        report = self.estimator.add_view(frame.measurements, T_w_c, K, frame)
        self._seen[digest] = len(self.frames)
        self.frames_T_w_c.append(T_w_c.copy())
        self.frames.append(frame)
        self.reports.append(report)
        # New objects come from the last pool_views views: older images are probed rarely, and a long session
        # would keep every one (about 1 MB per 640x480 view).
        old = len(self.frames) - 1 - self.config.scene.association.pool_views
        if old >= 0 and hasattr(self.frames[old], "drop_image"):
            self.frames[old].drop_image()
        timing = dict(frame.seconds)
        timing.update({k: v for k, v in report.seconds.items() if k != "total"})
        # LINE-2D runs inside the estimator's orientation stage; report it once, as its own stage.
        timing["orientation"] = report.seconds.get("orientation", 0.0)
        timing["total"] = time.perf_counter() - t0
        self.timings.append(timing)
        if self.recorder is not None:
            k = len(self.frames) - 1
            self.recorder.log_view(k, T_w_c, K, image, frame)
            self.recorder.log_estimates(k, self.estimator.objects(rescue=False), self.model)
        return report

    def poses(self, min_support: float = 0.0, min_views: int = 2, confident: bool = False) -> list[PartPose]:
        """The parts estimated so far (world frame, metres), those seen in at least ``min_views`` views
        with ``support >= min_support``. Wrong pairings of identical parts ("ghosts") have low support, and so
        do parts first seen in the last views. ``confident=True``: only what
        :func:`~activepose.estimate.confident` keeps (support >= 0.5, an edge fit and a translation σ at most
        1.3 × and 2 × the bin's median, and no more than 5 % of the volume inside a better-fitting estimate):
        what to pick from."""
        if isinstance(min_support, bool) or not isinstance(min_support, int | float) or not 0 <= min_support <= 1:
            raise InputError(f"min_support must be a number in [0, 1], got {min_support!r}")
        if isinstance(min_views, bool) or not isinstance(min_views, int | np.integer) or min_views < 1:
            raise InputError(f"min_views must be a whole number >= 1, got {min_views!r}")
        objs = self.estimator.objects()
        keep = keep_confident(objs, volume=self.volume) if confident else np.ones(len(objs), dtype=bool)
        return [PartPose.of(o) for o, k in zip(objs, keep, strict=True)
                if k and o.support >= min_support and o.n_views >= min_views]

    @property
    def information(self):
        """NBV's measurement model: ``config.information`` with the front end's resolution
        (:meth:`~activepose.pipeline.LearnedFrontEnd.information`)."""
        return self.frontend.information(self.config.information)

    def belief(self, objects=None):
        """The estimate packed for NBV scoring (:class:`~activepose.nbv.SceneBelief`); ``objects``: the
        estimator's :meth:`~activepose.estimate.SceneEstimator.objects`, if already at hand (default: its
        poses before the rescue, ``objects(rescue=False)``)."""
        from activepose.nbv import pack_belief

        objects = self.estimator.objects(rescue=False) if objects is None else objects
        return pack_belief(objects, self.T_w_c, self.estimator.K, [f.intensity for f in self.frames], self.edges,
                           self.information)

    def _visibility(self, objects, cands: np.ndarray, K: np.ndarray) -> np.ndarray:
        """``(N, M)`` visible fraction of each of ``objects`` (the belief's parts, in order) from each candidate,
        rendered from the current estimate at the last image's size (one renderer, made on first use)."""
        from activepose.nbv import VisibilityConfig, VisibilityPredictor

        H, W = self.frames[-1].image_size
        if self._vis is None or (self._vis.config.width, self._vis.config.height) != (W, H):
            if self._vis is not None:
                self._vis.release()
            occ = self.config.occluder_bin
            self._vis = VisibilityPredictor(self.model, VisibilityConfig(width=W, height=H,
                                                                         bin=False if occ is None else occ))
        return self._vis.predict(np.stack([o.T_w_o for o in objects]), cands, K)

    def next_best_view(self, candidate_T_w_c: np.ndarray, K: np.ndarray | None = None,
                       policy: str = "nbv-occlusion",
                       target: int | None = None, seed: int | None = 0) -> NextView:
        """Rank candidate camera poses ``(N, 4, 4)`` by predicted scene entropy and return the best.

        ``policy``: ``nbv-occlusion`` (the default: least predicted entropy, each part's information weighted
        by its visible fraction rendered from the current estimate, ``PipelineConfig.occluder_bin`` included;
        it led or tied every other policy on every part measured), ``nbv`` (the
        paper's: every part seen in full from everywhere), ``random``, ``max-distance``, ``max-angle``;
        ``target``: a part id to reduce the entropy of, instead of the whole bin. Never raises for
        candidates that see nothing (it falls back to the farthest candidate and says so)."""
        from activepose.nbv import Decision, NBVConfig, make_policy

        cands = real_array(candidate_T_w_c, "candidate_T_w_c")
        if cands.ndim != 3 or cands.shape[1:] != (4, 4):
            raise InputError(f"candidate_T_w_c must have shape (N, 4, 4), got {cands.shape}")
        N = len(cands)
        if N == 0:
            return NextView(None, None, np.zeros(0), np.zeros(0, int), "no candidates")
        se3.check_T(cands, "candidate_T_w_c")
        Kc = np.array(np.broadcast_to(self._K(K), (N, 3, 3)))
        pol = make_policy(policy, self.edges, NBVConfig(information=self.information, target=target), seed=seed)
        visited = self.T_w_c if self.estimator.n_views else np.zeros((0, 4, 4))
        objects = self.estimator.objects(rescue=False)  # the rescue is paid in poses(), not at every view
        belief = self.belief(objects)
        visib = self._visibility(objects, cands, Kc) if pol.needs_visibility and len(belief) else None
        choice = pol.choose(Decision(belief, cands, Kc, np.arange(N), visited, visib))
        scores = np.asarray(choice.scores, float)
        fin = np.flatnonzero(np.isfinite(scores))
        ranking = fin[np.argsort(scores[fin], kind="stable")]
        i = choice.index
        if self.recorder is not None:
            self.recorder.log_candidates(max(len(self.frames) - 1, 0), cands, scores, i, Kc, choice.reason)
        return NextView(None if i is None else int(i), None if i is None else cands[int(i)].copy(), scores, ranking,
                        choice.reason)
