"""A pose's silhouette against MEC-Net's visible masks: the splat of the part's surface points, closed, and its IoU
with the mask (the multi-view refiner's second score, :class:`~.multiview.PoseAligner`); the compiled kernel
beside the numpy reference it is tested against."""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from activepose.errors import InputError

__all__ = ["silhouette_iou", "closing", "point_spacing"]


def silhouette_iou(points_o: np.ndarray, R_w_o: np.ndarray, t_w_o: np.ndarray, mask: np.ndarray,
                   T_w_c: np.ndarray, K: np.ndarray, spacing_m: float, threshold: float = 0.5,
                   backend: str = "numba") -> float:
    """IoU of the silhouette of a part at ``R_w_o (3, 3)``, ``t_w_o (3,)`` (m) with a visible-mask
    probability ``mask (H, W)`` (pixels above ``threshold``) of a camera ``T_w_c (4, 4)``, ``K (3, 3)``.

    The silhouette is the splat of the part's surface points ``points_o (N, 3)`` (object frame, nearest
    neighbours ``spacing_m`` apart: :func:`point_spacing`) on a grid of half pixels, closed over the
    points' projected spacing. Against the rendered silhouette of the eye bolt it scores 0.85–0.95 at
    0.4–0.8 m on the 640×480 camera (a splat on whole pixels: 0.77–0.91, its border pixels are only
    partly covered). NaN when the mask is empty or the part is behind the camera.
    ``backend``: ``"numba"`` (one compiled kernel) or ``"numpy"`` (the reference it is tested against).
    """
    win = _mask_window(mask, threshold)
    if win is None:
        return float("nan")
    if backend == "numpy":
        return _window_iou(points_o, R_w_o, t_w_o, win, T_w_c, K, spacing_m)
    return _window_iou_compiled(np.asarray(points_o, float), R_w_o, t_w_o, win, np.asarray(T_w_c, float),
                                np.linalg.inv(np.asarray(T_w_c, float)), np.asarray(K, float), spacing_m)


def _mask_window(mask: np.ndarray, threshold: float):
    """``(on (h, w) bool, x0, y0)``: the bounding window of the mask's pixels above ``threshold``, or None."""
    on = np.asarray(mask) > threshold
    rows, cols = np.flatnonzero(on.any(1)), np.flatnonzero(on.any(0))
    if len(rows) == 0:
        return None
    return np.ascontiguousarray(on[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]), int(cols[0]), int(rows[0])


def _window_iou_compiled(points_o, R_w_o, t_w_o, win, T_w_c, T_c_w, K, spacing_m) -> float:
    """:func:`_window_iou` by one compiled kernel; ``T_c_w (4, 4)`` is ``inv(T_w_c)``. The reference answers
    where the splat's window is not finite."""
    from . import _multiview_kernels as _kernels  # numba, imported on first use

    on, mx, my = win
    Rc = T_c_w[:3, :3] @ R_w_o
    tc = T_c_w[:3, :3] @ t_w_o + T_c_w[:3, 3]
    got = _kernels.window_iou(np.ascontiguousarray(points_o, np.float64), np.ascontiguousarray(Rc),
                               np.ascontiguousarray(tc), np.ascontiguousarray(K, np.float64),
                               np.ascontiguousarray(on, np.bool_), int(mx), int(my), float(spacing_m), 2)
    if got == -1.0:
        return _window_iou(points_o, R_w_o, t_w_o, win, T_w_c, K, spacing_m)
    return float(got)


def _window_iou(points_o, R_w_o, t_w_o, win, T_w_c, K, spacing_m) -> float:
    """The IoU of :func:`silhouette_iou` with the mask's window ``win`` (:func:`_mask_window`): the reference."""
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
