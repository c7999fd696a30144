"""One pose against every view's edges at once: multi-view chamfer verification and refinement.

Per view, LINE-2D + the chamfer re-rank (:mod:`.refine`) sees one outline. On a part whose rotation
about one axis shows in only a small feature (the eye bolt's ring about its ribbed shank, a connector's
flange) one view often cannot tell 20–40° apart, and the max-mixture then keeps whichever
hypothesis most views agreed on. Yet the views together see the feature from several sides: a pose
that fits all of them at once is rarely wrong. This module scores world-frame pose hypotheses
``(R_w_o, t_w_o)`` by the sum over the views of the truncated, two-way chamfer cost of
:func:`.refine.chamfer_costs`, after refining each by Gauss-Newton on the summed model → image
distance over the full pose (3 rotation + 3 translation: with several views the depth is observed too).

Edge points are view-dependent (a silhouette moves with the viewing direction): for each view and
hypothesis the template view of the bank nearest to the part's viewing direction in the object frame
(over the part's symmetries) supplies them, as in :func:`.refine.rerank`; they are re-picked at each
Gauss-Newton step since the rotation moves. :func:`align_poses_reference` is the slow, obviously
correct version (one hypothesis, one view at a time, scipy's exact distance transform); tests
compare the two. ``MultiViewParams.backend``: ``numba`` runs the whole refinement and scoring of all hypotheses
on all views in one compiled kernel (:func:`_align_compiled`) and the silhouettes' splats in another; ``numpy``
is the batched numpy path they are tested against (same arithmetic).

Edges alone barely separate some poses (the eye bolt's ring face-on and edge-on, or turned 15°
about its shank, differ by ~2 % in chamfer cost): :class:`PoseAligner` chooses among the refined
hypotheses with the silhouettes' agreement with MEC-Net's visible masks too (:func:`silhouette_iou`).
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, replace

import numpy as np

from activepose.config import check_fields
from activepose.errors import InputError

from ..geometry import se3, so3
from .refine import RerankParams, _sample, chamfer_costs, kernel_intrinsics, project_edges, query_edges
from .roi import canonical_side
from .silhouette import _mask_window, _window_iou, _window_iou_compiled, point_spacing, silhouette_iou

__all__ = ["MultiViewParams", "PoseAligner", "PoseView", "pose_view", "distinct_rotations", "nearest_template_views",
           "distinct_rotations_reference", "align_poses", "align_poses_reference", "multiview_costs", "silhouette_iou",
           "point_spacing"]


@dataclass(frozen=True)
class MultiViewParams:
    """How pose hypotheses are refined and scored against several views' edge maps."""

    iterations: int = 8
    """Gauss-Newton steps on the full pose (0: score only); more steps pay up to about 8. Extra spread
    hypotheses are not added: the cost then picks a wrong one as often as it finds a better one."""
    truncate_px: float = 3.0
    """Chamfer truncation (image px, or the edge map's own pixels where :class:`PoseAligner` knows them), as
    :attr:`.refine.RerankParams.truncate_px`."""
    reverse_weight: float = 1.0
    """Weight of the image → model term in the score (see :mod:`.refine`)."""
    damping: float = 1e-2
    """Levenberg-Marquardt damping, relative to the normal matrix's diagonal."""
    max_step_deg: float = 5.0
    """A step rotating more than this is scaled down (the template's edge points hold near its view)."""
    max_step_mm: float = 3.0
    """A step moving the translation more than this is scaled down."""
    tol_deg: float = 0.05
    """A hypothesis whose step rotates less than this and moves less than ``tol_mm`` has converged."""
    tol_mm: float = 0.02
    """See ``tol_deg``."""
    dedupe_deg: float = 2.0
    """Hypotheses within this angle of a kept one (over the part's symmetries) are dropped before the
    refinement: the components and per-view measurements of one mode are often near-copies."""
    max_points: int = 96
    """Edge points per view and hypothesis (evenly strided from the template's ~190): the cost is a mean,
    96 points keep it within noise of all of them at half the time."""
    silhouette_weight: float = 4.0
    """Weight of ``1 - IoU`` of each refined hypothesis's silhouette with the views' visible masks (mean
    over the views) added to its chamfer cost when the best one is chosen (0: chamfer alone). Edges
    barely tell the eye bolt's ring face-on from edge-on or turned 15° about the shank, its mask does;
    weights from 2 to 8 choose alike."""
    polish_iterations: int = 8
    """Gauss-Newton steps more for the chosen hypothesis alone, on ``polish_points`` edge points per view
    (0: none): finer than refining every hypothesis on all points, at a third of the alignment's time."""
    polish_points: int = 192
    """Edge points per view of the polishing steps (the templates have ~190: all of them)."""
    silhouette_top: int = 4
    """Only the hypotheses with the lowest chamfer costs are scored by silhouette (each costs a projection
    and a splat per view; the lowest few choose as well as all of them)."""
    backend: str = "numba"
    """``numba``: the refinement and scoring of every hypothesis on every view by one compiled kernel, the
    silhouettes' IoU by another; ``numpy``: the batched numpy path they are tested against (same arithmetic)."""

    def __post_init__(self):
        check_fields(self, iterations="index", truncate_px="positive", reverse_weight="non-negative",
                     damping="non-negative", max_step_deg="positive", max_step_mm="positive", tol_deg="non-negative",
                     tol_mm="non-negative", dedupe_deg="non-negative", max_points="count",
                     silhouette_weight="non-negative", polish_iterations="index", polish_points="count",
                     silhouette_top="index")
        if self.backend not in ("numba", "numpy"):
            raise InputError(f"backend must be 'numba' or 'numpy', got {self.backend!r}")

    def rerank(self) -> RerankParams:
        """The :class:`~.refine.RerankParams` of the per-view crops and costs."""
        return RerankParams(truncate_px=self.truncate_px, reverse_weight=self.reverse_weight,
                            distance_cap=max(6.0, self.truncate_px + 3.0))


