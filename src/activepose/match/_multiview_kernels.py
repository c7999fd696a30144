"""The compiled kernels of the multi-view pose refinement (:mod:`.multiview`'s ``numba`` backend; its ``numpy``
backend is the reference the tests compare them with), at module top level for numba's on-disk cache (see
:mod:`._compiled`). Imported on first use."""

from __future__ import annotations

import numba
import numpy as np

# Multi-view pose refinement, whole (multiview.align_poses' numba backend; the numpy backend is its reference). The
# views' distance maps are packed flat: view v's (h, w) maps start at off[v], its query points are
# qpts[qoff[v]:qoff[v + 1]] (image px); cameras R_cw (V, 3, 3), t_cw (V, 3), Kf (V, 5) (refine.kernel_intrinsics).

@numba.njit(cache=True, nogil=True, boundscheck=False)
def mv_nearest(R0, R1, R2, t0, t1, t2, axes, syms):  # pragma: no cover - compiled; nearest_template_views, one
    """``(view, symmetry)`` nearest to the viewing direction of a part at R_c_o (rows R0, R1, R2), t_c_o."""
    n = np.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
    r0, r1, r2 = t0 / n, t1 / n, t2 / n
    d0 = R0[0] * r0 + R1[0] * r1 + R2[0] * r2  # R_c_oᵀ ray
    d1 = R0[1] * r0 + R1[1] * r1 + R2[1] * r2
    d2 = R0[2] * r0 + R1[2] * r1 + R2[2] * r2
    best = -np.inf
    bv, bs = 0, 0
    for s in range(syms.shape[0]):
        e0 = d0 * syms[s, 0, 0] + d1 * syms[s, 1, 0] + d2 * syms[s, 2, 0]  # S_sᵀ d_o
        e1 = d0 * syms[s, 0, 1] + d1 * syms[s, 1, 1] + d2 * syms[s, 2, 1]
        e2 = d0 * syms[s, 0, 2] + d1 * syms[s, 1, 2] + d2 * syms[s, 2, 2]
        for v in range(axes.shape[0]):
            dot = e0 * axes[v, 0] + e1 * axes[v, 1] + e2 * axes[v, 2]
            if dot != dot:  # np.argmax: the first maximum, or the first NaN
                return v, s
            if dot > best:
                best, bv, bs = dot, v, s
    return bv, bs


@numba.njit(cache=True, nogil=True, boundscheck=False)
def mv_points(epts, n_edge, syms, tv, s, step, out):  # pragma: no cover - compiled; multiview._edges_for, one
    """Template view ``tv``'s valid edge points (every ``step``-th) turned by symmetry ``s`` into ``out``; their
    number."""
    n = 0
    for p in range(0, min(epts.shape[1], n_edge[tv]), step):  # the valid ones: a prefix
        e0, e1, e2 = np.float64(epts[tv, p, 0]), np.float64(epts[tv, p, 1]), np.float64(epts[tv, p, 2])
        out[n, 0] = e0 * syms[s, 0, 0] + e1 * syms[s, 0, 1] + e2 * syms[s, 0, 2]
        out[n, 1] = e0 * syms[s, 1, 0] + e1 * syms[s, 1, 1] + e2 * syms[s, 1, 2]
        out[n, 2] = e0 * syms[s, 2, 0] + e1 * syms[s, 2, 1] + e2 * syms[s, 2, 2]
        n += 1
    return n


@numba.njit(cache=True, nogil=True, boundscheck=False)
def mv_in_camera(R_cw, t_cw, Rw, tw, Rc, tc):  # pragma: no cover - compiled; multiview._in_camera, one
    for i in range(3):
        for j in range(3):
            Rc[i, j] = R_cw[i, 0] * Rw[0, j] + R_cw[i, 1] * Rw[1, j] + R_cw[i, 2] * Rw[2, j]
        tc[i] = tw[0] * R_cw[i, 0] + tw[1] * R_cw[i, 1] + tw[2] * R_cw[i, 2] + t_cw[i]


