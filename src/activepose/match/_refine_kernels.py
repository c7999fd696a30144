"""The compiled kernels of :mod:`activepose.match.refine` (the chamfer refinement and re-ranking of LINE-2D's
hypotheses), at module top level on the terms of :mod:`._compiled`: the capped distance transform, the query-to-model
distances, and the Gauss-Newton refinement with its chamfer cost. Each kernel's arithmetic is that of the numpy
reference named beside it, which the tests compare it with."""

from __future__ import annotations

import numba
import numpy as np

# Capped distance transform (refine.capped_distance).

@numba.njit(cache=True, nogil=True, boundscheck=False)
def capped_dt(on, cap, dist, gx, gy):  # pragma: no cover - compiled
    h, w = on.shape
    c2 = cap * cap
    sq = np.full((h, w), c2)
    r = int(np.ceil(cap))
    # Splat: a pixel within cap of an edge pixel has that edge pixel within r rows and columns.
    for y in range(h):
        for x in range(w):
            if on[y, x]:
                for yy in range(max(y - r, 0), min(y + r + 1, h)):
                    dy2 = (yy - y) * (yy - y)
                    for xx in range(max(x - r, 0), min(x + r + 1, w)):
                        d2 = dy2 + (xx - x) * (xx - x)
                        if d2 < sq[yy, xx]:
                            sq[yy, xx] = d2
    for y in range(h):
        for x in range(w):
            dist[y, x] = min(np.sqrt(sq[y, x]), cap)
    # np.gradient: central differences inside, one-sided at the borders.
    for y in range(h):
        for x in range(w):
            if w == 1:
                gx[y, x] = 0.0
            elif x == 0:
                gx[y, x] = dist[y, 1] - dist[y, 0]
            elif x == w - 1:
                gx[y, x] = dist[y, w - 1] - dist[y, w - 2]
            else:
                gx[y, x] = 0.5 * (dist[y, x + 1] - dist[y, x - 1])
            if h == 1:
                gy[y, x] = 0.0
            elif y == 0:
                gy[y, x] = dist[1, x] - dist[0, x]
            elif y == h - 1:
                gy[y, x] = dist[h - 1, x] - dist[h - 2, x]
            else:
                gy[y, x] = 0.5 * (dist[y + 1, x] - dist[y - 1, x])


# Query -> model distances (refine.reverse_distances).

@numba.njit(cache=True, nogil=True, boundscheck=False)
def reverse(q, uv, valid, tau, out):  # pragma: no cover - compiled; same sum as the reference
    k, P = valid.shape
    t2 = tau * tau
    for h in range(k):
        any_valid = False
        for p in range(P):
            if valid[h, p]:
                any_valid = True
                break
        if not any_valid or q.shape[0] == 0:
            out[h] = tau
            continue
        acc = 0.0
        for i in range(q.shape[0]):
            best = t2
            qx, qy = q[i, 0], q[i, 1]
            for p in range(P):
                if valid[h, p]:
                    dx, dy = uv[h, p, 0] - qx, uv[h, p, 1] - qy
                    d2 = dx * dx + dy * dy
                    if d2 < best:
                        best = d2
            acc += np.sqrt(best)
        out[h] = acc / q.shape[0]


# Gauss-Newton refinement + chamfer cost (refine.refine_and_score).

@numba.njit(cache=True, nogil=True, boundscheck=False)
def bil(m, x, y):  # pragma: no cover - compiled; as _bilinear
    h, w = m.shape
    x = min(max(x, 0.0), w - 1.001)
    y = min(max(y, 0.0), h - 1.001)
    x0, y0 = int(x), int(y)
    fx, fy = x - x0, y - y0
    a, b = m[y0, x0], m[y0, x0 + 1]
    c, d = m[y0 + 1, x0], m[y0 + 1, x0 + 1]
    return (a + fx * (b - a)) * (1 - fy) + (c + fx * (d - c)) * fy

