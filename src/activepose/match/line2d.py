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
   relative shifts, ``Σ_f response[label_f, y_f + dy, x_f + dx] / (4 F)``, in ``[0, 1]``.

:func:`score_templates` is a numba kernel (the fast path, single threaded);
:func:`score_templates_reference` is the same sum in plain numpy, one template at a time, kept
to test the kernel against. Scores are exactly equal (integer sums, same normalisation).
"""

from __future__ import annotations

import functools
import logging
import sys
from dataclasses import dataclass

import numpy as np

from activepose.errors import InputError

from .bins import N_BINS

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

log = logging.getLogger(__name__)

_BIN_WIDTH = np.pi / N_BINS
_RESPONSE_EXACT = 4  # LINE-MOD's lookup: same bin scores 4, a neighbouring bin 1
_RESPONSE_NEIGHBOUR = 1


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
        lut[o] = np.where((b >> o) & 1, _RESPONSE_EXACT, np.where(near, _RESPONSE_NEIGHBOUR, 0))
    return lut


_LUT = _response_lut()


def response_maps(spread_bits: np.ndarray) -> np.ndarray:
    """``(8, H, W) uint8`` similarity of each orientation bin to the spread query bits (0, 1 or 4)."""
    spread_bits = np.asarray(spread_bits, dtype=np.uint8)
    if spread_bits.ndim != 2:
        raise InputError(f"spread_bits must be (H, W), got {spread_bits.shape}")
    return _LUT[:, spread_bits]


def window_offsets(radius: int, step: int) -> np.ndarray:
    """Shifts ``(D, 2)`` int (dx, dy) on a square grid ``-radius..radius`` with ``step``; (0, 0) included.
    Read-only: the same array for the same arguments (every orientation call asks for two)."""
    return _window_offsets(int(radius), max(int(step), 1))


@functools.lru_cache(maxsize=64)
def _window_offsets(radius: int, step: int) -> np.ndarray:
    r = np.arange(0, radius + 1, step)
    r = np.unique(np.concatenate([-r, r]))
    dy, dx = np.meshgrid(r, r, indexing="ij")
    out = np.stack([dx.ravel(), dy.ravel()], axis=1).astype(np.int64)
    out.flags.writeable = False
    return out


def _check_score_args(responses, xy, labels, n_valid, idx, base, window):
    responses = np.ascontiguousarray(responses, dtype=np.uint8)
    if responses.ndim != 3 or responses.shape[0] != N_BINS:
        raise InputError(f"responses must be ({N_BINS}, H, W) uint8, got {responses.shape}")
    xy = np.asarray(xy)
    labels = np.asarray(labels)
    n_valid = np.asarray(n_valid)
    if xy.ndim != 3 or xy.shape[2] != 2 or labels.shape != xy.shape[:2] or n_valid.shape != xy.shape[:1]:
        raise InputError(f"need xy (N, F, 2), labels (N, F), n_valid (N,); got {xy.shape}, {labels.shape}, "
                         f"{n_valid.shape}")
    idx = np.asarray(idx, dtype=np.int64).reshape(-1)
    base = np.asarray(base, dtype=np.int64)
    if base.shape == (2,):
        base = np.broadcast_to(base, (len(idx), 2))
    window = np.asarray(window, dtype=np.int64)
    if base.shape != (len(idx), 2) or window.ndim != 2 or window.shape[1] != 2:
        raise InputError(f"need base (M, 2) or (2,) and window (D, 2); got {base.shape}, {window.shape}")
    if len(idx) and (idx.min() < 0 or idx.max() >= len(xy)):
        raise InputError(f"template indices out of range [0, {len(xy)})")
    return responses, xy, labels, n_valid, idx, base, window


def score_templates_reference(responses: np.ndarray, xy: np.ndarray, labels: np.ndarray, n_valid: np.ndarray,
                              idx: np.ndarray, base: np.ndarray, window: np.ndarray,
                              max_features: int | None = None) -> np.ndarray:
    """Plain-numpy LINE-2D scores, one template and one shift at a time (the reference).

    Args:
        responses: ``(8, H, W)`` uint8 from :func:`response_maps`.
        xy: ``(N, F, 2)`` int feature pixels (x, y) of every template in RoI coordinates.
        labels: ``(N, F)`` orientation bins; ``n_valid (N,)``: features ``:n_valid[n]`` are real.
        idx: ``(M,)`` templates to score; ``base``: ``(M, 2)`` or ``(2,)`` shift (dx, dy) per template.
        window: ``(D, 2)`` shifts added to ``base``.
        max_features: use only the first this many features of each template.

    Returns:
        ``(M, D)`` float32 scores in ``[0, 1]``; features that fall outside the map count 0.
        A template with no features scores 0.
    """
    responses, xy, labels, n_valid, idx, base, window = _check_score_args(
        responses, xy, labels, n_valid, idx, base, window)
    _, H, W = responses.shape
    out = np.zeros((len(idx), len(window)), dtype=np.float32)
    for m, n in enumerate(idx):
        F = int(n_valid[n]) if max_features is None else min(int(n_valid[n]), int(max_features))
        if F == 0:
            continue
        lab = labels[n, :F].astype(np.int64)
        for d, (dx, dy) in enumerate(window):
            x = xy[n, :F, 0].astype(np.int64) + base[m, 0] + dx
            y = xy[n, :F, 1].astype(np.int64) + base[m, 1] + dy
            inside = (x >= 0) & (x < W) & (y >= 0) & (y < H)
            total = int(responses[lab[inside], y[inside], x[inside]].astype(np.int64).sum())
            out[m, d] = total / (_RESPONSE_EXACT * F)
    return out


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


def _make_kernel():
    try:
        from . import _compiled
    except ImportError:  # pragma: no cover - numba is a declared dependency
        log.warning("numba is not installed: LINE-2D scoring falls back to the slow numpy reference")
        return None
    return _compiled.score, _compiled.screen, (_compiled.grid_layout, _compiled.score_grid, _compiled.screen_grid)


_KERNEL = None
_SCREEN = None
_GRID = None
_KERNEL_TRIED = False


def _kernels():
    global _KERNEL, _SCREEN, _GRID, _KERNEL_TRIED
    if not _KERNEL_TRIED:
        k = _make_kernel()
        _KERNEL, _SCREEN, _GRID = k if k is not None else (None, None, None)
        _KERNEL_TRIED = True
    return _KERNEL, _SCREEN


def flat_feature_index(xy: np.ndarray, labels: np.ndarray, height: int, width: int) -> np.ndarray:
    """``(N, F) int32`` index of each feature into ``responses.reshape(-1)`` of ``(8, height, width)`` maps.

    ``xy`` must lie inside the maps. Precomputed once per bank so that screening is a pure gather.
    """
    xy = np.asarray(xy)
    if xy.size and (xy.min() < 0 or xy[..., 0].max() >= width or xy[..., 1].max() >= height):
        raise InputError(f"feature pixels fall outside the {width}×{height} maps")
    if N_BINS * height * width >= 2**31:
        raise InputError("response maps too large for int32 indices")
    return (np.asarray(labels, np.int32) * (height * width) + xy[..., 1].astype(np.int32) * width
            + xy[..., 0].astype(np.int32))


def screen_templates(responses: np.ndarray, flat_idx: np.ndarray, n_valid: np.ndarray,
                     max_features: int | None = None, backend: str = "numba", validate: bool = True) -> np.ndarray:
    """Scores ``(N,)`` of every template at zero shift from :func:`flat_feature_index` indices.

    Equal to :func:`score_templates` with ``window = [[0, 0]]``; a pure gather, the screening pass
    over a whole bank. ``backend="reference"`` is the plain-numpy version. ``validate=False`` skips
    the range check of ``flat_idx`` (a scan of the whole bank, a third of the time) for indices
    already checked by their owner.
    """
    responses = np.ascontiguousarray(responses, dtype=np.uint8)
    if responses.ndim != 3 or responses.shape[0] != N_BINS:
        raise InputError(f"responses must be ({N_BINS}, H, W) uint8, got {responses.shape}")
    flat_idx = np.asarray(flat_idx)
    n_valid = np.asarray(n_valid)
    if flat_idx.ndim != 2 or n_valid.shape != flat_idx.shape[:1]:
        raise InputError(f"need flat_idx (N, F) and n_valid (N,), got {flat_idx.shape}, {n_valid.shape}")
    if validate and flat_idx.size and (flat_idx.min() < 0 or flat_idx.max() >= responses.size):
        raise InputError("flat_idx does not index these response maps (built for another RoI size?)")
    max_f = flat_idx.shape[1] if max_features is None else int(max_features)
    flat = responses.reshape(-1)
    _, screen = _kernels()
    if backend == "reference" or screen is None:
        F = np.minimum(n_valid, max_f)
        vals = flat[flat_idx[:, :max_f]].astype(np.int64)
        vals[np.arange(vals.shape[1])[None, :] >= F[:, None]] = 0
        with np.errstate(invalid="ignore", divide="ignore"):
            out = vals.sum(axis=1) / (4.0 * F)
        return np.where(F > 0, out, 0.0).astype(np.float32)
    out = np.empty(len(flat_idx), dtype=np.float32)
    screen(flat, np.ascontiguousarray(flat_idx, dtype=np.int32), np.ascontiguousarray(n_valid, dtype=np.int32),
           max_f, out)
    return out


def score_templates(responses: np.ndarray, xy: np.ndarray, labels: np.ndarray, n_valid: np.ndarray,
                    idx: np.ndarray, base: np.ndarray, window: np.ndarray,
                    max_features: int | None = None, kernel: str = "auto") -> np.ndarray:
    """The same scores as :func:`score_templates_reference`, from a compiled numba kernel (the fast path).

    ``kernel``: ``"gather"`` reads each feature's shifts one by one (a feature whose whole window lies inside
    the maps skips the bounds checks); ``"grid"``, for a window of :func:`window_offsets`, first lays the maps
    out so that each feature's shifts are one contiguous run (:func:`~activepose.match._compiled.grid_layout`),
    2–3× faster on the screening pass over a whole bank at ±16 px, slower where little
    is scored; ``"auto"`` picks by the work. Any input is safe and gives the reference's scores.
    """
    got = _score(responses, xy, labels, n_valid, idx, base, window, max_features, kernel, every=True)
    if got is None:  # pragma: no cover - without numba
        return score_templates_reference(responses, xy, labels, n_valid, idx, base, window, max_features)
    return got


def best_scores(responses: np.ndarray, xy: np.ndarray, labels: np.ndarray, n_valid: np.ndarray,
                idx: np.ndarray, base: np.ndarray, window: np.ndarray, max_features: int | None = None,
                kernel: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """Each template's best score ``(M,)`` float32 over ``window`` and the index ``(M,)`` of its shift (the
    first of equal ones): ``s.max(1)`` and ``s.argmax(1)`` of :func:`score_templates`'s ``s``, without
    the ``(M, D)`` array where the grid kernel runs (a whole bank's screening: 23 112 × 81 for the fandisk)."""
    got = _score(responses, xy, labels, n_valid, idx, base, window, max_features, kernel, every=False)
    if got is None:  # pragma: no cover - without numba
        return best_scores_reference(responses, xy, labels, n_valid, idx, base, window, max_features)
    return got if isinstance(got, tuple) else _best_of(got)


def best_scores_reference(responses: np.ndarray, xy: np.ndarray, labels: np.ndarray, n_valid: np.ndarray,
                          idx: np.ndarray, base: np.ndarray, window: np.ndarray,
                          max_features: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`best_scores` from :func:`score_templates_reference` (the plain-numpy reference)."""
    return _best_of(score_templates_reference(responses, xy, labels, n_valid, idx, base, window, max_features))


def _best_of(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each row's max of scores ``s (M, D)`` and its first argmax."""
    if s.shape[1] == 0:
        raise InputError("best_scores: the window is empty")
    arg = np.argmax(s, axis=1)
    return s[np.arange(len(s)), arg], arg


def _score(responses, xy, labels, n_valid, idx, base, window, max_features, kernel: str, every: bool):
    """The compiled scores (``every``) or, where the grid kernel runs and not ``every``, ``(best, arg)``;
    None without numba."""
    if kernel not in ("auto", "gather", "grid"):
        raise InputError(f"score_templates: kernel must be 'auto', 'gather' or 'grid', got {kernel!r}")
    gather, _ = _kernels()
    if gather is None:  # pragma: no cover
        return None
    responses, xy, labels, n_valid, idx, base, window = _check_score_args(
        responses, xy, labels, n_valid, idx, base, window)
    grid = window_grid(window)
    if kernel == "grid" and grid is None:
        raise InputError(f"score_templates: kernel 'grid' needs a window of window_offsets(), got {window.tolist()}")
    if len(idx) == 0 or len(window) == 0:
        return np.zeros((len(idx), len(window)), dtype=np.float32)
    max_f = xy.shape[1] if max_features is None else int(max_features)
    # Conversions are no-ops for a TemplateBank's arrays (stored in these dtypes).
    args = (np.ascontiguousarray(xy, dtype=np.int16), np.ascontiguousarray(labels, dtype=np.uint8),
            np.ascontiguousarray(n_valid, dtype=np.int32), idx, np.ascontiguousarray(base))
    if kernel == "auto":
        # The layout holds 2k+1 copies of the maps: worth it for a bank's screening pass, not for the
        # candidates' full pass, where laying it out costs more than the gather.
        big = grid is not None and len(idx) * len(window) * max_f > 8 * responses.size * (2 * grid[1] + 1)
        kernel = "grid" if big else "gather"
    if kernel == "gather":
        out = np.zeros((len(idx), len(window)), dtype=np.float32)
        gather(responses, *args, window, max_f, out)
        return out
    layout, score_grid, _ = _GRID
    step, k = grid
    out = np.zeros((len(idx) if every else 0, len(window)), dtype=np.float32)
    best, arg = np.zeros(0 if every else len(idx), np.float32), np.zeros(0 if every else len(idx), np.int64)
    score_grid(layout(responses, step, k), *args, k, max_f, out, best, arg)
    return out if every else (best, arg)


def grid_runs(xy: np.ndarray, labels: np.ndarray, n_valid: np.ndarray, height: int, width: int, window: np.ndarray,
              shift=(0, 0), max_features: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Where each feature's shifts start in the grid layout of ``(8, height, width)`` maps for a ``window`` of
    :func:`window_offsets` (:func:`~activepose.match._compiled.grid_layout`), for templates ``xy (N, F, 2)``,
    ``labels (N, F)`` placed at ``shift (2,)``: ``run (N, F) int64`` indices of 8-byte words, and ``inside (N,)``,
    whether
    every used feature's window lies inside the padded layout (the others need the general kernel). Fixed by
    the bank, the window and the shift: computed once, it spares each query the index arithmetic
    (:func:`best_scores_grid`)."""
    grid = window_grid(window)
    if grid is None:
        raise InputError("grid_runs needs a window of window_offsets()")
    step, k = grid
    xy = np.asarray(xy)
    F = xy.shape[1] if max_features is None else min(int(max_features), xy.shape[1])
    s, n, pad = int(step), 2 * int(k) + 1, int(k) + 1
    words = (n + 7) // 8  # per block of the layout
    hc = (int(height) + s - 1) // s + 2 * pad
    wc = (int(width) + s - 1) // s + 2 * pad
    x = xy[:, :F, 0].astype(np.int64) + int(shift[0])
    y = xy[:, :F, 1].astype(np.int64) + int(shift[1])
    x0, y0 = x // s + pad - k, y // s + pad - k
    plane = (np.asarray(labels)[:, :F].astype(np.int64) * s + y % s) * s + x % s
    used = np.arange(F)[None] < np.asarray(n_valid)[:, None]
    fits = (x0 >= 0) & (x0 + n <= wc) & (y0 >= 0) & (y0 + n <= hc)
    run = np.where(fits & used, ((plane * hc + y0) * wc + x0) * words, 0)
    if run.size and run.max() < 2**31:  # half the memory the screening streams through per query
        run = run.astype(np.int32)
    return run, np.all(fits | ~used, axis=1)


def best_scores_grid(responses: np.ndarray, run: np.ndarray, inside: np.ndarray, xy: np.ndarray, labels: np.ndarray,
                     n_valid: np.ndarray, idx: np.ndarray, shift, window: np.ndarray,
                     max_features: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`best_scores` of templates ``idx (M,)`` all at ``shift (2,)`` over a ``window`` of
    :func:`window_offsets`, from the :func:`grid_runs` of that shift and grid (``run``, ``inside``): the screening
    of a whole bank around one point. Same scores as :func:`best_scores_reference`."""
    grid = window_grid(window)
    _kernels()
    if grid is None or _GRID is None:
        raise InputError("best_scores_grid needs numba and a window of window_offsets()")
    responses = np.ascontiguousarray(responses, dtype=np.uint8)
    layout, score_grid, screen_grid = _GRID
    step, k = grid
    idx = np.asarray(idx, np.int64)
    max_f = xy.shape[1] if max_features is None else int(max_features)
    lin = layout(responses, step, k)
    best, arg = np.zeros(len(idx), np.float32), np.zeros(len(idx), np.int64)
    # The word kernel sums a block's shifts as the bytes of one word: no byte may pass 255, and the bytes must
    # be in the words' order. Otherwise every template takes the general kernel.
    F = min(max_f, xy.shape[1])
    bytewise = sys.byteorder == "little" and (len(idx) == 0 or int(responses.max(initial=0)) * F <= 255)
    fast = np.asarray(inside)[idx] & bytewise
    if fast.all():  # a whole bank's screening: no masks to gather and scatter through
        screen_grid(lin.reshape(-1).view(np.uint64), run, np.ascontiguousarray(n_valid, dtype=np.int32), idx, max_f,
                    2 * k + 1, best, arg)
        return best, arg
    if fast.any():
        b, a = np.zeros(int(fast.sum()), np.float32), np.zeros(int(fast.sum()), np.int64)
        screen_grid(lin.reshape(-1).view(np.uint64), run, np.ascontiguousarray(n_valid, dtype=np.int32), idx[fast],
                    max_f, 2 * k + 1, b, a)
        best[fast], arg[fast] = b, a
    if not fast.all():
        rest = idx[~fast]
        b, a = np.zeros(len(rest), np.float32), np.zeros(len(rest), np.int64)
        base = np.ascontiguousarray(np.broadcast_to(np.asarray(shift, np.int64), (len(rest), 2)))
        score_grid(lin, np.ascontiguousarray(xy, dtype=np.int16), np.ascontiguousarray(labels, dtype=np.uint8),
                   np.ascontiguousarray(n_valid, dtype=np.int32), rest, base, k, max_f,
                   np.zeros((0, len(window)), np.float32), b, a)
        best[~fast], arg[~fast] = b, a
    return best, arg


def window_grid(window: np.ndarray) -> tuple[int, int] | None:
    """``(step, k)`` if ``window (D, 2)`` is :func:`window_offsets` ``(k * step, step)`` (in its order), else None."""
    window = np.asarray(window)
    if window.ndim != 2 or window.shape[1] != 2:
        return None
    if window.dtype.kind not in "iu" and not np.array_equal(window, np.round(window)):
        return None
    return _window_grid(np.ascontiguousarray(window, np.int64).tobytes())


@functools.lru_cache(maxsize=64)
def _window_grid(key: bytes) -> tuple[int, int] | None:
    window = np.frombuffer(key, np.int64).reshape(-1, 2)
    n = int(round(np.sqrt(len(window))))
    if n * n != len(window) or n % 2 == 0:
        return None
    k = n // 2
    step = int(window[1, 0] - window[0, 0]) if k else 1
    if step < 1 or not np.array_equal(window, window_offsets(k * step, step)):
        return None
    return step, k
