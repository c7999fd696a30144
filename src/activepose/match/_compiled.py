"""The compiled kernels of :mod:`activepose.match`, at module top level.

numba's on-disk cache keys a closure by its pickled free variables too, and a jitted callee
(``orient`` calling ``corr_sep``, ``refine_score`` calling ``bil3``) pickles differently in every
process: defined inside the lazy accessors, these kernels would be recompiled by each new process
(seconds before the first orientation estimate) and pile up cache entries. As module globals they
have no free variables and load from the cache.

The chamfer refinement's kernels are in :mod:`._refine_kernels` and the multi-view refinement's in
:mod:`._multiview_kernels`, on the same terms. Importing this module
imports numba; the public modules import it lazily on first use, so
``import activepose.match`` stays free of numba. Each kernel's arithmetic is that of the
numpy reference named beside it, which the tests compare it with.
"""

from __future__ import annotations

import numba
import numpy as np

from .bins import N_BINS

# LINE-2D preprocessing (line2d.edge_orientations, line2d.spread_responses).

@numba.njit(cache=True, nogil=True)
def corr_sep(a, kx, ky):  # pragma: no cover - compiled; zero padding as _correlate_sep
    H, W = a.shape
    rx, ry = kx.shape[0] // 2, ky.shape[0] // 2
    p = np.zeros((H + 2 * ry, W + 2 * rx), np.float32)
    p[ry:ry + H, rx:rx + W] = a
    tmp = np.zeros((H + 2 * ry, W), np.float32)
    for y in range(ry, ry + H):
        for i in range(kx.shape[0]):
            w = kx[i]
            for x in range(W):
                tmp[y, x] += w * p[y, x + i]
    out = np.zeros((H, W), np.float32)
    for y in range(H):
        for i in range(ky.shape[0]):
            w = ky[i]
            for x in range(W):
                out[y, x] += w * tmp[y + i, x]
    return out

@numba.njit(cache=True, nogil=True)
def orient(e, g, dk, t, thr, min_coh, labels, angle, coherence):  # pragma: no cover - compiled
    gx = corr_sep(e, dk, g)
    gy = corr_sep(e, g, dk)
    jxx = corr_sep(gx * gx, t, t)
    jxy = corr_sep(gx * gy, t, t)
    jyy = corr_sep(gy * gy, t, t)
    H, W = e.shape
    scale = np.float32(N_BINS / np.pi)
    for y in range(H):
        for x in range(W):
            labels[y, x] = -1
            angle[y, x] = 0.0
            coherence[y, x] = 0.0
            if not e[y, x] > thr:  # the arctangent only where it is used
                continue
            d = jxx[y, x] - jyy[y, x]
            o = jxy[y, x]
            tr = jxx[y, x] + jyy[y, x]
            half = np.float32(0.5) * np.float32(np.arctan2(np.float32(2.0) * o, d))
            coh = np.float32(np.sqrt(d * d + np.float32(4.0) * o * o)) / max(tr, np.float32(1e-12))
            coherence[y, x] = coh
            angle[y, x] = half + np.float32(np.pi) if half < 0 else half
            if coh >= min_coh and tr > 1e-8:
                labels[y, x] = np.int8(np.int64(half * scale + np.float32(N_BINS + 0.5)) & (N_BINS - 1))

@numba.njit(cache=True, nogil=True)
def spread_resp(labels, T, lut, out):  # pragma: no cover - compiled
    H, W = labels.shape
    lo = T // 2
    row = np.zeros((H, W), np.uint8)
    for y in range(H):
        for x in range(W):
            lab = labels[y, x]
            if lab >= 0:
                b = np.uint8(1 << lab)
                for k in range(T):
                    xx = x - (T - 1 - lo) + k  # pixels this one reaches: x - (T-1-lo) .. x + lo
                    if 0 <= xx < W:
                        row[y, xx] |= b
    bits = np.empty(W, np.uint8)
    for y in range(H):  # the column OR of a row at once, then each bin's plane written along the row
        for x in range(W):
            bits[x] = 0
        for k in range(T):
            yy = y - lo + k
            if 0 <= yy < H:
                for x in range(W):
                    bits[x] |= row[yy, x]
        for o in range(N_BINS):
            for x in range(W):
                out[o, y, x] = lut[o, bits[x]]


# LINE-2D scoring (line2d.score_templates, line2d.screen_templates).

