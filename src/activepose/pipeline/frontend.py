"""The learned per-frame front end: image → detections, centres with Σ_u, and orientation on demand.

One view goes through the detector and MEC-Net at once (:meth:`LearnedFrontEnd.measure`); the
orientation of a detection needs the part's translation first (the canonical re-crop scales the edge
RoI by the part's depth), so it is computed later, when the estimator asks for it through
:meth:`FrameMeasurement.orient`: canonical re-crop of that detection's edge map, LINE-2D, chamfer
re-rank, viewing-ray correction (:func:`activepose.match.estimate_orientation`).

The paper's ablations of that measurement are settings of :class:`FrontEndConfig`: ``orientation_input``
(MEC-Net's mask outline instead of its edge map), ``sequential`` (multi-scale templates without the
translation) and ``ray_correction`` (:mod:`activepose.pipeline.ablations`).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace

import numpy as np

from activepose.config import check_fields
from activepose.errors import InputError
from activepose.estimate import Measurements
from activepose.geometry import camera
from activepose.geometry.distortion import check_dist, undistort_image
from activepose.match.multiview import MultiViewParams, PoseAligner

from .maps import _Edge, mask_outline, ridges, silhouette_points

__all__ = ["FrontEndConfig", "FrameMeasurement", "LearnedFrontEnd", "ORIENTATION_INPUTS", "check_frame", "mask_outline",
           "ridges"]

ORIENTATION_INPUTS = ("edge", "mask")
"""The values of :attr:`FrontEndConfig.orientation_input`."""

_LOG = logging.getLogger(__name__)


@dataclass(frozen=True)
class FrontEndConfig:
    """Settings of a :class:`LearnedFrontEnd`."""

    min_sigma_px: float = 0.5
    """Floor on each axis of Σ_u (px): a clean crop's votes can report a sub-pixel spread that the network's
    own bias does not support, and a near-singular Σ_u would dominate every fit."""
    edge_floor: float = 0.1
    """Edge probability below which a pixel does not count in a detection's edge intensity."""
    thin: bool = True
    """Match on the ridge lines of the edge probability, not the probability: MEC-Net's edges are 2–4 px wide,
    which LINE-2D's gradient orientations and the chamfer would read as two edges."""
    ridge_threshold: float = 0.3
    """Edge probability a ridge pixel needs."""
    dense_radius_px: float = 0.0
    """Outline regions of edge probability above 0.5 that a disk of this radius (px) fits in, instead of their
    ridges (a thread's creases), for weights trained on outlined targets; 0: off."""
    dense_min_fraction: float = 0.02
    """``dense_radius_px`` applies only to parts whose templates have at least this share of their edge pixels in
    dense regions (:attr:`~activepose.match.TemplateBank.dense_fraction`)."""
    refine_center: bool = True
    """Report the centre refined by the chamfer alignment with each orientation; the estimator then uses it
    instead of the voted one (more precise)."""
    top_k: int = 5
    """Orientation hypotheses matched per detection (the best one after re-ranking is used)."""
    screen_radius: int | None = 16
    """Shifts (RoI px) LINE-2D's screening pass searches around the projection of the translation estimate:
    early translations are several px off; ``None``: the bank's own. Wider costs LINE-2D time."""
    screen_sigmas: float | None = 3.0
    """Narrow that search to this many σ of the projected translation uncertainty, never beyond
    ``screen_radius`` (``None``: always ``screen_radius``): a part seen in many views needs no wide search."""
    probe_box_scale: float = 0.7
    """Half the side of a probe's square box (:meth:`FrameMeasurement.probe`) as a fraction of the part's
    image radius (a part's visible box is smaller than the circle of its diameter)."""
    multiview: MultiViewParams | None = field(default_factory=MultiViewParams)
    """The estimator's multi-view pose refinement (orientation hypotheses refined on the edges of all views at
    once); ``None``: off (the mixture's heaviest component and the centres' translation)."""
    nbv_resolution: bool = True
    """NBV's measurement model takes this front end's resolution (:attr:`LearnedFrontEnd.resolution_px`) where
    its own is unset: a part imaged larger than MEC-Net's crop is measured no better; ``False``: the paper's."""
    orientation_input: str = "edge"
    """What LINE-2D and the chamfer re-rank of :meth:`FrameMeasurement.orient` read, at the same re-crop: ``"edge"``,
    MEC-Net's edge map (the method); ``"mask"``, the outline of MEC-Net's visible mask (:func:`mask_outline`), the
    paper's "edge map" ablation (``ablate(config, "edge")``): it has no inner edges, and has the occluders' borders.
    The per-frame measurement only: the multi-view pose refiner (:meth:`FrameMeasurement.maps`) still aligns MEC-Net's
    edges and masks (the paper has no refiner; ``multiview=None`` turns it off)."""
    sequential: bool = True
    """Orientation after the translation (the method, paper §3.3): the canonical re-crop at the translation estimate's
    depth. ``False``: the paper's "simultaneous" ablation (``ablate(config, "sequential")``): multi-scale templates
    (:class:`~activepose.match.MultiScaleBank`, 9 distances 0.35–0.9 m at the image's focal length; built on first use
    for each focal length and cached on disk, about 40 s for a part) matched around the detection's centre at the
    image's own scale, then the same chamfer re-rank at the matched template's depth. The translation estimate is not
    read (neither its depth nor the screening and near searches it sets), so a detection is matched once per view;
    the translation still comes from the multi-view centres. Needs the part's model (:class:`LearnedFrontEnd`)."""
    ray_correction: bool = True
    """The viewing-ray correction ``R_c_o = R_ray · R_template`` (paper §3.3.1, :func:`~activepose.match.ray_rotation`);
    ``False``: the ablation (``ablate(config, "ray")``): LINE-2D's answer, relative to a camera looking along the
    part's ray, is taken as the image camera's, wrong by the ray's angle off the optical axis (up to 36° at the corners
    of a 640×480 image with a 60° field of view). The chamfer re-rank still refines the hypotheses from there (at most
    3 × 6°), which on rendered parts 14–23° off-axis took back most of that error in most cases."""

    def __post_init__(self):
        check_fields(self, min_sigma_px="positive", edge_floor="fraction", ridge_threshold="fraction",
                     dense_radius_px="non-negative", dense_min_fraction="fraction", top_k="count",
                     screen_radius="index", screen_sigmas="positive", probe_box_scale="positive")
        if self.orientation_input not in ORIENTATION_INPUTS:
            raise InputError(f"FrontEndConfig.orientation_input must be one of {', '.join(ORIENTATION_INPUTS)}, got "
                             f"{self.orientation_input!r}")


