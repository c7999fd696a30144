"""LINE-2D on edge maps: quantised orientations, spreading, response maps and template scoring.

Hinterstoisser et al.'s LINE-2D scores a template by summing, over its sparse features, how well
the query's gradient orientation near each feature agrees with the feature's own orientation.
Here both the templates and the query are *edge maps* (rendered ones for templates, MEC-Net's or
ground truth for queries), so the orientation of a pixel is the orientation of the edge line
through it, taken from the structure tensor of the blurred edge map: unlike the plain gradient it
is well defined on the ridge of a 1-px line, where the templates' features sit.

Pipeline for a query RoI ``(H, W)``:

1. :func:`edge_orientations` — orientation bin ``0..7`` of every edge pixel (``-1`` elsewhere);
   bins split ``[0, π)`` (a line has no polarity), bin ``b`` is centred on ``b · 22.5°``.
2. :func:`spread_orientations` — OR of the one-hot orientation bits over a ``T × T`` block, which
   makes the score tolerant to ±T/2 px of misalignment.
3. :func:`response_maps` — ``(8, H, W)`` uint8: 4 where the spread bits hold the feature's bin,
   1 where they hold a neighbouring bin, 0 otherwise (LINE-MOD's lookup table).
4. :func:`score_templates` — for templates ``idx`` at per-template base shifts and a window of
   relative shifts, ``Σ_f response[label_f, y_f + dy, x_f + dx] / (4 F)``, in ``[0, 1]``
   (:mod:`.scoring`, whose names this module re-exports).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from activepose.errors import InputError

from .bins import N_BINS, RESPONSE_EXACT, RESPONSE_NEIGHBOUR
from .scoring import (  # noqa: F401 - re-exported: LINE-2D's scoring is part of its public face
    best_scores,
    best_scores_grid,
    best_scores_reference,
    flat_feature_index,
    grid_runs,
    score_templates,
    score_templates_reference,
    screen_templates,
    window_grid,
    window_offsets,
)

__all__ = [
    "N_BINS",
    "Line2DParams",
    "edge_orientations",
    "edge_orientations_reference",
    "spread_responses",
    "select_features",
    "spread_orientations",
    "response_maps",
    "window_offsets",
    "score_templates",
    "score_templates_reference",
    "flat_feature_index",
    "screen_templates",
]

_BIN_WIDTH = np.pi / N_BINS


@dataclass(frozen=True)
class Line2DParams:
    """How edge maps become LINE-2D orientations and features (shared by templates and queries)."""

    edge_threshold: float = 0.3
    """Edge-map value above which a pixel counts as an edge pixel (maps are in [0, 1])."""
    grad_sigma: float = 1.0
    """Gaussian sigma (px) of the derivative filters applied to the edge map."""
    tensor_sigma: float = 1.0
    """Gaussian sigma (px) over which the structure tensor is averaged."""
    min_coherence: float = 0.3
    """Edge pixels whose structure tensor is less coherent than this (corners, junctions, blobs)
    get no orientation: it would be noise."""
    feature_coherence: float = 0.6
    """Template features are drawn only from edge pixels at least this coherent (straight edges)."""


def _check_edge(edge: np.ndarray, name: str = "edge") -> np.ndarray:
    edge = np.asarray(edge)
    if edge.ndim != 2 or min(edge.shape) < 3:
        raise InputError(f"{name} must be a 2-D edge map (H, W) with H, W >= 3, got shape {edge.shape}")
    if edge.dtype == bool:
        return edge.astype(np.float32)
    edge = edge.astype(np.float32, copy=False)
    if not np.all(np.isfinite(edge)):
        raise InputError(f"{name} contains NaN or infinite values")
    return edge


def _binomial(sigma: float) -> np.ndarray:
    """Smallest odd binomial kernel whose variance (n - 1) / 4 reaches ``sigma²`` (3 taps minimum)."""
    n = max(3, int(np.ceil(4.0 * sigma * sigma)) + 1)
    n += 1 - n % 2
    k = np.array([1.0])
    for _ in range(n - 1):
        k = np.convolve(k, [1.0, 1.0])
    return (k / k.sum()).astype(np.float32)


def _correlate_sep(a: np.ndarray, kx: np.ndarray, ky: np.ndarray) -> np.ndarray:
    """Separable correlation with zero padding, as a few shifted-slice sums (short kernels on small
    RoIs: several times faster than scipy.ndimage's general filters)."""
    H, W = a.shape
    rx, ry = len(kx) // 2, len(ky) // 2
    p = np.zeros((H, W + 2 * rx), np.float32)
    p[:, rx:rx + W] = a
    t = np.zeros((H, W), np.float32)
    for i, w in enumerate(kx):
        if w:
            t += w * p[:, i:i + W]
    p = np.zeros((H + 2 * ry, W), np.float32)
    p[ry:ry + H] = t
    out = np.zeros((H, W), np.float32)
    for i, w in enumerate(ky):
        if w:
            out += w * p[i:i + H]
    return out


def edge_orientations(edge: np.ndarray, params: Line2DParams = Line2DParams()
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quantised line orientation of every edge pixel (compiled; same as :func:`edge_orientations_reference`).

    Args:
        edge: ``(H, W)`` edge map, bool or float in ``[0, 1]``.

    Returns:
        ``labels (H, W) int8`` bin ``0..7`` or ``-1``; ``angle (H, W) float32`` in ``[0, π)``;
        ``coherence (H, W) float32`` — see :func:`edge_orientations_reference`.
    """
    e = _check_edge(edge)
    k = _preprocess_kernels()
    if k is None:  # pragma: no cover
        return edge_orientations_reference(e, params)
    g = _binomial(params.grad_sigma)
    t = _binomial(params.tensor_sigma)
    dk = np.ascontiguousarray(np.convolve(g, [0.5, 0.0, -0.5])[1:-1][::-1], dtype=np.float32)
    labels = np.empty(e.shape, np.int8)
    angle = np.empty(e.shape, np.float32)
    coherence = np.empty(e.shape, np.float32)
    k[0](np.ascontiguousarray(e), g, dk, t, np.float32(params.edge_threshold), np.float32(params.min_coherence),
         labels, angle, coherence)
    return labels, angle, coherence


def edge_orientations_reference(edge: np.ndarray, params: Line2DParams = Line2DParams()
                                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quantised line orientation of every edge pixel (plain numpy).

    Args:
        edge: ``(H, W)`` edge map, bool or float in ``[0, 1]``.

    Returns:
        ``labels (H, W) int8`` bin ``0..7`` or ``-1`` (not an edge pixel, or incoherent);
        ``angle (H, W) float32`` orientation of the edge normal in ``[0, π)`` (image x right,
        y down, angle from +x towards +y); ``coherence (H, W) float32`` in ``[0, 1]``; both 0 off
        the edge pixels (``edge <= edge_threshold``).
    """
    e = _check_edge(edge)
    g = _binomial(params.grad_sigma)
    t = _binomial(params.tensor_sigma)
    dk = np.convolve(g, [0.5, 0.0, -0.5])[1:-1].astype(np.float32)  # derivative of the smoothing kernel
    # Correlation with reversed derivative taps gives +∂/∂x (towards larger x).
    gx = _correlate_sep(e, dk[::-1], g)
    gy = _correlate_sep(e, g, dk[::-1])
    jxx = _correlate_sep(gx * gx, t, t)
    jxy = _correlate_sep(gx * gy, t, t)
    jyy = _correlate_sep(gy * gy, t, t)
    # The dominant eigenvector of the tensor is the edge normal (mod π); half-angle in (-π/2, π/2].
    diff = jxx - jyy
    half = np.float32(0.5) * np.arctan2(2.0 * jxy, diff)
    tr = jxx + jyy
    coherence = np.sqrt(diff * diff + 4.0 * jxy * jxy) / np.maximum(tr, np.float32(1e-12))
    ok = (e > params.edge_threshold) & (coherence >= params.min_coherence) & (tr > 1e-8)
    # +8.5 keeps the value positive so truncation is rounding; & 7 wraps bin 8 (= π) onto bin 0.
    labels = (half * np.float32(N_BINS / np.pi) + np.float32(N_BINS + 0.5)).astype(np.int8) & (N_BINS - 1)
    labels[~ok] = -1
    angle = half + np.float32(np.pi) * (half < 0)
    on = e > params.edge_threshold  # like the compiled version: angle and coherence only on edge pixels
    angle = np.where(on, angle, np.float32(0.0))
    coherence = np.where(on, coherence, np.float32(0.0)).astype(np.float32)
    return labels, angle, coherence


def select_features(labels: np.ndarray, coherence: np.ndarray, n: int,
                    params: Line2DParams = Line2DParams()) -> np.ndarray:
    """Up to ``n`` well-spread feature pixels ``(F, 2)`` int (x, y), F ≤ n, in farthest-point order.

    Candidates are pixels with a label and coherence ≥ ``params.feature_coherence`` (all labelled
    pixels if too few are that coherent). Farthest-point sampling from the most coherent one makes
    every prefix of the result well spread too, so a coarse search can use the first features only.
    """
    ys, xs = np.nonzero(labels >= 0)
    if len(xs) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    c = coherence[ys, xs]
    strong = c >= params.feature_coherence
    if strong.sum() >= n:
        ys, xs, c = ys[strong], xs[strong], c[strong]
    pts = np.stack([xs, ys], axis=1).astype(np.float64)
    n = min(int(n), len(pts))
    chosen = np.empty(n, dtype=np.int64)
    chosen[0] = int(np.argmax(c))
    d2 = np.sum((pts - pts[chosen[0]]) ** 2, axis=1)
    for i in range(1, n):
        # Ties broken towards coherent pixels: a tiny bonus that never outweighs one pixel of distance.
        k = int(np.argmax(d2 + 1e-3 * c))
        chosen[i] = k
        d2 = np.minimum(d2, np.sum((pts - pts[k]) ** 2, axis=1))
    return np.stack([xs[chosen], ys[chosen]], axis=1).astype(np.int64)


def spread_orientations(labels: np.ndarray, T: int) -> np.ndarray:
    """OR of one-hot orientation bits over the ``T × T`` block centred on each pixel: ``(H, W) uint8``.

    For even ``T`` the block reaches one pixel further up/left than down/right.
    """
    labels = np.asarray(labels)
    if labels.ndim != 2:
        raise InputError(f"labels must be (H, W), got {labels.shape}")
    T = int(T)
    if T < 1:
        raise InputError(f"spread T must be >= 1, got {T}")
    bits = np.where(labels >= 0, np.left_shift(1, np.maximum(labels, 0)), 0).astype(np.uint8)
    lo = T // 2  # block offsets -lo .. T - 1 - lo
    H, W = bits.shape
    # Separable OR: rows, then columns; padding with zeros means "no orientation" beyond the RoI.
    p = np.zeros((H, W + T - 1), np.uint8)
    p[:, lo:lo + W] = bits
    row = np.zeros_like(bits)
    for k in range(T):
        row |= p[:, k:k + W]
    p = np.zeros((H + T - 1, W), np.uint8)
    p[lo:lo + H] = row
    out = np.zeros_like(bits)
    for k in range(T):
        out |= p[k:k + H]
    return out


def spread_responses(labels: np.ndarray, T: int) -> np.ndarray:
    """``response_maps(spread_orientations(labels, T))`` in one compiled pass: ``(8, H, W) uint8``."""
    labels = np.asarray(labels)
    if labels.ndim != 2:
        raise InputError(f"labels must be (H, W), got {labels.shape}")
    k = _preprocess_kernels()
    if k is None or int(T) < 1:  # pragma: no cover
        return response_maps(spread_orientations(labels, T))
    out = np.empty((N_BINS,) + labels.shape, np.uint8)
    k[1](np.ascontiguousarray(labels, dtype=np.int8), int(T), _LUT, out)
    return out


def _response_lut() -> np.ndarray:
    lut = np.zeros((N_BINS, 256), dtype=np.uint8)
    b = np.arange(256)
    for o in range(N_BINS):
        near = ((b >> ((o + 1) % N_BINS)) & 1) | ((b >> ((o - 1) % N_BINS)) & 1)
        lut[o] = np.where((b >> o) & 1, RESPONSE_EXACT, np.where(near, RESPONSE_NEIGHBOUR, 0))
    return lut


_LUT = _response_lut()


def response_maps(spread_bits: np.ndarray) -> np.ndarray:
    """``(8, H, W) uint8`` similarity of each orientation bin to the spread query bits (0, 1 or 4)."""
    spread_bits = np.asarray(spread_bits, dtype=np.uint8)
    if spread_bits.ndim != 2:
        raise InputError(f"spread_bits must be (H, W), got {spread_bits.shape}")
    return _LUT[:, spread_bits]


_PRE = None
_PRE_TRIED = False


def _preprocess_kernels():
    """Compiled orientation and spread+response kernels (None without numba)."""
    global _PRE, _PRE_TRIED
    if _PRE_TRIED:
        return _PRE
    _PRE_TRIED = True
    try:
        from . import _compiled
    except ImportError:  # pragma: no cover
        return None
    _PRE = (_compiled.orient, _compiled.spread_resp)
    return _PRE
