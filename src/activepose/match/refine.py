"""Re-ranking and local refinement of LINE-2D hypotheses by a chamfer score at full image resolution.

LINE-2D scores a template by its 64 sparse features against a spread, 8-bin quantised query in the
canonical RoI. On thin parts 35-45 px across, near-symmetric views (a bolt seen from either side,
a connector flipped) light up the same spread bins, and the right one is in the top 5 far more
often than first. This stage scores each of the top hypotheses again, on the image's own edge map,
with what LINE-2D leaves out:

* **exact geometry**: the view's dense edge points (``TemplateBank.edge_points_o``, ~1.5 image px
  apart) are projected with the hypothesis's full ``R_c_o``, the translation and the image's ``K``
  (no RoI resampling, no pixel grid of templates);
* **distances, not bins**: a truncated chamfer distance on the Euclidean distance transform of the
  query's edges (once per query, on a crop around the part; only distances up to ``distance_cap``
  are needed, so the fast path splats each edge pixel's neighbourhood, and
  ``scipy.ndimage.distance_transform_edt`` is its reference);
* **both directions**: the query's edge pixels must be near the hypothesis's edges too, which a
  hypothesis whose outline is a subset of the query's (a flipped or edge-on view) fails.

Before scoring, every hypothesis is refined by a few Gauss-Newton steps on the truncated chamfer
distance over a small rotation (3) and the translation's x, y (2): the templates are ~8.6° × 10°
apart, so the right hypothesis starts a few degrees off and would otherwise lose to a wrong one that
happens to sit on a grid point. The view's edge points are kept fixed under the small rotation
(silhouette points slide by a fraction of a pixel per degree; the truncation absorbs it).

Fast paths and references (tests compare them): :func:`refine_and_score` runs one numba kernel for
Gauss-Newton + both chamfer terms, or the batched-numpy :func:`gauss_newton` + :func:`chamfer_costs`
(with :func:`reverse_distances_reference`); :func:`capped_distance` is a numba splat, or scipy's
exact transform capped. numpy on these (16, 192) arrays costs ~6 ms per object, the kernels ~1 ms.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from activepose.errors import InputError

from ..geometry import so3
from ..geometry.camera import check_K
from . import line2d
from .hypothesis import Match
from .roi import canonical_side

__all__ = ["RerankParams", "QueryEdges", "query_edges", "capped_distance", "capped_distance_reference",
           "project_edges", "chamfer_costs", "reverse_distances", "reverse_distances_reference", "gauss_newton",
           "refine_and_score", "rerank"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RerankParams:
    """How the top LINE-2D hypotheses are refined and re-ranked (see module doc)."""

    candidates: int = 16
    """LINE-2D hypotheses (more than ``nms_deg`` apart) re-ranked: more candidates hold the right one more
    often, each for ~0.1 ms."""
    truncate_px: float = 3.0
    """Chamfer distances are truncated here (image px): farther points count as missed, so clutter or a
    missing edge costs a bounded amount."""
    reverse_weight: float = 1.0
    """Weight of the query → model term (query edge pixels' truncated distance to the projected edges):
    it rejects a hypothesis whose outline is a subset of the query's, which matters most on thin parts."""
    score_weight: float = 0.0
    """Weight of the LINE-2D score subtracted from the chamfer cost (0: chamfer alone decides)."""
    iterations: int = 3
    """Gauss-Newton steps on rotation + translation x, y per hypothesis (0: score only); the right
    hypothesis starts a few degrees off the template grid."""
    damping: float = 1e-2
    """Levenberg-Marquardt damping, relative to the normal matrix's diagonal."""
    max_step_deg: float = 6.0
    """A Gauss-Newton step rotating more than this is scaled down (the view's edge points only hold
    near the view they were taken from)."""
    distance_cap: float = 6.0
    """Distances are only computed up to here (px; at least ``truncate_px + 3``, so that every value a
    point nearer than ``truncate_px`` reads, bilinear sample and central-difference gradient alike, is
    exact): the fast path splats each edge pixel's neighbourhood instead of a full distance transform."""
    max_query_points: int = 128
    """Query edge pixels used by the query → model term (evenly strided beyond this): this term is most
    of the stage's time, and more pixels do not change the ranking."""
    backend: str = "numba"
    """``numba`` (fast path) or ``reference`` (plain numpy) for the query → model distances."""

    def __post_init__(self):
        if self.backend not in ("numba", "reference"):
            raise InputError(f"backend must be 'numba' or 'reference', got {self.backend!r}")
        if self.candidates < 1 or self.truncate_px <= 0 or self.iterations < 0:
            raise InputError("need candidates >= 1, truncate_px > 0, iterations >= 0")
        if self.distance_cap < self.truncate_px + 3.0:
            raise InputError(f"distance_cap must be >= truncate_px + 3, got {self.distance_cap}")


@dataclass(frozen=True)
class QueryEdges:
    """Distance transform of a query's edges on an image crop (all maps ``(h, w)``, crop pixels)."""

    origin: np.ndarray
    """``(2,)`` image pixel (x, y) of the crop's top-left pixel."""
    dist: np.ndarray
    """Euclidean distance (px) to the nearest edge pixel."""
    grad: np.ndarray
    """``(2, h, w)`` d dist / dx, d dist / dy (central differences)."""
    points: np.ndarray
    """``(Q, 2)`` float crop pixels (x, y) of the query's edge pixels (strided to ``max_query_points``)."""


_L2D = line2d.Line2DParams()


def query_edges(edge_map: np.ndarray, center: np.ndarray, half: float, params: RerankParams = RerankParams(),
                l2d: line2d.Line2DParams = _L2D) -> QueryEdges | None:
    """:class:`QueryEdges` of the square crop ``center ± half`` (image px) of ``edge_map``; None without edges."""
    edge = np.asarray(edge_map)
    H, W = edge.shape
    x0, y0 = int(max(np.floor(center[0] - half), 0)), int(max(np.floor(center[1] - half), 0))
    x1, y1 = int(min(np.ceil(center[0] + half) + 1, W)), int(min(np.ceil(center[1] + half) + 1, H))
    if x1 - x0 < 3 or y1 - y0 < 3:
        return None
    crop = edge[y0:y1, x0:x1].astype(np.float32)
    on = crop > l2d.edge_threshold
    if not on.any():
        return None
    dist, grad = capped_distance(on, params.distance_cap, params.backend)
    ys, xs = np.nonzero(on)
    step = max(1, int(np.ceil(len(xs) / params.max_query_points)))
    pts = np.stack([xs[::step], ys[::step]], axis=1).astype(np.float64)
    return QueryEdges(np.array([x0, y0], float), dist, grad, pts)


def capped_distance_reference(on: np.ndarray, cap: float) -> tuple[np.ndarray, np.ndarray]:
    """``min(EDT, cap)`` to the ``True`` pixels of ``on (h, w)`` and its gradient ``(2, h, w)`` (x, y;
    ``np.gradient``'s central differences): scipy's exact transform, the reference."""
    dist = np.minimum(ndimage.distance_transform_edt(~on), cap).astype(np.float64)
    return dist, np.stack(np.gradient(dist)[::-1])


_DT = None
_DT_TRIED = False


def _dt_kernel():
    global _DT, _DT_TRIED
    if _DT_TRIED:
        return _DT
    _DT_TRIED = True
    try:
        from . import _refine_kernels
    except ImportError:  # pragma: no cover
        return None
    _DT = _refine_kernels.capped_dt
    return _DT


def capped_distance(on: np.ndarray, cap: float, backend: str = "numba") -> tuple[np.ndarray, np.ndarray]:
    """:func:`capped_distance_reference` by splatting each edge pixel's ``cap``-neighbourhood (the fast
    path: ~n_edge · (2 cap + 1)² operations instead of a transform of the whole crop); equal values."""
    kern = _dt_kernel()
    if backend == "reference" or kern is None or min(on.shape) < 2:
        return capped_distance_reference(on, cap)
    dist = np.empty(on.shape, np.float64)
    grad = np.empty((2,) + on.shape, np.float64)
    kern(np.ascontiguousarray(on, np.bool_), float(cap), dist, grad[0], grad[1])
    return dist, grad


def kernel_intrinsics(K: np.ndarray) -> np.ndarray:
    """``(5,)`` the compiled kernels' form of ``K (3, 3)``: ``fx, s, cx, fy, cy``."""
    return np.array([K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]], np.float64)