@dataclass
class FrameMeasurement:
    """What the front end made of one image: ``D`` detections; the estimator's
    :class:`~activepose.estimate.ViewMeasurer` of that view (:meth:`orient`, :meth:`maps`, :meth:`probe`)."""

    measurements: Measurements
    """Centres ``u (D, 2)`` px and ``cov_u (D, 2, 2)`` px² (no orientations: see :meth:`orient`)."""
    boxes: np.ndarray
    """``(D, 4)`` xyxy px (mask-refined)."""
    scores: np.ndarray
    """``(D,)`` detector confidence."""
    intensity: np.ndarray
    """``(D,)`` mean edge probability of each detection's edge pixels, in [0, 1] (Σ_m of past views)."""
    image_size: tuple[int, int]
    """``(H, W)``."""
    K: np.ndarray
    """``(3, 3)`` intrinsics of the image."""
    seconds: dict[str, float]
    """``detect``, ``mecnet`` (MEC-Net + voting, both passes), ``edges`` (ridge extraction), ``undistort`` (only
    for an image with a lens distortion); ``orientation`` grows as :meth:`orient` is called."""
    _edges: list[_Edge] = field(repr=False, default_factory=list)
    _masks: list[_Edge] = field(repr=False, default_factory=list)
    _bank: object = field(repr=False, default=None)
    _config: FrontEndConfig = field(repr=False, default_factory=FrontEndConfig)
    _center_o: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(3))
    _image: np.ndarray | None = field(repr=False, default=None)
    _frontend: LearnedFrontEnd | None = field(repr=False, default=None)
    _multiscale: object = field(repr=False, default=None)
    _simultaneous: dict = field(repr=False, default_factory=dict)
    _outlines: dict = field(repr=False, default_factory=dict)
    orientations: dict[int, tuple[np.ndarray, float]] = field(default_factory=dict)
    """Detection → ``(R_c_o, score)`` of the orientations computed so far."""
    searches: dict[str, int] = field(default_factory=dict)
    """How :meth:`orient` searched when given hypotheses: ``near`` them only, or the whole bank after a ``fallback``."""

    def __len__(self) -> int:
        return len(self.boxes)

    def edge_map(self, det: int) -> np.ndarray:
        """``(H, W)`` float32 edge probability of detection ``det``."""
        return self._edges[det].full(*self.image_size)

    def mask_map(self, det: int) -> np.ndarray | None:
        """``(H, W)`` float32 visible-mask probability of detection ``det`` (``None`` if not kept)."""
        return self._masks[det].full(*self.image_size) if det < len(self._masks) else None

    def maps(self, det: int) -> tuple[np.ndarray, np.ndarray | None]:
        """``(edge_map, mask_map)`` of detection ``det``: what the multi-view pose refiner uses."""
        return self.edge_map(det), self.mask_map(det)

    def orientation_map(self, det: int) -> np.ndarray:
        """``(H, W)`` float32 map :meth:`orient` matches for detection ``det``: its edge map, or its mask's outline
        (:attr:`FrontEndConfig.orientation_input`; zeros without a mask)."""
        if self._config.orientation_input == "edge":
            return self.edge_map(det)
        if det >= len(self._masks):
            return np.zeros(self.image_size, np.float32)
        if det not in self._outlines:  # orient asks again as the translation moves
            m = self._masks[det]
            self._outlines[det] = _Edge(m.y0, m.x0, mask_outline(m.patch))
        return self._outlines[det].full(*self.image_size)

    searches_near = True
    """:meth:`orient` takes ``near`` (:class:`~activepose.estimate.ViewMeasurer`)."""

    def orient(self, det: int, t_c_o: np.ndarray, cov_t_c: np.ndarray | None = None, near=None
               ) -> tuple[np.ndarray, float, np.ndarray | None] | None:
        """``(R_c_o (3, 3), score, u (2,) or None)`` of detection ``det`` for a part whose vote point is at
        ``t_c_o (3,)`` m (camera frame): the best orientation and the vote point's image refined by aligning
        the template's edges with the edge map (chamfer, full resolution); ``None`` if no match.
        ``cov_t_c (3, 3)`` m²: the translation's covariance, which narrows the screening search
        (``FrontEndConfig.screen_sigmas``). ``near``: ``(R_c_o (k, 3, 3), max_deg, min_score)``, search the
        templates within ``max_deg`` of these first and the whole bank only where the best match there scores under
        ``min_score`` (:attr:`~activepose.estimate.OrientationConfig.local_deg`). With
        :attr:`FrontEndConfig.sequential` off, ``t_c_o`` only has to be valid: the answer is the detection's one
        multi-scale match, whatever the translation, and ``cov_t_c`` and ``near`` are not used."""
        t0 = time.perf_counter()
        try:
            t_c_o = np.asarray(t_c_o, float).reshape(3)
            if not np.all(np.isfinite(t_c_o)) or t_c_o[2] <= 0:
                return None
            if self._config.sequential:
                ms = self._match_at(det, t_c_o, cov_t_c, near)
            else:
                if det not in self._simultaneous:
                    self._simultaneous[det] = self._match_multiscale(det)
                ms = self._simultaneous[det]
            if not ms:
                return None
            R, score = ms[0]
            u = None
            t_ref = getattr(ms[0], "t_refined", None)
            if self._config.refine_center and t_ref is not None and t_ref[2] > 0:
                p = self.K @ (np.asarray(t_ref, float) + np.asarray(R, float) @ self._center_o)
                u = p[:2] / p[2]
            got = (np.asarray(R, float), float(np.clip(score, 1e-3, 1.0)), u)
            self.orientations[int(det)] = got
            return got
        finally:
            self.seconds["orientation"] = self.seconds.get("orientation", 0.0) + time.perf_counter() - t0

    def _match_at(self, det: int, t_c_o: np.ndarray, cov_t_c: np.ndarray | None, near) -> list:
        """:func:`~activepose.match.estimate_orientation`'s matches of detection ``det`` at ``t_c_o``."""
        from activepose.match import estimate_orientation

        cfg = self._config
        bank = self._screened_bank(t_c_o, cov_t_c)
        edge = self.orientation_map(det)
        ms = []
        if near is not None and hasattr(bank, "near"):
            R_near, max_deg, min_score = near
            ms = estimate_orientation(edge, t_c_o, self.K, bank, top_k=cfg.top_k, ray_correction=cfg.ray_correction,
                                      near=(R_near, max_deg))
            if ms and ms[0].score < min_score:
                ms = []
            self.searches["near" if ms else "fallback"] = self.searches.get("near" if ms else "fallback", 0) + 1
        if not ms:
            ms = estimate_orientation(edge, t_c_o, self.K, bank, top_k=cfg.top_k, ray_correction=cfg.ray_correction)
        return ms

    def _match_multiscale(self, det: int) -> list:
        """The multi-scale matches of detection ``det`` around its centre (``FrontEndConfig.sequential`` off)."""
        from activepose.match import RerankParams

        if self._multiscale is None:
            raise InputError("FrontEndConfig.sequential is off but this frame has no multi-scale template bank")
        cfg = self._config
        return self._multiscale.match(self.orientation_map(det), self.measurements.u[det], self.K, top_k=cfg.top_k,
                                      ray_correction=cfg.ray_correction, rerank=RerankParams())

    def _screened_bank(self, t_c_o: np.ndarray, cov_t_c: np.ndarray | None):
        """The bank to match with: screened over ``screen_radius``, or less where ``cov_t_c`` says the
        projection of ``t_c_o`` is good to a few pixels (``FrontEndConfig.screen_sigmas``)."""
        cfg, bank = self._config, self._bank
        if cfg.screen_sigmas is None or cov_t_c is None or bank is None:
            return bank
        cov = np.asarray(cov_t_c, float)
        if cov.shape != (3, 3) or not np.all(np.isfinite(cov)):
            return bank
        r = screen_radius_for(t_c_o, cov, self.K, bank, cfg.screen_sigmas, bank.match_params.screen_radius)
        if r == bank.match_params.screen_radius:
            return bank
        return self._frontend._match_bank(r) if self._frontend is not None else bank.with_params(screen_radius=r)

    def drop_image(self) -> None:
        """Let go of the image, the largest part of a view's memory: :meth:`probe` then measures nothing here (the
        maps, orientations and centres stay)."""
        self._image = None

    def probe(self, u: np.ndarray, radius_px: float):
        """MEC-Net on a square box centred at ``u (2,)`` px, of half side ``FrontEndConfig.probe_box_scale``
        × ``radius_px`` (the part's image radius): the measurement of a part that the detector missed or
        boxed badly, where the estimate says it is. Returns an :class:`~activepose.estimate.Probe`, or
        ``None`` when MEC-Net votes no centre there (:meth:`~activepose.estimate.ViewMeasurer.probe`)."""
        from activepose.estimate import Probe

        if self._image is None or self._frontend is None:
            return None
        t0 = time.perf_counter()
        try:
            u = np.asarray(u, float).reshape(2)
            h = float(self._config.probe_box_scale * radius_px)
            H, W = self.image_size
            if not (np.all(np.isfinite(u)) and np.isfinite(h) and h >= 2):
                return None
            box = np.array([[max(u[0] - h, 0.0), max(u[1] - h, 0.0), min(u[0] + h, W), min(u[1] + h, H)]])
            sub = self._frontend.measure_boxes(self._image, self.K, box, np.ones(1), keep_image=False)
        finally:
            self.seconds["probe"] = self.seconds.get("probe", 0.0) + time.perf_counter() - t0
        if len(sub) == 0:
            return None
        return Probe(sub.measurements.u[0], sub.measurements.cov_u[0], sub, 0)


