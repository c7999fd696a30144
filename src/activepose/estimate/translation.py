"""Object translation from the 2D centres seen in several views (paper §3.2 and §4.1.1).

Residual of view ``k`` (label ``equ_trans_residual``)::

    r_k(t_w_o) = π(K_k, R_c_w,k t_w_o + t_c_w,k) - u_k

minimised in the Σ_u,k⁻¹ norm (``equ_trans_loss``) by Gauss-Newton (``GN_trans``) with the chain-rule
Jacobian (``equ4``) ``∂r_k/∂t_w_o = ∂π/∂p_c · R_c_w,k``. The covariance is the inverse Fisher
information ``(Jᵀ Σ_u⁻¹ J)⁻¹`` (``equ_trans_cov``) and the entropy its differential entropy
(``equ_trans_entropy``).

Gating: a view is tested against the estimate made *without* it, ``e = u_k - π(t₋ₖ)`` with
``S = Σ_u,k + J_k Σ_t,₋ₖ J_kᵀ``; ``eᵀ S⁻¹ e`` is χ²(2) for an inlier. For the view being added that is
the innovation test; for a view already in the fit it equals, to first order, the deletion residual
``r_kᵀ W_k (Σ_u,k + J_k H₋ₖ⁻¹ J_kᵀ) W_k r_k`` of the full fit, which needs no refit. Both are
compared with the 99 % quantile, 9.21.

Batched core functions work on ``M`` objects seen in ``V`` views at once, with a ``valid (M, V)``
mask saying which views each object has a measurement in; :func:`fit_translation` and
:func:`estimate_translation` are the one-object entry points.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from activepose.errors import InputError
from activepose.geometry import camera, se3

__all__ = [
    "CHI2_2DOF_99",
    "CHI2_1DOF_99",
    "CHI2_2DOF_95",
    "chi2_quantile_99",
    "TranslationResult",
    "estimate_translation",
    "fit_translation",
    "check_measurements",
    "check_covariances",
    "cameras_from_poses",
    "triangulate",
    "triangulate_pairs",
    "translation_jacobian",
    "predict_pixels",
    "project_into",
    "gauss_newton",
    "deletion_chi2",
    "innovation_chi2",
    "differential_entropy",
]

_LOG = logging.getLogger(__name__)

CHI2_2DOF_99 = 9.210340371976182  # scipy.stats.chi2.ppf(0.99, 2)
CHI2_1DOF_99 = 6.634896601021214  # scipy.stats.chi2.ppf(0.99, 1)
CHI2_2DOF_95 = 5.991464547107979  # scipy.stats.chi2.ppf(0.95, 2)

_Z_MIN = 1e-6  # metres: a point closer to the image plane than this counts as behind the camera
_DEGENERATE = 1e-12  # eigenvalue ratio of an information matrix below which depth is unobserved


# ---------------------------------------------------------------------------- validation


def check_covariances(cov: np.ndarray, name: str = "cov_u", n: int = 2) -> np.ndarray:
    """Return ``cov (..., n, n)`` as floats after checking it is finite, symmetric, positive definite.

    Singular matrices (smallest eigenvalue below 1e-12 of the largest) are refused as well: their
    inverse, the information a measurement carries, would be infinite in some direction.
    """
    cov = np.asarray(cov, dtype=float)
    if cov.ndim < 2 or cov.shape[-2:] != (n, n):
        raise InputError(f"{name} must have shape (..., {n}, {n}), got {cov.shape}")
    if not np.all(np.isfinite(cov)):
        raise InputError(f"{name} (shape {cov.shape}) contains NaN or infinite values")
    scale = np.abs(cov).max(axis=(-2, -1), keepdims=True)
    asym = np.abs(cov - np.swapaxes(cov, -1, -2)) > 1e-9 * np.maximum(scale, 1e-300)
    if np.any(asym):
        idx = tuple(int(i) for i in np.argwhere(asym.any(axis=(-2, -1)))[0])
        raise InputError(f"{name} (shape {cov.shape}) is not symmetric at index {idx}: {cov[idx].tolist()}")
    eig = np.linalg.eigvalsh(cov) if cov.size else np.zeros(cov.shape[:-1])
    bad = ~(eig[..., 0] > _DEGENERATE * np.maximum(eig[..., -1], 0.0)) | ~(eig[..., -1] > 0.0)
    if np.any(bad):
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise InputError(
            f"{name} (shape {cov.shape}) is singular or not positive definite at index {idx}: "
            f"eigenvalues {eig[idx].tolist()}"
        )
    return cov


def check_measurements(
    u: np.ndarray, cov_u: np.ndarray, T_w_c: np.ndarray, K: np.ndarray, min_views: int = 2
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Validate the inputs of a translation fit; returns ``u (V, 2), cov_u (V, 2, 2), T_w_c (V, 4, 4), K (V, 3, 3)``.

    ``K`` may be one ``(3, 3)`` shared by every view. Raises ``InputError`` quoting the offending
    shape or value: wrong shapes, NaNs, non-rigid poses, bad intrinsics, covariances that are not
    positive definite, fewer than ``min_views`` views.
    """
    u = np.asarray(u, dtype=float)
    if u.ndim != 2 or u.shape[1] != 2:
        raise InputError(f"u must have shape (K, 2), got {u.shape}")
    V = len(u)
    if V < min_views:
        raise InputError(f"need at least {min_views} views to fix a translation, got {V} (u shape {u.shape})")
    if not np.all(np.isfinite(u)):
        raise InputError(f"u (shape {u.shape}) contains NaN or infinite values in rows "
                         f"{np.flatnonzero(~np.isfinite(u).all(axis=1)).tolist()}")
    cov_u = np.asarray(cov_u, dtype=float)
    if cov_u.shape != (V, 2, 2):
        raise InputError(f"cov_u must have shape ({V}, 2, 2) to match u {u.shape}, got {cov_u.shape}")
    check_covariances(cov_u, "cov_u")
    T_w_c = np.asarray(T_w_c, dtype=float)
    if T_w_c.shape != (V, 4, 4):
        raise InputError(f"T_w_c must have shape ({V}, 4, 4) to match u {u.shape}, got {T_w_c.shape}")
    se3.check_T(T_w_c, "T_w_c")
    K = np.asarray(K, dtype=float)
    if K.shape == (3, 3):
        K = np.broadcast_to(K, (V, 3, 3))
    elif K.shape != (V, 3, 3):
        raise InputError(f"K must have shape (3, 3) or ({V}, 3, 3), got {K.shape}")
    camera.check_K(K)
    return u, cov_u, T_w_c, np.ascontiguousarray(K)