@numba.njit(cache=True, nogil=True, boundscheck=False)
def score(resp, xy, labels, n_valid, idx, base, window, max_f, out):  # pragma: no cover - compiled
    n_bins, H, W = resp.shape
    flat = resp.reshape(n_bins * H * W)
    D = window.shape[0]
    woff = np.empty(D, np.int64)
    wx_lo, wx_hi, wy_lo, wy_hi = window[0, 0], window[0, 0], window[0, 1], window[0, 1]
    for d in range(D):
        woff[d] = window[d, 1] * W + window[d, 0]
        wx_lo, wx_hi = min(wx_lo, window[d, 0]), max(wx_hi, window[d, 0])
        wy_lo, wy_hi = min(wy_lo, window[d, 1]), max(wy_hi, window[d, 1])
    acc = np.empty(D, np.int64)
    rows = np.empty(xy.shape[1], np.int64)
    for m in range(idx.shape[0]):
        n = idx[m]
        F = min(n_valid[n], max_f)
        for d in range(D):
            acc[d] = 0
        k = 0
        for f in range(F):
            x = np.int64(xy[n, f, 0]) + base[m, 0]
            y = np.int64(xy[n, f, 1]) + base[m, 1]
            plane = np.int64(labels[n, f]) * (H * W)
            if x + wx_lo >= 0 and x + wx_hi < W and y + wy_lo >= 0 and y + wy_hi < H:
                rows[k] = plane + y * W + x
                k += 1
            else:  # the window reaches past the map: outside counts 0, as in the reference
                for d in range(D):
                    xd, yd = x + window[d, 0], y + window[d, 1]
                    if 0 <= xd < W and 0 <= yd < H:
                        acc[d] += flat[plane + yd * W + xd]
        # Shift by shift over the features whose window lies inside: one sum in a register per shift, where
        # adding feature by feature into acc made each add wait on the previous feature's store.
        for d in range(D):
            o = woff[d]
            a = np.int64(0)
            for i in range(k):
                a += flat[rows[i] + o]
            acc[d] += a
        s = 1.0 / (4.0 * F) if F > 0 else 0.0
        for d in range(D):
            out[m, d] = acc[d] * s

