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
compare the two.

Edges alone barely separate some poses (the eye bolt's ring face-on and edge-on, or turned 15°
about its shank, differ by ~2 % in chamfer cost): :class:`PoseAligner` chooses among the refined
hypotheses with the silhouettes' agreement with MEC-Net's visible masks too (:func:`silhouette_iou`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
from scipy import ndimage

from activepose.config import check_fields
from activepose.errors import InputError

from ..geometry import se3, so3
from .refine import RerankParams, _sample, chamfer_costs, kernel_intrinsics, project_edges, query_edges
from .roi import canonical_side

__all__ = ["MultiViewParams", "PoseAligner", "PoseView", "pose_view", "distinct_rotations", "nearest_template_views",
           "align_poses", "align_poses_reference", "multiview_costs", "silhouette_iou", "point_spacing"]


@dataclass(frozen=True)
class MultiViewParams:
    """How pose hypotheses are refined and scored against several views' edge maps."""

    iterations: int = 8
    """Gauss-Newton steps on the full pose (0: score only); more steps pay up to about 8. Extra spread
    hypotheses are not added: the cost then picks a wrong one as often as it finds a better one."""
    truncate_px: float = 3.0
    """Chamfer truncation (image px), as :attr:`.refine.RerankParams.truncate_px`."""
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
    """``numba``: the Gauss-Newton normal equations by one compiled kernel per view; ``numpy``: the batched
    numpy path it is tested against (same arithmetic)."""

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
    side = canonical_side(t_c_o, K, bank.z_r, bank.roi_size, bank.focal).max()
    rp = params.rerank()
    q = query_edges(edge_map, uv, 0.5 * side + 2.0 * rp.truncate_px, rp, bank.line2d_params)
    return None if q is None else PoseView(q, T_c_w, np.asarray(K, float))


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


def _normal_kernel():
    from . import _compiled  # numba, imported on first use

    return _compiled.mv_normal


def align_poses(views: list[PoseView], bank, R_w_o: np.ndarray, t_w_o: np.ndarray,
                params: MultiViewParams = MultiViewParams()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Refine hypotheses ``R_w_o (H, 3, 3)``, ``t_w_o (H, 3)`` (m) on every view's edges at once, then score them.

    Gauss-Newton on the summed truncated model → image distance over the views; unknowns per hypothesis a
    world-frame rotation ``ω`` about the part's origin (``R_w_o ← exp(ω) R_w_o``) and ``t_w_o``. Points
    beyond the truncation have no gradient (a robust step). Returns refined ``R_w_o``, ``t_w_o`` and
    :func:`multiview_costs` of the refined poses ``(H,)``.
    """
    R_w_o = np.array(R_w_o, float).reshape(-1, 3, 3)
    t_w_o = np.array(t_w_o, float).reshape(-1, 3)
    H = len(R_w_o)
    tau = params.truncate_px
    lim_r, lim_t = np.radians(params.max_step_deg), 1e-3 * params.max_step_mm
    active = np.ones(H, bool)
    kernel = _normal_kernel() if params.backend == "numba" else None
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
            if kernel is not None:
                q = v.query
                kernel(q.dist, q.grad[0], q.grad[1], float(q.origin[0]), float(q.origin[1]),
                       kernel_intrinsics(v.K),
                       np.ascontiguousarray(v.T_c_w[:3, :3]), np.ascontiguousarray(v.T_c_w[:3, 3]),
                       np.ascontiguousarray(Ra), np.ascontiguousarray(ta), np.ascontiguousarray(pts), valid, tau, A, b)
                continue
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
    return R_w_o, t_w_o, multiview_costs(views, bank, R_w_o, t_w_o, params)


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
    return R_w_o, t_w_o, multiview_costs(views, bank, R_w_o, t_w_o, params)


def distinct_rotations(R: np.ndarray, symmetries: np.ndarray, min_deg: float) -> np.ndarray:
    """The rotations of ``R (H, 3, 3)``, in order, that are at least ``min_deg`` from every earlier kept
    one up to ``symmetries (S, 3, 3)``."""
    keep: list[int] = []
    S = np.asarray(symmetries, float)
    for i in range(len(R)):
        if keep:
            ang = so3.angle_between(R[i][None, None], R[keep][:, None] @ S[None])
            if np.degrees(ang.min()) < min_deg:
                continue
        keep.append(i)
    return R[keep]


def silhouette_iou(points_o: np.ndarray, R_w_o: np.ndarray, t_w_o: np.ndarray, mask: np.ndarray,
                   T_w_c: np.ndarray, K: np.ndarray, spacing_m: float, threshold: float = 0.5) -> float:
    """IoU of the silhouette of a part at ``R_w_o (3, 3)``, ``t_w_o (3,)`` (m) with a visible-mask
    probability ``mask (H, W)`` (pixels above ``threshold``) of a camera ``T_w_c (4, 4)``, ``K (3, 3)``.

    The silhouette is the splat of the part's surface points ``points_o (N, 3)`` (object frame, nearest
    neighbours ``spacing_m`` apart: :func:`point_spacing`) on a grid of half pixels, closed over the
    points' projected spacing. Against the rendered silhouette of the eye bolt it scores 0.85–0.95 at
    0.4–0.8 m on the 640×480 camera (a splat on whole pixels: 0.77–0.91, its border pixels are only
    partly covered). NaN when the mask is empty or the part is behind the camera.
    """
    win = _mask_window(mask, threshold)
    return float("nan") if win is None else _window_iou(points_o, R_w_o, t_w_o, win, T_w_c, K, spacing_m)


def _mask_window(mask: np.ndarray, threshold: float):
    """``(on (h, w) bool, x0, y0)``: the bounding window of the mask's pixels above ``threshold``, or None."""
    on = np.asarray(mask) > threshold
    rows, cols = np.flatnonzero(on.any(1)), np.flatnonzero(on.any(0))
    if len(rows) == 0:
        return None
    return on[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1], int(cols[0]), int(rows[0])


def _window_iou(points_o, R_w_o, t_w_o, win, T_w_c, K, spacing_m) -> float:
    on, mx, my = win
    T_c_w = np.linalg.inv(np.asarray(T_w_c, float))
    X = (points_o @ (T_c_w[:3, :3] @ R_w_o).T) + (T_c_w[:3, :3] @ t_w_o + T_c_w[:3, 3])
    if np.any(X[:, 2] <= 1e-6):
        return float("nan")
    uv = X[:, :2] / X[:, 2:] @ K[:2, :2].T + K[:2, 2]
    mh, mw = on.shape
    # The window spans the mask and the points (off the image too: the mask is 0 there).
    x0 = int(min(mx, np.floor(uv[:, 0].min()))) - 3
    y0 = int(min(my, np.floor(uv[:, 1].min()))) - 3
    x1 = int(max(mx + mw, np.ceil(uv[:, 0].max()))) + 4
    y1 = int(max(my + mh, np.ceil(uv[:, 1].max()))) + 4
    if (x1 - x0) * (y1 - y0) > 16 * mh * mw + 10_000:  # projected far off the mask: no overlap worth a splat
        return 0.0
    sub = 2
    h, w = sub * (y1 - y0), sub * (x1 - x0)
    sil = np.zeros((h, w), bool)
    ij = np.floor((uv + 0.5 - [x0, y0]) * sub).astype(int)  # pixel centres are integer coordinates
    sil[ij[:, 1], ij[:, 0]] = True
    # Gaps between projected points are ~2 nearest-neighbour spacings (fewer where front and back overlap).
    gap = 2.0 * spacing_m * K[0, 0] / np.median(X[:, 2]) * sub
    sil |= closing(sil, max(1, int(np.ceil(gap / 2))))
    m = np.zeros((y1 - y0, x1 - x0), bool)
    m[my - y0:my - y0 + mh, mx - x0:mx - x0 + mw] = on
    m = np.repeat(np.repeat(m, sub, axis=0), sub, axis=1)
    union = (sil | m).sum()
    return float((sil & m).sum() / union) if union else float("nan")


def closing(mask: np.ndarray, iterations: int, backend: str = "numba") -> np.ndarray:
    """``ndimage.binary_closing(mask (h, w) bool, iterations=iterations)`` (the 4-neighbour cross, outside the
    array 0): from two city-block distance transforms (``"numba"``, 2–3× faster at the silhouettes'
    4-5 iterations), or scipy's ``2 · iterations`` passes (``"reference"``)."""
    mask = np.asarray(mask, bool)
    if mask.ndim != 2 or iterations < 1:
        raise InputError(f"closing: need a 2-D mask and iterations >= 1, got {mask.shape} and {iterations}")
    if backend == "reference":
        return ndimage.binary_closing(mask, iterations=int(iterations))
    from . import _compiled  # numba, imported on first use

    out = np.empty(mask.shape, bool)
    _compiled.l1_closing(np.ascontiguousarray(mask), int(iterations), out)
    return out


def point_spacing(points_o: np.ndarray) -> float:
    """Median distance (m) from each of ``points_o (N, 3)`` to its nearest neighbour."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(points_o).query(points_o, k=2)
    return float(np.median(d[:, 1]))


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

    ``center_o (3,)`` (m, object frame; default the origin): the ``t_w_o`` the aligner is given is the world
    position of this point of the part (the voted centres' point, :func:`~activepose.objects.model.vote_point`);
    each hypothesis starts at ``t_w_o - R_w_o · center_o`` and the result is the object frame's pose.
    """

    def __init__(self, bank, params: MultiViewParams = MultiViewParams(), min_views: int = 2,
                 points_o: np.ndarray | None = None, center_o: np.ndarray | None = None):
        self.bank = bank
        self.params = params
        self.min_views = int(min_views)
        self.center_o = se3.check_point(center_o, "center_o")
        self.points_o = None
        if points_o is not None:
            self.points_o = np.asarray(points_o, float)
            if self.points_o.ndim != 2 or self.points_o.shape[1] != 3 or len(self.points_o) < 2:
                raise InputError(f"points_o must have shape (N >= 2, 3), got {self.points_o.shape}")
            self.spacing_m = point_spacing(self.points_o)
        self.seconds = 0.0
        self.calls = 0

    def __deepcopy__(self, memo):  # stateless apart from timings: copies of an estimator share it
        return self

    def __call__(self, R_w_o: np.ndarray, t_w_o: np.ndarray, views: list):
        t0 = time.perf_counter()
        try:
            R_w_o = np.asarray(R_w_o, float).reshape(-1, 3, 3)
            t_w_o = np.asarray(t_w_o, float).reshape(3)
            pvs = [pose_view(v[0], v[1], v[2], t_w_o, self.bank, self.params) for v in views]
            pvs = [p for p in pvs if p is not None]
            if len(pvs) < self.min_views or len(R_w_o) == 0:
                return None
            R_w_o = distinct_rotations(R_w_o, self.bank.symmetries, self.params.dedupe_deg)
            R, t, cost = align_poses(pvs, self.bank, R_w_o, t_w_o - R_w_o @ self.center_o, self.params)
            i = self._choose(R, t, cost, [v for v in views if len(v) > 3 and v[3] is not None])
            if self.params.polish_iterations > 0:
                polish = replace(self.params, max_points=self.params.polish_points,
                                 iterations=self.params.polish_iterations)
                Rp, tp, cp = align_poses(pvs, self.bank, R[i:i + 1], t[i:i + 1], polish)
                return Rp[0], tp[0], float(cp[0])
            return R[i], t[i], float(cost[i])
        finally:
            self.seconds += time.perf_counter() - t0
            self.calls += 1

    def _choose(self, R: np.ndarray, t: np.ndarray, cost: np.ndarray, masked: list) -> int:
        """Index of the best of the refined hypotheses (see the class doc)."""
        w = self.params.silhouette_weight
        if self.points_o is None or w <= 0 or not masked or len(cost) < 2:
            return int(np.argmin(cost))
        top = np.argsort(cost)[: max(1, self.params.silhouette_top)]
        wins = [(win, v[1], v[2]) for v in masked if (win := _mask_window(v[3], 0.5)) is not None]
        miss = np.zeros(len(top))
        for k, i in enumerate(top):
            iou = [_window_iou(self.points_o, R[i], t[i], win, T, Kv, self.spacing_m) for win, T, Kv in wins]
            iou = [x for x in iou if np.isfinite(x)]
            miss[k] = 1.0 - np.mean(iou) if iou else 0.0
        return int(top[np.argmin(cost[top] + w * miss)])
