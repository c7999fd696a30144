"""``SceneEstimator``: every part of one bin, updated view by view (paper §3, DESIGN §1).

Per view: detections are associated with the objects already known (:func:`association.associate`);
each object seen again is refined by Gauss-Newton from its previous estimate over all its views, and a
view that then fails the 99 % χ² deletion test is taken out of the object and its detection returned
to the pool; unexplained detections of all views form a pool from which new objects are triangulated
(:func:`association.propose_objects`); weakly supported objects whose every detection other
objects explain are dissolved and their detections handed over; optionally, objects seen in only two
views are measured by a ``probe`` callback in the views that lack them (``SceneConfig.probe_misses``);
finally every new (object, view) pair contributes its orientation measurement to the object's mixture.
All objects are handled together in batched calls.

With a ``pose_refiner`` (the learned pipeline's multi-view edge alignment,
:class:`~activepose.match.multiview.PoseAligner`) and per-view ``edges`` callbacks, the pose reported
for an object is the best of its orientation hypotheses (mixture components and single-view
measurements) after a joint refinement against the edges of every view that sees it; computed when
:meth:`SceneEstimator.objects` is asked, and again only once the object's observations changed.

The centres are images of one point of the part, ``center_o`` (the networks' vote point,
:func:`~activepose.objects.model.vote_point`; the origin by default), so the translation state is that
point's world position ``q``; an object's pose is ``t_w_o = q - R_w_o · center_o`` once its
orientation is known (and ``q`` before).

State is structure-of-arrays: observation ``(object, view)`` cells for the centres, a
:class:`~activepose.estimate.orientation.MixtureBank` whose slot is the view index for orientations.
"""

from __future__ import annotations

import inspect
import itertools
import logging
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from activepose.geometry import camera, se3, so3

from .association import AssociationConfig, Pool, associate, propose_objects
from .collision import part_volume
from .confidence import confident
from .orientation import Component, MixtureBank, mixture_entropy_upper_bound, symmetric_angle
from .translation import (
    CHI2_2DOF_95,
    CHI2_2DOF_99,
    cameras_from_poses,
    check_covariances,
    deletion_chi2,
    differential_entropy,
    gauss_newton,
    innovation_chi2,
)

__all__ = ["Measurements", "Probe", "SceneConfig", "ObjectEstimate", "ViewReport", "SceneEstimator"]

_LOG = logging.getLogger(__name__)

# The part size assumed when the estimator is given bare symmetry rotations (the built-in parts are 43–55 mm).
_DEFAULT_DIAMETER_M = 0.05

OrientFn = Callable[..., "tuple[np.ndarray, float] | tuple[np.ndarray, float, np.ndarray] | None"]
"""``orient(view, det, t_c_o (3,) m[, cov_t_c=(3, 3) m²])`` -> ``(R_c_o, score[, u_refined (2,) px])`` or ``None``:
the orientation of detection ``det`` for a part whose vote point is at ``t_c_o`` (camera frame). A callback with a
keyword parameter ``cov_t_c`` is also given the translation's covariance in the camera frame (how far the
projection of ``t_c_o`` may be off: e.g. for the search radius of the matching)."""
EdgesFn = Callable[[int, int], "np.ndarray | tuple[np.ndarray, np.ndarray | None]"]
"""``edges(view, det)`` -> ``(H, W)`` edge map of one detection, or ``(edge_map, mask)`` with its
``(H, W)`` visible-mask probability (or ``None``)."""
ProbeFn = Callable[[int, np.ndarray, float], "Probe | None"]
"""``probe(view, u (2,) px, radius_px)`` -> a :class:`Probe`, or ``None``: measure the part whose vote point
projects at ``u`` (image radius of the part ``radius_px``) without a detector box, e.g. MEC-Net on a crop
there (:meth:`activepose.pipeline.FrameMeasurement.probe`)."""
PoseRefiner = Callable[[np.ndarray, np.ndarray, list], "tuple[np.ndarray, np.ndarray, float] | None"]
"""``refine(R_w_o (H, 3, 3) hypotheses, q_w (3,), [(edge_map (H, W), T_w_c (4, 4), K (3, 3)[, mask]), ...])``
-> the best ``(R_w_o (3, 3), t_w_o (3,), cost)`` or ``None``: given the vote point's position ``q_w``, the
object frame's pose; ``mask``: the ``(H, W)`` visible-mask probability, in the views whose ``EdgesFn``
gave one."""


def takes_translation_covariance(fn: Callable) -> bool:
    """Whether an orientation callback ``fn`` takes the keyword argument ``cov_t_c`` (or any keyword): the
    estimator then gives it the translation's covariance (see :data:`OrientFn`)."""
    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):  # builtins without a signature: call them as documented
        return False
    return "cov_t_c" in params or any(p.kind is p.VAR_KEYWORD for p in params.values())