def screen_radius_for(t_c_o: np.ndarray, cov_t_c: np.ndarray, K: np.ndarray, bank, sigmas: float,
                      max_radius: int) -> int:
    """LINE-2D screening radius (RoI px, a multiple of ``bank.match_params.screen_step``, in ``[0, max_radius]``)
    that covers ``sigmas`` σ of the image of ``t_c_o (3,)`` m with covariance ``cov_t_c (3, 3)`` m² (camera
    frame) at the bank's canonical scale, less what the screening spread absorbs (``screen_spread // 2``)."""
    from activepose.match.roi import canonical_side

    J = camera.project_jacobian(K, t_c_o[None], check=False)[0]
    sigma_px = float(np.sqrt(max(np.linalg.eigvalsh(J @ cov_t_c @ J.T)[-1], 0.0)))
    px_per_roi = float(canonical_side(t_c_o, K, bank.z_r, bank.roi_size, bank.focal).min()) / bank.roi_size
    p = bank.match_params
    need = sigmas * sigma_px / px_per_roi - p.screen_spread // 2
    if need <= 0:
        return 0
    return int(min(max_radius, p.screen_step * np.ceil(need / p.screen_step)))


def template_config(bank):
    """The :class:`~activepose.match.TemplateConfig` ``bank`` was built with (from its file's record; the defaults,
    with a warning, where that record does not read back)."""
    from activepose.config import ConfigError, from_dict
    from activepose.match import TemplateConfig

    recorded = getattr(bank, "meta", {}).get("config")
    if isinstance(recorded, dict):
        try:
            return from_dict(TemplateConfig, {k: v for k, v in recorded.items() if v is not None}, source="bank")
        except ConfigError as e:
            _LOG.warning("%s: the multi-scale templates use the default template settings", e)
    return TemplateConfig()