def cameras_from_poses(T_w_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera ``R_c_w (..., 3, 3)`` and ``t_c_w (..., 3)`` of camera poses ``T_w_c (..., 4, 4)``."""
    R_w_c = np.asarray(T_w_c, dtype=float)[..., :3, :3]
    R_c_w = np.swapaxes(R_w_c, -1, -2)
    t_c_w = -np.einsum("...ij,...j->...i", R_c_w, np.asarray(T_w_c, dtype=float)[..., :3, 3])
    return R_c_w, t_c_w


# ---------------------------------------------------------------------------- triangulation


def _rays_world(u: np.ndarray, T_w_c: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera centres ``(..., 3)`` and unit world-frame ray directions ``(..., 3)`` through pixels ``u``."""
    d_c = camera.pixel_rays(K, u)
    d_w = np.einsum("...ij,...j->...i", T_w_c[..., :3, :3], d_c)
    return T_w_c[..., :3, 3], d_w


def triangulate(u: np.ndarray, T_w_c: np.ndarray, K: np.ndarray, min_angle_deg: float = 0.1) -> np.ndarray:
    """Least-squares intersection ``(3,)`` of the viewing rays through ``u (V, 2)``, ``V >= 2``.

    Minimises the sum of squared distances to the rays (the multi-view midpoint): a start for
    Gauss-Newton, not an estimate in its own right. ``K`` is ``(3, 3)`` or ``(V, 3, 3)``. Raises
    ``InputError`` if the rays are (nearly) parallel, spread less than ``min_angle_deg``, or if the
    point lies behind one of the cameras.
    """
    u = np.asarray(u, dtype=float)
    T_w_c = np.asarray(T_w_c, dtype=float)
    if u.ndim != 2 or u.shape[1] != 2 or len(u) < 2:
        raise InputError(f"u must have shape (V, 2) with V >= 2, got {u.shape}")
    if T_w_c.shape != (len(u), 4, 4):
        raise InputError(f"T_w_c must have shape ({len(u)}, 4, 4), got {T_w_c.shape}")
    c, d = _rays_world(u, T_w_c, np.asarray(K, dtype=float))
    P = np.eye(3) - d[:, :, None] * d[:, None, :]  # projector orthogonal to each ray
    A = P.sum(axis=0)
    b = np.einsum("vij,vj->i", P, c)
    # Largest pairwise angle between the rays: A's conditioning alone mixes it with the view count.
    cos = np.clip(np.abs(d @ d.T), 0.0, 1.0)
    spread = np.degrees(np.arccos(cos.min()))
    if spread < min_angle_deg:
        raise InputError(f"viewing rays are nearly parallel (largest angle {spread:.3g}° < {min_angle_deg}°): "
                         "the views do not fix the depth")
    t = np.linalg.solve(A, b)
    z = np.einsum("vi,vi->v", t - c, T_w_c[:, :3, 2])
    if np.any(z <= _Z_MIN):
        raise InputError(f"the rays meet behind camera(s) {np.flatnonzero(z <= _Z_MIN).tolist()} "
                         f"(depths {np.round(z, 4).tolist()} m): the measurements are inconsistent")
    return t


def triangulate_pairs(
    u_a: np.ndarray, T_a: np.ndarray, K_a: np.ndarray, u_b: np.ndarray, T_b: np.ndarray, K_b: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Midpoints of pairs of rays, batched: ``u_a, u_b (P, 2)``, poses ``(P, 4, 4)`` or ``(4, 4)``, ``K`` likewise.

    Returns ``t_w (P, 3)``, the angle between the two rays ``(P,)`` in degrees and ``valid (P,)``:
    the point is in front of both cameras and the rays are not parallel. Unchecked inputs: for
    inner loops whose arguments were validated once.
    """
    c_a, d_a = _rays_world(u_a, T_a, K_a)
    c_b, d_b = _rays_world(u_b, T_b, K_b)
    c_a, d_a, c_b, d_b = np.broadcast_arrays(c_a, d_a, c_b, d_b)
    w = c_a - c_b
    b = np.einsum("pi,pi->p", d_a, d_b)
    dw_a = np.einsum("pi,pi->p", d_a, w)
    dw_b = np.einsum("pi,pi->p", d_b, w)
    den = 1.0 - b * b
    ok = den > 1e-12
    den = np.where(ok, den, 1.0)
    s = (b * dw_b - dw_a) / den  # distance along ray a
    r = (dw_b - b * dw_a) / den  # distance along ray b
    t = 0.5 * ((c_a + s[:, None] * d_a) + (c_b + r[:, None] * d_b))
    angle = np.degrees(np.arccos(np.clip(b, -1.0, 1.0)))
    za = np.einsum("pi,pi->p", t - c_a, np.broadcast_to(T_a[..., :3, 2], t.shape))
    zb = np.einsum("pi,pi->p", t - c_b, np.broadcast_to(T_b[..., :3, 2], t.shape))
    return t, angle, ok & (za > _Z_MIN) & (zb > _Z_MIN)


# ---------------------------------------------------------------------------- projection model


def project_into(t: np.ndarray, R_c_w: np.ndarray, t_c_w: np.ndarray, K: np.ndarray):
    """``t (M, 3)`` into ``V`` cameras: ``p_c (M, V, 3)``, ``uv (M, V, 2)``, ``front (M, V)``.

    Behind-camera entries get a harmless depth so that no NaN leaks; callers mask them with ``front``.
    (matmul rather than einsum throughout: on these small stacks einsum's overhead dominates.)
    """
    p_c = (R_c_w @ t[:, None, :, None])[..., 0] + t_c_w
    front = p_c[..., 2] > _Z_MIN
    p_safe = np.where(front[..., None], p_c, np.array([0.0, 0.0, 1.0]))
    uv = (K[..., :2, :] @ p_safe[..., None])[..., 0] / p_safe[..., 2:3]
    return p_safe, uv, front


def translation_jacobian(t_w_o: np.ndarray, T_w_c: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``∂π(T_c_w t)/∂t`` (paper ``equ4``): ``t_w_o (M, 3)`` or ``(3,)``, ``T_w_c (V, 4, 4)``.

    Returns ``(M, V, 2, 3)``, or ``(V, 2, 3)`` for a single point.

    ``project_jacobian(K, p_c) · R_c_w``. Raises ``InputError`` if the point is behind a camera.
    """
    t = np.asarray(t_w_o, dtype=float)
    single = t.ndim == 1
    t = np.atleast_2d(t)
    if t.shape[-1] != 3 or t.ndim != 2:
        raise InputError(f"t_w_o must have shape (3,) or (M, 3), got {np.shape(t_w_o)}")
    R_c_w, t_c_w = cameras_from_poses(T_w_c)
    p_c = np.einsum("vij,mj->mvi", R_c_w, t) + t_c_w
    J = camera.project_jacobian(K, p_c, check=True) @ R_c_w
    return J[0] if single else J


def _jacobian(p_c: np.ndarray, R_c_w: np.ndarray, K: np.ndarray) -> np.ndarray:
    return camera.project_jacobian(K, p_c, check=False) @ R_c_w


def predict_pixels(
    t: np.ndarray, cov_t: np.ndarray, R_c_w: np.ndarray, t_c_w: np.ndarray, K: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where objects ``t (M, 3)`` with covariance ``cov_t (M, 3, 3)`` appear in one camera.

    ``R_c_w (3, 3)``, ``t_c_w (3,)``, ``K (3, 3)``. Returns pixels ``(M, 2)``, the projected
    covariance ``J Σ_t Jᵀ (M, 2, 2)`` and ``front (M,)`` (in front of the camera).
    """
    p_c, uv, front = project_into(t, R_c_w[None], t_c_w[None], K[None])
    J = _jacobian(p_c, R_c_w[None], K[None])[:, 0]
    S = J @ cov_t @ np.swapaxes(J, -1, -2)
    return uv[:, 0], S, front[:, 0]


def innovation_chi2(
    t: np.ndarray,
    cov_t: np.ndarray,
    u: np.ndarray,
    cov_u: np.ndarray,
    R_c_w: np.ndarray,
    t_c_w: np.ndarray,
    K: np.ndarray,
) -> np.ndarray:
    """χ²(2) distances ``(M, D)`` of detections ``u (D, 2)``, ``cov_u (D, 2, 2)`` to objects ``t (M, 3)``.

    ``cov_t (M, 3, 3)`` is the objects' translation covariance.

    ``eᵀ (J Σ_t Jᵀ + Σ_u)⁻¹ e`` with ``e = u - π(t)`` in one camera (``R_c_w (3, 3)``, ``t_c_w (3,)``,
    ``K (3, 3)``); ``inf`` where the object is behind the camera.
    """
    uv, S_t, front = predict_pixels(t, cov_t, R_c_w, t_c_w, K)
    e = u[None, :, :] - uv[:, None, :]
    S = S_t[:, None] + cov_u[None]
    d2 = _quad_inv2(S, e)
    return np.where(front[:, None], d2, np.inf)


def _quad_inv2(S: np.ndarray, e: np.ndarray) -> np.ndarray:
    """``eᵀ S⁻¹ e`` for 2×2 ``S (..., 2, 2)`` in closed form (the batched ``solve`` costs 10× more)."""
    a, b, c = S[..., 0, 0], S[..., 0, 1], S[..., 1, 1]
    det = a * c - b * b
    x, y = e[..., 0], e[..., 1]
    return (c * x * x - 2.0 * b * x * y + a * y * y) / det


# ---------------------------------------------------------------------------- Gauss-Newton


def _fixed(H: np.ndarray) -> np.ndarray:
    """``(M,)`` whether each information matrix ``H (M, 3, 3)`` is finite and not (numerically) singular."""
    finite = np.isfinite(H).all(axis=(1, 2))
    eig = np.linalg.eigvalsh(np.where(finite[:, None, None], H, np.eye(3)))
    return finite & (eig[:, 0] > _DEGENERATE * np.maximum(eig[:, -1], 1e-300))


def gauss_newton(
    t0: np.ndarray,
    u: np.ndarray,
    W: np.ndarray,
    valid: np.ndarray,
    R_c_w: np.ndarray,
    t_c_w: np.ndarray,
    K: np.ndarray,
    max_iter: int = 20,
    tol: float = 1e-8,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Gauss-Newton on the weighted reprojection error of ``M`` objects at once (paper ``GN_trans``).

    Args:
        t0: ``(M, 3)`` starting points, in front of every camera they are measured in.
        u: ``(M, V, 2)`` measured centres (anything where ``valid`` is False).
        W: ``(M, V, 2, 2)`` information matrices ``Σ_u⁻¹``.
        valid: ``(M, V)`` which views measure which object.
        R_c_w, t_c_w, K: ``(V, 3, 3)``, ``(V, 3)``, ``(V, 3, 3)`` cameras.
        max_iter: iteration cap. tol: step size (m) below which an object has converged.

    Returns:
        ``t (M, 3)``, information ``H = Σ Jᵀ W J (M, 3, 3)`` at ``t``, cost ``Σ rᵀ W r (M,)``, iterations
        ``(M,)`` and ``ok (M,)``: ``False`` where the views do not fix the point (fewer than two or
        parallel rays) or it is behind a camera that measures it.

    Steps that would raise the cost or put the point behind a camera are halved (up to 30 times), so
    the cost never increases.
    """
    t = np.array(t0, dtype=float, copy=True)
    M = len(t)
    Wm = W * valid[..., None, None]

    def evaluate(tt):
        p_c, uv, front = project_into(tt, R_c_w, t_c_w, K)
        r = np.where(valid[..., None], uv - u, 0.0)
        cost = (r[..., None, :] @ Wm @ r[..., None])[..., 0, 0].sum(axis=1)
        behind = np.any(valid & ~front, axis=1)
        return p_c, r, np.where(behind, np.inf, cost), behind

    def normal_equations(p_c, r):
        J = _jacobian(p_c, R_c_w, K)
        JtW = np.swapaxes(J, -1, -2) @ Wm
        return (JtW @ J).sum(axis=1), (JtW @ r[..., None]).sum(axis=1)[..., 0]

    p_c, r, cost, behind = evaluate(t)
    iters = np.zeros(M, dtype=int)
    ok = ~behind
    H, g = normal_equations(p_c, r)
    # Depth is unobserved where the views are fewer than two or their rays parallel: the
    # information matrix is (numerically) singular.
    ok &= _fixed(H)
    active = ok.copy()
    for _ in range(max_iter):
        if not np.any(active):
            break
        Hs = np.where(active[:, None, None], H, np.eye(3))
        step = -np.linalg.solve(Hs, np.where(active[:, None], g, 0.0)[..., None])[..., 0]
        step[~active] = 0.0
        # Backtracking: accept the largest step 2^-k that does not raise the cost.
        pending = active.copy()
        t_new, p_new, r_new, cost_new = t.copy(), p_c, r, cost.copy()
        scale = 1.0
        for _ls in range(30):
            t_try = t + scale * step
            p_try, r_try, cost_try, _ = evaluate(t_try)
            good = pending & (cost_try <= cost * (1.0 + 1e-12) + 1e-300)
            if np.any(good):
                t_new[good] = t_try[good]
                cost_new[good] = cost_try[good]
                p_new = np.where(good[:, None, None], p_try, p_new)
                r_new = np.where(good[:, None, None], r_try, r_new)
            pending &= ~good
            if not np.any(pending):
                break
            scale *= 0.5
        moved = np.linalg.norm(t_new - t, axis=1)
        iters += active
        t, p_c, r, cost = t_new, p_new, r_new, cost_new
        active &= moved > tol
        if not np.any(active):
            break  # H from before a step below tol (≤ 10 nm) is as good: one evaluation saved
        H, g = normal_equations(p_c, r)
        # Rays that barely diverge pull the fit out towards infinity, where H vanishes: such a point
        # is not fixed by its views (wrong pairings of identical parts do this).
        fixed = _fixed(H)
        ok &= fixed
        active &= fixed
    return t, H, cost, iters, ok


def deletion_chi2(
    t: np.ndarray,
    H: np.ndarray,
    u: np.ndarray,
    W: np.ndarray,
    cov_u: np.ndarray,
    valid: np.ndarray,
    R_c_w: np.ndarray,
    t_c_w: np.ndarray,
    K: np.ndarray,
) -> np.ndarray:
    """Per-view χ²(2) of each measurement against the fit without it, ``(M, V)``; NaN where untestable.

    ``r_kᵀ W_k (Σ_u,k + J_k H₋ₖ⁻¹ J_kᵀ) W_k r_k`` with ``H₋ₖ = H - J_kᵀ W_k J_k``: equal, to first order,
    to the innovation of view ``k`` against the estimate of the other views. Untestable (NaN): views
    not in ``valid``, and views without which the others do not fix the point (``H₋ₖ`` singular,
    e.g. any view of a two-view fit).
    """
    p_c, uv, _front = project_into(t, R_c_w, t_c_w, K)
    r = uv - u
    J = _jacobian(p_c, R_c_w, K)
    JtWJ = np.einsum("mvai,mvab,mvbj->mvij", J, W, J)
    Hk = H[:, None] - JtWJ
    eig = np.linalg.eigvalsh(Hk)
    testable = valid & (eig[..., 0] > 1e-9 * np.maximum(eig[..., -1], 1e-300))
    Hk = np.where(testable[..., None, None], Hk, np.eye(3))
    S = cov_u + J @ np.linalg.solve(Hk, np.swapaxes(J, -1, -2))
    Wr = np.einsum("mvab,mvb->mva", W, r)
    d2 = np.einsum("mva,mvab,mvb->mv", Wr, S, Wr)
    return np.where(testable, d2, np.nan)


def differential_entropy(cov: np.ndarray) -> np.ndarray:
    """Differential entropy (nats) of Gaussians ``cov (..., n, n)``: ``½ ln((2πe)ⁿ |Σ|)`` (``equ_trans_entropy``)."""
    cov = np.asarray(cov, dtype=float)
    n = cov.shape[-1]
    sign, logdet = np.linalg.slogdet(cov)
    return np.where(sign > 0, 0.5 * (n * np.log(2.0 * np.pi * np.e) + logdet), np.nan)


# ---------------------------------------------------------------------------- one object


@dataclass(frozen=True)
class TranslationResult:
    """Outcome of :func:`fit_translation`."""

    t_w_o: np.ndarray
    """``(3,)`` object origin in the world frame (m)."""
    cov: np.ndarray
    """``(3, 3)`` covariance ``(Jᵀ Σ_u⁻¹ J)⁻¹`` over the views used (m²)."""
    entropy: float
    """Differential entropy of ``cov`` (nats)."""
    used: np.ndarray
    """Indices of the views in the fit, ascending."""
    rejected: np.ndarray
    """Indices of the views the χ² gate (or a point behind the camera) rejected, ascending."""
    chi2: np.ndarray
    """``(V,)`` per-view χ²(2) against the fit without that view (NaN where untestable)."""
    cost: float
    """Weighted squared reprojection error over the views used."""
    dof: int
    """Degrees of freedom of ``cost``: ``2·len(used) - 3``."""
    consistent: bool
    """``cost`` passes the 99 % χ²(dof) test: with two views the only check there is (a view cannot
    be singled out then)."""
    iterations: int
    """Gauss-Newton iterations of the last fit."""


def chi2_quantile_99(dof):
    """99 % quantile of χ²(dof), vectorised; ``inf`` for ``dof <= 0`` (nothing to test)."""
    from scipy.special import chdtri  # inverse survival function; scipy.stats costs 0.3 s to import

    dof = np.asarray(dof, dtype=float)
    return np.where(dof > 0, chdtri(np.maximum(dof, 1.0), 0.01), np.inf)


def fit_translation(
    u: np.ndarray,
    cov_u: np.ndarray,
    T_w_c: np.ndarray,
    K: np.ndarray,
    gate: float = CHI2_2DOF_99,
    max_iter: int = 20,
) -> TranslationResult:
    """Translation of one object from its centres ``u (V, 2)`` in ``V >= 2`` views, with outlier gating.

    1. Start: every pair of views is triangulated and refined on its two views; the pair that the most
       other views agree with (innovation χ² < ``gate``) wins.
    2. Gauss-Newton on the views that agreed; views left out come back if they pass the innovation test.
    3. While some view's deletion χ² exceeds ``gate`` and at least three views remain, the worst
       view is rejected and the fit repeated.

    Args:
        u: ``(V, 2)`` pixels. cov_u: ``(V, 2, 2)`` px². T_w_c: ``(V, 4, 4)``. K: ``(3, 3)`` or ``(V, 3, 3)``.
        gate: χ²(2) threshold (default 99 %).

    Raises:
        InputError: invalid inputs (see :func:`check_measurements`), or no two views fix a point in
            front of their cameras (parallel rays, a point behind the cameras).
    """
    u, cov_u, T_w_c, K = check_measurements(u, cov_u, T_w_c, K)
    V = len(u)
    R_c_w, t_c_w = cameras_from_poses(T_w_c)
    W = np.linalg.inv(cov_u)

    # 1. Every pair as a candidate start, refined on its own two views in one batched call.
    ia, ib = np.triu_indices(V, 1)
    t_pair, _angle, ok = triangulate_pairs(u[ia], T_w_c[ia], K[ia], u[ib], T_w_c[ib], K[ib])
    if not np.any(ok):
        raise InputError(f"no pair of the {V} views triangulates to a point in front of both cameras "
                         "(parallel rays or inconsistent centres)")
    ia, ib, t_pair = ia[ok], ib[ok], t_pair[ok]
    P = len(ia)
    valid = np.zeros((P, V), dtype=bool)
    valid[np.arange(P), ia] = True
    valid[np.arange(P), ib] = True
    t_pair, H_pair, _c, _it, ok = gauss_newton(
        t_pair, np.broadcast_to(u, (P, V, 2)), np.broadcast_to(W, (P, V, 2, 2)), valid, R_c_w, t_c_w, K, max_iter
    )
    if not np.any(ok):
        raise InputError(f"the {V} views do not fix the depth: every pair of rays is (nearly) parallel")
    agree = valid | (_innovations(t_pair, H_pair, ok, u, cov_u, R_c_w, t_c_w, K) < gate)
    agree &= ok[:, None]
    cost_pair = np.where(ok, _c, np.inf)
    best = np.lexsort((cost_pair, -agree.sum(axis=1)))[0]
    used = agree[best].copy()

    # 2. Fit on the agreeing views, let the others back in if they pass against that fit.
    t, H, cost, iters, ok1 = _fit(t_pair[best], used, u, W, R_c_w, t_c_w, K, max_iter)
    if ok1 and not used.all():
        back = ~used & (_innovations(t[None], H[None], np.array([True]), u, cov_u, R_c_w, t_c_w, K)[0] < gate)
        if back.any():
            trial = used | back
            t2, H2, cost2, it2, ok2 = _fit(t, trial, u, W, R_c_w, t_c_w, K, max_iter)
            if ok2:
                used, t, H, cost, iters = trial, t2, H2, cost2, it2

    # 3. Reject the worst view while one fails the deletion test.
    chi2 = deletion_chi2(t[None], H[None], u[None], W[None], cov_u[None], used[None], R_c_w, t_c_w, K)[0]
    while used.sum() >= 3:
        worst = int(np.nanargmax(np.where(np.isnan(chi2), -np.inf, chi2))) if np.any(~np.isnan(chi2)) else -1
        if worst < 0 or not chi2[worst] > gate:
            break
        trial = used.copy()
        trial[worst] = False
        t2, H2, cost2, it2, ok2 = _fit(t, trial, u, W, R_c_w, t_c_w, K, max_iter)
        if not ok2:
            break
        used, t, H, cost, iters = trial, t2, H2, cost2, it2
        chi2 = deletion_chi2(t[None], H[None], u[None], W[None], cov_u[None], used[None], R_c_w, t_c_w, K)[0]

    # Views outside the fit get their innovation against it, so that `chi2` reports every view.
    out = ~used
    if out.any():
        chi2 = np.where(out, _innovations(t[None], H[None], np.array([True]), u, cov_u, R_c_w, t_c_w, K)[0], chi2)
    cov = np.linalg.inv(H)
    cov = 0.5 * (cov + cov.T)
    dof = int(2 * used.sum() - 3)
    result = TranslationResult(
        t_w_o=t,
        cov=cov,
        entropy=float(differential_entropy(cov)),
        used=np.flatnonzero(used),
        rejected=np.flatnonzero(~used),
        chi2=chi2,
        cost=float(cost),
        dof=dof,
        consistent=bool(cost <= chi2_quantile_99(dof)),
        iterations=int(iters),
    )
    return result


def _fit(t0, used, u, W, R_c_w, t_c_w, K, max_iter):
    t, H, cost, iters, ok = gauss_newton(t0[None], u[None], W[None], used[None], R_c_w, t_c_w, K, max_iter)
    return t[0], H[0], float(cost[0]), int(iters[0]), bool(ok[0])


def _innovations(t, H, ok, u, cov_u, R_c_w, t_c_w, K):
    """χ² ``(M, V)`` of every view against each of ``M`` estimates with information ``H``; inf if behind."""
    Hs = np.where(ok[:, None, None], H, np.eye(3))
    cov_t = np.linalg.inv(Hs)
    p_c, uv, front = project_into(t, R_c_w, t_c_w, K)
    J = _jacobian(p_c, R_c_w, K)
    S = J @ cov_t[:, None] @ np.swapaxes(J, -1, -2) + cov_u[None]
    d2 = _quad_inv2(S, u[None] - uv)
    return np.where(front & ok[:, None], d2, np.inf)


def estimate_translation(
    u: np.ndarray, cov_u: np.ndarray, T_w_c: np.ndarray, K: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The DESIGN §5 contract: ``(t_w_o (3,), cov_t (3, 3))`` from centres ``u (V, 2)`` seen in ``V >= 2`` views.

    ``cov_u (V, 2, 2)`` px², ``T_w_c (V, 4, 4)``, ``K (3, 3)`` or ``(V, 3, 3)``. Views failing the 99 %
    χ² gate are left out of both outputs and logged as a warning; :func:`fit_translation` returns
    them (and more) in a :class:`TranslationResult`.
    """
    res = fit_translation(u, cov_u, T_w_c, K)
    if len(res.rejected):
        _LOG.warning("estimate_translation: views %s rejected by the 99%% χ² gate (χ² %s)",
                     res.rejected.tolist(), np.round(res.chi2[res.rejected], 2).tolist())
    if not res.consistent:
        _LOG.warning("estimate_translation: the %d views used are mutually inconsistent "
                     "(cost %.2f > 99%% χ²(%d))", len(res.used), res.cost, res.dof)
    return res.t_w_o, res.cov