@numba.njit(cache=True, nogil=True, boundscheck=False)
def grid_layout(resp, s, k):  # pragma: no cover - compiled
    # score_grid's layout of (8, H, W) maps for shifts (2k+1)² on a grid of step s (LINE-MOD's linearised
    # memory, one step further): lin[b, py, px, yc, xc, i] = resp[b, (yc + i - pad) s + py, (xc - pad) s + px]
    # for i < 2k+1, zero where that pixel is outside the maps and in the block's padding. A feature at (x, y)
    # then reads its (2k+1)² shifts as one contiguous run of 2k+1 blocks: lin[b, y % s, x % s,
    # y // s + pad - k, x // s + pad - k + j, i] over j, i. A block is padded to whole 8-byte words so that
    # screen_grid adds a block's 2k+1 bytes as one word.
    n_bins, H, W = resp.shape
    n = 2 * k + 1
    pad = k + 1
    hc = (H + s - 1) // s + 2 * pad
    wc = (W + s - 1) // s + 2 * pad
    lin = np.zeros((n_bins, s, s, hc, wc, 8 * ((n + 7) // 8)), np.uint8)
    for b in range(n_bins):
        for py in range(s):
            for px in range(s):
                nx = (W - px + s - 1) // s  # the columns x = px, px + s, ... < W
                for yc in range(hc):
                    for i in range(n):
                        y = (yc + i - pad) * s + py
                        if y < 0 or y >= H:
                            continue
                        row = resp[b, y]
                        dst = lin[b, py, px, yc]
                        for j in range(nx):
                            dst[pad + j, i] = row[px + j * s]
    return lin


@numba.njit(cache=True, nogil=True, boundscheck=False)
def score_grid(lin, xy, labels, n_valid, idx, base, k, max_f, out, best, arg):  # pragma: no cover - compiled
    # `score` for the window line2d.window_offsets(k * s, s) on grid_layout(resp, s, k): the same sums,
    # 2-3x faster on a bank's screening at +-16 px: each block's contiguous run vectorises,
    # where `score` gathers (2k+1)² scattered bytes per feature. Only a window that leaves the padded
    # layout is bounds-checked, and what lies outside it is outside the maps, which counts 0 as in the
    # reference. uint16 sums: a feature adds at most 4 and a template has far fewer than 2**14 features.
    # `out (M, D)` gets every score, or, when it has no rows, `best (M,)` and `arg (M,)` get each
    # template's best and its first shift in window order (np.argmax's), without the (M, D) array a
    # whole bank's screening would fill.
    _, s, _, hc, wc, B = lin.shape
    n = 2 * k + 1
    pad = k + 1
    nn = n * n
    every = out.shape[0] > 0
    flat = lin.reshape(lin.size)
    acc = np.zeros(nn, np.uint16)
    for m in range(idx.shape[0]):
        t = idx[m]
        F = min(n_valid[t], max_f)
        acc[:] = 0
        for f in range(F):
            x = np.int64(xy[t, f, 0]) + base[m, 0]
            y = np.int64(xy[t, f, 1]) + base[m, 1]
            x0 = x // s + pad - k  # floor division and modulo as in Python, negative x included
            y0 = y // s + pad - k
            plane = (np.int64(labels[t, f]) * s + y % s) * s + x % s
            if x0 >= 0 and x0 + n <= wc and y0 >= 0 and y0 + n <= hc:
                r = np.uint64(((plane * hc + y0) * wc + x0) * B)  # unsigned: no wraparound test, so it vectorises
                for j in range(n):
                    rj = r + np.uint64(j * B)
                    for i in range(n):
                        acc[j * n + i] += flat[rj + np.uint64(i)]
            else:
                for j in range(n):
                    xx = x0 + j
                    if 0 <= xx < wc:
                        for i in range(n):
                            yy = y0 + i
                            if 0 <= yy < hc:
                                acc[j * n + i] += flat[((plane * hc + yy) * wc + xx) * B]
        sc = 1.0 / (4.0 * F) if F > 0 else 0.0
        if every:
            for i in range(n):
                for j in range(n):
                    out[m, i * n + j] = acc[j * n + i] * sc
        else:
            top, at = -1, 0
            for i in range(n):
                for j in range(n):
                    if acc[j * n + i] > top:  # equal sums, equal scores: the first stays, as np.argmax's
                        top, at = np.int64(acc[j * n + i]), i * n + j
            best[m] = top * sc
            arg[m] = at


@numba.njit(cache=True, nogil=True, boundscheck=False)
def screen_grid(words, run, n_valid, templates, max_f, n, best, arg):  # pragma: no cover - compiled
    # score_grid's best/arg for templates all at one base shift, on grid_layout's maps as 8-byte words
    # `words`, whose features' runs `run (N, F)` (the word index of each feature's first block, fixed by the bank,
    # the grid and the shift) lie inside the padded layout: the per-feature index arithmetic and bounds tests are
    # done once per bank, not per query. A block's 2k+1 shifts are the bytes of one word, so one word add sums
    # them all: the caller makes sure no byte's sum passes 255 (a feature adds at most 4). For 2k+1 <= 7 the
    # block sums are locals: in an array, each feature's adds would wait on the previous feature's stores
    # (2x slower at 3x3 shifts).
    nw = (n + 7) // 8
    acc = np.zeros(n * nw, np.uint64)
    for m in range(templates.shape[0]):
        t = templates[m]
        F = min(n_valid[t], max_f)
        if n <= 7:
            a0 = a1 = a2 = a3 = a4 = a5 = a6 = np.uint64(0)
            for f in range(F):  # the tests on n are loop-invariant: compiled as one loop per n
                r = np.uint64(run[t, f])
                a0 += words[r]
                if n > 1:
                    a1 += words[r + np.uint64(1)]
                    a2 += words[r + np.uint64(2)]
                    if n > 3:
                        a3 += words[r + np.uint64(3)]
                        a4 += words[r + np.uint64(4)]
                        if n > 5:
                            a5 += words[r + np.uint64(5)]
                            a6 += words[r + np.uint64(6)]
            acc[0] = a0
            if n > 1:
                acc[1] = a1
                acc[2] = a2
                if n > 3:
                    acc[3] = a3
                    acc[4] = a4
                    if n > 5:
                        acc[5] = a5
                        acc[6] = a6
        else:
            acc[:] = 0
            for f in range(F):
                r = np.uint64(run[t, f])
                for q in range(n * nw):
                    acc[q] += words[r + np.uint64(q)]
        sc = 1.0 / (4.0 * F) if F > 0 else 0.0
        top, at = -1, 0
        for i in range(n):
            w, sh = i // 8, np.uint64(8 * (i % 8))
            for j in range(n):
                v = np.int64((acc[j * nw + w] >> sh) & np.uint64(0xFF))
                if v > top:  # window order, the first of equal sums (np.argmax's), as score_grid
                    top, at = v, i * n + j
        best[m] = top * sc
        arg[m] = at


@numba.njit(cache=True, nogil=True, boundscheck=False)
def screen(flat_resp, flat_idx, n_valid, max_f, out):  # pragma: no cover - compiled
    for n in range(flat_idx.shape[0]):
        F = min(n_valid[n], max_f)
        acc = 0
        for f in range(F):
            acc += flat_resp[flat_idx[n, f]]
        out[n] = acc / (4.0 * F) if F > 0 else 0.0


# Greedy NMS of LINE-2D's hypotheses over the part's symmetries (TemplateBank._top_k).

@numba.njit(cache=True, nogil=True, boundscheck=False)
def nms_symmetric(R, syms, cos_nms, suppress, top_k, out):  # pragma: no cover - compiled; TemplateBank._nms_reference
    # R (M, 3, 3) best first: each is kept unless a kept one lies within the angle (its symmetric cosine above
    # cos_nms); up to top_k kept, their positions into out. Returns how many.
    M, S = R.shape[0], syms.shape[0]
    Q = np.empty((max(top_k, 1), S, 3, 3))  # R_kept S_sᵀ: tr(R_iᵀ R_kept S_sᵀ) = <R_i, Q>_F
    n = 0
    for i in range(M):
        if n >= top_k:
            break
        keep = True
        if suppress:
            for a in range(n):
                best = -np.inf
                for s in range(S):
                    tr = 0.0
                    for u in range(3):
                        for v in range(3):
                            tr += R[i, u, v] * Q[a, s, u, v]
                    best = max(best, tr)
                if (best - 1.0) / 2.0 > cos_nms:
                    keep = False
                    break
        if keep:
            out[n] = i
            for s in range(S):
                for u in range(3):
                    for v in range(3):
                        Q[n, s, u, v] = (R[i, u, 0] * syms[s, v, 0] + R[i, u, 1] * syms[s, v, 1]
                                         + R[i, u, 2] * syms[s, v, 2])
            n += 1
    return n


# Binary closing by the 4-neighbour cross (multiview.closing).

@numba.njit(cache=True, nogil=True, boundscheck=False)
def _l1_pass(d):  # pragma: no cover - compiled; two raster passes: the exact city-block distance
    h, w = d.shape
    for y in range(h):
        for x in range(w):
            if y > 0 and d[y - 1, x] + 1 < d[y, x]:
                d[y, x] = d[y - 1, x] + 1
            if x > 0 and d[y, x - 1] + 1 < d[y, x]:
                d[y, x] = d[y, x - 1] + 1
    for y in range(h - 1, -1, -1):
        for x in range(w - 1, -1, -1):
            if y < h - 1 and d[y + 1, x] + 1 < d[y, x]:
                d[y, x] = d[y + 1, x] + 1
            if x < w - 1 and d[y, x + 1] + 1 < d[y, x]:
                d[y, x] = d[y, x + 1] + 1


@numba.njit(cache=True, nogil=True, boundscheck=False)
def l1_closing(on, k, out):  # pragma: no cover - compiled; ndimage.binary_closing(on, iterations=k)
    # k dilations by the cross reach the pixels within city-block distance k of a set one; k erosions (the
    # outside counting 0, as ndimage's border_value) keep those whose nearest unset pixel, or the outside,
    # is farther than k. Two distance transforms instead of 2k passes over the window.
    h, w = on.shape
    big = h + w + 2
    d = np.empty((h + 2, w + 2), np.int32)
    for y in range(h + 2):
        for x in range(w + 2):
            d[y, x] = big
    for y in range(h):
        for x in range(w):
            if on[y, x]:
                d[y + 1, x + 1] = 0
    _l1_pass(d)  # the frame is never set, so it does not change the distances inside
    for y in range(h + 2):
        for x in range(w + 2):
            inside = 0 < y < h + 1 and 0 < x < w + 1
            d[y, x] = big if inside and d[y, x] <= k else 0
    _l1_pass(d)
    for y in range(h):
        for x in range(w):
            out[y, x] = d[y + 1, x + 1] > k


# Canonical RoI warp (roi.crop_edge_roi).

@numba.njit(cache=True, nogil=True)
def warp(img, Hm, c, out):  # pragma: no cover - compiled; same arithmetic as warp_reference
    h, w_ = img.shape
    n = out.shape[0]
    for i in range(n):
        gy = i - c
        for j in range(n):
            gx = j - c
            w = Hm[2, 0] * gx + Hm[2, 1] * gy + Hm[2, 2]
            u = (Hm[0, 0] * gx + Hm[0, 1] * gy + Hm[0, 2]) / w
            v = (Hm[1, 0] * gx + Hm[1, 1] * gy + Hm[1, 2]) / w
            if u <= -1.0 or v <= -1.0 or u >= w_ or v >= h:
                out[i, j] = 0.0
                continue
            x0 = int(np.floor(u))
            y0 = int(np.floor(v))
            fx = np.float32(u - x0)
            fy = np.float32(v - y0)
            a = img[y0, x0] if 0 <= x0 < w_ and 0 <= y0 < h else np.float32(0.0)
            b = img[y0, x0 + 1] if 0 <= x0 + 1 < w_ and 0 <= y0 < h else np.float32(0.0)
            cc = img[y0 + 1, x0] if 0 <= x0 < w_ and 0 <= y0 + 1 < h else np.float32(0.0)
            d = img[y0 + 1, x0 + 1] if 0 <= x0 + 1 < w_ and 0 <= y0 + 1 < h else np.float32(0.0)
            top = a + fx * (b - a)
            bot = cc + fx * (d - cc)
            out[i, j] = top + fy * (bot - top)