def project_edges(R: np.ndarray, t: np.ndarray, K: np.ndarray, pts_o: np.ndarray) -> np.ndarray:
    """Project hypotheses' edge points: ``uv (k, P, 2)`` image px.

    Args:
        R: ``(k, 3, 3)`` R_c_o; t: ``(k, 3)`` t_c_o; pts_o: ``(k, P, 3)`` object-frame points.
    """
    p = np.einsum("kij,kpj->kpi", R, pts_o) + t[:, None, :]
    z = np.maximum(p[..., 2], 1e-6)
    fx, fy, s, cx, cy = K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2]
    x, y = p[..., 0] / z, p[..., 1] / z
    return np.stack([fx * x + s * y + cx, fy * y + cy], axis=-1)


def _bilinear(maps: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``maps (C, h, w)`` at crop pixels ``x, y`` (clamped to the crop): ``(C, ...)``."""
    _, h, w = maps.shape
    x = np.clip(x, 0.0, w - 1.001)
    y = np.clip(y, 0.0, h - 1.001)
    x0, y0 = x.astype(np.int64), y.astype(np.int64)
    fx, fy = x - x0, y - y0
    a, b = maps[:, y0, x0], maps[:, y0, x0 + 1]
    c, d = maps[:, y0 + 1, x0], maps[:, y0 + 1, x0 + 1]
    return (a + fx * (b - a)) * (1 - fy) + (c + fx * (d - c)) * fy


def _sample(q: QueryEdges, uv: np.ndarray, tau: float):
    """Truncated distance ``(k, P)``, inside-crop mask, and DT gradient ``(2, k, P)`` at image pixels ``uv``."""
    x, y = uv[..., 0] - q.origin[0], uv[..., 1] - q.origin[1]
    h, w = q.dist.shape
    inside = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
    d = _bilinear(q.dist[None], x, y)[0]
    g = _bilinear(q.grad, x, y)
    d = np.where(inside, np.minimum(d, tau), tau)
    return d, inside, g, x, y


def reverse_distances_reference(query_pts: np.ndarray, uv: np.ndarray, valid: np.ndarray, tau: float) -> np.ndarray:
    """``(k,)`` mean over query points of the distance to the nearest valid projected point, truncated
    at ``tau`` (plain numpy, one hypothesis at a time)."""
    out = np.full(len(uv), tau)
    if len(query_pts) == 0:
        return out
    for h in range(len(uv)):
        p = uv[h][valid[h]]
        if len(p) == 0:
            continue
        d = np.sqrt(((query_pts[:, None, :] - p[None]) ** 2).sum(-1)).min(axis=1)
        out[h] = np.minimum(d, tau).mean()
    return out


_REV = None
_REV_TRIED = False


def _reverse_kernel():
    global _REV, _REV_TRIED
    if _REV_TRIED:
        return _REV
    _REV_TRIED = True
    try:
        from . import _refine_kernels
    except ImportError:  # pragma: no cover
        return None
    _REV = _refine_kernels.reverse
    return _REV


def reverse_distances(query_pts: np.ndarray, uv: np.ndarray, valid: np.ndarray, tau: float,
                      backend: str = "numba") -> np.ndarray:
    """:func:`reverse_distances_reference` from a compiled kernel (the fast path); same values."""
    kern = _reverse_kernel()
    if backend == "reference" or kern is None:
        return reverse_distances_reference(query_pts, uv, valid, tau)
    out = np.empty(len(uv), np.float64)
    kern(np.ascontiguousarray(query_pts, np.float64), np.ascontiguousarray(uv, np.float64),
         np.ascontiguousarray(valid, np.bool_), float(tau), out)
    return out


def chamfer_costs(q: QueryEdges, uv: np.ndarray, valid: np.ndarray,
                  params: RerankParams = RerankParams()) -> np.ndarray:
    """``(k,)`` cost of each hypothesis (lower is better) from its projected edge points ``uv (k, P, 2)``:
    model → query truncated distance, plus ``reverse_weight`` × query → model distance, all over τ."""
    tau = params.truncate_px
    d = _sample(q, uv, tau)[0]
    per = d / tau
    cnt = np.maximum(valid.sum(axis=1), 1)
    fwd = np.where(valid, per, 0.0).sum(axis=1) / cnt
    if params.reverse_weight <= 0:
        return fwd
    pts = q.points + q.origin
    rev = reverse_distances(pts, uv, valid, tau, params.backend) / tau
    return fwd + params.reverse_weight * rev


def gauss_newton(q: QueryEdges, R: np.ndarray, t: np.ndarray, K: np.ndarray, pts_o: np.ndarray,
                 valid: np.ndarray, params: RerankParams = RerankParams()):
    """Refine ``R (k, 3, 3)``, ``t (k, 3)`` by Gauss-Newton on the truncated chamfer distance.

    Unknowns per hypothesis: a rotation ``ω`` about the object's origin (``R ← exp(ω) R``) and the
    translation's x, y (z is the caller's: the scale of a 40-px part says little about it). Points
    beyond ``truncate_px`` have no gradient and drop out, so the step is a robust (truncated) one.
    """
    tau = params.truncate_px
    fx, fy, s = K[0, 0], K[1, 1], K[0, 1]
    R, t = R.copy(), t.copy()
    lim = np.radians(params.max_step_deg)
    for _ in range(params.iterations):
        qo = np.einsum("kij,kpj->kpi", R, pts_o)
        p = qo + t[:, None, :]
        uv = project_edges(R, t, K, pts_o)
        d, inside, g, _, _ = _sample(q, uv, tau)
        wgt = (valid & inside & (d < tau)).astype(np.float64)
        z = np.maximum(p[..., 2], 1e-6)
        x, y = p[..., 0] / z, p[..., 1] / z
        # d/dp of (u, v): rows (k, P, 3)
        du = np.stack([fx / z, s / z, -(fx * x + s * y) / z], axis=-1)
        dv = np.stack([np.zeros_like(z), fy / z, -fy * y / z], axis=-1)
        gp = g[0][..., None] * du + g[1][..., None] * dv  # d dist / dp, (k, P, 3)
        # dp/dω = -[qo]×, so d dist/dω = qo × gp; dp/dt_xy = identity's first two columns.
        J = np.concatenate([np.cross(qo, gp), gp[..., :2]], axis=-1)  # (k, P, 5)
        Jw = J * wgt[..., None]
        A = np.einsum("kpi,kpj->kij", Jw, J)
        b = np.einsum("kpi,kp->ki", Jw, d)
        A += params.damping * np.eye(5) * (np.einsum("kii->ki", A)[:, None, :] + 1e-12)
        try:
            delta = -np.linalg.solve(A, b[..., None])[..., 0]
        except np.linalg.LinAlgError:  # a hypothesis with no points near edges: singular; leave all as they are
            break
        ang = np.linalg.norm(delta[:, :3], axis=1)
        delta[:, :3] *= np.minimum(1.0, lim / np.maximum(ang, 1e-12))[:, None]
        R = so3.exp(delta[:, :3]) @ R
        t[:, :2] += delta[:, 3:]
    return R, t


_RS = None
_RS_TRIED = False


def _refine_kernel():
    """Compiled Gauss-Newton + cost per hypothesis: the arithmetic of :func:`gauss_newton` and
    :func:`chamfer_costs`, point by point instead of as (k, P) arrays (numpy's per-call overhead on
    such small arrays was ~6 ms per object)."""
    global _RS, _RS_TRIED
    if _RS_TRIED:
        return _RS
    _RS_TRIED = True
    try:
        from . import _refine_kernels
    except ImportError:  # pragma: no cover
        return None
    _RS = _refine_kernels.refine_score
    return _RS


def refine_and_score(q: QueryEdges, R: np.ndarray, t: np.ndarray, K: np.ndarray, pts_o: np.ndarray,
                     n_valid: np.ndarray, params: RerankParams = RerankParams()):
    """:func:`gauss_newton` then :func:`chamfer_costs`: refined ``R (k, 3, 3)``, ``t (k, 3)`` and costs ``(k,)``.

    ``pts_o`` ``(k, P, 3)``; the first ``n_valid[h]`` points of hypothesis h are real.
    ``params.backend == "numba"`` runs one compiled kernel; ``"reference"`` the numpy functions.
    """
    valid = np.arange(pts_o.shape[1])[None, :] < np.asarray(n_valid)[:, None]
    kern = _refine_kernel()
    if params.backend == "reference" or kern is None:
        if params.iterations:
            R, t = gauss_newton(q, R, t, K, pts_o, valid, params)
        return R, t, chamfer_costs(q, project_edges(R, t, K, pts_o), valid, params)
    R = np.array(R, dtype=np.float64, order="C")
    t = np.array(t, dtype=np.float64, order="C")
    cost = np.empty(len(R))
    Kf = kernel_intrinsics(K)
    kern(q.dist, q.grad[0], q.grad[1], float(q.origin[0]), float(q.origin[1]), Kf, R, t,
         np.ascontiguousarray(pts_o, np.float64),
         np.ascontiguousarray(n_valid, np.int64), np.ascontiguousarray(q.points + q.origin, np.float64),
         float(params.truncate_px), float(params.reverse_weight),
         int(params.iterations), float(params.damping), float(np.radians(params.max_step_deg)), cost)
    return R, t, cost


def rerank(edge_map: np.ndarray, t_c_o: np.ndarray, K: np.ndarray, bank, matches: list,
           params: RerankParams = RerankParams(), top_k: int | None = None) -> list:
    """Refine and re-order :func:`~activepose.match.estimate_orientation`'s hypotheses (best first).

    Args:
        edge_map: ``(H, W)`` edge map of the image (the one the hypotheses were matched on).
        t_c_o: ``(3,)`` translation estimate (m); K: ``(3, 3)`` image intrinsics.
        bank: the :class:`~activepose.match.TemplateBank` the hypotheses come from.
        matches: ``Match`` items with ``R_c_o`` (camera frame, ray-corrected), ``view`` and ``offset_px``.
        top_k: return only the best this many (None: all).

    Returns:
        ``Match`` items (all, or ``top_k``) with refined ``R_c_o``, ordered by chamfer cost; each has
        ``chamfer`` (the cost) and ``t_refined`` (the refined translation). The input unchanged when
        the crop holds no edge pixels.
    """
    if not matches or top_k == 0:
        return []
    K = check_K(K)
    t_c_o = np.asarray(t_c_o, dtype=float)
    k = len(matches)
    R = np.stack([m.R_c_o for m in matches])
    # The LINE-2D shift of each hypothesis, as a translation at the estimate's depth.
    off = np.stack([getattr(m, "offset_px", np.zeros(2)) for m in matches])
    t = np.repeat(t_c_o[None], k, axis=0)
    t[:, 0] += off[:, 0] * t_c_o[2] / K[0, 0]
    t[:, 1] += off[:, 1] * t_c_o[2] / K[1, 1]
    uv0 = K[:2, :2] @ (t_c_o[:2] / t_c_o[2]) + K[:2, 2]
    side = canonical_side(t_c_o, K, bank.z_r, bank.roi_size, bank.focal).max()
    q = query_edges(edge_map, uv0, 0.5 * side + 2.0 * params.truncate_px, params, bank.line2d_params)
    if q is None:
        log.info("re-ranking skipped: no edge pixels around the part")
        return list(matches)[:top_k]
    views = np.array([m.view for m in matches])
    pts_o = bank.edge_points_o[views].astype(np.float64)
    R, t, cost = refine_and_score(q, R, t, K, pts_o, bank.n_edge[views], params)
    cost = cost - params.score_weight * np.array([m.score for m in matches])
    order = np.argsort(cost, kind="stable")[:top_k]
    out = []
    for i in order:
        m = matches[i]
        extra = {kk: v for kk, v in vars(m).items() if kk not in ("R_c_o", "score", "offset", "template")}
        extra.update(chamfer=float(cost[i]), t_refined=t[i])
        if "R_template" in extra:  # keep R_c_o = R_ray · R_template
            extra["R_template"] = extra["R_template"] @ m.R_c_o.T @ R[i]
        out.append(Match(R[i], m.score, m.offset, m.template, **extra))
    return out
