"""The compiled kernels of :class:`~activepose.estimate.mixture.OrientationMixture` (numba, on-disk cache).

They are plain functions here and are compiled on the first ``OrientationMixture`` (:func:`_kernels`), so that
importing this module does not import numba. Each is self-contained (no jitted callee), which keeps numba's
on-disk cache valid across processes. Their arithmetic is that of the numpy functions named beside them, which
the tests compare them with.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np


def _k_rigid_ok(R, T, atol):  # pragma: no cover - compiled
    """True if ``R (3, 3)`` and ``T (4, 4)`` pass ``so3.check_rotation`` / ``se3.check_T`` with half of ``atol``
    to spare (finite, orthonormal, det +1, last row ``[0, 0, 0, 1]``): the numpy checks cannot then fail."""
    for i in range(3):
        for j in range(3):
            if not np.isfinite(R[i, j]):
                return False
    for i in range(4):
        for j in range(4):
            if not np.isfinite(T[i, j]):
                return False
    lim = 0.5 * atol
    for j in range(4):
        if abs(T[3, j] - (1.0 if j == 3 else 0.0)) > lim:
            return False
    A = np.empty((3, 3))
    for m in range(2):
        for i in range(3):
            for j in range(3):
                A[i, j] = R[i, j] if m == 0 else T[i, j]
        for i in range(3):
            for j in range(3):
                d = A[0, i] * A[0, j] + A[1, i] * A[1, j] + A[2, i] * A[2, j] - (1.0 if i == j else 0.0)
                if not abs(d) < lim:
                    return False
        det = (A[0, 0] * (A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1]) - A[0, 1] * (A[1, 0] * A[2, 2] - A[1, 2] * A[2, 0])
               + A[0, 2] * (A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]))
        if not abs(det - 1.0) < lim:
            return False
    return True


def _k_polar(X):  # pragma: no cover - compiled
    """``so3.project_to_so3`` of near-rotations ``X (B, 3, 3)``, in place: their orthogonal polar factor by
    Newton-Schulz steps ``X ← X (I - (XᵀX - I)/2)``, which reach rounding level in two or three steps from the
    1e-5 that ``check_rotation`` lets through (the SVD gives the same factor, det +1, at several times the cost)."""
    E = np.empty((3, 3))
    Y = np.empty((3, 3))
    for b in range(X.shape[0]):
        for _ in range(8):
            err = 0.0
            for i in range(3):
                for j in range(3):
                    E[i, j] = X[b, 0, i] * X[b, 0, j] + X[b, 1, i] * X[b, 1, j] + X[b, 2, i] * X[b, 2, j]
                    E[i, j] -= 1.0 if i == j else 0.0
                    err = max(err, abs(E[i, j]))
            if err < 1e-15:
                break
            for i in range(3):
                for j in range(3):
                    Y[i, j] = X[b, i, j] - 0.5 * (X[b, i, 0] * E[0, j] + X[b, i, 1] * E[1, j] + X[b, i, 2] * E[2, j])
            X[b] = Y


# Series of asin(s)/s in s² and of so3.right_jacobian_inv's c(θ) = 1/θ² - cot(θ/2)/(2θ) in θ², to rounding below 0.1.
_ASIN = np.array([1.0, 1 / 6, 3 / 40, 5 / 112, 35 / 1152, 63 / 2816, 231 / 13312, 143 / 10240, 6435 / 557056])
_JINV_C = np.array([1 / 12, 1 / 720, 1 / 30240, 1 / 1209600, 1 / 47900160, 1382 / 2615348736000])


def _k_gauss_newton(R0, M9, idx, w, S, max_iter, tol):  # pragma: no cover - compiled
    """:func:`gauss_newton_orientation` of ``B`` starts ``R0 (B, 3, 3)`` on the measurements ``M9[idx] (n, 9)``
    (rows of ``M``) with weights ``w[idx] (n,)``; returns ``R (B, 3, 3)`` (not re-orthonormalised: ``_k_polar``),
    ``H (B, 3, 3)`` and ``cost (B,)`` with the reference's iteration and stopping rule.

    One pass over the measurements per evaluation: the trace and ``vee`` of ``E = S_jᵀ Mᵀ R`` are linear in
    ``M``'s entries, and with ``J = J_r⁻¹(r) Rᵀ`` the sums are ``Σ JᵀJ = R (Σ I + α (rrᵀ - |r|² I)) Rᵀ`` with
    ``α = 2c - 1/4 - c²|r|²`` (``J_r⁻¹ = I + W/2 + c W²``, ``W = [r]×``: the odd terms cancel) and
    ``Σ Jᵀ r = R Σ r`` (``W r = 0``). Below 0.1 rad, ``θ = asin |vee|`` and ``c`` come from their series
    (exact to rounding there; ``arctan2``, ``sin`` and ``cos`` would cost more than the rest of the pass).
    """
    B = R0.shape[0]
    n = idx.shape[0]
    nS = S.shape[0]
    R_out = np.empty((B, 3, 3))
    H_out = np.empty((B, 3, 3))
    cost_out = np.empty(B)
    L = np.empty((nS, 4, 9))
    R = np.empty((3, 3))
    H = np.empty((3, 3))
    X = np.empty((3, 3))
    A = np.empty((3, 3))
    E = np.empty((3, 3))
    Q = np.empty((3, 3))
    a = np.empty((3, 4))
    r = np.empty(3)
    u = np.empty(3)
    gv = np.empty(3)
    g = np.empty(3)
    delta = np.empty(3)
    wsum = 0.0
    for kk in range(n):
        wsum += w[idx[kk]]
    for b in range(B):
        R[:, :] = R0[b]
        cost = 0.0
        it = 0
        while True:
            # tr and vee of S_sᵀ Mᵀ R, as linear forms in M[d, c]: dot and half cross product of R[d] and S_s[c].
            for s in range(nS):
                for d in range(3):
                    for c in range(3):
                        q = 3 * d + c
                        L[s, 0, q] = R[d, 0] * S[s, c, 0] + R[d, 1] * S[s, c, 1] + R[d, 2] * S[s, c, 2]
                        L[s, 1, q] = 0.5 * (R[d, 1] * S[s, c, 2] - R[d, 2] * S[s, c, 1])
                        L[s, 2, q] = 0.5 * (R[d, 2] * S[s, c, 0] - R[d, 0] * S[s, c, 2])
                        L[s, 3, q] = 0.5 * (R[d, 0] * S[s, c, 1] - R[d, 1] * S[s, c, 0])
            # Σ w α r rᵀ (upper triangle), Σ w r, Σ w (1 - α t²) and the cost, in scalars (registers).
            x00 = x01 = x02 = x11 = x12 = x22 = 0.0
            g0 = g1 = g2 = 0.0
            diag = 0.0
            cost = 0.0
            for kk in range(n):
                k = idx[kk]
                j = 0
                if nS > 1:
                    best = -np.inf
                    for s in range(nS):
                        t = 0.0
                        for q in range(9):
                            t += L[s, 0, q] * M9[k, q]
                        if t > best:
                            best = t
                            j = s
                tr = 0.0
                v0 = 0.0
                v1 = 0.0
                v2 = 0.0
                for q in range(9):
                    m = M9[k, q]
                    tr += L[j, 0, q] * m
                    v0 += L[j, 1, q] * m
                    v1 += L[j, 2, q] * m
                    v2 += L[j, 3, q] * m
                # r = so3.log(E), t = |r|
                cs = min(max((tr - 1.0) / 2.0, -1.0), 1.0)
                s2 = v0 * v0 + v1 * v1 + v2 * v2
                sn = np.sqrt(s2)
                if sn <= 0.1 and cs > 0.0:
                    f = _ASIN[8]
                    for i in range(7, -1, -1):
                        f = f * s2 + _ASIN[i]
                    r[0] = v0 * f
                    r[1] = v1 * f
                    r[2] = v2 * f
                    t = sn * f
                else:
                    th = np.arctan2(sn, cs)
                    if th < 1e-4:
                        f = 1.0 + th * th / 6.0
                        r[0] = v0 * f
                        r[1] = v1 * f
                        r[2] = v2 * f
                    elif th > np.pi - 1e-3:
                        # Near π the axis comes from the symmetric part of E itself, as in so3.log.
                        for i in range(3):
                            for c in range(3):
                                A[i, c] = (M9[k, i] * R[0, c] + M9[k, 3 + i] * R[1, c] + M9[k, 6 + i] * R[2, c])
                        for i in range(3):
                            for c in range(3):
                                E[i, c] = S[j, 0, i] * A[0, c] + S[j, 1, i] * A[1, c] + S[j, 2, i] * A[2, c]
                        cs = min(max((E[0, 0] + E[1, 1] + E[2, 2] - 1.0) / 2.0, -1.0), 1.0)
                        u[0] = 0.5 * (E[2, 1] - E[1, 2])
                        u[1] = 0.5 * (E[0, 2] - E[2, 0])
                        u[2] = 0.5 * (E[1, 0] - E[0, 1])
                        sn = np.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
                        th = np.arctan2(sn, cs)
                        if th < 1e-4:
                            for i in range(3):
                                r[i] = u[i] * (1.0 + th * th / 6.0)
                        elif th > np.pi - 1e-3:
                            omc = 1.0 - cs
                            for i in range(3):
                                for c in range(3):
                                    Q[i, c] = (0.5 * (E[i, c] + E[c, i]) - (cs if i == c else 0.0)) / omc
                            kk = 0
                            for i in range(1, 3):
                                if max(Q[i, i], 0.0) > max(Q[kk, kk], 0.0):
                                    kk = i
                            dk = np.sqrt(max(Q[kk, kk], 0.0))
                            for i in range(3):
                                r[i] = Q[kk, i] / dk
                            sg = -1.0 if r[0] * u[0] + r[1] * u[1] + r[2] * u[2] < 0.0 else 1.0
                            nr = np.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
                            for i in range(3):
                                r[i] = r[i] * sg / nr * th
                        else:
                            for i in range(3):
                                r[i] = u[i] * (th / sn)
                    else:
                        f = th / sn
                        r[0] = v0 * f
                        r[1] = v1 * f
                        r[2] = v2 * f
                    t = np.sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2])
                # c(t) of so3.right_jacobian_inv
                if t < 0.1:
                    y = t * t
                    cc = _JINV_C[5]
                    for i in range(4, -1, -1):
                        cc = cc * y + _JINV_C[i]
                else:
                    cc = 1.0 / (t * t) - np.cos(0.5 * t) / (2.0 * t * np.sin(0.5 * t))
                wk = w[k]
                al = wk * (2.0 * cc - 0.25 - cc * cc * t * t)
                r0, r1, r2 = r[0], r[1], r[2]
                x00 += al * r0 * r0
                x01 += al * r0 * r1
                x02 += al * r0 * r2
                x11 += al * r1 * r1
                x12 += al * r1 * r2
                x22 += al * r2 * r2
                g0 += wk * r0
                g1 += wk * r1
                g2 += wk * r2
                diag += wk - al * t * t
                cost += wk * (r0 * r0 + r1 * r1 + r2 * r2)
            X[0, 0], X[0, 1], X[0, 2] = x00 + diag, x01, x02
            X[1, 0], X[1, 1], X[1, 2] = x01, x11 + diag, x12
            X[2, 0], X[2, 1], X[2, 2] = x02, x12, x22 + diag
            gv[0], gv[1], gv[2] = g0, g1, g2
            for i in range(3):      # H = R X Rᵀ, g = R gv
                for c in range(3):
                    A[i, c] = R[i, 0] * X[0, c] + R[i, 1] * X[1, c] + R[i, 2] * X[2, c]
                g[i] = R[i, 0] * gv[0] + R[i, 1] * gv[1] + R[i, 2] * gv[2]
            for i in range(3):
                for c in range(3):
                    H[i, c] = A[i, 0] * R[c, 0] + A[i, 1] * R[c, 1] + A[i, 2] * R[c, 2]
            if not wsum > 0.0 or it >= max_iter:
                break
            # delta = -H⁻¹ g: Gaussian elimination with partial pivoting (np.linalg.solve's LU).
            for i in range(3):
                for c in range(3):
                    a[i, c] = H[i, c]
                a[i, 3] = -g[i]
            for c in range(3):
                p = c
                for i in range(c + 1, 3):
                    if abs(a[i, c]) > abs(a[p, c]):
                        p = i
                if p != c:
                    for q in range(4):
                        tmp = a[c, q]
                        a[c, q] = a[p, q]
                        a[p, q] = tmp
                for i in range(c + 1, 3):
                    f = a[i, c] / a[c, c]
                    for q in range(c, 4):
                        a[i, q] -= f * a[c, q]
            for i in range(2, -1, -1):
                acc = a[i, 3]
                for c in range(i + 1, 3):
                    acc -= a[i, c] * delta[c]
                delta[i] = acc / a[i, i]
            # R ← exp(delta) R (so3.exp)
            th = np.sqrt(delta[0] * delta[0] + delta[1] * delta[1] + delta[2] * delta[2])
            if th < 1e-6:
                ca = 1.0 - th * th / 6.0
                cb = 0.5 - th * th / 24.0
            else:
                ca = np.sin(th) / th
                sh = np.sin(0.5 * th)
                cb = 2.0 * sh * sh / (th * th)
            Q[:, :] = 0.0
            Q[0, 1] = -delta[2]
            Q[0, 2] = delta[1]
            Q[1, 0] = delta[2]
            Q[1, 2] = -delta[0]
            Q[2, 0] = -delta[1]
            Q[2, 1] = delta[0]
            for i in range(3):
                for c in range(3):
                    E[i, c] = ((1.0 if i == c else 0.0) + ca * Q[i, c]
                               + cb * (Q[i, 0] * Q[0, c] + Q[i, 1] * Q[1, c] + Q[i, 2] * Q[2, c]))
            for i in range(3):
                for c in range(3):
                    A[i, c] = E[i, 0] * R[0, c] + E[i, 1] * R[1, c] + E[i, 2] * R[2, c]
            R[:, :] = A
            it += 1
            if not th > tol:
                break  # H and cost stay those of the point before this step, as in the reference
        R_out[b] = R
        H_out[b] = H
        cost_out[b] = cost
    return R_out, H_out, cost_out


def _k_refresh(M9, rows, K, ids, near, c_near):  # pragma: no cover - compiled
    """For each of ``rows``: the component of ``ids`` (ascending) with the largest symmetric trace
    ``max_s tr(S_sᵀ Mᵀ R_c)`` (the smallest :func:`symmetric_angle`, first on ties) into ``near`` and that trace
    into ``c_near`` (``-1`` and ``-inf`` without components). ``K (C, S·9)``: rows of ``R_c S_sᵀ``."""
    nS = K.shape[1] // 9
    for i in rows:
        best = -np.inf
        bi = -1
        for c in ids:
            v = -np.inf
            for s in range(nS):
                t = 0.0
                for q in range(9):
                    t += M9[i, q] * K[c, 9 * s + q]
                v = max(v, t)
            if v > best:
                best = v
                bi = c
        near[i] = bi
        c_near[i] = best


def _k_column(M9, n, K, c, assign, near, c_near, c_cur):  # pragma: no cover - compiled
    """Component ``c`` moved: its symmetric trace to measurements ``0..n-1`` into ``c_cur`` (its members) and
    ``near`` / ``c_near`` (where it is now the closest). Returns the rows whose closest it was and that it
    moved away from: their closest must be searched anew (``_k_refresh``)."""
    nS = K.shape[1] // 9
    out = np.empty(n, dtype=np.int64)
    m = 0
    for i in range(n):
        v = -np.inf
        for s in range(nS):
            t = 0.0
            for q in range(9):
                t += M9[i, q] * K[c, 9 * s + q]
            v = max(v, t)
        if assign[i] == c:
            c_cur[i] = v
        if near[i] == c:
            if v < c_near[i]:
                out[m] = i
                m += 1
            else:
                c_near[i] = v
        elif v > c_near[i] or (v == c_near[i] and c < near[i]):
            near[i] = c
            c_near[i] = v
    return out[:m]


def _k_pairs(R9, K, c, alive, merge, close):  # pragma: no cover - compiled
    """Row and column ``c`` of the symmetric ``close`` matrix: alive pairs within ``merge`` rad, the angle of pair
    ``a < b`` taken as ``symmetric_angle(R_a, R_b)`` as ``MixtureBank._merge`` does. Returns the change in the
    number of close pairs."""
    nS = K.shape[1] // 9
    change = 0
    for d in range(R9.shape[0]):
        now = False
        if d != c and alive[d] and alive[c]:
            lo, hi = (d, c) if d < c else (c, d)
            v = -np.inf
            for s in range(nS):
                t = 0.0
                for q in range(9):
                    t += R9[hi, q] * K[lo, 9 * s + q]
                v = max(v, t)
            now = np.arccos(min(max(0.5 * (v - 1.0), -1.0), 1.0)) < merge
        change += int(now) - int(close[c, d])
        close[c, d] = now
        close[d, c] = now
    return change


def _k_moves(n, near, assign, c_near, c_cur, gate):  # pragma: no cover - compiled
    """Measurements ``0..n-1`` that ``MixtureBank._reassign`` moves: to a strictly closer component within the gate."""
    out = np.empty(n, dtype=np.int64)
    m = 0
    for i in range(n):
        if near[i] >= 0 and near[i] != assign[i]:
            tn = np.arccos(min(max(0.5 * (c_near[i] - 1.0), -1.0), 1.0))
            tc = np.arccos(min(max(0.5 * (c_cur[i] - 1.0), -1.0), 1.0))
            if tn < gate and tn < tc - 1e-9:
                out[m] = i
                m += 1
    return out[:m]


def _k_step(R, m, w, S, info, R_out, info_out):  # pragma: no cover - compiled
    """One Gauss-Newton step of the mean ``R (3, 3)`` for one more measurement ``m (9,)`` (a row of ``M``) of weight
    ``w``, the other members' gradient taken as zero and their information ``info (3, 3)`` as kept: ``info_out =
    info + w JᵀJ``, ``R_out = exp(-info_out⁻¹ w Jᵀ r) R`` (not re-orthonormalised: ``_k_polar``), with ``r``, ``J``
    of :func:`~activepose.estimate.orientation.symmetric_residual` / ``orientation_jacobian``. Returns False (and
    writes nothing) for a residual beyond π/2, where the caller refits instead."""
    nS = S.shape[0]
    A = np.empty((3, 3))  # Mᵀ R
    for i in range(3):
        for j in range(3):
            A[i, j] = m[i] * R[0, j] + m[3 + i] * R[1, j] + m[6 + i] * R[2, j]
    best, jb = -np.inf, 0
    for k in range(nS):
        t = 0.0
        for a in range(3):
            for b in range(3):
                t += S[k, a, b] * A[a, b]
        if t > best:
            best, jb = t, k
    E = np.empty((3, 3))  # S_jᵀ Mᵀ R
    for i in range(3):
        for j in range(3):
            E[i, j] = S[jb, 0, i] * A[0, j] + S[jb, 1, i] * A[1, j] + S[jb, 2, i] * A[2, j]
    cs = 0.5 * (E[0, 0] + E[1, 1] + E[2, 2] - 1.0)
    if cs < 0.0:
        return False
    v0, v1, v2 = 0.5 * (E[2, 1] - E[1, 2]), 0.5 * (E[0, 2] - E[2, 0]), 0.5 * (E[1, 0] - E[0, 1])
    sn = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    th = np.arctan2(sn, cs)
    f = th / sn if sn > 1e-12 else 1.0
    r = np.array([v0 * f, v1 * f, v2 * f])
    if th < 1e-4:
        c = 1.0 / 12.0 + th * th / 720.0
    else:
        c = 1.0 / (th * th) - np.cos(0.5 * th) / (2.0 * th * np.sin(0.5 * th))
    W = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
    Ji = np.eye(3) + 0.5 * W + c * (W @ W)  # J_r⁻¹(r)
    J = Ji @ R.T
    H = info + w * (J.T @ J)
    g = w * (J.T @ r)
    d = -np.linalg.solve(H, g)
    t2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    t = np.sqrt(t2)
    D = np.array([[0.0, -d[2], d[1]], [d[2], 0.0, -d[0]], [-d[1], d[0], 0.0]])
    if t < 1e-8:
        a, b = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0
    else:
        a, b = np.sin(t) / t, (1.0 - np.cos(t)) / t2
    X = (np.eye(3) + a * D + b * (D @ D)) @ R
    R_out[:, :] = X
    info_out[:, :] = H
    return True


_KERNELS = None


def _kernels():
    """The compiled kernels (numba, on-disk cache), compiled or loaded on the first call."""
    global _KERNELS
    if _KERNELS is None:
        import numba

        jit = numba.njit(cache=True, nogil=True)
        _KERNELS = SimpleNamespace(rigid_ok=jit(_k_rigid_ok), polar=jit(_k_polar), gauss_newton=jit(_k_gauss_newton),
                                   refresh=jit(_k_refresh), column=jit(_k_column), pairs=jit(_k_pairs),
                                   moves=jit(_k_moves), step=jit(_k_step))
    return _KERNELS
