"""The comparison methods by name, built for one part and one front end: what ``activepose evaluate --methods`` runs.

Every method sees what ours sees in the same run: the learned front end's detections with MEC-Net's centre, edge
map and mask (one :class:`~activepose.pipeline.frontend.FrameMeasurement` per view, measured once and shared), the
known camera poses and ``K``; the RGB-D methods also read the view's depth image (a sensor's, as
``synth --sensors`` writes it, or the renderer's exact one).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from activepose.errors import InputError

from .cosypose import CosyPose
from .protocol import MethodPose, ViewInput

__all__ = ["METHODS", "OURS", "MethodRun", "MethodFactory", "run_method", "check_methods", "require"]

OURS = "ours"
"""The method of this library (the estimator of :class:`~activepose.pipeline.ActivePoseEstimator`)."""

METHODS: dict[str, str] = {
    OURS: "activepose: translation from all views first, then LINE-2D at the canonical scale, max-mixture, "
          "multi-view edge alignment",
    "cosypose-line2d-multiscale": "CosyPose's fusion of LINE-2D with templates at 9 distances (RGB)",
    "cosypose-line2d-depth": "CosyPose's fusion of LINE-2D with the scale from the depth image (RGB-D)",
    "cosypose-pvnet": "CosyPose's fusion of PVNet (8 keypoints + centre, RANSAC voting, PnP; RGB)",
}
"""Names of the methods ``evaluate --methods`` knows, with what each is."""


def check_methods(names: Sequence[str]) -> tuple[str, ...]:
    """``names`` as a tuple, each a key of :data:`METHODS` and none twice; an InputError listing the known ones."""
    names = tuple(names)
    unknown = [n for n in names if n not in METHODS]
    if unknown:
        raise InputError(f"unknown method(s) {', '.join(unknown)}; choose from {', '.join(METHODS)}")
    if len(set(names)) != len(names):
        raise InputError(f"a method is named twice in {', '.join(names)}")
    return names


@dataclass(frozen=True)
class MethodRun:
    """What one method made of one set of views."""

    poses: list[MethodPose]
    """World-frame estimates, best first."""
    seconds: float
    """Wall time of the method over the views (the shared front end's time not included)."""
    single_view_seconds: float
    """Of which the single-view estimates (the orientation stage the paper times per object)."""
    detections: int
    """Detections the single-view estimator was run on."""


@dataclass
class MethodFactory:
    """Builds the baselines for one part and front end, once each (a multi-scale bank per focal length).

    ``model``: the :class:`~activepose.objects.ObjectModel`; ``frontend``: the
    :class:`~activepose.pipeline.LearnedFrontEnd` whose measurements the methods share (its canonical bank and vote
    point serve the LINE-2D baselines); ``pvnet_weights``: the part's PVNet weights file, which ``cosypose-pvnet``
    needs (none are shipped: :func:`~activepose.baselines.pvnet.load_pvnet_for`)."""

    model: object
    frontend: object
    pvnet_weights: object = None
    _made: dict = field(default_factory=dict, repr=False)

    def __call__(self, name: str, K: np.ndarray) -> CosyPose:
        """The method ``name`` (not :data:`OURS`) for images with intrinsics ``K (3, 3)``."""
        check_methods([name])
        if name == OURS:
            raise InputError("'ours' is the estimator itself, not a baseline to build")
        focal = round(float(np.asarray(K, float)[0, 0]), 3) if name == "cosypose-line2d-multiscale" else None
        key = (name, focal)
        if key not in self._made:
            self._made[key] = CosyPose(self._single_view(name, K), self.model)
        return self._made[key]

    def _single_view(self, name: str, K: np.ndarray):
        center_o = getattr(self.frontend, "center_o", None)
        if name == "cosypose-line2d-multiscale":
            from activepose.match.multiscale import MultiScaleBank

            from .singleview import Line2DMultiScale

            return Line2DMultiScale(MultiScaleBank.cached(self.model, K), center_o=center_o)
        if name == "cosypose-line2d-depth":
            from .singleview import Line2DDepth

            return Line2DDepth(self.frontend.bank, self.model, center_o=center_o)
        return _pvnet().PVNet.load(self.pvnet_weights, self.model)


def _pvnet():
    """The PVNet baseline's module, or an InputError saying it is not in this build."""
    try:
        from . import pvnet
    except ImportError as exc:
        raise InputError(f"cosypose-pvnet: the PVNet baseline is not available in this build ({exc})") from None
    return pvnet


def require(names: Sequence[str], model=None, pvnet_weights=None) -> None:
    """An InputError before any work when a method of ``names`` cannot be built here for ``model`` (the
    :class:`~activepose.objects.ObjectModel`): for ``cosypose-pvnet``, PVNet's module and ``pvnet_weights``, a
    readable PVNet weights file of that part (``None``: none given, and none are shipped; FileNotFoundError for a
    missing file), as :class:`MethodFactory` will load them."""
    if "cosypose-pvnet" in names:
        _pvnet().load_pvnet_for(pvnet_weights, model)


def run_method(method: CosyPose, views: Sequence[ViewInput], clock: Callable[[], float] = time.perf_counter
               ) -> MethodRun:
    """``method`` on ``views``: the single-view estimates of every view, then the fusion, timed apart."""
    t0 = clock()
    candidates = [c for i, v in enumerate(views) for c in method.single_view.candidates(v, i)]
    t1 = clock()
    if views:
        poses = method.fuse(candidates, np.stack([v.T_w_c for v in views]), np.stack([v.K for v in views]))
    else:
        poses = []
    return MethodRun(poses, clock() - t0, t1 - t0, int(sum(v.n_detections for v in views)))