def check_thread_count(n, what: str) -> None:
    """Refuse a thread count ``n`` that is not an int >= 1 (bools included), naming the setting ``what``."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"{what} must be an int >= 1, got {n!r}")


def call_each(fn: Callable, items: Sequence, threads: int = 1) -> list[tuple[object, Exception | None]]:
    """``[(fn(item), None) or (None, exception)]`` in the order of ``items``, ``fn`` called from up to
    ``threads`` threads. An exception is returned, not raised, so that the caller meets it where a loop over
    ``items`` would have, with every earlier result used as that loop would have."""

    def one(item):
        try:
            return fn(item), None
        except Exception as exc:  # handed back to the caller, who decides (the callbacks are user code)
            return None, exc

    if threads <= 1 or len(items) < 2:
        return [one(x) for x in items]
    with ThreadPoolExecutor(min(threads, len(items))) as pool:
        return list(pool.map(one, items))


@dataclass(frozen=True)
class Measurements:
    """What the per-frame front end reports for one view: ``D`` detections. Validated on construction."""

    u: np.ndarray
    """``(D, 2)`` 2D object centres (px)."""
    cov_u: np.ndarray
    """``(D, 2, 2)`` their covariances (px²), symmetric positive definite."""
    R_c_o: np.ndarray | None = None
    """``(D, 3, 3)`` orientation measurements, or ``None`` (then supply ``orient`` to ``add_view``)."""
    score: np.ndarray | None = None
    """``(D,)`` confidence of each orientation (> 0); ``None`` means 1."""

    def __post_init__(self):
        u = np.asarray(self.u, dtype=float).reshape(-1, 2) if np.size(self.u) == 0 else np.asarray(self.u, float)
        if u.ndim != 2 or u.shape[1] != 2:
            raise ValueError(f"Measurements.u must have shape (D, 2), got {u.shape}")
        if not np.all(np.isfinite(u)):
            raise ValueError(f"Measurements.u (shape {u.shape}) contains NaN or infinite values")
        D = len(u)
        cov = np.asarray(self.cov_u, dtype=float)
        if D == 0:
            cov = cov.reshape(0, 2, 2)
        if cov.shape != (D, 2, 2):
            raise ValueError(f"Measurements.cov_u must have shape ({D}, 2, 2) to match u {u.shape}, got {cov.shape}")
        check_covariances(cov, "Measurements.cov_u")
        R = self.R_c_o
        if R is not None:
            R = np.asarray(R, dtype=float)
            if D == 0:
                R = R.reshape(0, 3, 3)
            if R.shape != (D, 3, 3):
                raise ValueError(f"Measurements.R_c_o must have shape ({D}, 3, 3), got {R.shape}")
            if D:
                so3.check_rotation(R, "Measurements.R_c_o")
        s = self.score
        if s is not None:
            s = np.asarray(s, dtype=float).reshape(-1)
            if s.shape != (D,):
                raise ValueError(f"Measurements.score must have shape ({D},), got {np.shape(self.score)}")
            if not np.all(np.isfinite(s) & (s > 0)):
                bad = s[~(np.isfinite(s) & (s > 0))]
                raise ValueError(f"Measurements.score must be positive and finite, got {bad}")
        for name, a in (("u", u), ("cov_u", cov), ("R_c_o", R), ("score", s)):
            if a is not None:
                a = np.array(a, copy=True)
                a.setflags(write=False)
            object.__setattr__(self, name, a)

    def __len__(self) -> int:
        return len(self.u)


@dataclass(frozen=True)
class Probe:
    """What a :data:`ProbeFn` measured: one centre, and the callbacks of that one measurement."""

    u: np.ndarray
    """``(2,)`` the voted centre (px)."""
    cov_u: np.ndarray
    """``(2, 2)`` its covariance (px²)."""
    orient: Callable[..., object] | None = None
    """``orient(t_c_o (3,)[, cov_t_c=(3, 3)])``: as an :data:`OrientFn` for this measurement (``None``: no
    orientation)."""
    edges: Callable[[], object] | None = None
    """``edges()``: as an :data:`EdgesFn` for this measurement (``None``: no edges)."""


@dataclass(frozen=True)
class SceneConfig:
    """Settings of a :class:`SceneEstimator`."""

    association: AssociationConfig = field(default_factory=AssociationConfig)
    """Gates of association and object creation (its ``workspace`` should be the bin)."""
    gate: float = CHI2_2DOF_99
    """χ²(2) deletion gate of a view already in an object's translation fit (99 %)."""
    orientation_gate_deg: float = 30.0
    """Max-mixture acceptance gate."""
    orientation_sigma_deg: float | None = None
    """Per-axis σ of an orientation measurement of score 1, for calibrated orientation covariances;
    ``None``: the paper's ``Λ = score·I``."""
    g_t: float = 1.0
    """Weight of the translation entropy in ``h_6D``."""
    g_phi: float = 1.0
    """Weight of the orientation entropy in ``h_6D``."""
    max_iter: int = 10
    """Gauss-Newton iteration cap of a translation update."""
    refined_center_sigma_px_per_mm: float = 0.0115
    """σ (px, per axis) of a centre refined by the orientation callback (its optional third return value,
    e.g. the chamfer alignment of the template's edges at full resolution) per mm of the part's diameter,
    and no less than ``refined_center_sigma_min_px``: 0.6 px for the 52 mm eye bolt, 1.0 px for the 90 mm
    fandisk. The alignment's error grows with the part: the refined centre's median error is 0.64 px on
    the eye bolt and 3.9 px on the fandisk (tuning bins). Fandisk tuning bins (6), 4 views, ADD*: 77.7 %
    at 0.6 px, 84.5 at 1.0, 87.3 at 1.2, 84.1 at 2; with σ a fraction of the *projected* diameter at the
    object's depth instead (1.0 px at 0.55 m, 0.7–1.4 px over the views) 80.0."""
    refined_center_sigma_min_px: float = 0.6
    """Floor of that σ (px): the small parts' calibration (median error 0.36 px, p90 1.1 px on held-out
    bins, against 1.0 / 2.5 px for the voted centre; eye_bolt (5 mm, 10°) 88.8 % at 0.6 px, 82.0 at 2)."""
    refined_center_gate: float = CHI2_2DOF_99
    """χ²(2) gate of a refined centre against the detection's own centre and Σ_u: a refinement that
    moved further belongs to a wrong orientation hypothesis and is ignored."""
    refined_center_score_knee: float = 0.0
    """Orientation score (in (0, 1]) below which a refined centre is trusted less: its σ is multiplied by
    ``(knee / score)²``; 0: off. The alignment of a poorly matched template is where the refined centre's
    gross errors are. Fandisk (shared28, 4 views, 16 bins): median error 0.3–0.5 px at every score, but
    more than 3 px off in 48 % of the centres scored below 0.5, 15 % at 0.5–0.6, 7 % at 0.6–0.7 and ≤ 2 %
    above. Scores are not comparable across parts (dsub's median is 0.77, the fandisk's 0.67), hence off
    by default; see the README's measurements before turning it on."""
    dissolve_interpenetrating: bool = False
    """After each update from the third view on, dissolve every object that shares more than 5 % of its volume
    with one that fits better (:func:`~activepose.estimate.collision.suppress_interpenetrating` over
    :meth:`SceneEstimator.objects`, ranked by the pose refiner's cost); its detections go back to the pool,
    and no two of them start an object again.
    Two parts cannot share space, and a wrong pairing of identical parts is placed where real parts are.
    Needs the part's ``ObjectModel`` (its mesh); without one it does nothing. Fandisk (16 bins, 8 views):
    false estimates 37.6 → 18.1 % (seed 901) and 41.8 → 19.7 % (seed 555), ADD* 94.7 → 94.4 % and
    90.2 → 92.2 %, unchanged at 4 views; built-in parts: ADD* unchanged but one din_clip trial, false
    estimates 14–100 % fewer at 8 views (README "Room")."""
    check_pair_orientation: bool = False
    """Dissolve an object seen in two views whose two orientation measurements disagree (fall in different
    mixture components), and never pair those two detections again: among identical parts a wrong
    pairing triangulates a "ghost" whose per-view orientations (matched at the ghost's depth) are
    unrelated. It costs the real parts whose one orientation is wrong until a third view supports them."""
    reorient_mm: float | None = None
    """Ask the ``orient`` callback again for an observation once its object's translation has moved more
    than this (mm) since the orientation was measured (the canonical re-crop's scale and the viewing
    ray come from the translation, and an object made from two views starts with the least accurate
    one); ``None``: each observation is asked once."""
    growth_gate: bool = True
    """A new-object hypothesis that holds both detections of a young (two-view) object plus others is
    refused when one of those others fails the object's χ²(2) association gate and, against the object
    refitted on its voted centres, the 95 % gate (``SceneEstimator._bad_growth``). Built-in parts'
    tuning bins: neutral (mean ADD* 4 v ; 8 v 96.8 ; 98.7 → 96.8 ; 98.9 %); README "The growth gate"."""
    refine_min_views: int = 2
    """Views with edges an object needs before the ``pose_refiner`` is asked for its pose."""
    refine_max_shift: float = 0.3
    """A refined translation further than this fraction of the part's diameter from the centres' fit is not
    used (the alignment slid onto a neighbour's edges); the refined orientation still is. Relative, since
    the centres' error grows with the part: voted centres are 0.7 px off (median) on the 52 mm eye bolt,
    8 px on the 90 mm fandisk (tuning bins, 4 views, fandisk ADD* 39 % at a 5 mm limit, 47 % at 0.3 d;
    no built-in part loses)."""
    rescue_fit_ratio: float | None = None
    """An object whose refined pose fits its views' edges worse than this many times the median of the bin's
    objects is refined again from other translations (``rescue_view_starts``, ``rescue_offsets``), with
    orientations measured anew there (``rescue_remeasure``); the pose that fits best is kept.
    ``None``: off. A translation 15–35 mm off (a crop re-cut in the wrong place, a voted centre 10–20 px off)
    gives wrong orientations, and the refiner, started there, stays in that basin, while its cost at the true
    pose is lower in 2 of 3 such cases (fandisk, seed 555, 4 views). With ``rescue_view_starts``, 0.9: fandisk,
    48 bins, ADD* at 4 views 90.9 → 93.4 % (1.1 with the offsets alone: 92.5). README "Rescue"."""
    rescue_min_cost: float = 1.0
    """An object goes through the rescue (``rescue_fit_ratio``) only if its cost is above this too: the alignment's
    mean truncated chamfer cost on its views' edges (0 perfect, 2 nothing in place). A pose that fits its edges
    well is left alone however well the bin's others fit. On the built-in parts, whose poses mostly fit below 0.8,
    the rescue then costs a tenth of its time for the same poses (zigzag, 16 bins, 4 views, ratio 0.9: 185 → 13
    objects rescued, 33.7 → 2.8 s, ADD* 97.3 % both); fandisk (16 bins of seed 555): 193 → 140 rescued, ADD* 90.1 %
    both (0.9: 90.1; 1.1: 89.4). The price: the built-in parts' gains from the rescue came from poses fitting below
    0.7 (dsub, 16 bins, 4 views: 94.6 % without the rescue and with the floor, 96.4 with the ratio alone; mean of
    six parts +0.6 points). ``0``: the ratio alone (the rescue before 2026-12-22), for about twice the time.
    README "Rescue"."""
    rescue_margin: float = 0.05
    """A pose refined from a rescue start replaces the first refinement only if it fits at least this fraction
    better (cost below ``(1 - margin)`` × the first's). Without it (0) a wrong pose that fits a little better
    (a neighbour's edges) replaced right ones: tube_fitting, 16 bins, 4 views, ADD* off 98.4, rescue 96.5,
    with 5 % 98.7; dsub 96.3, 97.7, 97.8; fandisk (48 bins) 90.9, 94.0, 93.2 (README "Rescue")."""
    rescue_offsets: tuple[float, ...] = (0.13, 0.27)
    """Offsets of starts along each world axis, both ways, as fractions of the part's diameter (12 mm and 24 mm
    for the fandisk): the second round's, about the best start when it fit better, and the first round's where
    ``rescue_view_starts`` finds none (or is off)."""
    rescue_view_starts: bool = True
    """The rescue's first round starts from the object's centres refitted without one view (objects in three or
    more views), without two (in four or five) and on the voted centres alone (where refined ones replaced
    some), instead of from ``rescue_offsets`` about the fit. What puts a pose in the wrong basin is a centre or
    two that pull the fit: a voted centre 10–20 px off (a box that holds a neighbour), or a refined one aligned
    with a wrong orientation; the fit without them is near the part. 1–16 starts instead of 12 (at most 11 at 4
    views, 9 at 8), each measured by LINE-2D in every view. ``False``: the offsets (the rescue before 2026-12-22).
    README "Rescue"."""
    rescue_first_offsets: tuple[float, ...] = ()
    """Offsets about the fit along each world axis, both ways, as fractions of the part's diameter, that join
    ``rescue_view_starts``' starts in the first round (``()``: the view starts alone). Where the view starts all
    miss (every centre of the object off the same way, a wrong crop in every view) the offsets are otherwise
    never tried. ``(0.13, 0.27)`` (the 12 starts of ``rescue_offsets``), fandisk, 48 bins, ADD* at 4 views 93.4 →
    94.3 % (+0.9 [+0.2, +1.8], paired), at 8 views 96.1 → 97.4 % (+1.3 [+0.5, +2.2]), for 1.8–3.3× the rescue's
    time; so off by default (README "Rescue")."""
    rescue_cov_scale: float = 0.0
    """The object's translation covariance is scaled by this before it goes with each rescue start to the
    ``orient`` callbacks, where it sets LINE-2D's screening search (``FrontEndConfig.screen_sigmas``). ``0``: each
    start is matched as the one point it is: the starts, 12–24 mm apart on the fandisk, already do the searching.
    ``1``: the object's own covariance (the rescue before 2026-12-22). Fandisk, 48 bins, ADD* at 4 / 8 views: 0
    92.5 / 96.3 %, 1 92.7 / 96.2 (paired −0.2 [−0.5, +0.1], +0.1); LINE-2D at the starts 31–39 % and the rescue 8–20 %
    faster (README "Rescue")."""
    rescue_remeasure: int | None = None
    """``None``: orientations measured anew (the ``orient`` callback of each view: LINE-2D for the learned
    front end) at every start before it is refined, most of the rescue's time. ``k``: each start refined with
    the object's own hypotheses first, then orientations measured at the vote points of the ``k`` best-fitting
    and refined again with them; ``0``: the object's own hypotheses only. Fandisk, 16 bins, 4 views, ADD* /
    ms per view: seed 555, ``None`` 87.6 / 2776, ``2`` 86.4 / 2065, ``0`` 86.4 / 1675 (off: 84.5 / 1113);
    seed 901, ``None`` 97.2 / 2519, ``2`` 97.0 / 1834. A wrong orientation refines to a wrong translation,
    so the search has to pair starts with orientations measured there (README "Rescue")."""
    refined_fallback: bool = True
    """A view failing the deletion test whose observation holds a refined centre gets its voted centre back
    and is judged again; only a voted centre that fails is taken out. The refined centre is the alignment of
    one orientation hypothesis: mostly within 1 px, but a wrong hypothesis puts it 10–20 px off (fandisk), and
    the detection itself is still that part's. Benchmark bins, 4 views, ADD*: fandisk (16 bins, probing on)
    81.1 → 82.7 %; built-in parts (4 bins, probing on) unchanged to +2.5 (dsub 91.7 → 94.2)."""
    probe_misses: bool = False
    """Where an object seen in ``probe_min_views`` to ``probe_max_views`` views projects inside a view without a
    detection of it (a miss: the detector merged it with a neighbour, or its box held the neighbour), ask that view's
    ``probe`` callback to measure it there (MEC-Net on a crop at the projection) and take the centre as the
    object's detection in that view if it passes the association gate and is not another object's
    detection of that view. Each (object, view) is probed again only once the object moved more than
    ``probe_move_mm``."""
    probe_min_views: int = 2
    """Views an object needs before its misses are probed."""
    probe_max_views: int = 2
    """Objects seen in more views than this are not probed: a two-view object is the one a third view
    settles (its depth rests on two rays), while the misses of an object seen three or more times are
    mostly occlusions, where MEC-Net's crop measures the occluder or a biased centre."""
    probe_move_mm: float = 3.0
    """Translation change (mm) after which a miss already probed is probed again."""
    callback_threads: int = 1
    """Threads that the ``orient`` callbacks of one update, the ``pose_refiner`` (one part each) and the
    rescue's starts are called from; their results are used in the order of one thread, so any count gives the
    same estimate. Give more than 1 only with thread-safe callbacks: the learned front end's are, and LINE-2D's
    compiled kernels release the GIL (``PipelineConfig.match_threads``, README "Rescue", "On two threads")."""

    def __post_init__(self):
        sig, floor = self.refined_center_sigma_px_per_mm, self.refined_center_sigma_min_px
        if not (np.isfinite(sig) and np.isfinite(floor) and sig >= 0 and floor >= 0 and max(sig, floor) > 0):
            raise ValueError("SceneConfig: refined_center_sigma_px_per_mm and refined_center_sigma_min_px must be "
                             f"finite, >= 0 and not both 0, got {sig} and {floor}")
        if not 0.0 <= self.refined_center_score_knee <= 1.0:  # also refuses NaN
            raise ValueError("SceneConfig: refined_center_score_knee must be in [0, 1], got "
                             f"{self.refined_center_score_knee}")
        if not 1 <= self.probe_min_views <= self.probe_max_views or not (np.isfinite(self.probe_move_mm)
                                                                         and self.probe_move_mm >= 0):
            raise ValueError("SceneConfig: need 1 <= probe_min_views <= probe_max_views and probe_move_mm finite "
                             f"and >= 0, got {self.probe_min_views}, {self.probe_max_views} and {self.probe_move_mm}")
        if self.rescue_fit_ratio is not None and not self.rescue_fit_ratio > 0.0:
            raise ValueError(f"SceneConfig: rescue_fit_ratio must be > 0 or None, got {self.rescue_fit_ratio}")
        if not (np.isfinite(self.rescue_min_cost) and self.rescue_min_cost >= 0):
            raise ValueError(f"SceneConfig: rescue_min_cost must be finite and >= 0, got {self.rescue_min_cost}")
        if not 0.0 <= self.rescue_margin < 1.0:  # also refuses NaN
            raise ValueError(f"SceneConfig: rescue_margin must be in [0, 1), got {self.rescue_margin}")
        if not all(np.isfinite(m) and m > 0 for m in self.rescue_offsets):
            raise ValueError(f"SceneConfig: rescue_offsets must be finite and > 0, got {self.rescue_offsets}")
        if not all(np.isfinite(m) and m > 0 for m in self.rescue_first_offsets):
            raise ValueError(
                f"SceneConfig: rescue_first_offsets must be finite and > 0, got {self.rescue_first_offsets}")
        if not isinstance(self.rescue_view_starts, (bool, np.bool_)):
            raise ValueError(f"SceneConfig: rescue_view_starts must be True or False, got {self.rescue_view_starts!r}")
        if not (np.isfinite(self.rescue_cov_scale) and self.rescue_cov_scale >= 0):
            raise ValueError(f"SceneConfig: rescue_cov_scale must be finite and >= 0, got {self.rescue_cov_scale}")
        k = self.rescue_remeasure
        if k is not None and (isinstance(k, bool) or not isinstance(k, int) or k < 0):
            raise ValueError(f"SceneConfig: rescue_remeasure must be an int >= 0 or None, got {k!r}")
        check_thread_count(self.callback_threads, "SceneConfig: callback_threads")