def check_frame(image, K, where: str = "image") -> tuple[np.ndarray, np.ndarray]:
    """Validate one view: ``image (H, W, 3)`` or ``(H, W)`` uint8 and ``K (3, 3)`` whose principal point
    lies inside it; returns ``(image (H, W, 3) uint8, K)``. ``where`` names the input in errors."""
    image = np.asarray(image)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise InputError(f"{where}: expected an (H, W, 3) image, got shape {image.shape}")
    if image.dtype != np.uint8:
        raise InputError(f"{where}: expected an image of uint8 pixels, got {image.dtype}")
    image = image[..., :3]
    K = camera.check_K(np.asarray(K, float))
    if K.shape != (3, 3):
        raise InputError(f"{where}: K must have shape (3, 3), got {K.shape}")
    H, W = image.shape[:2]
    cx, cy = K[0, 2], K[1, 2]
    # A principal point outside the image (or far off its centre) means K belongs to another camera
    # or resolution, e.g. a 1280×1024 K with a 640×480 image.
    off_centre = abs(cx - (W - 1) / 2) > 0.3 * W or abs(cy - (H - 1) / 2) > 0.3 * H
    if not (0 <= cx <= W - 1 and 0 <= cy <= H - 1) or off_centre:
        raise InputError(f"{where}: image size {W}×{H} disagrees with K (principal point {cx:.1f}, {cy:.1f})")
    return image, K