@numba.njit(cache=True, nogil=True, boundscheck=False)
def bil3(m, gx, gy, x, y):  # pragma: no cover - compiled; bil() of three maps, weights computed once
    h, w = m.shape
    x = min(max(x, 0.0), w - 1.001)
    y = min(max(y, 0.0), h - 1.001)
    x0, y0 = int(x), int(y)
    fx, fy = x - x0, y - y0
    w00, w01, w10, w11 = (1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy
    d = m[y0, x0] * w00 + m[y0, x0 + 1] * w01 + m[y0 + 1, x0] * w10 + m[y0 + 1, x0 + 1] * w11
    a = gx[y0, x0] * w00 + gx[y0, x0 + 1] * w01 + gx[y0 + 1, x0] * w10 + gx[y0 + 1, x0 + 1] * w11
    b = gy[y0, x0] * w00 + gy[y0, x0 + 1] * w01 + gy[y0 + 1, x0] * w10 + gy[y0 + 1, x0 + 1] * w11
    return d, a, b

@numba.njit(cache=True, nogil=True, boundscheck=False)
def sample_point(dist, gx, gy, fx, fy, s, cx, cy, ox, oy, tau, p0, p1, p2):  # pragma: no cover - compiled
    """A camera-frame point's truncated distance and its gradient d dist / d p_c: ``(ok, d, g_c (3))``;
    ``ok`` False outside the crop or beyond ``tau`` (no gradient there)."""
    h, w = dist.shape
    z = max(p2, 1e-6)
    x, y = p0 / z, p1 / z
    u = fx * x + s * y + cx - ox
    v = fy * y + cy - oy
    if not (u >= 0.0 and u <= w - 1 and v >= 0.0 and v <= h - 1):
        return False, 0.0, 0.0, 0.0, 0.0
    d, g0, g1 = bil3(dist, gx, gy, u, v)
    if not d < tau:
        return False, 0.0, 0.0, 0.0, 0.0
    # the projection's Jacobian applied to the image gradient
    return True, d, g0 * fx / z, (g0 * s + g1 * fy) / z, -(g0 * (fx * x + s * y) + g1 * fy * y) / z

@numba.njit(cache=True, nogil=True, boundscheck=False)
def refine_score(dist, gx, gy, ox, oy, Kf, R, t, pts, nval, qpts, tau, w_rev, iters, damping,
                 lim, out_cost):  # pragma: no cover - compiled
    h, w = dist.shape
    fx, s, cx, fy, cy = Kf[0], Kf[1], Kf[2], Kf[3], Kf[4]
    k = R.shape[0]
    A = np.empty((5, 5))
    b = np.empty(5)
    uv = np.empty((pts.shape[1], 2))
    for hh in range(k):
        P = nval[hh]
        for _ in range(iters):
            # The normal equations' sums in locals: in A and b each point's adds waited on the previous point's
            # stores.
            a00 = a01 = a02 = a03 = a04 = a11 = a12 = a13 = a14 = a22 = a23 = a24 = a33 = a34 = a44 = 0.0
            b0 = b1 = b2 = b3 = b4 = 0.0
            for p in range(P):
                q0 = R[hh, 0, 0] * pts[hh, p, 0] + R[hh, 0, 1] * pts[hh, p, 1] + R[hh, 0, 2] * pts[hh, p, 2]
                q1 = R[hh, 1, 0] * pts[hh, p, 0] + R[hh, 1, 1] * pts[hh, p, 1] + R[hh, 1, 2] * pts[hh, p, 2]
                q2 = R[hh, 2, 0] * pts[hh, p, 0] + R[hh, 2, 1] * pts[hh, p, 1] + R[hh, 2, 2] * pts[hh, p, 2]
                ok, d, p0, p1, p2 = sample_point(dist, gx, gy, fx, fy, s, cx, cy, ox, oy, tau,
                                                 q0 + t[hh, 0], q1 + t[hh, 1], q2 + t[hh, 2])
                if not ok:
                    continue
                j0 = q1 * p2 - q2 * p1
                j1 = q2 * p0 - q0 * p2
                j2 = q0 * p1 - q1 * p0
                b0 += j0 * d
                b1 += j1 * d
                b2 += j2 * d
                b3 += p0 * d
                b4 += p1 * d
                a00 += j0 * j0
                a01 += j0 * j1
                a02 += j0 * j2
                a03 += j0 * p0
                a04 += j0 * p1
                a11 += j1 * j1
                a12 += j1 * j2
                a13 += j1 * p0
                a14 += j1 * p1
                a22 += j2 * j2
                a23 += j2 * p0
                a24 += j2 * p1
                a33 += p0 * p0
                a34 += p0 * p1
                a44 += p1 * p1
            b[0], b[1], b[2], b[3], b[4] = -b0, -b1, -b2, -b3, -b4
            A[0, 0], A[0, 1], A[0, 2], A[0, 3], A[0, 4] = a00, a01, a02, a03, a04
            A[1, 1], A[1, 2], A[1, 3], A[1, 4] = a11, a12, a13, a14
            A[2, 2], A[2, 3], A[2, 4] = a22, a23, a24
            A[3, 3], A[3, 4] = a33, a34
            A[4, 4] = a44
            for i in range(5):  # the lower triangle mirrors the upper
                for j in range(i):
                    A[i, j] = A[j, i]
            diag = np.empty(5)
            for i in range(5):
                diag[i] = A[i, i]
            for i in range(5):
                A[i, i] += damping * (diag[i] + 1e-12)
            # Gaussian elimination with partial pivoting (5 × 5).
            ok = True
            for c in range(5):
                piv = c
                for r in range(c + 1, 5):
                    if abs(A[r, c]) > abs(A[piv, c]):
                        piv = r
                if abs(A[piv, c]) < 1e-300:
                    ok = False
                    break
                if piv != c:
                    for j in range(5):
                        A[c, j], A[piv, j] = A[piv, j], A[c, j]
                    b[c], b[piv] = b[piv], b[c]
                for r in range(c + 1, 5):
                    f = A[r, c] / A[c, c]
                    for j in range(c, 5):
                        A[r, j] -= f * A[c, j]
                    b[r] -= f * b[c]
            if not ok:
                break
            for c in range(4, -1, -1):
                acc = b[c]
                for j in range(c + 1, 5):
                    acc -= A[c, j] * b[j]
                b[c] = acc / A[c, c]
            ang = np.sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2])
            sc = min(1.0, lim / max(ang, 1e-12))
            wx, wy, wz = b[0] * sc, b[1] * sc, b[2] * sc
            th = ang * sc
            # Rodrigues: exp([ω]×)
            E = np.eye(3)
            if th > 1e-12:
                ax, ay, az = wx / th, wy / th, wz / th
                c_, s_ = np.cos(th), np.sin(th)
                C = 1.0 - c_
                E[0, 0], E[0, 1], E[0, 2] = c_ + ax * ax * C, ax * ay * C - az * s_, ax * az * C + ay * s_
                E[1, 0], E[1, 1], E[1, 2] = ay * ax * C + az * s_, c_ + ay * ay * C, ay * az * C - ax * s_
                E[2, 0], E[2, 1], E[2, 2] = az * ax * C - ay * s_, az * ay * C + ax * s_, c_ + az * az * C
            R[hh] = E @ R[hh]
            t[hh, 0] += b[3]
            t[hh, 1] += b[4]
        # Cost of the refined hypothesis.
        fwd = 0.0
        for p in range(P):
            q0 = R[hh, 0, 0] * pts[hh, p, 0] + R[hh, 0, 1] * pts[hh, p, 1] + R[hh, 0, 2] * pts[hh, p, 2]
            q1 = R[hh, 1, 0] * pts[hh, p, 0] + R[hh, 1, 1] * pts[hh, p, 1] + R[hh, 1, 2] * pts[hh, p, 2]
            q2 = R[hh, 2, 0] * pts[hh, p, 0] + R[hh, 2, 1] * pts[hh, p, 1] + R[hh, 2, 2] * pts[hh, p, 2]
            z = max(q2 + t[hh, 2], 1e-6)
            x, y = (q0 + t[hh, 0]) / z, (q1 + t[hh, 1]) / z
            u = fx * x + s * y + cx
            v = fy * y + cy
            uv[p, 0], uv[p, 1] = u, v
            u -= ox
            v -= oy
            d = tau
            if u >= 0 and u <= w - 1 and v >= 0 and v <= h - 1:
                d = min(bil(dist, u, v), tau)
            fwd += d / tau
        cost = fwd / max(P, 1)
        if w_rev > 0:
            rev = tau
            if P > 0 and qpts.shape[0] > 0:
                acc = 0.0
                t2 = tau * tau
                for i in range(qpts.shape[0]):
                    best = t2
                    for p in range(P):
                        ddx, ddy = uv[p, 0] - qpts[i, 0], uv[p, 1] - qpts[i, 1]
                        d2 = ddx * ddx + ddy * ddy
                        if d2 < best:
                            best = d2
                    acc += np.sqrt(best)
                rev = acc / qpts.shape[0]
            cost += w_rev * rev / tau
        out_cost[hh] = cost