@dataclass(frozen=True)
class PoseView:
    """One view of one part: its edges' distance transform and the camera."""

    query: object
    """:class:`~.refine.QueryEdges` of the part's crop in this view."""
    T_c_w: np.ndarray
    """``(4, 4)`` world → camera."""
    K: np.ndarray
    """``(3, 3)`` intrinsics."""


def pose_view(edge_map: np.ndarray, T_w_c: np.ndarray, K: np.ndarray, t_w_o: np.ndarray, bank,
              params: MultiViewParams = MultiViewParams()) -> PoseView | None:
    """:class:`PoseView` of a part at ``t_w_o (3,)`` m seen in ``edge_map (H, W)`` by a camera ``T_w_c (4, 4)``
    with ``K (3, 3)``: the crop spans the part's canonical RoI plus the truncation; ``None`` without edges
    there or with the part behind the camera."""
    T_c_w = np.linalg.inv(np.asarray(T_w_c, float))
    t_c_o = T_c_w[:3, :3] @ np.asarray(t_w_o, float) + T_c_w[:3, 3]
    if t_c_o[2] <= 1e-6:
        return None
    uv = K[:2, :2] @ (t_c_o[:2] / t_c_o[2]) + K[:2, 2]
    # canonical_side(t_c_o, K, ...).max(), its arithmetic without its checks (they raise where this is not finite)
    a = bank.roi_size * (bank.z_r / t_c_o[2])
    side = max(a * K[0, 0] / bank.focal, a * K[1, 1] / bank.focal)
    if not (np.isfinite(side) and side > 0):
        side = canonical_side(t_c_o, K, bank.z_r, bank.roi_size, bank.focal).max()
    rp = _rerank_params(params)
    q = query_edges(edge_map, uv, 0.5 * side + 2.0 * rp.truncate_px, rp, bank.line2d_params)
    return None if q is None else PoseView(q, T_c_w, np.asarray(K, float))


@functools.lru_cache(maxsize=64)
def _rerank_params(params: MultiViewParams) -> RerankParams:
    return params.rerank()


def _view_axes(bank) -> np.ndarray:
    """``(V, 3)`` camera → part direction of each template view, in the object frame (cached on the bank)."""
    got = getattr(bank, "_mv_axes", None)
    if got is None:
        got = np.zeros((len(bank.n_edge), 3))
        first = np.unique(bank.view, return_index=True)
        got[first[0]] = bank.R_c_o[first[1], 2, :]  # R_c_oᵀ e_z: the template camera's optical axis
        bank._mv_axes = got
    return got