class LearnedFrontEnd:
    """Detector + MEC-Net per image, LINE-2D per detection on demand.

    >>> fe = LearnedFrontEnd(FramePredictor.load(), TemplateBank.cached(model))   # doctest: +SKIP
    >>> frame = fe.measure(image, K)                                               # doctest: +SKIP
    >>> estimator.add_view(frame.measurements, T_w_c, K, frame)  # the frame is a ViewMeasurer  # doctest: +SKIP
    """

    def __init__(self, predictor, bank, config: FrontEndConfig = FrontEndConfig(), model=None, multiscale=None):
        """``predictor``: a :class:`~activepose.net.FramePredictor`; ``bank``: the part's
        :class:`~activepose.match.TemplateBank`; ``model``: the part's
        :class:`~activepose.objects.ObjectModel`, needed when the weights vote for another point of the
        part than its origin (``predictor.vote_point``), and for ``config.sequential`` off unless ``multiscale`` is
        given; ``multiscale``: :class:`~activepose.match.MultiScaleBank` (or a list of them, one per focal length)
        to match with when ``config.sequential`` is off (:meth:`multiscale_bank`)."""
        self.predictor = predictor
        self.bank = bank
        self.config = config
        self.model = model
        """The part's :class:`~activepose.objects.ObjectModel`, or ``None``."""
        given = [] if multiscale is None else [multiscale] if hasattr(multiscale, "distances") else list(multiscale)
        self._multiscale = {float(b.focal): b for b in given}
        if not config.sequential and model is None and not self._multiscale:
            raise InputError("FrontEndConfig.sequential off (multi-scale templates) needs the part's model or a "
                             "MultiScaleBank: LearnedFrontEnd(..., model=...)")
        mode = getattr(predictor, "vote_point", "origin")
        if model is None and mode != "origin":
            raise InputError(f"these weights vote for the part's {mode}: give the front end the part's model")
        self.center_o = np.zeros(3) if model is None else model.vote_point(mode)
        """``(3,)`` m, object frame: the point whose images the voted centres are (give it to the
        :class:`~activepose.estimate.SceneEstimator`)."""

    def _match_bank(self, radius: int | None = None):
        """The bank the frames' ``orient`` matches with: :attr:`bank` screened over ``radius`` (default
        ``config.screen_radius``); one copy per radius sharing the arrays, made again only when :attr:`bank`
        is replaced."""
        r = self.config.screen_radius if radius is None else radius
        if r is None or self.bank.match_params.screen_radius == r:
            return self.bank
        got = getattr(self, "_screened", None)
        if got is None or got[0] is not self.bank:
            got = self._screened = (self.bank, {})
        if r not in got[1]:
            got[1][r] = self.bank.with_params(screen_radius=r)
        return got[1][r]

    def multiscale_bank(self, K: np.ndarray):
        """The :class:`~activepose.match.MultiScaleBank` for the focal length of ``K (3, 3)`` that frames match with
        when ``config.sequential`` is off: one given to the constructor, else built from the part's model with the
        template settings of :attr:`bank` (``MultiScaleBank.cached``: on disk, about 40 s the first time), kept."""
        from activepose.match import MultiScaleBank

        f = float(K[0, 0])
        for focal, got in self._multiscale.items():
            if abs(focal - f) <= 1e-3 * f:
                return got
        if self.model is None:
            raise InputError(f"no multi-scale template bank for focal length {f:.2f} px, and no part model to build "
                             "one from: LearnedFrontEnd(..., model=...)")
        got = self._multiscale[f] = MultiScaleBank.cached(self.model, K, config=template_config(self.bank))
        return got

    @property
    def dense_radius_px(self) -> float:
        """The radius of :attr:`FrontEndConfig.dense_radius_px` in use for this part: 0 when it is off, when
        the part's templates have no dense edge regions, or when MEC-Net learned the raw edge definition
        (weights whose ``edge_dense_radius_px`` is 0)."""
        frac = float(getattr(self.bank, "dense_fraction", 0.0))
        trained = float(getattr(self.predictor, "edge_dense_radius_px", 0.0)) > 0
        return self.config.dense_radius_px if trained and frac >= self.config.dense_min_fraction else 0.0

    @property
    def resolution_px(self) -> float | None:
        """Image size (px) of a part that fills MEC-Net's crop: the crop's side over the window's scale of the
        box (128 / 1.22 = 105 px); ``None`` for a predictor that does not say."""
        crop = getattr(getattr(getattr(self.predictor, "mecnet", None), "cfg", None), "crop", None)
        if crop is None:
            return None
        from activepose.net.predictor import INFERENCE_BOX_SCALE

        return float(crop) / INFERENCE_BOX_SCALE

    def information(self, info):
        """``info`` (an :class:`~activepose.nbv.InformationConfig`) with this front end's
        :attr:`resolution_px` where it has none and :attr:`FrontEndConfig.nbv_resolution` is on."""
        if info.resolution_px is not None or not self.config.nbv_resolution or self.resolution_px is None:
            return info
        return replace(info, resolution_px=self.resolution_px)

    def pose_aligner(self, model=None) -> PoseAligner | None:
        """The estimator's multi-view pose refiner for this part (``None`` when ``config.multiview`` is off);
        with the part's :class:`~activepose.objects.ObjectModel` it also weighs silhouettes against MEC-Net's
        masks (:attr:`~activepose.match.multiview.MultiViewParams.silhouette_weight`)."""
        if self.config.multiview is None:
            return None
        points = None if model is None else silhouette_points(model)
        return PoseAligner(self.bank, self.config.multiview, points_o=points, center_o=self.center_o,
                           edge_scale_m=self.edge_scale_m(model))

    def edge_scale_m(self, model=None) -> float | None:
        """:class:`~activepose.match.multiview.PoseAligner`'s ``edge_scale_m`` of MEC-Net's edge maps: its window
        (``INFERENCE_BOX_SCALE`` × a box about the part's diameter) over :attr:`FramePredictor.edge_pixels`;
        ``None`` without the part's diameter."""
        from activepose.net.predictor import INFERENCE_BOX_SCALE

        diameter = self.bank.meta.get("diameter") if model is None else model.diameter
        pixels = getattr(self.predictor, "edge_pixels", None)
        if diameter is None or not pixels:
            return None
        return INFERENCE_BOX_SCALE * float(diameter) / pixels

    def warmup(self, K: np.ndarray | None = None, size: tuple[int, int] | None = None) -> float:
        """Run every stage once on a synthetic frame of ``size`` ``(W, H)`` (default: the network's input
        size, else 640×480): numba compiles or loads LINE-2D's kernels on first use (~1–8 s), so per-view
        timings after this are steady-state. Returns the seconds it took."""
        t0 = time.perf_counter()
        W, H = size or self.predictor.image_size or (640, 480)
        if K is None:
            K = np.array([[W / 1.1547, 0, (W - 1) / 2], [0, W / 1.1547, (H - 1) / 2], [0, 0, 1.0]])
        blank = np.full((H, W, 3), 128, np.uint8)
        self.measure(blank, K, "warm-up frame")
        # A blank frame has no detections: run MEC-Net on a box too (torch builds its kernels on first use).
        self.predictor.predict_boxes(blank, np.array([[W / 2 - 24, H / 2 - 24, W / 2 + 24, H / 2 + 24]]), np.ones(1))
        edge = np.zeros((H, W), np.float32)
        cy, cx = H // 2, W // 2
        edge[cy - 20:cy + 20, cx - 30] = edge[cy - 20:cy + 20, cx + 30] = 1.0
        edge[cy - 20, cx - 30:cx + 30] = edge[cy + 20, cx - 30:cx + 30] = 1.0
        inside = np.pad(np.ones((41, 61), np.float32), ((cy - 20, H - cy - 21), (cx - 30, W - cx - 31)))
        frame = FrameMeasurement(Measurements(np.array([[cx, cy]], float), np.eye(2)[None]), np.zeros((1, 4)),
                                 np.ones(1), np.ones(1), (H, W), np.asarray(K, float), {}, _edges=[_Edge.of(edge)[0]],
                                 _masks=[_Edge.of(inside)[0]], _bank=self._match_bank(), _config=self.config,
                                 _multiscale=None if self.config.sequential else self.multiscale_bank(K))
        t_c_o = np.array([0.0, 0.0, float(self.bank.z_r)])
        frame.orient(0, t_c_o)
        if self.config.multiview is not None:  # the multi-view alignment's kernel too
            # with surface points and a mask: the silhouette's kernel too
            points = np.asarray(self.bank.edge_points_o[0, : max(int(self.bank.n_edge[0]), 1)], float)
            aligner = PoseAligner(self.bank, replace(self.config.multiview, iterations=1, polish_iterations=0),
                                  min_views=1, points_o=points)
            aligner(np.eye(3)[None], t_c_o, [(edge, np.eye(4), np.asarray(K, float), (edge > 0).astype(np.float32))])
        return time.perf_counter() - t0

    def measure(self, image: np.ndarray, K: np.ndarray, where: str = "image", dist=None) -> FrameMeasurement:
        """Detections of one ``image (H, W, 3) uint8`` with intrinsics ``K (3, 3)``; empty when nothing is found.

        ``dist``: the lens distortion of the image (OpenCV's ``k1, k2, p1, p2[, k3]``, or ``None``): the image is
        undistorted to the pinhole camera ``K`` first (:func:`~activepose.geometry.undistort_image`, maps cached
        per camera), so the frame, its centres and edge maps are all pinhole."""
        image, K = check_frame(image, K, where)
        dist = check_dist(dist, f"{where}: dist")
        t0 = time.perf_counter()
        if dist is not None:
            image = undistort_image(image, K, dist)
        t_undistort = time.perf_counter() - t0
        t0 = time.perf_counter()
        boxes, scores = self.predictor.detector.detect(image)
        t_detect = time.perf_counter() - t0
        frame = self.measure_boxes(image, K, boxes, scores, where)
        frame.seconds["detect"] = t_detect
        if dist is not None:
            frame.seconds["undistort"] = t_undistort
        return frame

    def measure_boxes(self, image: np.ndarray, K: np.ndarray, boxes: np.ndarray, scores: np.ndarray | None = None,
                      where: str = "image", keep_image: bool = True) -> FrameMeasurement:
        """MEC-Net on given ``boxes (N, 4)`` xyxy px of one ``image (H, W, 3) uint8`` instead of the detector's
        (``scores (N,)``, default 1); ``keep_image``: keep a reference to the image, for
        :meth:`FrameMeasurement.probe`."""
        image, K = check_frame(image, K, where)
        boxes = np.asarray(boxes, float).reshape(-1, 4)
        t1 = time.perf_counter()
        dets = self.predictor.predict_boxes(image, boxes, scores) if len(boxes) else []
        t2 = time.perf_counter()
        D = len(dets)
        u = np.array([d.center for d in dets], float).reshape(D, 2)
        cov = np.array([d.cov for d in dets], float).reshape(D, 2, 2)
        cov = 0.5 * (cov + np.swapaxes(cov, -1, -2)) + self.config.min_sigma_px ** 2 * np.eye(2)
        edges, masks, inten = [], [], np.ones(D)
        dense_r = self.dense_radius_px
        for i, d in enumerate(dets):
            y0, x0, patch = d.edge_window
            e, inten[i] = _Edge.of(np.asarray(patch, np.float32), self.config.thin, self.config.ridge_threshold,
                                   self.config.edge_floor, dense_r, origin=(y0, x0))
            edges.append(e)
            y0, x0, patch = d.mask_window
            masks.append(_Edge.of(np.asarray(patch, np.float32), origin=(y0, x0))[0])
        t3 = time.perf_counter()
        ok = np.all(np.isfinite(u), axis=1) & np.all(np.isfinite(cov), axis=(1, 2))
        if not ok.all():
            _LOG.warning("%s: %d detections with a non-finite centre dropped", where, int((~ok).sum()))
        keep = np.flatnonzero(ok)
        return FrameMeasurement(
            measurements=Measurements(u[keep], cov[keep]),
            boxes=np.array([dets[k].box for k in keep], float).reshape(-1, 4),
            scores=np.array([dets[k].score for k in keep], float),
            intensity=inten[keep],
            image_size=image.shape[:2],
            K=K,
            seconds={"detect": 0.0, "mecnet": t2 - t1, "edges": t3 - t2},
            _edges=[edges[k] for k in keep],
            _masks=[masks[k] for k in keep],
            _bank=self._match_bank(),
            _config=self.config,
            _center_o=self.center_o,
            _multiscale=None if self.config.sequential else self.multiscale_bank(K),
            _image=image if keep_image else None,
            _frontend=self if keep_image else None,
        )
