"""LINE-2D's template scoring on response maps (:mod:`.line2d`'s step 4): the windows of shifts, the numpy
reference, the compiled gather and grid kernels (:mod:`._compiled`), and the whole-bank screening.

For templates ``idx`` at per-template base shifts and a window of relative shifts, a score is
``Σ_f response[label_f, y_f + dy, x_f + dx] / (4 F)``, in ``[0, 1]``. :func:`score_templates` is a numba kernel
(the fast path, single threaded); :func:`score_templates_reference` is the same sum in plain numpy, one template
at a time, kept to test the kernel against. Scores are exactly equal (integer sums, same normalisation).
"""

from __future__ import annotations

import functools
import logging
import sys

import numpy as np

from activepose.errors import InputError

from .bins import N_BINS, RESPONSE_EXACT

__all__ = [
    "window_offsets",
    "window_grid",
    "score_templates",
    "score_templates_reference",
    "best_scores",
    "best_scores_reference",
    "flat_feature_index",
    "screen_templates",
    "grid_runs",
    "best_scores_grid",
]

log = logging.getLogger(__name__)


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
            out[m, d] = total / (RESPONSE_EXACT * F)
    return out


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