def nearest_template_views(bank, R_c_o: np.ndarray, t_c_o: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Template view and symmetry nearest to each hypothesis's viewing direction.

    Args:
        R_c_o: ``(H, 3, 3)``; t_c_o: ``(H, 3)`` (m).

    Returns:
        ``view (H,)`` template view indices and ``S (H, 3, 3)`` the symmetry with ``R_c_o · S`` seen from
        that template view (the template's edge points, in the object frame, are then ``S · P``).
    """
    ray = t_c_o / np.linalg.norm(t_c_o, axis=-1, keepdims=True)
    d_o = (np.swapaxes(R_c_o, -1, -2) @ ray[..., None])[..., 0]  # R_c_oᵀ ray: viewing direction, object frame
    syms = np.asarray(bank.symmetries, float)
    # A part seen along d_o looks like the part rotated by S seen along Sᵀ d_o.
    d_s = d_o @ np.swapaxes(syms, -1, -2).reshape(-1, 3).T  # (H, S·3): block s of row h is S_sᵀ d_o
    dots = d_s.reshape(len(R_c_o), -1, 3) @ _view_axes(bank).T  # (H, S, V)
    flat = dots.reshape(len(R_c_o), -1).argmax(axis=1)
    s, v = np.divmod(flat, dots.shape[2])
    return v, syms[s]


def _edges_for(bank, R_c_o, t_c_o, max_points):
    view, S = nearest_template_views(bank, R_c_o, t_c_o)
    n = bank.n_edge[view]
    P = bank.edge_points_o.shape[1]
    step = max(1, int(np.ceil(P / max_points)))
    pts = bank.edge_points_o[view][:, ::step].astype(np.float64) @ np.swapaxes(S, -1, -2)
    valid = np.arange(0, P, step)[None, :] < n[:, None]
    return pts, valid


def _in_camera(v: PoseView, R_w_o, t_w_o):
    R = v.T_c_w[:3, :3] @ R_w_o
    t = t_w_o @ v.T_c_w[:3, :3].T + v.T_c_w[:3, 3]
    return R, t


def multiview_costs(views: list[PoseView], bank, R_w_o: np.ndarray, t_w_o: np.ndarray,
                    params: MultiViewParams = MultiViewParams()) -> np.ndarray:
    """``(H,)`` mean over ``views`` of the two-way truncated chamfer cost of hypotheses ``R_w_o (H, 3, 3)``,
    ``t_w_o (H, 3)`` (in units of the truncation: 0 perfect, ~1 + reverse_weight nothing aligned)."""
    if params.backend == "numba":
        return _align_compiled(_pack(views), bank, R_w_o, t_w_o, params, iterations=0)[2]
    R_w_o = np.asarray(R_w_o, float).reshape(-1, 3, 3)
    t_w_o = np.asarray(t_w_o, float).reshape(-1, 3)
    total = np.zeros(len(R_w_o))
    rp = params.rerank()
    for v in views:
        R, t = _in_camera(v, R_w_o, t_w_o)
        pts, valid = _edges_for(bank, R, t, params.max_points)
        total += chamfer_costs(v.query, project_edges(R, t, v.K, pts), valid, rp)
    return total / max(len(views), 1)


def _moving(delta: np.ndarray, params: MultiViewParams) -> np.ndarray:
    """``(H,)`` whether steps ``delta (H, 6)`` are above the convergence tolerances."""
    return (np.linalg.norm(delta[:, :3], axis=1) > np.radians(params.tol_deg)) | \
        (np.linalg.norm(delta[:, 3:], axis=1) > 1e-3 * params.tol_mm)


@dataclass(frozen=True)
class _Packed:
    """The views of :func:`_align_compiled`'s kernel: every view's maps flat, one after another."""

    dist: np.ndarray
    """``(N,)`` the views' distance maps, each ``(h, w)`` row-major from ``off``."""
    gx: np.ndarray
    """``(N,)`` their x gradients."""
    gy: np.ndarray
    """``(N,)`` their y gradients."""
    off: np.ndarray
    """``(V,)`` where each view's maps start."""
    h: np.ndarray
    """``(V,)`` their heights."""
    w: np.ndarray
    """``(V,)`` their widths."""
    origin: np.ndarray
    """``(V, 2)`` image pixel (x, y) of each crop's top-left pixel."""
    qpts: np.ndarray
    """``(Q, 2)`` the views' query edge pixels (image px), view v's from ``qoff[v]`` to ``qoff[v + 1]``."""
    qoff: np.ndarray
    """``(V + 1,)``."""
    R_c_w: np.ndarray
    """``(V, 3, 3)``."""
    t_c_w: np.ndarray
    """``(V, 3)``."""
    Kf: np.ndarray
    """``(V, 5)`` :func:`~.refine.kernel_intrinsics` of each view."""

    def __len__(self) -> int:
        return len(self.off)


def _pack(views: list[PoseView]) -> _Packed:
    """The :class:`_Packed` form of ``views``."""
    qs = [v.query for v in views]
    sizes = np.array([q.dist.size for q in qs], np.int64)
    off = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64) if qs else np.zeros(0, np.int64)
    nq = np.array([len(q.points) for q in qs], np.int64)

    def flat(arrays):
        return np.concatenate([np.ravel(a) for a in arrays]).astype(np.float64, copy=False) if qs else np.zeros(0)

    return _Packed(
        dist=flat(q.dist for q in qs), gx=flat(q.grad[0] for q in qs), gy=flat(q.grad[1] for q in qs), off=off,
        h=np.array([q.dist.shape[0] for q in qs], np.int64), w=np.array([q.dist.shape[1] for q in qs], np.int64),
        origin=np.array([q.origin for q in qs], np.float64).reshape(-1, 2),
        qpts=np.concatenate([q.points + q.origin for q in qs]).reshape(-1, 2) if qs else np.zeros((0, 2)),
        qoff=np.concatenate([[0], np.cumsum(nq)]).astype(np.int64),
        R_c_w=np.array([v.T_c_w[:3, :3] for v in views], np.float64).reshape(-1, 3, 3),
        t_c_w=np.array([v.T_c_w[:3, 3] for v in views], np.float64).reshape(-1, 3),
        Kf=np.array([kernel_intrinsics(v.K) for v in views], np.float64).reshape(-1, 5))


def _bank_arrays(bank) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``edge_points_o (V, P, 3)``, ``n_edge (V,)``, :func:`_view_axes` and the symmetries ``(S, 3, 3)`` as the
    kernels take them (cached on the bank)."""
    got = getattr(bank, "_mv_arrays", None)
    if got is None:
        got = (np.ascontiguousarray(bank.edge_points_o), np.ascontiguousarray(bank.n_edge, np.int64),
               np.ascontiguousarray(_view_axes(bank), np.float64),
               np.ascontiguousarray(np.asarray(bank.symmetries, np.float64)))
        bank._mv_arrays = got
    return got


def _align_compiled(packed: _Packed, bank, R_w_o: np.ndarray, t_w_o: np.ndarray, params: MultiViewParams,
                    iterations: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`align_poses` (``iterations``: default ``params.iterations``; 0: :func:`multiview_costs`) by one
    compiled kernel over all hypotheses, views and steps: the arithmetic of :func:`_align_numpy`."""
    from . import _multiview_kernels as _kernels  # numba, imported on first use

    R = np.array(R_w_o, np.float64, order="C").reshape(-1, 3, 3)
    t = np.array(t_w_o, np.float64, order="C").reshape(-1, 3)
    cost = np.zeros(len(R))
    if len(packed) == 0 or len(R) == 0:
        return R, t, cost
    epts, n_edge, axes, syms = _bank_arrays(bank)
    step = max(1, int(np.ceil(epts.shape[1] / params.max_points)))
    _kernels.mv_align(packed.dist, packed.gx, packed.gy, packed.off, packed.h, packed.w, packed.origin,
                       packed.qpts, packed.qoff, packed.R_c_w, packed.t_c_w, packed.Kf, epts, n_edge, axes, syms,
                       step, R, t, int(params.iterations if iterations is None else iterations),
                       float(params.truncate_px), float(params.reverse_weight), float(params.damping),
                       float(np.radians(params.max_step_deg)), 1e-3 * float(params.max_step_mm),
                       float(np.radians(params.tol_deg)), 1e-3 * float(params.tol_mm), cost)
    return R, t, cost


def align_poses(views: list[PoseView], bank, R_w_o: np.ndarray, t_w_o: np.ndarray,
                params: MultiViewParams = MultiViewParams()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Refine hypotheses ``R_w_o (H, 3, 3)``, ``t_w_o (H, 3)`` (m) on every view's edges at once, then score them.

    Gauss-Newton on the summed truncated model → image distance over the views; unknowns per hypothesis a
    world-frame rotation ``ω`` about the part's origin (``R_w_o ← exp(ω) R_w_o``) and ``t_w_o``. Points
    beyond the truncation have no gradient (a robust step). Returns refined ``R_w_o``, ``t_w_o`` and
    :func:`multiview_costs` of the refined poses ``(H,)``. ``params.backend``: one compiled kernel
    (``numba``) or the batched numpy path (``numpy``, :func:`_align_numpy`).
    """
    if params.backend == "numba":
        return _align_compiled(_pack(views), bank, R_w_o, t_w_o, params)
    return _align_numpy(views, bank, R_w_o, t_w_o, params)


def _align_numpy(views: list[PoseView], bank, R_w_o: np.ndarray, t_w_o: np.ndarray,
                 params: MultiViewParams = MultiViewParams()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`align_poses` batched over the hypotheses in numpy, view by view (the compiled kernel's reference)."""
    R_w_o = np.array(R_w_o, float).reshape(-1, 3, 3)
    t_w_o = np.array(t_w_o, float).reshape(-1, 3)
    H = len(R_w_o)
    tau = params.truncate_px
    lim_r, lim_t = np.radians(params.max_step_deg), 1e-3 * params.max_step_mm
    active = np.ones(H, bool)
    for _ in range(params.iterations if views else 0):
        idx = np.flatnonzero(active)
        if len(idx) == 0:
            break
        Ra, ta = R_w_o[idx], t_w_o[idx]
        A = np.zeros((len(idx), 6, 6))
        b = np.zeros((len(idx), 6))
        for v in views:
            R, t = _in_camera(v, Ra, ta)
            pts, valid = _edges_for(bank, R, t, params.max_points)
            q_w = pts @ np.swapaxes(Ra, -1, -2)  # object points about the part's origin, world axes
            p = q_w @ v.T_c_w[:3, :3].T + t[:, None, :]
            uv = project_edges(R, t, v.K, pts)
            d, inside, g, _, _ = _sample(v.query, uv, tau)
            wgt = (valid & inside & (d < tau)).astype(np.float64)
            # d(u, v)/dp_c written out (camera.project_jacobian's formula): its einsum costs ~10 % of this loop
            fx, fy, s = v.K[0, 0], v.K[1, 1], v.K[0, 1]
            z = np.maximum(p[..., 2], 1e-6)
            x, y = p[..., 0] / z, p[..., 1] / z
            du = np.stack([fx / z, s / z, -(fx * x + s * y) / z], axis=-1)
            dv = np.stack([np.zeros_like(z), fy / z, -fy * y / z], axis=-1)
            g_c = g[0][..., None] * du + g[1][..., None] * dv  # d dist / d p_c
            g_w = g_c @ v.T_c_w[:3, :3]  # d dist / d p_w  (p_c = R_c_w p_w + t_c_w)
            # p_w = exp(ω) q_w + t_w_o: dp_w/dω = -[q_w]×, so d dist/dω = q_w × g_w; dp_w/dt = I.
            J = np.concatenate([np.cross(q_w, g_w), g_w], axis=-1)  # (H, P, 6)
            Jw = J * wgt[..., None]
            A += np.swapaxes(Jw, -1, -2) @ J
            b += (np.swapaxes(Jw, -1, -2) @ d[..., None])[..., 0]
        diag = np.einsum("hii->hi", A)
        A = A + params.damping * (diag[:, None, :] + 1e-12) * np.eye(6)
        ok = diag.sum(axis=1) > 1e-12  # a hypothesis with no point near an edge stays where it is
        delta = np.zeros((len(idx), 6))
        if ok.any():
            delta[ok] = -np.linalg.solve(A[ok], b[ok][..., None])[..., 0]
        ang = np.linalg.norm(delta[:, :3], axis=1)
        delta[:, :3] *= np.minimum(1.0, lim_r / np.maximum(ang, 1e-12))[:, None]
        mov = np.linalg.norm(delta[:, 3:], axis=1)
        delta[:, 3:] *= np.minimum(1.0, lim_t / np.maximum(mov, 1e-12))[:, None]
        R_w_o[idx] = so3.exp(delta[:, :3]) @ Ra
        t_w_o[idx] = ta + delta[:, 3:]
        active[idx] = _moving(delta, params)
    return R_w_o, t_w_o, multiview_costs(views, bank, R_w_o, t_w_o, replace(params, backend="numpy"))


def align_poses_reference(views: list[PoseView], bank, R_w_o: np.ndarray, t_w_o: np.ndarray,
                          params: MultiViewParams = MultiViewParams(), eps: float = 1e-7):
    """:func:`align_poses` one hypothesis and one point at a time, the Jacobian of each point's image
    position by central differences of the projection (the reference of the hand-derived chain rule),
    times the distance map's sampled gradient; same arguments and returns."""
    R_w_o = np.array(R_w_o, float).reshape(-1, 3, 3)
    t_w_o = np.array(t_w_o, float).reshape(-1, 3)
    tau = params.truncate_px
    lim_r, lim_t = np.radians(params.max_step_deg), 1e-3 * params.max_step_mm
    for h in range(len(R_w_o)):
        R0, t0 = R_w_o[h], t_w_o[h]
        for _ in range(params.iterations if views else 0):
            A, b = np.zeros((6, 6)), np.zeros(6)
            for v in views:
                R, t = _in_camera(v, R0[None], t0[None])
                pts, valid = _edges_for(bank, R, t, params.max_points)

                def image_points(x, v=v, pts=pts, R0=R0, t0=t0):
                    Rc, tc = _in_camera(v, (so3.exp(x[:3]) @ R0)[None], (t0 + x[3:])[None])
                    return project_edges(Rc, tc, v.K, pts)[0]  # (P, 2)

                uv = image_points(np.zeros(6))
                d, inside, g, _, _ = _sample(v.query, uv[None], tau)
                duv = np.stack([(image_points(e * eps) - image_points(-e * eps)) / (2 * eps) for e in np.eye(6)],
                               axis=-1)  # (P, 2, 6)
                for i in range(len(uv)):
                    if not (valid[0, i] and inside[0, i] and d[0, i] < tau):
                        continue
                    J = g[0, 0, i] * duv[i, 0] + g[1, 0, i] * duv[i, 1]
                    A += np.outer(J, J)
                    b += J * d[0, i]
            if np.trace(A) <= 1e-12:
                break
            delta = -np.linalg.solve(A + params.damping * (np.diag(np.diag(A)) + 1e-12 * np.eye(6)), b)
            delta[:3] *= min(1.0, lim_r / max(np.linalg.norm(delta[:3]), 1e-12))
            delta[3:] *= min(1.0, lim_t / max(np.linalg.norm(delta[3:]), 1e-12))
            R0, t0 = so3.exp(delta[:3]) @ R0, t0 + delta[3:]
            if not _moving(delta[None], params)[0]:
                break
        R_w_o[h], t_w_o[h] = R0, t0
    return R_w_o, t_w_o, multiview_costs(views, bank, R_w_o, t_w_o, replace(params, backend="numpy"))


def distinct_rotations(R: np.ndarray, symmetries: np.ndarray, min_deg: float) -> np.ndarray:
    """The rotations of ``R (H, 3, 3)``, in order, that are at least ``min_deg`` from every earlier kept
    one up to ``symmetries (S, 3, 3)``: every pair's angle in one batched call, then the greedy choice of
    :func:`distinct_rotations_reference`."""
    R = np.asarray(R, float)
    S = np.asarray(symmetries, float)
    if len(R) < 2:
        return R.copy()
    deg = np.degrees(so3.angle_between(R[:, None, None], (R[:, None] @ S[None])[None]).min(axis=2))  # (H, H)
    keep: list[int] = []
    for i in range(len(R)):
        if keep and deg[i, keep].min() < min_deg:
            continue
        keep.append(i)
    return R[keep]


def distinct_rotations_reference(R: np.ndarray, symmetries: np.ndarray, min_deg: float) -> np.ndarray:
    """:func:`distinct_rotations` one rotation at a time against the kept ones (the reference)."""
    keep: list[int] = []
    S = np.asarray(symmetries, float)
    for i in range(len(R)):
        if keep:
            ang = so3.angle_between(R[i][None, None], R[keep][:, None] @ S[None])
            if np.degrees(ang.min()) < min_deg:
                continue
        keep.append(i)
    return R[keep]


@functools.lru_cache(maxsize=64)
def _scaled_params(params: MultiViewParams, scale: float) -> MultiViewParams:
    """``params`` with ``truncate_px`` × ``scale`` (:meth:`PoseAligner.params_at`; few scales: cached)."""
    return replace(params, truncate_px=params.truncate_px * scale)


@functools.lru_cache(maxsize=64)
def _polish_params(params: MultiViewParams) -> MultiViewParams:
    """The parameters of :class:`PoseAligner`'s polishing steps."""
    return replace(params, max_points=params.polish_points, iterations=params.polish_iterations)


class PoseAligner:
    """The multi-view pose refiner of a part (its template bank): the ``pose_refiner`` of a
    :class:`~activepose.estimate.SceneEstimator`.

    ``aligner(R_w_o (H, 3, 3), t_w_o (3,), [(edge_map (H, W), T_w_c (4, 4), K (3, 3)[, mask (H, W)]), ...])``
    refines every hypothesis on all the views (:func:`align_poses`) and returns the best
    ``(R_w_o, t_w_o, cost)`` (``cost``: the chamfer cost), or ``None`` when fewer than ``min_views`` views
    have edges around the part. The best is the cheapest by chamfer cost, plus
    ``params.silhouette_weight · (1 - IoU)`` with the views' visible masks (:func:`silhouette_iou`)
    when ``points_o (N, 3)`` (the part's surface points, object frame, m) are given and views carry a
    mask. ``seconds`` adds up its time.

    A view may carry a ``scratch`` dict (:class:`~activepose.estimate.alignment.RefinerView`: the same dict for the
    same maps, call after call), where the aligner keeps what it derives from the maps alone (the mask's window).

    ``center_o (3,)`` (m, object frame; default the origin): the ``t_w_o`` the aligner is given is the world
    position of this point of the part (the voted centres' point, :func:`~activepose.objects.model.vote_point`);
    each hypothesis starts at ``t_w_o - R_w_o · center_o`` and the result is the object frame's pose.

    ``edge_scale_m`` (m; default ``None``: image pixels): the pixel of the views' edge maps, in image px, is
    ``f · edge_scale_m / z`` for a part at depth ``z`` seen with focal length ``f`` (px) where that is above one
    image pixel, as for MEC-Net's maps, predicted over a window about the part's size and resampled to the image.
    ``params.truncate_px`` is then in those pixels (:meth:`params_at`): the chamfer cost, and every threshold on it,
    means the same at 640×480 and at 1280×1024, for a near part and a far one.
    """

    def __init__(self, bank, params: MultiViewParams = MultiViewParams(), min_views: int = 2,
                 points_o: np.ndarray | None = None, center_o: np.ndarray | None = None,
                 edge_scale_m: float | None = None):
        self.bank = bank
        self.params = params
        if edge_scale_m is not None and not (np.isfinite(edge_scale_m) and edge_scale_m > 0):
            raise InputError(f"edge_scale_m must be a positive number of metres or None, got {edge_scale_m}")
        self.edge_scale_m = edge_scale_m
        self.min_views = int(min_views)
        self.center_o = se3.check_point(center_o, "center_o")
        self.points_o = None
        if points_o is not None:
            self.points_o = np.ascontiguousarray(points_o, float)
            if self.points_o.ndim != 2 or self.points_o.shape[1] != 3 or len(self.points_o) < 2:
                raise InputError(f"points_o must have shape (N >= 2, 3), got {self.points_o.shape}")
            self.spacing_m = point_spacing(self.points_o)
        self.seconds = 0.0
        self.calls = 0

    def __deepcopy__(self, memo):  # stateless apart from timings: copies of an estimator share it
        return self

    def params_at(self, t_w_o: np.ndarray, views: list) -> MultiViewParams:
        """The parameters for a part at ``t_w_o (3,)`` (world, m) in ``views``: ``params`` with ``truncate_px`` in
        edge-map pixels (``edge_scale_m``), the median over the views of their size in image px, in steps of 1/8
        (the rescue compares the costs of nearby starts: they keep one unit) and never below one image px."""
        if self.edge_scale_m is None or not views:
            return self.params
        T_w_c = np.array([np.asarray(v[1], float) for v in views])
        z = np.einsum("vi,vi->v", T_w_c[:, :3, 2], t_w_o - T_w_c[:, :3, 3])  # depth along each optical axis
        f = np.array([0.5 * (np.asarray(v[2])[0, 0] + np.asarray(v[2])[1, 1]) for v in views])
        ok = z > 1e-6
        if not ok.any():
            return self.params
        scale = np.round(8.0 * float(np.median(f[ok] * self.edge_scale_m / z[ok]))) / 8.0
        if not scale > 1.0:
            return self.params
        return _scaled_params(self.params, float(scale))

    def __call__(self, R_w_o: np.ndarray, t_w_o: np.ndarray, views: list):
        t0 = time.perf_counter()
        try:
            R_w_o = np.asarray(R_w_o, float).reshape(-1, 3, 3)
            t_w_o = np.asarray(t_w_o, float).reshape(3)
            params = self.params_at(t_w_o, views)
            pvs = [pose_view(v[0], v[1], v[2], t_w_o, self.bank, params) for v in views]
            pvs = [p for p in pvs if p is not None]
            if len(pvs) < self.min_views or len(R_w_o) == 0:
                return None
            R_w_o = distinct_rotations(R_w_o, self.bank.symmetries, self.params.dedupe_deg)
            if self.params.backend == "numba":
                packed = _pack(pvs)  # once for both refinements

                def align(R, t, params):
                    return _align_compiled(packed, self.bank, R, t, params)
            else:
                def align(R, t, params):
                    return align_poses(pvs, self.bank, R, t, params)
            R, t, cost = align(R_w_o, t_w_o - R_w_o @ self.center_o, params)
            i = self._choose(R, t, cost, [v for v in views if len(v) > 3 and v[3] is not None])
            if params.polish_iterations > 0:
                Rp, tp, cp = align(R[i:i + 1], t[i:i + 1], _polish_params(params))
                return Rp[0], tp[0], float(cp[0])
            return R[i], t[i], float(cost[i])
        finally:
            self.seconds += time.perf_counter() - t0
            self.calls += 1

    @staticmethod
    def _window(view):
        """:func:`_mask_window` of a view's mask, kept in its ``scratch`` when it has one."""
        scratch = getattr(view, "scratch", None)
        if scratch is None:
            return _mask_window(view[3], 0.5)
        if "mask_window" not in scratch:
            scratch["mask_window"] = _mask_window(view[3], 0.5)
        return scratch["mask_window"]

    def _choose(self, R: np.ndarray, t: np.ndarray, cost: np.ndarray, masked: list) -> int:
        """Index of the best of the refined hypotheses (see the class doc)."""
        w = self.params.silhouette_weight
        if self.points_o is None or w <= 0 or not masked or len(cost) < 2:
            return int(np.argmin(cost))
        top = np.argsort(cost)[: max(1, self.params.silhouette_top)]
        wins = [(win, np.asarray(v[1], float), np.asarray(v[2], float)) for v in masked
                if (win := self._window(v)) is not None]
        compiled = self.params.backend == "numba"
        if compiled:
            inv = [np.linalg.inv(T) for _, T, _ in wins]
        miss = np.zeros(len(top))
        for k, i in enumerate(top):
            if compiled:
                iou = [_window_iou_compiled(self.points_o, R[i], t[i], win, T, T_c_w, Kv, self.spacing_m)
                       for (win, T, Kv), T_c_w in zip(wins, inv, strict=True)]
            else:
                iou = [_window_iou(self.points_o, R[i], t[i], win, T, Kv, self.spacing_m) for win, T, Kv in wins]
            iou = [x for x in iou if np.isfinite(x)]
            miss[k] = 1.0 - np.mean(iou) if iou else 0.0
        return int(top[np.argmin(cost[top] + w * miss)])