@dataclass(frozen=True)
class ObjectEstimate:
    """The state of one object."""

    id: int
    """Stable identifier (creation order)."""
    T_w_o: np.ndarray
    """``(4, 4)`` pose: ``R_w_o`` and ``t_w_o``."""
    t_w_o: np.ndarray
    """``(3,)`` translation (m): the multi-view edge alignment's when a pose refiner is set and it succeeded,
    else the fit of the centres (less ``R_w_o · center_o``)."""
    cov_t: np.ndarray
    """``(3, 3)`` covariance (m²) of the centres' fit: of the vote point's position (the origin's when
    ``center_o`` is the origin), without the orientation's share."""
    R_w_o: np.ndarray | None
    """``(3, 3)`` orientation: the pose refiner's best hypothesis when one is set, else the heaviest
    component; ``None`` without orientation measurements."""
    cov_R: np.ndarray | None
    """``(3, 3)`` covariance (rad², world-frame tangent) of the component nearest to ``R_w_o``."""
    components: tuple[Component, ...]
    """Orientation mixture, heaviest first; ``Component.measurements`` are view indices."""
    entropy_t: float
    """Translation differential entropy (nats)."""
    entropy_R: float
    """Upper bound of the orientation mixture entropy (nats) from the component covariances (NaN if none)."""
    entropy_6d: float
    """``g_t·entropy_t + g_phi·entropy_R``."""
    views: tuple[int, ...]
    """Views whose centre is in the translation fit."""
    detections: tuple[int, ...]
    """Detection index in each of ``views``."""
    rejected_views: tuple[int, ...]
    """Views whose detection was taken out by the χ² gate."""
    misses: int
    """Views in which the object projects inside the image, in front of the camera, yet has no detection."""
    alignment_cost: float = float("nan")
    """The pose refiner's cost of the pose (mean truncated chamfer per view, 0 perfect); NaN if not refined."""

    @property
    def n_views(self) -> int:
        return len(self.views)

    @property
    def support(self) -> float:
        """``n_views / (n_views + misses)``: near 1 for a real, unoccluded part; low for a wrong pairing
        (a "ghost" seen only where it was made) or a part hidden in most views. A ranking score."""
        return self.n_views / (self.n_views + self.misses)


@dataclass(frozen=True)
class ViewReport:
    """What :meth:`SceneEstimator.add_view` did with one view."""

    view: int
    """Index of the view."""
    matched: dict[int, int]
    """Detection index → id of the existing object it was associated with."""
    created: tuple[int, ...]
    """Ids of the objects created."""
    dissolved: tuple[int, ...]
    """Ids of young objects dissolved because better-supported objects took their detections."""
    rejected: tuple[tuple[int, int], ...]
    """``(object id, view)`` observations the χ² gate took out of objects."""
    reassigned: tuple[tuple[int, tuple[int, ...]], ...]
    """``(removed id, receiving ids)``: objects dissolved because others explained all their detections
    (a wrong pairing of identical parts, or one part split into two objects)."""
    unexplained: tuple[int, ...]
    """Detections of this view left in the pool."""
    observations: int
    """(object, view) observations this update added: the matched detections kept, plus every
    observation of each object created (the unit of the per-update timings)."""
    seconds: dict[str, float]
    """Time per stage: ``associate``, ``translation``, ``create``, ``probe``, ``orientation``, ``room`` (with
    ``SceneConfig.dissolve_interpenetrating``), ``total``."""
    probed: tuple[tuple[int, int], ...] = ()
    """``(object id, view)`` observations the ``probe`` callbacks added (``SceneConfig.probe_misses``)."""