@numba.njit(cache=True, nogil=True, boundscheck=False)
def mv_bil(m, off, h, w, x, y):  # pragma: no cover - compiled; bil() on a flat map
    x = min(max(x, 0.0), w - 1.001)
    y = min(max(y, 0.0), h - 1.001)
    x0, y0 = int(x), int(y)
    fx, fy = x - x0, y - y0
    i = off + y0 * w + x0
    a, b = m[i], m[i + 1]
    c, d = m[i + w], m[i + w + 1]
    return (a + fx * (b - a)) * (1 - fy) + (c + fx * (d - c)) * fy


@numba.njit(cache=True, nogil=True, boundscheck=False)
def mv_bil3(m, gx, gy, off, h, w, x, y):  # pragma: no cover - compiled; bil3() on flat maps
    x = min(max(x, 0.0), w - 1.001)
    y = min(max(y, 0.0), h - 1.001)
    x0, y0 = int(x), int(y)
    fx, fy = x - x0, y - y0
    w00, w01, w10, w11 = (1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy
    i = off + y0 * w + x0
    d = m[i] * w00 + m[i + 1] * w01 + m[i + w] * w10 + m[i + w + 1] * w11
    a = gx[i] * w00 + gx[i + 1] * w01 + gx[i + w] * w10 + gx[i + w + 1] * w11
    b = gy[i] * w00 + gy[i + 1] * w01 + gy[i + w] * w10 + gy[i + w + 1] * w11
    return d, a, b


@numba.njit(cache=True, nogil=True, boundscheck=False)
def mv_view_cost(dist, off, h, w, ox, oy, Kf, qpts, q0, q1, Rc, tc, pts, n, tau, w_rev, uv):
    # pragma: no cover - compiled; refine.chamfer_costs of one hypothesis in one view (project_edges, _sample)
    fx, sk, cx, fy, cy = Kf[0], Kf[1], Kf[2], Kf[3], Kf[4]
    fwd = 0.0
    for p in range(n):
        p0 = Rc[0, 0] * pts[p, 0] + Rc[0, 1] * pts[p, 1] + Rc[0, 2] * pts[p, 2] + tc[0]
        p1 = Rc[1, 0] * pts[p, 0] + Rc[1, 1] * pts[p, 1] + Rc[1, 2] * pts[p, 2] + tc[1]
        p2 = Rc[2, 0] * pts[p, 0] + Rc[2, 1] * pts[p, 1] + Rc[2, 2] * pts[p, 2] + tc[2]
        z = max(p2, 1e-6)
        x, y = p0 / z, p1 / z
        u = fx * x + sk * y + cx
        v = fy * y + cy
        uv[p, 0], uv[p, 1] = u, v
        u -= ox
        v -= oy
        d = tau
        if u >= 0 and u <= w - 1 and v >= 0 and v <= h - 1:
            d = min(mv_bil(dist, off, h, w, u, v), tau)
        fwd += d / tau
    cost = fwd / max(n, 1)
    if w_rev <= 0:
        return cost
    rev = tau
    if n > 0 and q1 > q0:
        acc = 0.0
        t2 = tau * tau
        for i in range(q0, q1):
            best = t2
            for p in range(n):
                ddx, ddy = uv[p, 0] - qpts[i, 0], uv[p, 1] - qpts[i, 1]
                d2 = ddx * ddx + ddy * ddy
                if d2 < best:
                    best = d2
            acc += np.sqrt(best)
        rev = acc / (q1 - q0)
    return cost + w_rev * (rev / tau)


@numba.njit(cache=True, nogil=True, boundscheck=False)
def mv_exp(w0, w1, w2, E):  # pragma: no cover - compiled; so3.exp of one rotation vector
    th = np.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    if th < 1e-6:
        a = 1.0 - th ** 2 / 6.0
        b = 0.5 - th ** 2 / 24.0
    else:
        a = np.sin(th) / th
        s = np.sin(0.5 * th)
        b = 2.0 * s * s / (th * th)
    W = np.zeros((3, 3))
    W[0, 1], W[0, 2], W[1, 0] = -w2, w1, w2
    W[1, 2], W[2, 0], W[2, 1] = -w0, -w1, w0
    for i in range(3):
        for j in range(3):
            ww = W[i, 0] * W[0, j] + W[i, 1] * W[1, j] + W[i, 2] * W[2, j]
            E[i, j] = ((1.0 if i == j else 0.0) + a * W[i, j]) + b * ww


@numba.njit(cache=True, nogil=True, boundscheck=False)
def mv_align(dist, gx, gy, off, mh, mw, org, qpts, qoff, R_cw, t_cw, Kf, epts, n_edge, axes, syms, step, R, t,
             iters, tau, w_rev, damping, lim_r, lim_t, tol_r, tol_t, cost):  # pragma: no cover - compiled
    """Gauss-Newton of every hypothesis ``R (H, 3, 3)``, ``t (H, 3)`` (world frame, refined in place) on every
    view, then each one's mean chamfer cost over the views into ``cost (H,)``: multiview.align_poses' numpy path
    (with iters = 0, multiview_costs), hypothesis by hypothesis."""
    V = off.shape[0]
    n_max = (epts.shape[1] + step - 1) // step
    pts = np.empty((n_max, 3))
    uv = np.empty((n_max, 2))
    Rc = np.empty((3, 3))
    tc = np.empty(3)
    A = np.empty((6, 6))
    b = np.empty((6, 1))
    E = np.empty((3, 3))
    for hh in range(R.shape[0]):
        Ra = R[hh]
        ta = t[hh]
        for _ in range(iters if V > 0 else 0):
            # JᵀJ's upper triangle and Jᵀd summed in scalars (in the order the numpy path sums them), mirrored below
            a00 = a01 = a02 = a03 = a04 = a05 = a11 = a12 = a13 = a14 = a15 = 0.0
            a22 = a23 = a24 = a25 = a33 = a34 = a35 = a44 = a45 = a55 = 0.0
            b0 = b1 = b2 = b3 = b4 = b5 = 0.0
            for v in range(V):
                mv_in_camera(R_cw[v], t_cw[v], Ra, ta, Rc, tc)
                tv, s = mv_nearest(Rc[0], Rc[1], Rc[2], tc[0], tc[1], tc[2], axes, syms)
                n = mv_points(epts, n_edge, syms, tv, s, step, pts)
                fx, sk, cx, fy, cy = Kf[v, 0], Kf[v, 1], Kf[v, 2], Kf[v, 3], Kf[v, 4]
                ox, oy = org[v, 0], org[v, 1]
                h, w, o = mh[v], mw[v], off[v]
                Rv = R_cw[v]
                # as the numpy path: p_c = R_c_w (R_w_o P) + (R_c_w t_w_o + t_c_w)
                tc0 = Rv[0, 0] * ta[0] + Rv[0, 1] * ta[1] + Rv[0, 2] * ta[2] + t_cw[v, 0]
                tc1 = Rv[1, 0] * ta[0] + Rv[1, 1] * ta[1] + Rv[1, 2] * ta[2] + t_cw[v, 1]
                tc2 = Rv[2, 0] * ta[0] + Rv[2, 1] * ta[1] + Rv[2, 2] * ta[2] + t_cw[v, 2]
                for p in range(n):
                    q0 = Ra[0, 0] * pts[p, 0] + Ra[0, 1] * pts[p, 1] + Ra[0, 2] * pts[p, 2]
                    q1 = Ra[1, 0] * pts[p, 0] + Ra[1, 1] * pts[p, 1] + Ra[1, 2] * pts[p, 2]
                    q2 = Ra[2, 0] * pts[p, 0] + Ra[2, 1] * pts[p, 1] + Ra[2, 2] * pts[p, 2]
                    p0 = Rv[0, 0] * q0 + Rv[0, 1] * q1 + Rv[0, 2] * q2 + tc0
                    p1 = Rv[1, 0] * q0 + Rv[1, 1] * q1 + Rv[1, 2] * q2 + tc1
                    p2 = Rv[2, 0] * q0 + Rv[2, 1] * q1 + Rv[2, 2] * q2 + tc2
                    z = max(p2, 1e-6)
                    x, y = p0 / z, p1 / z
                    u = fx * x + sk * y + cx - ox
                    vv = fy * y + cy - oy
                    if not (u >= 0.0 and u <= w - 1 and vv >= 0.0 and vv <= h - 1):
                        continue
                    d, g0, g1 = mv_bil3(dist, gx, gy, o, h, w, u, vv)
                    if not d < tau:
                        continue
                    gc0 = g0 * fx / z
                    gc1 = (g0 * sk + g1 * fy) / z
                    gc2 = -(g0 * (fx * x + sk * y) + g1 * fy * y) / z
                    gw0 = Rv[0, 0] * gc0 + Rv[1, 0] * gc1 + Rv[2, 0] * gc2
                    gw1 = Rv[0, 1] * gc0 + Rv[1, 1] * gc1 + Rv[2, 1] * gc2
                    gw2 = Rv[0, 2] * gc0 + Rv[1, 2] * gc1 + Rv[2, 2] * gc2
                    j0 = q1 * gw2 - q2 * gw1
                    j1 = q2 * gw0 - q0 * gw2
                    j2 = q0 * gw1 - q1 * gw0
                    j3, j4, j5 = gw0, gw1, gw2
                    b0 += j0 * d
                    b1 += j1 * d
                    b2 += j2 * d
                    b3 += j3 * d
                    b4 += j4 * d
                    b5 += j5 * d
                    a00 += j0 * j0
                    a01 += j0 * j1
                    a02 += j0 * j2
                    a03 += j0 * j3
                    a04 += j0 * j4
                    a05 += j0 * j5
                    a11 += j1 * j1
                    a12 += j1 * j2
                    a13 += j1 * j3
                    a14 += j1 * j4
                    a15 += j1 * j5
                    a22 += j2 * j2
                    a23 += j2 * j3
                    a24 += j2 * j4
                    a25 += j2 * j5
                    a33 += j3 * j3
                    a34 += j3 * j4
                    a35 += j3 * j5
                    a44 += j4 * j4
                    a45 += j4 * j5
                    a55 += j5 * j5
            A[0, 0], A[0, 1], A[0, 2], A[0, 3], A[0, 4], A[0, 5] = a00, a01, a02, a03, a04, a05
            A[1, 1], A[1, 2], A[1, 3], A[1, 4], A[1, 5] = a11, a12, a13, a14, a15
            A[2, 2], A[2, 3], A[2, 4], A[2, 5] = a22, a23, a24, a25
            A[3, 3], A[3, 4], A[3, 5] = a33, a34, a35
            A[4, 4], A[4, 5] = a44, a45
            A[5, 5] = a55
            for i in range(6):
                for j in range(i):
                    A[i, j] = A[j, i]
            b[0, 0], b[1, 0], b[2, 0], b[3, 0], b[4, 0], b[5, 0] = b0, b1, b2, b3, b4, b5
            dsum = 0.0
            for i in range(6):
                dsum += A[i, i]
            for i in range(6):
                A[i, i] += damping * (A[i, i] + 1e-12)
            d0 = d1 = d2 = d3 = d4 = d5 = 0.0
            if dsum > 1e-12:  # a hypothesis with no point near an edge stays where it is
                x = np.linalg.solve(A, b)
                d0, d1, d2, d3, d4, d5 = -x[0, 0], -x[1, 0], -x[2, 0], -x[3, 0], -x[4, 0], -x[5, 0]
            ang = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            sc = min(1.0, lim_r / max(ang, 1e-12))
            d0, d1, d2 = d0 * sc, d1 * sc, d2 * sc
            mov = np.sqrt(d3 * d3 + d4 * d4 + d5 * d5)
            sc = min(1.0, lim_t / max(mov, 1e-12))
            d3, d4, d5 = d3 * sc, d4 * sc, d5 * sc
            mv_exp(d0, d1, d2, E)
            for j in range(3):
                c0 = E[0, 0] * Ra[0, j] + E[0, 1] * Ra[1, j] + E[0, 2] * Ra[2, j]
                c1 = E[1, 0] * Ra[0, j] + E[1, 1] * Ra[1, j] + E[1, 2] * Ra[2, j]
                c2 = E[2, 0] * Ra[0, j] + E[2, 1] * Ra[1, j] + E[2, 2] * Ra[2, j]
                Ra[0, j], Ra[1, j], Ra[2, j] = c0, c1, c2
            ta[0] += d3
            ta[1] += d4
            ta[2] += d5
            if not (np.sqrt(d0 * d0 + d1 * d1 + d2 * d2) > tol_r or np.sqrt(d3 * d3 + d4 * d4 + d5 * d5) > tol_t):
                break
        total = 0.0
        for v in range(V):
            mv_in_camera(R_cw[v], t_cw[v], Ra, ta, Rc, tc)
            tv, s = mv_nearest(Rc[0], Rc[1], Rc[2], tc[0], tc[1], tc[2], axes, syms)
            n = mv_points(epts, n_edge, syms, tv, s, step, pts)
            total += mv_view_cost(dist, off[v], mh[v], mw[v], org[v, 0], org[v, 1], Kf[v], qpts, qoff[v],
                                  qoff[v + 1], Rc, tc, pts, n, tau, w_rev, uv)
        cost[hh] = total / max(V, 1)


_U1 = np.uint64(1)
_U63 = np.uint64(63)
_M1 = np.uint64(0x5555555555555555)
_M2 = np.uint64(0x3333333333333333)
_M4 = np.uint64(0x0F0F0F0F0F0F0F0F)
_H01 = np.uint64(0x0101010101010101)
_U56 = np.uint64(56)


@numba.njit(cache=True, nogil=True, boundscheck=False)
def _popcount(x):  # pragma: no cover - compiled
    x = x - ((x >> _U1) & _M1)
    x = (x & _M2) + ((x >> np.uint64(2)) & _M2)
    x = (x + (x >> np.uint64(4))) & _M4
    return (x * _H01) >> _U56


@numba.njit(cache=True, nogil=True, boundscheck=False)
def _cross_step(cur, nxt, last, dilate):  # pragma: no cover - compiled
    """One binary dilation (or erosion) of bit rows ``cur (h, nw)`` by the 4-neighbour cross into ``nxt``, the
    outside 0 (ndimage's border_value); ``last``: the valid bits of the last word."""
    h, nw = cur.shape
    zero = np.uint64(0)
    for y in range(h):
        for i in range(nw):
            c = cur[y, i]
            left = (c << _U1) | ((cur[y, i - 1] >> _U63) if i > 0 else zero)  # bit x: pixel x - 1
            right = (c >> _U1) | ((cur[y, i + 1] << _U63) if i + 1 < nw else zero)  # bit x: pixel x + 1
            up = cur[y - 1, i] if y > 0 else zero
            down = cur[y + 1, i] if y + 1 < h else zero
            if dilate:
                v = c | left | right | up | down
            else:
                v = c & left & right & up & down
            nxt[y, i] = v & last if i == nw - 1 else v


@numba.njit(cache=True, nogil=True, boundscheck=False)
def bit_closing(bits, w, k):  # pragma: no cover - compiled; ndimage.binary_closing(iterations=k), bit-packed
    """``bits (h, nw) uint64``: rows of a ``(h, w)`` mask, pixel x at bit x % 64 of word x // 64 (bits past ``w``
    clear); returns the closing's rows (k dilations, then k erosions, by the 4-neighbour cross)."""
    h, nw = bits.shape
    rem = w - 64 * (nw - 1)
    last = ~np.uint64(0) if rem == 64 else (_U1 << np.uint64(rem)) - _U1
    a = bits.copy()
    b = np.empty_like(bits)
    for _ in range(k):
        _cross_step(a, b, last, True)
        a, b = b, a
    for _ in range(k):
        _cross_step(a, b, last, False)
        a, b = b, a
    return a


@numba.njit(cache=True, nogil=True, boundscheck=False)
def _l1_sep(d):  # pragma: no cover - compiled; _l1_pass's exact city-block distance, rows then columns
    h, w = d.shape
    for y in range(h):
        for x in range(1, w):
            if d[y, x - 1] + 1 < d[y, x]:
                d[y, x] = d[y, x - 1] + 1
        for x in range(w - 2, -1, -1):
            if d[y, x + 1] + 1 < d[y, x]:
                d[y, x] = d[y, x + 1] + 1
    for y in range(1, h):  # whole rows at a time: no dependency along a row
        for x in range(w):
            d[y, x] = min(d[y, x], d[y - 1, x] + 1)
    for y in range(h - 2, -1, -1):
        for x in range(w):
            d[y, x] = min(d[y, x], d[y + 1, x] + 1)


@numba.njit(cache=True, nogil=True, boundscheck=False)
def l1_closing_sep(on, k, out):  # pragma: no cover - compiled; l1_closing with separable distance transforms
    h, w = on.shape
    big = h + w + 2
    d = np.full((h + 2, w + 2), big, np.int32)
    for y in range(h):
        for x in range(w):
            if on[y, x]:
                d[y + 1, x + 1] = 0
    _l1_sep(d)  # distance to the nearest set pixel
    for y in range(h + 2):
        for x in range(w + 2):
            inside = 0 < y < h + 1 and 0 < x < w + 1
            d[y, x] = big if inside and d[y, x] <= k else 0
    _l1_sep(d)  # distance to the nearest pixel outside the dilation, or outside the array
    for y in range(h):
        for x in range(w):
            out[y, x] = d[y + 1, x + 1] > k


@numba.njit(cache=True, nogil=True, boundscheck=False)
def window_iou(pts, Rc, tc, K, on, mx, my, spacing, sub):  # pragma: no cover - compiled; silhouette._window_iou
    """IoU of the splat of ``pts (N, 3)`` at ``Rc``, ``tc`` (camera frame) with the mask window ``on (mh, mw)`` at
    ``(mx, my)``; NaN behind the camera or with an empty union, -1 where the window is not finite (the caller's
    reference decides)."""
    N = pts.shape[0]
    u = np.empty(N)
    v = np.empty(N)
    z = np.empty(N)
    umin, umax, vmin, vmax = np.inf, -np.inf, np.inf, -np.inf
    finite = True
    for i in range(N):
        X0 = pts[i, 0] * Rc[0, 0] + pts[i, 1] * Rc[0, 1] + pts[i, 2] * Rc[0, 2] + tc[0]
        X1 = pts[i, 0] * Rc[1, 0] + pts[i, 1] * Rc[1, 1] + pts[i, 2] * Rc[1, 2] + tc[1]
        X2 = pts[i, 0] * Rc[2, 0] + pts[i, 1] * Rc[2, 1] + pts[i, 2] * Rc[2, 2] + tc[2]
        if X2 <= 1e-6:
            return np.nan
        xn, yn = X0 / X2, X1 / X2
        u[i] = xn * K[0, 0] + yn * K[0, 1] + K[0, 2]
        v[i] = xn * K[1, 0] + yn * K[1, 1] + K[1, 2]
        z[i] = X2
        if not (abs(u[i]) < 1e12 and abs(v[i]) < 1e12):  # NaN or far off: the reference's business
            finite = False
        umin, umax = min(umin, u[i]), max(umax, u[i])
        vmin, vmax = min(vmin, v[i]), max(vmax, v[i])
    if not finite:
        return -1.0
    mh, mw = on.shape
    x0 = int(min(float(mx), np.floor(umin))) - 3
    y0 = int(min(float(my), np.floor(vmin))) - 3
    x1 = int(max(float(mx + mw), np.ceil(umax))) + 4
    y1 = int(max(float(my + mh), np.ceil(vmax))) + 4
    if float(x1 - x0) * float(y1 - y0) > 16.0 * mh * mw + 10_000:
        return 0.0
    h, w = sub * (y1 - y0), sub * (x1 - x0)
    nw = (w + 63) // 64
    sil = np.zeros((h, nw), np.uint64)  # bit rows (bit_closing)
    for i in range(N):
        r = int(np.floor((v[i] + 0.5 - y0) * sub))
        c = int(np.floor((u[i] + 0.5 - x0) * sub))
        sil[r, c >> 6] |= _U1 << np.uint64(c & 63)
    gap = 2.0 * spacing * K[0, 0] / np.median(z) * sub
    closed = bit_closing(sil, w, max(1, int(np.ceil(gap / 2))))
    n_sil = 0
    for r in range(h):
        for i in range(nw):
            sil[r, i] |= closed[r, i]
            n_sil += np.int64(_popcount(sil[r, i]))
    # the mask's pixels, each sub × sub cells of the grid (all inside it)
    n_on = 0
    inter = 0
    for r in range(mh):
        for c in range(mw):
            if on[r, c]:
                n_on += 1
                for a in range(sub):
                    rr = (r + my - y0) * sub + a
                    for b in range(sub):
                        cc = (c + mx - x0) * sub + b
                        inter += np.int64((sil[rr, cc >> 6] >> np.uint64(cc & 63)) & _U1)
    union = n_sil + sub * sub * n_on - inter
    return inter / union if union else np.nan
