"""What a view gives the :class:`~activepose.estimate.SceneEstimator`: its detections (:class:`Measurements`) and,
optionally, a :class:`ViewMeasurer` that measures more on demand (orientations at a translation, edge maps, a part
where no detection is).

The learned front end's :class:`~activepose.pipeline.FrameMeasurement` is a ``ViewMeasurer``; the estimator stays
free of torch and of the front end by calling it only through this protocol.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import numpy as np

from activepose.errors import InputError
from activepose.geometry import so3

from .translation import check_covariances

__all__ = ["Measurements", "Orientation", "EdgeMaps", "Probe", "ViewMeasurer", "call_each"]


@dataclass(frozen=True)
class Measurements:
    """What the per-frame front end reports for one view: ``D`` detections. Validated on construction."""

    u: np.ndarray
    """``(D, 2)`` 2D object centres (px)."""
    cov_u: np.ndarray
    """``(D, 2, 2)`` their covariances (px²), symmetric positive definite."""
    R_c_o: np.ndarray | None = None
    """``(D, 3, 3)`` orientation measurements, or ``None`` (then the view's :class:`ViewMeasurer` orients)."""
    score: np.ndarray | None = None
    """``(D,)`` confidence of each orientation (> 0); ``None`` means 1."""

    def __post_init__(self):
        u = np.asarray(self.u, dtype=float).reshape(-1, 2) if np.size(self.u) == 0 else np.asarray(self.u, float)
        if u.ndim != 2 or u.shape[1] != 2:
            raise InputError(f"Measurements.u must have shape (D, 2), got {u.shape}")
        if not np.all(np.isfinite(u)):
            raise InputError(f"Measurements.u (shape {u.shape}) contains NaN or infinite values")
        D = len(u)
        cov = np.asarray(self.cov_u, dtype=float)
        if D == 0:
            cov = cov.reshape(0, 2, 2)
        if cov.shape != (D, 2, 2):
            raise InputError(f"Measurements.cov_u must have shape ({D}, 2, 2) to match u {u.shape}, got {cov.shape}")
        check_covariances(cov, "Measurements.cov_u")
        R = self.R_c_o
        if R is not None:
            R = np.asarray(R, dtype=float)
            if D == 0:
                R = R.reshape(0, 3, 3)
            if R.shape != (D, 3, 3):
                raise InputError(f"Measurements.R_c_o must have shape ({D}, 3, 3), got {R.shape}")
            if D:
                so3.check_rotation(R, "Measurements.R_c_o")
        s = self.score
        if s is not None:
            s = np.asarray(s, dtype=float).reshape(-1)
            if s.shape != (D,):
                raise InputError(f"Measurements.score must have shape ({D},), got {np.shape(self.score)}")
            if not np.all(np.isfinite(s) & (s > 0)):
                bad = s[~(np.isfinite(s) & (s > 0))]
                raise InputError(f"Measurements.score must be positive and finite, got {bad}")
        for name, a in (("u", u), ("cov_u", cov), ("R_c_o", R), ("score", s)):
            if a is not None:
                a = np.array(a, copy=True)
                a.setflags(write=False)
            object.__setattr__(self, name, a)

    def __len__(self) -> int:
        return len(self.u)


class Orientation(NamedTuple):
    """One orientation measurement of a detection, as :meth:`ViewMeasurer.orient` returns it."""

    R_c_o: np.ndarray
    """``(3, 3)`` the part's orientation in the camera frame."""
    score: float
    """Match confidence, > 0 (the measurement's information scales with it)."""
    u: np.ndarray | None = None
    """``(2,)`` px: the vote point's image refined by the match (e.g. the template's edges aligned at full
    resolution), or ``None``; the estimator then uses it instead of the voted centre."""


class EdgeMaps(NamedTuple):
    """A detection's maps for the multi-view pose refiner, as :meth:`ViewMeasurer.maps` returns them."""

    edges: np.ndarray
    """``(H, W)`` edge probability."""
    mask: np.ndarray | None = None
    """``(H, W)`` visible-mask probability, or ``None``."""


class ViewMeasurer(Protocol):
    """Measurements of one view on demand; given to :meth:`SceneEstimator.add_view` with the view's detections.

    The estimator calls these from up to ``SceneConfig.callback_threads`` threads at once; any exception is logged
    and costs that one measurement.
    """

    def orient(self, detection: int, t_c_o: np.ndarray, cov_t_c: np.ndarray) -> Orientation | None:
        """The orientation of ``detection`` for a part whose vote point is at ``t_c_o (3,)`` m (camera frame) with
        covariance ``cov_t_c (3, 3)`` m² (how far its projection may be off: a search radius); ``None``: none."""

    # Optional: a measurer with ``searches_near = True`` also takes ``orient(..., near=(R_c_o (k, 3, 3), max_deg,
    # min_score))``: search within ``max_deg`` of these orientations first, the whole range only where the best
    # match there scores under ``min_score`` (``OrientationConfig.local_deg``).

    def maps(self, detection: int) -> EdgeMaps | None:
        """The edge map (and visible mask) of ``detection`` for the pose refiner; ``None``: none."""

    def probe(self, u: np.ndarray, radius_px: float) -> Probe | None:
        """Measure the part whose vote point projects at ``u (2,)`` px (image radius ``radius_px``) without a
        detector box, e.g. MEC-Net on a crop there; ``None``: nothing found."""


@dataclass(frozen=True)
class Probe:
    """What :meth:`ViewMeasurer.probe` found: one centre, and where to measure it further."""

    u: np.ndarray
    """``(2,)`` the voted centre (px)."""
    cov_u: np.ndarray
    """``(2, 2)`` its covariance (px²)."""
    measurer: ViewMeasurer | None = None
    """Orients and maps this measurement as its ``detection`` (``None``: no orientation, no edges)."""
    detection: int = 0
    """The index this measurement has for ``measurer``."""


def call_each(fn: Callable, items: Sequence, threads: int = 1) -> list[tuple[object, Exception | None]]:
    """``[(fn(item), None) or (None, exception)]`` in the order of ``items``, ``fn`` called from up to
    ``threads`` threads. An exception is returned, not raised, so that the caller meets it where a loop over
    ``items`` would have, with every earlier result used as that loop would have."""

    def one(item):
        try:
            return fn(item), None
        except Exception as exc:  # handed back to the caller, who decides (measurers are user code)
            return None, exc

    if threads <= 1 or len(items) < 2:
        return [one(x) for x in items]
    with ThreadPoolExecutor(min(threads, len(items))) as pool:
        return list(pool.map(one, items))