class SceneEstimator:
    """All parts of one bin, estimated incrementally as views arrive.

    >>> cfg = SceneConfig(association=AssociationConfig(workspace=box))          # doctest: +SKIP
    >>> est = SceneEstimator(model.symmetries, cfg)                               # doctest: +SKIP
    >>> report = est.add_view(Measurements(u, cov_u, R_c_o, score), T_w_c, K)   # doctest: +SKIP
    >>> [(o.T_w_o, o.cov_t, o.entropy_6d, o.views) for o in est.objects()]     # doctest: +SKIP
    """

    def __init__(self, symmetries, config: SceneConfig = SceneConfig(), pose_refiner: PoseRefiner | None = None,
                 center_o: np.ndarray | None = None):
        """``symmetries``: the part's ``(S, 3, 3)`` symmetry rotations or its ``ObjectModel`` (whose diameter
        scales ``config.refine_max_shift`` and ``config.refined_center_sigma_px_per_mm``; 50 mm without one);
        ``pose_refiner``: see the module doc (``None``: poses from the mixture and the centres alone); it is
        given the vote point's position and must return the object frame's pose;
        ``center_o (3,)``: the point (m, object frame) whose images the centres are (default: the origin)."""
        self.config = config
        self.pose_refiner = pose_refiner
        self.center_o = se3.check_point(center_o, "center_o")
        self._diameter = float(getattr(symmetries, "diameter", _DEFAULT_DIAMETER_M))
        self._refined_sigma_px = max(config.refined_center_sigma_px_per_mm * 1e3 * self._diameter,
                                     config.refined_center_sigma_min_px)
        self._edges: list[EdgesFn | None] = []
        self._aligned: dict[int, tuple] = {}  # object -> (key, (R_w_o, t_w_o, cost) or None) of its last refinement
        self._rescued: dict[int, tuple] = {}  # object -> (key, (R_w_o, t_w_o, cost) or None): config.rescue_fit_ratio
        self.refine_seconds = 0.0
        """Time spent in the pose refiner so far (it runs when :meth:`objects` is asked, not per view)."""
        self.bank = MixtureBank(symmetries, config.orientation_gate_deg, config.orientation_sigma_deg)
        self._volume = part_volume(symmetries) if config.dissolve_interpenetrating else None
        self._T = np.zeros((0, 4, 4))
        self._R_c_w = np.zeros((0, 3, 3))
        self._t_c_w = np.zeros((0, 3))
        self._K = np.zeros((0, 3, 3))
        self._meas: list[Measurements] = []
        self._owner: list[np.ndarray] = []   # per view (D,): object id or -1
        self._fresh: list[np.ndarray] = []   # per view (D,): not yet tried for new objects
        self._orient: list[OrientFn | None] = []
        self._orient_cov: list[bool] = []  # per view: its orient callback takes the covariance too
        self.n_obj = 0
        self._alive = np.zeros(0, dtype=bool)
        self._t = np.zeros((0, 3))
        self._H = np.zeros((0, 3, 3))
        self._det = np.zeros((0, 0), dtype=int)      # (M, V) detection index or -1
        self._u = np.zeros((0, 0, 2))                # (M, V, 2) its centre, kept in step with _det
        self._cov = np.zeros((0, 0, 2, 2))           # (M, V, 2, 2) its covariance (identity where none)
        self._W = np.zeros((0, 0, 2, 2))             # (M, V, 2, 2) the inverse
        self._tried = np.zeros((0, 0), dtype=bool)   # (M, V) orientation of that cell already asked for
        self._t_asked = np.zeros((0, 0, 3))           # (M, V, 3) translation the callback was given there
        self._forbidden: set[tuple[int, int, int, int]] = set()  # detection pairs that may not start an object
        self._probe: list[ProbeFn | None] = []
        self._probes: list[dict[int, Probe]] = []  # per view: detection index -> the probe that made it
        self._probed_at: dict[tuple[int, int], np.ndarray] = {}  # (object, view) -> its position when probed
        self._rejected: list[set[int]] = []

    # -- properties ----------------------------------------------------------

    @property
    def n_views(self) -> int:
        return len(self._meas)

    @property
    def T_w_c(self) -> np.ndarray:
        """``(V, 4, 4)`` camera poses added so far."""
        return self._T.copy()

    @property
    def K(self) -> np.ndarray:
        """``(V, 3, 3)`` intrinsics of the views added so far."""
        return self._K.copy()

    # -- storage -------------------------------------------------------------

    def _grow_objects(self, n: int) -> np.ndarray:
        ids = np.arange(self.n_obj, self.n_obj + n)
        self.n_obj += n
        V = self.n_views
        self._alive = np.r_[self._alive, np.ones(n, dtype=bool)]
        self._t = np.concatenate([self._t, np.zeros((n, 3))])
        self._H = np.concatenate([self._H, np.tile(np.eye(3), (n, 1, 1))])
        self._det = np.concatenate([self._det, np.full((n, V), -1, dtype=int)])
        self._u = np.concatenate([self._u, np.zeros((n, V, 2))])
        self._cov = np.concatenate([self._cov, np.broadcast_to(np.eye(2), (n, V, 2, 2))])
        self._W = np.concatenate([self._W, np.broadcast_to(np.eye(2), (n, V, 2, 2))])
        self._tried = np.concatenate([self._tried, np.zeros((n, V), dtype=bool)])
        self._t_asked = np.concatenate([self._t_asked, np.zeros((n, V, 3))])
        self._rejected += [set() for _ in range(n)]
        self.bank.add_objects(n)
        return ids

    def _obs(self, objs: np.ndarray):
        """Observation arrays of objects: ``u (m, V, 2)``, ``W``, ``cov (m, V, 2, 2)``, ``valid (m, V)``."""
        return self._u[objs], self._W[objs], self._cov[objs], self._det[objs] >= 0

    def _attach(self, objs, w: int, dets) -> None:
        """Detections ``dets`` of view ``w`` now belong to objects ``objs`` (arrays or scalars alike)."""
        objs, dets = np.asarray(objs, dtype=int), np.asarray(dets, dtype=int)
        m = self._meas[w]
        self._det[objs, w] = dets
        self._owner[w][dets] = objs
        self._fresh[w][dets] = False
        self._u[objs, w] = m.u[dets]
        cov = m.cov_u[dets]
        self._cov[objs, w] = cov
        a, b, c = cov[..., 0, 0], cov[..., 0, 1], cov[..., 1, 1]
        det = a * c - b * b
        self._W[objs, w] = np.stack([np.stack([c, -b], -1), np.stack([-b, a], -1)], -2) / det[..., None, None]

    def _detach(self, o: int, w: int) -> None:
        """View ``w`` no longer observes object ``o``; its detection goes back to the pool, fresh."""
        d = self._det[o, w]
        self._det[o, w] = -1
        self._cov[o, w] = self._W[o, w] = np.eye(2)
        self._tried[o, w] = False
        self._owner[w][d] = -1
        self._fresh[w][d] = True

    # -- the update ----------------------------------------------------------

    def add_view(
        self,
        measurements: Measurements,
        T_w_c: np.ndarray,
        K: np.ndarray,
        orient: OrientFn | None = None,
        edges: EdgesFn | None = None,
        probe: ProbeFn | None = None,
    ) -> ViewReport:
        """Take one view: detections ``measurements`` seen by a camera at ``T_w_c (4, 4)`` with intrinsics ``K (3, 3)``.

        ``orient(view, det, t_c_o)`` -> ``(R_c_o, score)`` or ``None`` supplies orientations when the
        measurements carry none (the canonical re-crop needs the translation first; ``t_c_o`` is the vote
        point's position in the camera frame); it is kept and may be called later for this view's detections
        when they start a new object. It may return a refined centre ``u (2,)`` px (the vote point's image)
        as a third value: the observation then uses it, with σ from
        ``refined_center_sigma_px_per_mm`` (at least ``refined_center_sigma_min_px``), and the object's
        translation is fitted again. A callback with a keyword parameter ``cov_t_c`` is also given the
        translation's ``(3, 3)`` covariance (m², camera frame). ``edges(view, det)`` -> ``(H, W)`` edge map of
        a detection, for the pose refiner. ``probe(view, u, radius_px)`` measures a part at a given place of
        this view without a detection (see ``SceneConfig.probe_misses``); kept, and called for this view in
        later updates too.
        Raises ``ValueError`` for invalid inputs; the state is unchanged then.
        """
        t_start = time.perf_counter()
        if not isinstance(measurements, Measurements):
            raise ValueError(f"measurements must be a Measurements, got {type(measurements).__name__}")
        T_w_c = np.asarray(T_w_c, dtype=float)
        if T_w_c.shape != (4, 4):
            raise ValueError(f"T_w_c must have shape (4, 4), got {T_w_c.shape}")
        se3.check_T(T_w_c, "T_w_c")
        K = camera.check_K(np.asarray(K, dtype=float))
        if K.shape != (3, 3):
            raise ValueError(f"K must have shape (3, 3), got {K.shape}")
        if measurements.R_c_o is None and orient is None and len(measurements):
            _LOG.debug("view %d: no orientation measurements and no orient callback", self.n_views)

        v = self.n_views
        R_c_w, t_c_w = cameras_from_poses(T_w_c)
        self._T = np.concatenate([self._T, T_w_c[None]])
        self._R_c_w = np.concatenate([self._R_c_w, R_c_w[None]])
        self._t_c_w = np.concatenate([self._t_c_w, t_c_w[None]])
        self._K = np.concatenate([self._K, K[None]])
        self._meas.append(measurements)
        D = len(measurements)
        self._owner.append(np.full(D, -1, dtype=int))
        self._fresh.append(np.ones(D, dtype=bool))
        self._orient.append(orient)
        self._orient_cov.append(orient is not None and takes_translation_covariance(orient))
        self._edges.append(edges)
        self._probe.append(probe)
        self._probes.append({})
        self._det = np.concatenate([self._det, np.full((self.n_obj, 1), -1, dtype=int)], axis=1)
        self._u = np.concatenate([self._u, np.zeros((self.n_obj, 1, 2))], axis=1)
        self._cov = np.concatenate([self._cov, np.broadcast_to(np.eye(2), (self.n_obj, 1, 2, 2))], axis=1)
        self._W = np.concatenate([self._W, np.broadcast_to(np.eye(2), (self.n_obj, 1, 2, 2))], axis=1)
        self._tried = np.concatenate([self._tried, np.zeros((self.n_obj, 1), dtype=bool)], axis=1)
        self._t_asked = np.concatenate([self._t_asked, np.zeros((self.n_obj, 1, 3))], axis=1)
        seconds: dict[str, float] = {}

        # 1. associate with the objects already known
        t0 = time.perf_counter()
        alive = np.flatnonzero(self._alive)
        matched: dict[int, int] = {}
        if len(alive) and D:
            cov_t = np.linalg.inv(self._H[alive])
            m, d, _ = associate(self._t[alive], cov_t, measurements.u, measurements.cov_u,
                                R_c_w, t_c_w, K, self.config.association.gate)
            objs = alive[m]
            self._attach(objs, v, d)
            matched = {int(a): int(b) for a, b in zip(d, objs, strict=True)}
        seconds["associate"] = time.perf_counter() - t0

        # 2. refine the objects seen again; take out views failing the deletion test
        t0 = time.perf_counter()
        rejected: list[tuple[int, int]] = []
        seen = np.array(sorted(set(matched.values())), dtype=int)
        if len(seen):
            rejected = self._refine(seen)
        seconds["translation"] = time.perf_counter() - t0

        # 3. new objects from the pool; objects whose detections others explain dissolved
        t0 = time.perf_counter()
        created, dissolved = self._create()
        reassigned = self._reclaim(rejected)
        created = [o for o in created if self._alive[o]]
        seconds["create"] = time.perf_counter() - t0

        # 4. objects missing in views where they should appear: measured there, at their projection
        t0 = time.perf_counter()
        probed: list[tuple[int, int]] = []
        if self.config.probe_misses:
            probed, more = self._probe_misses()
            rejected += more
        seconds["probe"] = time.perf_counter() - t0

        # 5. an orientation measurement for every observation that has not had its chance yet
        t0 = time.perf_counter()
        if self.config.reorient_mm is not None:
            self._forget_stale_orientations()
        self._add_orientations(np.argwhere(self._alive[:, None] & (self._det >= 0) & ~self._tried))
        if self.config.check_pair_orientation:
            for o in self._inconsistent_pairs():
                dissolved.append(o)
                created = [c for c in created if c != o]
        seconds["orientation"] = time.perf_counter() - t0

        # 6. objects sharing space with one that fits better (SceneConfig.dissolve_interpenetrating)
        if self._volume is not None and self.n_views >= 3:
            t0 = time.perf_counter()
            gone = self._dissolve_interpenetrating()
            dissolved += gone
            created = [c for c in created if c not in gone]
            seconds["room"] = time.perf_counter() - t0
        seconds["total"] = time.perf_counter() - t_start
        matched = {d: o for d, o in matched.items() if self._owner[v][d] == o}
        return ViewReport(
            view=v,
            matched=matched,
            created=tuple(int(o) for o in created),
            dissolved=tuple(int(o) for o in dissolved),
            rejected=tuple(rejected),
            reassigned=tuple(reassigned),
            unexplained=tuple(int(d) for d in np.flatnonzero(self._owner[v] < 0)),
            observations=len(matched) + int((self._det[created] >= 0).sum()),
            seconds=seconds,
            probed=tuple(probed),
        )

    def _refine(self, objs: np.ndarray) -> list[tuple[int, int]]:
        """Gauss-Newton on ``objs`` from their current estimates; iteratively reject the worst failing view."""
        rejected: list[tuple[int, int]] = []
        todo = objs
        for _ in range(2 * self.n_views):  # each view may fall back to its voted centre once, then go
            u, W, cov, valid = self._obs(todo)
            t, H, _cost, _it, ok = gauss_newton(self._t[todo], u, W, valid, self._R_c_w, self._t_c_w, self._K,
                                                self.config.max_iter)
            self._t[todo[ok]] = t[ok]
            self._H[todo[ok]] = H[ok]
            d2 = deletion_chi2(t, H, u, W, cov, valid, self._R_c_w, self._t_c_w, self._K)
            d2 = np.where(np.isnan(d2), -np.inf, d2)
            worst = np.argmax(d2, axis=1)
            fail = ok & (d2[np.arange(len(todo)), worst] > self.config.gate) & (valid.sum(axis=1) >= 3)
            if not fail.any():
                break
            for o, w in zip(todo[fail], worst[fail], strict=True):
                o, w = int(o), int(w)
                if self.config.refined_fallback and self._uses_refined(o, w):
                    self._attach(o, w, self._det[o, w])  # back to the voted centre, then judged again
                    continue
                self._release(o, w)
                self._rejected[o].add(w)
                rejected.append((o, w))
            todo = todo[fail]
        return rejected

    def _uses_refined(self, o: int, w: int) -> bool:
        """Whether observation ``(o, w)`` holds a refined centre rather than its detection's voted one."""
        return bool(np.any(self._u[o, w] != self._meas[w].u[self._det[o, w]]))

    def _release(self, o: int, w: int) -> None:
        """Take view ``w`` out of object ``o``; its detection goes back to the pool."""
        self._detach(o, w)
        if w < self.bank.n_slots and self.bank.assign[o, w] >= 0:
            self.bank.remove(np.array([o]), np.array([w]))

    def _dissolve(self, o: int) -> None:
        for w in np.flatnonzero(self._det[o] >= 0):
            self._detach(o, int(w))
        self._alive[o] = False
        self.bank.clear(np.array([o]))

    def _pool(self) -> Pool:
        young = self._alive & ((self._det >= 0).sum(axis=1) == 2) if self.n_obj else np.zeros(0, dtype=bool)
        view, det, fresh, owner = [], [], [], []
        for w, own in enumerate(self._owner):
            keep = own < 0
            if self.n_obj:
                keep |= (own >= 0) & young[np.maximum(own, 0)]
            idx = np.flatnonzero(keep)
            view.append(np.full(len(idx), w))
            det.append(idx)
            fresh.append(self._fresh[w][idx])
            owner.append(own[idx])
        view, det = np.concatenate(view).astype(int), np.concatenate(det).astype(int)
        u = np.array([self._meas[w].u[d] for w, d in zip(view, det, strict=True)]).reshape(-1, 2)
        cov = np.array([self._meas[w].cov_u[d] for w, d in zip(view, det, strict=True)]).reshape(-1, 2, 2)
        return Pool(view=view, det=det, u=u, cov=cov, fresh=np.concatenate(fresh), owner=np.concatenate(owner),
                    forbidden=frozenset(self._forbidden))

    def _create(self) -> tuple[list[int], list[int]]:
        created: list[int] = []
        dissolved: list[int] = []
        for _round in range(3):  # dissolving young objects frees detections for another round
            pool = self._pool()
            if not (pool.fresh & (pool.owner < 0)).any():
                break
            hyps = propose_objects(pool, self._T, self._R_c_w, self._t_c_w, self._K, self.config.association)
            for fr in self._fresh:
                fr[:] = False
            freed = False
            dup = self._duplicates(hyps)
            accepted = []
            for h, is_dup in zip(hyps, dup, strict=True):
                if any(not self._alive[o] for o in h.steals):
                    continue  # an earlier hypothesis of this round changed what it was built on
                if is_dup and self._duplicates([h], exclude=h.steals)[0]:  # recheck: objects may have gone
                    continue
                if self.config.growth_gate and self._bad_growth(h):
                    continue
                for o in h.steals:
                    self._dissolve(o)
                    dissolved.append(o)
                    freed = True
                accepted.append(h)
            for o, h in zip(self._grow_objects(len(accepted)), accepted, strict=True):
                for w, d in zip(h.views, h.dets, strict=True):
                    self._attach(o, int(w), d)
                self._t[o] = h.t_w_o
                self._H[o] = h.H
                created.append(int(o))
            if not freed:
                break
        # Objects created then dissolved within the same update are of no interest to the caller.
        gone = set(dissolved)
        created_live = [o for o in created if o not in gone]
        dissolved = [o for o in dissolved if o not in set(created)]
        return created_live, dissolved

    def _bad_growth(self, h) -> bool:
        """Whether ``h`` grows a young object it steals by a detection that object's association refuses.

        A hypothesis that holds every detection of a young (two-view) object plus others is that object
        grown, not a better pairing: its extra detections are associations. Judged by its own
        consistency (χ²(2n-3) of the voted centres) alone, a confident detection a few px off joins as
        long as the fit can spread its error, dragging a right object tens of mm off (zigzag tuning bins).
        It is refused when an extra detection fails the χ²(2) gate against the object as it stands
        (its refined centres) *and* the stricter 95 % gate against the object refitted on its voted
        centres, as the hypothesis is built: a two-view object's refined centres can be those of a wrong
        orientation, which moves it as far, and then the grown hypothesis is the right one (gear).
        """
        hv = dict(zip(h.views.tolist(), h.dets.tolist(), strict=True))
        for o in h.steals:
            ws = np.flatnonzero(self._det[o] >= 0)
            if not all(hv.get(int(w)) == int(self._det[o, w]) for w in ws):
                continue
            extra = [(w, d) for w, d in hv.items() if self._det[o, w] < 0]
            if not extra:
                continue
            if not np.any(self._extra_chi2(self._t[o], self._H[o], extra) >= self.config.association.gate):
                continue
            V = self.n_views
            u, W, valid = np.zeros((1, V, 2)), np.tile(np.eye(2), (1, V, 1, 1)), np.zeros((1, V), dtype=bool)
            for w in ws:
                d = self._det[o, w]
                u[0, w], W[0, w], valid[0, w] = self._meas[w].u[d], np.linalg.inv(self._meas[w].cov_u[d]), True
            t, H, _cost, _it, ok = gauss_newton(self._t[o][None], u, W, valid, self._R_c_w, self._t_c_w, self._K,
                                                self.config.max_iter)
            if not ok[0] or np.any(self._extra_chi2(t[0], H[0], extra) >= CHI2_2DOF_95):
                return True
        return False

    def _extra_chi2(self, t: np.ndarray, H: np.ndarray, extra: list[tuple[int, int]]) -> np.ndarray:
        """χ²(2) innovation of detections ``extra`` ((view, det) pairs) against ``t (3,)`` of information ``H``."""
        cov_t = np.linalg.inv(H)[None]
        out = []
        for w, d in extra:
            m = self._meas[w]
            out.append(innovation_chi2(t[None], cov_t, m.u[d : d + 1], m.cov_u[d : d + 1], self._R_c_w[w],
                                       self._t_c_w[w], self._K[w])[0, 0])
        return np.array(out)

    def _reclaim(self, rejected: list[tuple[int, int]]) -> list[tuple[int, tuple[int, ...]]]:
        """Dissolve objects whose every detection another object explains; hand the detections over.

        Candidates are weakly supported objects (three views or fewer, or detected in under 60 % of the
        views it should appear in): wrong pairings among identical parts, or one part split in two.
        A detection is explained by an object that has no detection in that view, has at least as
        many views as the candidate, and gates it (χ²(2) innovation). Refits of the receivers may
        reject views; those are appended to ``rejected``.
        """
        out: list[tuple[int, tuple[int, ...]]] = []
        alive = np.flatnonzero(self._alive)
        if len(alive) < 2:
            return out
        n_views = (self._det[alive] >= 0).sum(axis=1)
        support = n_views / np.maximum(n_views + self._misses(alive), 1)
        weak = (n_views <= 3) | (support < 0.6)
        order = np.lexsort((support[weak], n_views[weak]))
        gate = self.config.association.gate
        for g in alive[weak][order]:
            if not self._alive[g]:
                continue
            views = np.flatnonzero(self._det[g] >= 0)
            others = np.flatnonzero(self._alive)
            others = others[(others != g) & ((self._det[others] >= 0).sum(axis=1) >= len(views))]
            claims: dict[int, int] = {}
            for w in views:
                lack = others[self._det[others, w] < 0]
                if len(lack) == 0:
                    break
                d = self._det[g, w]
                m = self._meas[w]
                d2 = innovation_chi2(self._t[lack], np.linalg.inv(self._H[lack]), m.u[d : d + 1], m.cov_u[d : d + 1],
                                     self._R_c_w[w], self._t_c_w[w], self._K[w])[:, 0]
                k = int(np.argmin(d2))
                if not d2[k] < gate:
                    break
                claims[int(w)] = int(lack[k])
            else:
                dets = {int(w): int(self._det[g, w]) for w in views}
                self._dissolve(int(g))
                for w, o in claims.items():
                    self._attach(o, w, dets[w])
                receivers = np.array(sorted(set(claims.values())))
                rejected += self._refine(receivers)
                out.append((int(g), tuple(int(o) for o in receivers)))
        return out

    def _dissolve_interpenetrating(self) -> list[int]:
        """Dissolve the objects :func:`~activepose.estimate.confident`'s room test drops."""
        objs = self.objects()
        keep = confident(objs, None, None, volume=self._volume, max_sigma_ratio=None)  # the room test alone
        gone = [o.id for o, k in zip(objs, keep, strict=True) if not k]
        for o in gone:
            # its detections may start other objects, not this one again (it would be made and dissolved anew)
            views = np.flatnonzero(self._det[o] >= 0)
            for i, wa in enumerate(views):
                for wb in views[i + 1:]:
                    self._forbidden.add((int(wa), int(self._det[o, wa]), int(wb), int(self._det[o, wb])))
            self._dissolve(o)
        return gone

    def _duplicates(self, hyps, exclude=()) -> np.ndarray:
        """Per hypothesis, whether it lies within the duplicate gate (χ²(3)) of a live object."""
        alive = np.flatnonzero(self._alive)
        alive = alive[~np.isin(alive, exclude)]
        if len(alive) == 0 or len(hyps) == 0:
            return np.zeros(len(hyps), dtype=bool)
        t_h = np.array([h.t_w_o for h in hyps])
        cov_h = np.linalg.inv(np.array([h.H for h in hyps]))
        cov = np.linalg.inv(self._H[alive])[None] + cov_h[:, None]            # (h, m, 3, 3)
        e = self._t[alive][None] - t_h[:, None]
        d2 = np.einsum("hmi,hmi->hm", e, np.linalg.solve(cov, e[..., None])[..., 0])
        return np.any(d2 < self.config.association.duplicate_gate, axis=1)

    def _inconsistent_pairs(self) -> list[int]:
        """Two-view objects whose orientations sit in different components: dissolved, their pair forbidden."""
        two = np.flatnonzero(self._alive & ((self._det >= 0).sum(axis=1) == 2))
        out = []
        for o in two:
            (wa, wb) = np.flatnonzero(self._det[o] >= 0)
            if wb >= self.bank.n_slots:
                continue
            ca, cb = self.bank.assign[o, wa], self.bank.assign[o, wb]
            if ca >= 0 and cb >= 0 and ca != cb:
                self._forbidden.add((int(wa), int(self._det[o, wa]), int(wb), int(self._det[o, wb])))
                self._dissolve(int(o))
                out.append(int(o))
        return out

    def _forget_stale_orientations(self) -> None:
        """Callback orientations measured at a translation now more than ``reorient_mm`` away: taken out
        of the mixture and marked to be asked again."""
        asked = self._alive[:, None] & (self._det >= 0) & self._tried
        asked &= np.array([[(self._orient[w] is not None or bool(self._probes[w])) and self._meas[w].R_c_o is None
                            for w in range(self.n_views)]]) if self.n_views else asked
        moved = np.linalg.norm(self._t[:, None, :] - self._t_asked, axis=-1) > 1e-3 * self.config.reorient_mm
        cells = np.argwhere(asked & moved)
        if len(cells) == 0:
            return
        has = cells[:, 1] < self.bank.n_slots
        has[has] = self.bank.assign[cells[has, 0], cells[has, 1]] >= 0
        if has.any():
            self.bank.remove(cells[has, 0], cells[has, 1])
        self._tried[cells[:, 0], cells[:, 1]] = False

    def _add_orientations(self, cells: np.ndarray) -> None:
        """Ask for the orientation of observation cells ``(object, view) (n, 2)`` once each."""
        if len(cells) == 0:
            return
        self._tried[cells[:, 0], cells[:, 1]] = True
        self._t_asked[cells[:, 0], cells[:, 1]] = self._t[cells[:, 0]]
        objs, slots, Ms, scores = [], [], [], []
        refined: list[int] = []
        views = np.unique(cells[:, 1])
        fns = {(int(o), int(w)): self._orient_fn(int(w), int(self._det[o, w]))
               for w in views if self._meas[w].R_c_o is None for o in cells[cells[:, 1] == w, 0]}
        asks = [(o, w) for (o, w), fn in fns.items() if fn is not None]

        def ask(cell):  # the callbacks change no state the next one reads, so they may run at once
            o, w = cell
            return fns[cell](self._R_c_w[w] @ self._t[o] + self._t_c_w[w],
                             self._R_c_w[w] @ np.linalg.inv(self._H[o]) @ self._R_c_w[w].T)

        answers = dict(zip(asks, call_each(ask, asks, self.config.callback_threads), strict=True))
        for w in views:
            sel = cells[cells[:, 1] == w, 0]
            dets = self._det[sel, w]
            meas = self._meas[w]
            if meas.R_c_o is not None:
                objs.append(sel)
                slots.append(np.full(len(sel), w))
                Ms.append(self._T[w, :3, :3] @ meas.R_c_o[dets])
                scores.append(np.ones(len(sel)) if meas.score is None else meas.score[dets])
                continue
            for o, d in zip(sel, dets, strict=True):
                if (int(o), int(w)) not in answers:
                    continue
                got, err = answers[int(o), int(w)]
                # The callback is the caller's code (re-crop + template matching): whatever it does
                # wrong costs this one measurement, not the update half-applied.
                try:
                    if err is not None:
                        raise err
                    if got is None:
                        continue
                    R_c_o = so3.check_rotation(np.asarray(got[0], dtype=float), "orient()[0]")
                    score = float(got[1])
                    if R_c_o.shape != (3, 3) or not (np.isfinite(score) and score > 0):
                        raise ValueError(f"need a (3, 3) rotation and a score > 0, got {R_c_o.shape} and {score}")
                    if len(got) > 2 and got[2] is not None and self._use_refined(int(o), int(w), int(d), got[2], score):
                        refined.append(int(o))
                except Exception as exc:  # any failure of user code is logged and skipped
                    _LOG.warning("view %d detection %d: orientation callback failed, skipped: %s", w, d, exc)
                    continue
                objs.append(np.array([o]))
                slots.append(np.array([w]))
                Ms.append((self._T[w, :3, :3] @ R_c_o)[None])
                scores.append(np.array([score]))
        if objs:
            self.bank.add(np.concatenate(objs), np.concatenate(slots), np.concatenate(Ms), np.concatenate(scores))
        if refined:
            # Views failing the deletion test now go back to the pool (for the next views' new objects).
            self._refine(np.unique(refined))

    def _orient_fn(self, w: int, d: int) -> Callable[[np.ndarray, np.ndarray], object] | None:
        """``orient(t_c_o, cov_t_c)`` of detection ``d`` of view ``w``: its probe's, else the view's callback
        (given the covariance only if it takes one)."""
        pr = self._probes[w].get(d)
        fn = self._orient[w] if pr is None else pr.orient
        if fn is None:
            return None
        if pr is not None:
            if takes_translation_covariance(fn):
                return lambda t_c_o, cov: fn(t_c_o, cov_t_c=cov)
            return lambda t_c_o, _cov: fn(t_c_o)
        if self._orient_cov[w]:
            return lambda t_c_o, cov: fn(w, d, t_c_o, cov_t_c=cov)
        return lambda t_c_o, _cov: fn(w, d, t_c_o)

    def _edges_fn(self, w: int, d: int) -> Callable[[], object] | None:
        """``edges()`` of detection ``d`` of view ``w``: its probe's, else the view's callback."""
        pr = self._probes[w].get(d)
        if pr is not None:
            return pr.edges
        fn = self._edges[w]
        return None if fn is None else (lambda: fn(w, d))

    def _probe_misses(self) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
        """Probe every (object, view) miss that has not been probed near the object's current position;
        attach the centres that gate. Returns ``(probed (object, view) pairs attached, rejected)``."""
        cfg = self.config
        alive = np.flatnonzero(self._alive)
        n_views = (self._det[alive] >= 0).sum(axis=1)
        alive = alive[(n_views >= cfg.probe_min_views) & (n_views <= cfg.probe_max_views)]
        if len(alive) == 0:
            return [], []
        z, uv = self._project(alive)
        size = 2.0 * self._K[:, :2, 2] + 1.0
        inside = (z > 1e-6) & np.all((uv >= 0) & (uv <= size - 1), axis=-1)
        cells = np.argwhere(inside & (self._det[alive] < 0))
        cov_t = np.linalg.inv(self._H[alive])
        gained: list[tuple[int, int]] = []
        for i, w in cells:
            o, w = int(alive[i]), int(w)
            # A view the deletion test took out stays out: probing it again cost fandisk 1 point at 8 views.
            if self._probe[w] is None or w in self._rejected[o] or self._meas[w].R_c_o is not None:
                continue
            last = self._probed_at.get((o, w))
            if last is not None and np.linalg.norm(self._t[o] - last) <= 1e-3 * cfg.probe_move_mm:
                continue
            self._probed_at[(o, w)] = self._t[o].copy()
            radius = float(self._K[w, 0, 0] * 0.5 * self._diameter / z[i, w])
            try:  # the probe is the caller's code: a failure costs this one measurement
                pr = self._probe[w](w, uv[i, w].copy(), radius)
                if pr is None:
                    continue
                u = np.asarray(pr.u, float).reshape(2)
                cov = check_covariances(np.asarray(pr.cov_u, float).reshape(1, 2, 2), "probe().cov_u")[0]
                if not np.all(np.isfinite(u)):
                    continue
            except Exception as exc:
                _LOG.warning("view %d: probing object %d failed, skipped: %s", w, o, exc)
                continue
            d2 = innovation_chi2(self._t[o][None], cov_t[i][None], u[None], cov[None], self._R_c_w[w],
                                 self._t_c_w[w], self._K[w])[0, 0]
            if not d2 < cfg.association.gate:
                continue
            m = self._meas[w]
            mine = np.flatnonzero(self._owner[w] >= 0)
            if len(mine):  # the crop found a part another object holds in this view: a neighbour
                e = m.u[mine] - u
                c = m.cov_u[mine] + cov
                if np.any(np.einsum("ni,ni->n", e, np.linalg.solve(c, e[..., None])[..., 0]) < cfg.association.gate):
                    continue
            d = len(m)
            self._meas[w] = Measurements(np.concatenate([m.u, u[None]]), np.concatenate([m.cov_u, cov[None]]),
                                         None, None if m.score is None else np.r_[m.score, 1.0])
            self._owner[w] = np.r_[self._owner[w], -1]
            self._fresh[w] = np.r_[self._fresh[w], False]
            self._probes[w][d] = pr
            self._attach(o, w, d)
            gained.append((o, w))
        rejected = self._refine(np.unique([o for o, _ in gained])) if gained else []
        return [g for g in gained if self._det[g[0], g[1]] >= 0], rejected

    def _use_refined(self, o: int, w: int, d: int, u_new, score: float = 1.0) -> bool:
        """Use the refined centre ``u_new (2,)`` for observation ``(o, w)`` (detection ``d``) if it passes the gate."""
        u_new = np.asarray(u_new, dtype=float).reshape(-1)
        if u_new.shape != (2,) or not np.all(np.isfinite(u_new)):
            return False
        m = self._meas[w]
        e = u_new - m.u[d]
        if float(e @ np.linalg.solve(m.cov_u[d], e)) > self.config.refined_center_gate:
            return False
        knee = self.config.refined_center_score_knee
        s2 = (self._refined_sigma_px * max(1.0, knee / score) ** 2) ** 2
        self._u[o, w] = u_new
        self._cov[o, w] = s2 * np.eye(2)
        self._W[o, w] = np.eye(2) / s2
        return True

    # -- queries ----------------------------------------------------------

    def _project(self, objs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Depth ``z (m, V)`` and image ``uv (m, V, 2)`` of objects' vote points in every view (``uv`` is
        meaningless where ``z <= 1e-6``: behind the camera)."""
        p_c = (self._R_c_w @ self._t[objs][:, None, :, None])[..., 0] + self._t_c_w
        z = p_c[..., 2]
        zs = np.where(z > 1e-6, z, 1.0)
        return z, (self._K[:, :2, :] @ p_c[..., None])[..., 0] / zs[..., None]

    def _misses(self, objs: np.ndarray) -> np.ndarray:
        """Per object, the views where it projects inside the image (``2·(cx, cy) + 1`` wide, the
        centred-principal-point convention) in front of the camera, without a detection."""
        if self.n_views == 0 or len(objs) == 0:
            return np.zeros(len(objs), dtype=int)
        z, uv = self._project(objs)
        size = 2.0 * self._K[:, :2, 2] + 1.0
        inside = (z > 1e-6) & np.all((uv >= -0.5) & (uv <= size - 0.5), axis=-1)
        return (inside & (self._det[objs] < 0)).sum(axis=1)

    def objects(self, rescue: bool = True) -> list[ObjectEstimate]:
        """Every live object: pose, covariances, entropies, the views used. ``rescue=False``: the poses before
        ``config.rescue_fit_ratio``'s rescue (what the estimator without it reports), for NBV's belief: the
        rescue costs 1.6–2.8× the time per view (README "Rescue"), and choosing views does without it, so an
        active loop pays it once, when the poses are asked for."""
        alive = np.flatnonzero(self._alive)
        if len(alive) == 0:
            return []
        cov_t = np.linalg.inv(self._H[alive])
        cov_t = 0.5 * (cov_t + np.swapaxes(cov_t, -1, -2))
        h_t = differential_entropy(cov_t)
        misses = self._misses(alive)
        all_comps = [tuple(c) for c in self.bank.components_of(alive)]
        t0 = time.perf_counter()  # wall time, which the threads' summed times would overstate
        aligned = []
        for got, err in call_each(lambda i: self._aligned_pose(int(alive[i]), all_comps[i]), range(len(alive)),
                                  self.config.callback_threads):
            if err is not None:  # _aligned_pose catches the refiner's failures: this is a bug of ours
                raise err
            aligned.append(got)
        ratio = self.config.rescue_fit_ratio
        costs = np.array([np.nan if g is None else g[2] for g in aligned])
        if rescue and ratio is not None and np.isfinite(costs).sum() >= 3:
            worse = np.flatnonzero((costs > ratio * np.nanmedian(costs)) & (costs > self.config.rescue_min_cost))
            for i in worse:  # each rescue runs its starts on the threads
                aligned[i] = self._rescued_pose(int(alive[i]), all_comps[i], aligned[i])
        self.refine_seconds += time.perf_counter() - t0
        out = []
        for i, o in enumerate(alive):
            comps = all_comps[i]
            R = comps[0].R_w_o if comps else None
            cov_R = comps[0].cov if comps else None
            t = self._t[o] - (0.0 if R is None else R @ self.center_o)
            cost = float("nan")
            got = aligned[i]
            if got is not None:
                R, t, cost = got
                near = np.argmin(symmetric_angle(R, np.stack([c.R_w_o for c in comps]), self.bank.S))
                cov_R = comps[int(near)].cov
            h_R = mixture_entropy_upper_bound(np.array([c.weight for c in comps]),
                                              np.array([c.cov for c in comps]).reshape(-1, 3, 3))
            views = np.flatnonzero(self._det[o] >= 0)
            out.append(ObjectEstimate(
                id=int(o),
                T_w_o=se3.make_T(np.eye(3) if R is None else R, t),
                t_w_o=t,
                cov_t=cov_t[i],
                R_w_o=R,
                cov_R=cov_R,
                components=comps,
                entropy_t=float(h_t[i]),
                entropy_R=float(h_R),
                entropy_6d=float(self.config.g_t * h_t[i] + self.config.g_phi * h_R),
                views=tuple(int(w) for w in views),
                detections=tuple(int(self._det[o, w]) for w in views),
                rejected_views=tuple(sorted(self._rejected[o])),
                misses=int(misses[i]),
                alignment_cost=cost,
            ))
        return out

    def _aligned_pose(self, o: int, comps: tuple[Component, ...]):
        """``(R_w_o, t_w_o, cost)`` of object ``o`` from the pose refiner, or ``None`` (no refiner, too few
        views with edges, no orientation, or the refiner failed). Cached until the observations change."""
        inputs = self._refiner_inputs(o, comps)
        if inputs is None:
            return None
        key, obs, hyps = inputs
        if (hit := self._cached(self._aligned, o, key)) is not None:
            return hit[0]
        got = None
        try:  # the refiner is the caller's code: a failure costs this object's refinement, not the estimate
            got = self._refine_from(hyps, self._t[o].copy(), self._refiner_views(obs), self._t[o])
        except Exception as exc:
            _LOG.warning("object %d: pose refinement failed, the mixture's pose is used: %s", o, exc)
        self._aligned[o] = (key, got)
        return got

    def _refiner_inputs(self, o: int, comps: tuple[Component, ...]):
        """``(cache key, [(view, detection)], hypotheses (H, 3, 3))`` of object ``o`` for the pose refiner, or
        ``None`` when it is not to be asked (no refiner, no orientation, too few views with edges)."""
        if self.pose_refiner is None or not comps:
            return None
        obs = [(int(w), int(self._det[o, w])) for w in np.flatnonzero(self._det[o] >= 0)
               if self._edges_fn(int(w), int(self._det[o, w])) is not None]
        if len(obs) < self.config.refine_min_views:
            return None
        slots = np.flatnonzero(self.bank.assign[o, : self.bank.n_slots] >= 0)
        key = (tuple(obs), tuple(int(x) for x in slots), tuple(np.round(self._t[o] * 1e5).astype(int)))
        return key, obs, np.concatenate([np.stack([c.R_w_o for c in comps]), self.bank.meas[o, slots]])

    @staticmethod
    def _cached(store: dict, o: int, key) -> tuple | None:
        """``(result,)`` stored for object ``o`` under ``key``, or ``None`` when there is none or it is stale."""
        hit = store.get(o)
        return (hit[1],) if hit is not None and hit[0] == key else None

    def _refiner_views(self, obs) -> list[tuple]:
        views = []
        for w, d in obs:
            got_w = self._edges_fn(w, d)()
            edge, mask = got_w if isinstance(got_w, tuple) else (got_w, None)
            views.append((edge, self._T[w], self._K[w]) + (() if mask is None else (mask,)))
        return views

    def _refine_from(self, hyps: np.ndarray, start: np.ndarray, views: list, anchor: np.ndarray):
        """The refiner's ``(R_w_o, t_w_o, cost)`` from ``hyps`` at vote point ``start``, or ``None``; a translation
        further than ``refine_max_shift`` from ``anchor`` is replaced by ``anchor``'s."""
        res = self.pose_refiner(hyps, start, views)
        if res is None:
            return None
        R = so3.check_rotation(np.asarray(res[0], float), "pose_refiner()[0]")
        t = np.asarray(res[1], float).reshape(3)
        shift = np.linalg.norm(t + R @ self.center_o - anchor)
        if not np.all(np.isfinite(t)) or shift > self.config.refine_max_shift * self._diameter:
            t = anchor - R @ self.center_o
        return R, t, float(res[2])

    def _orientations_at(self, obs, q_w: np.ndarray, cov_t: np.ndarray) -> list[np.ndarray]:
        """``R_w_o`` (1, 3, 3) each observation's ``orient`` callback measures with the vote point at ``q_w``."""
        out = []
        for w, d in obs:
            fn = self._orient_fn(w, d)
            m = None if fn is None else fn(self._R_c_w[w] @ q_w + self._t_c_w[w],
                                            self._R_c_w[w] @ cov_t @ self._R_c_w[w].T)
            if m is not None:
                out.append((self._T[w, :3, :3] @ so3.check_rotation(np.asarray(m[0], float), "orient()[0]"))[None])
        return out

    def _view_starts(self, o: int) -> list[np.ndarray]:
        """``rescue_view_starts``' vote points ``(3,)`` for object ``o``: its centres refitted without one view (3 or
        more views), without two (4 or 5 views) and on the voted centres alone (with their own covariances), each
        further than 2 mm from the fit and from the others."""
        views = np.flatnonzero(self._det[o] >= 0)
        u, W, _cov, valid = self._obs(np.array([o]))
        drops = [(w,) for w in views] if len(views) >= 3 else []
        if 4 <= len(views) <= 5:
            drops += list(itertools.combinations(views, 2))
        cases = []  # (u, W, valid) of each refit, all fitted in one batched call
        for d in drops:
            v = valid.copy()
            v[0, list(d)] = False
            cases.append((u, W, v))
        voted = np.array([self._meas[w].u[self._det[o, w]] for w in views])
        if not np.array_equal(voted, u[0, views]):
            uv, Wv = u.copy(), W.copy()
            uv[0, views] = voted
            Wv[0, views] = np.linalg.inv(np.array([self._meas[w].cov_u[self._det[o, w]] for w in views]))
            cases.append((uv, Wv, valid))
        if not cases:
            return []
        u_all, W_all, valid_all = (np.concatenate(x) for x in zip(*cases, strict=True))
        t, _H, _cost, _it, ok = gauss_newton(np.repeat(self._t[o][None], len(cases), axis=0), u_all, W_all,
                                             valid_all, self._R_c_w, self._t_c_w, self._K, self.config.max_iter)
        starts: list[np.ndarray] = []
        for q in t[ok]:
            if np.linalg.norm(q - self._t[o]) > 2e-3 and all(np.linalg.norm(q - p) > 2e-3 for p in starts):
                starts.append(q)
        return starts

    def _rescued_pose(self, o: int, comps: tuple[Component, ...], got):
        """``got`` (the refiner's pose of object ``o``), or a better-fitting one refined from other starts
        (``config.rescue_view_starts``, then ``rescue_offsets`` about the best), with orientations measured anew
        there (``config.rescue_remeasure``; see ``SceneConfig.rescue_fit_ratio``)."""
        inputs = self._refiner_inputs(o, comps)
        if inputs is None or got is None:
            return got
        key, obs, hyps = inputs
        if (hit := self._cached(self._rescued, o, key)) is not None:
            return hit[0]
        best = got
        limit = (1.0 - self.config.rescue_margin) * got[2]  # what a start's pose must beat to replace the first
        try:
            views = self._refiner_views(obs)
            cov = self.config.rescue_cov_scale * np.linalg.inv(self._H[o])
            def offsets(fractions):
                return [s * m * self._diameter * e for m in fractions for e in np.eye(3) for s in (-1, 1)]

            steps = offsets(self.config.rescue_offsets)
            center = self._t[o].copy()
            k = self.config.rescue_remeasure
            threads = self.config.callback_threads

            def from_start(start):  # the starts are independent of each other, so call_each may run them at once
                found = self._orientations_at(obs, start, cov) if k is None else []
                return self._refine_from(np.concatenate([hyps, *found]), start, views, start)

            def remeasured(q):
                found = self._orientations_at(obs, q, cov)
                return self._refine_from(np.concatenate([hyps, *found]), q, views, q) if found else None

            starts = self._view_starts(o) if self.config.rescue_view_starts else []
            if starts:
                starts += [center + dt for dt in offsets(self.config.rescue_first_offsets)]
            for _ in range(2):
                improved, tried = None, []
                starts = starts or [center + dt for dt in steps]
                for res, err in call_each(from_start, starts, threads):
                    if err is not None:
                        raise err
                    if res is None:
                        continue
                    tried.append(res)
                    if res[2] < min(best[2], limit):
                        best, improved = res, res[1] + res[0] @ self.center_o
                # rescue_remeasure=k: LINE-2D again only where the object's own hypotheses fit best, for a
                # fraction of the time of measuring at every start (and a point of ADD* on the fandisk)
                qs = [r[1] + r[0] @ self.center_o for r in sorted(tried, key=lambda r: r[2])[: k or 0]]
                for again, err in call_each(remeasured, qs, threads):
                    if err is not None:
                        raise err
                    if again is not None and again[2] < min(best[2], limit):
                        best, improved = again, again[1] + again[0] @ self.center_o
                if improved is None:
                    break
                center, starts = improved, []
        except Exception as exc:
            _LOG.warning("object %d: rescue refinement failed, its first refinement is kept: %s", o, exc)
        self._rescued[o] = (key, best)
        return best
