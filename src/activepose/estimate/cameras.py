"""Camera-pose error: what a calibration's error does to the centres, each view's pose corrected by the parts it
sees, and views whose pose disagrees with the others.

A hand-eye calibration is good to a millimetre or two and a few tenths of a degree, and a robot repeats its poses
to about as much. A camera pose off by ``δ = (ρ, φ)`` (camera frame: ``p' = Exp(φ) p + ρ``) moves the image of a
point ``p`` by ``J_cam δ`` with ``J_cam = J_π [I | -[p]×]``. The estimator treats the stated pose as a measurement
with the calibration's per-axis σ:

* every centre's covariance gains ``J_cam Σ_cam J_camᵀ`` (:func:`camera_covariance`), so the gates and the
  translation fit expect what the calibration allows; the rotation part of it does not depend on the depth;
* the views' poses are corrected together with the parts' positions (:func:`bundle_adjust`): a correction every
  view shares (the hand-eye calibration's error) and one of each view's own, with priors from their stated σ; many
  parts constrain each camera, as in CosyPose's scene bundle adjustment, and the priors fix the gauge (the whole
  scene moving with every camera), so the world frame stays the stated one;
* a view whose correction lies beyond its prior (Mahalanobis² over ``CameraConfig.gate``), or in which the parts
  known from other views are not found where they project (:func:`found_share`), is reported and left out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from activepose.errors import InputError
from activepose.geometry import camera, so3

__all__ = ["camera_jacobian", "camera_covariance", "consistent_shift", "ViewCorrection", "bundle_adjust", "Adjustment",
           "ViewResidual"]


def camera_jacobian(p_c: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``d(u, v) / d(ρ, φ)`` ``(..., 2, 6)`` at camera-frame points ``p_c (..., 3)`` (z > 0) for the left
    perturbation ``p' = Exp(φ) p + ρ`` of the camera pose."""
    J_pi = camera.project_jacobian(K, p_c, check=False)
    return np.concatenate([J_pi, -J_pi @ so3.hat(p_c)], axis=-1)


def camera_covariance(uv: np.ndarray, z: np.ndarray | float, K: np.ndarray, sigma_t_m: float,
                      sigma_r_rad: float) -> np.ndarray:
    """``(..., 2, 2)`` px² covariance of the image of a point seen at pixels ``uv (..., 2)`` and depth ``z`` (m,
    broadcasting against ``uv[..., 0]``) from a camera whose pose has per-axis σ ``sigma_t_m`` (position) and
    ``sigma_r_rad`` (orientation)."""
    uv = np.asarray(uv, dtype=float)
    p_c = camera.back_project(K, uv, np.broadcast_to(np.asarray(z, float), uv.shape[:-1]))
    J = camera_jacobian(p_c, K)
    s = np.r_[np.full(3, sigma_t_m ** 2), np.full(3, sigma_r_rad ** 2)]
    return (J * s) @ np.swapaxes(J, -1, -2)


@dataclass(frozen=True)
class ViewCorrection:
    """A correction of a view's stated pose: ``T_c_w = T_corr · T_c_w(stated)``."""

    R: np.ndarray
    """``(3, 3)`` rotation of the correction (``Exp(φ)``)."""
    rho: np.ndarray
    """``(3,)`` m, its translation (camera frame)."""
    info: np.ndarray
    """``(6, 6)`` information of ``(ρ, φ)`` after the fit (prior included)."""
    mahalanobis2: float
    """``δᵀ Σ_cam⁻¹ δ``: the correction against the prior, χ²(6) for a pose within its stated accuracy."""
    rms_px: float
    """Root mean square of the centres' residuals after the correction (px), inliers of the robust fit."""
    inliers: int
    """Centres within the robust fit's threshold."""

    @property
    def delta(self) -> np.ndarray:
        """``(6,)`` ``(ρ, φ)``."""
        return np.r_[self.rho, so3.log(self.R)]


def _huber(m2: np.ndarray, k: float) -> np.ndarray:
    d = np.sqrt(np.maximum(m2, 1e-300))
    return np.where(d <= k, 1.0, k / d)


def _prior(sigma_t_m: float, sigma_r_rad: float) -> np.ndarray | None:
    """``(6,)`` prior information of ``(ρ, φ)`` per axis, or ``None`` when the σ are 0 (no such correction)."""
    if sigma_t_m <= 0 or sigma_r_rad <= 0:
        return None
    return np.r_[np.full(3, 1.0 / sigma_t_m ** 2), np.full(3, 1.0 / sigma_r_rad ** 2)]


@dataclass(frozen=True)
class Adjustment:
    """What :func:`bundle_adjust` found."""

    q_w: np.ndarray
    """``(M, 3)`` the points."""
    shared: ViewCorrection | None
    """The correction every view shares (a hand-eye calibration's error); ``None`` without one."""
    views: list[ViewCorrection]
    """Per view, its whole correction (shared and own); ``mahalanobis2`` is that of its own part against its σ."""
    log_evidence: float
    """Laplace approximation of the log evidence of the priors (up to a constant that does not depend on them):
    ``-½ (robust cost + δᵀPδ) - ½ log det S + ½ log det P``, ``S`` the cameras' information; compares σ."""


def bundle_adjust(q_w: np.ndarray, u: np.ndarray, W: np.ndarray, valid: np.ndarray, R_c_w: np.ndarray,
                  t_c_w: np.ndarray, K: np.ndarray, shared_sigma: tuple[float, float] = (0.0, 0.0),
                  view_sigma: tuple[float, float] = (0.0, 0.0), iters: int = 8, huber: float = 3.0) -> Adjustment:
    """Points and camera corrections fitted together: the centres ``u (M, V, 2)`` (information ``W (M, V, 2, 2)``
    without the camera's share; ``valid (M, V)``) of ``M`` points starting at ``q_w (M, 3)``, seen by ``V`` cameras
    stated at ``(R_c_w (V, 3, 3), t_c_w (V, 3))``, ``K (V, 3, 3)``.

    View ``v``'s camera is ``E_v · S · T_c_w(stated)``: ``S`` a correction all views share (the eye-in-hand
    calibration's error, prior per-axis σ ``shared_sigma = (m, rad)``), ``E_v`` its own (the robot's repetition,
    ``view_sigma``); a σ pair of zeros leaves that correction out. Gauss-Newton with Huber weights (``huber``: the
    threshold in σ of a centre's residual), the points eliminated by their Schur complement (the cameras' system
    has ``6 + 6V`` unknowns at most).
    Fitting each camera alone against points fitted with it converges slowly: a camera's error also moved the
    points it made."""
    M, V = valid.shape
    Ps, Pv = _prior(*shared_sigma), _prior(*view_sigma)
    if Ps is None and Pv is None:
        raise InputError("bundle_adjust: both corrections have a σ of 0; nothing to adjust")
    q = np.array(q_w, dtype=float, copy=True)
    Rs, rs = np.eye(3), np.zeros(3)
    Rv, rv = np.tile(np.eye(3), (V, 1, 1)), np.zeros((V, 3))
    om, ov = np.nonzero(valid)
    Wc, uc, Kc = W[om, ov], u[om, ov], K[ov]
    i_s = 3 * M                       # the shared block, then the views' blocks
    i_v = i_s + (6 if Ps is not None else 0)
    n = i_v + (6 * V if Pv is not None else 0)
    w = np.ones(len(om))

    def forward():
        p0 = np.einsum("nij,nj->ni", R_c_w[ov], q[om]) + t_c_w[ov]
        ps = p0 @ Rs.T + rs
        p = np.einsum("nij,nj->ni", Rv[ov], ps) + rv[ov]
        front = p[:, 2] > 1e-6
        p = np.where(front[:, None], p, 1.0)
        return ps, p, front, uc - camera.project(Kc, p, check=False)

    C = n - 3 * M
    S = np.zeros((C, C))  # the cameras' information, the points marginalised out
    eye3 = np.broadcast_to(np.eye(3), (len(om), 3, 3))
    for _ in range(iters):
        ps, p, front, r = forward()
        m2 = np.einsum("ni,nij,nj->n", r, Wc, r)
        w = _huber(m2, huber) * front
        Ww = Wc * w[:, None, None]
        J_pi = camera.project_jacobian(Kc, p, check=False)
        Jq = J_pi @ Rv[ov] @ Rs @ R_c_w[ov]                       # (n, 2, 3)
        Jc, ic = [], []                                          # the camera unknowns each cell sees
        if Ps is not None:   # left perturbation of S, seen through E_v
            Jc.append((J_pi @ Rv[ov]) @ np.concatenate([eye3, -so3.hat(ps)], -1))
            ic.append(np.broadcast_to(np.arange(6), (len(om), 6)))
        if Pv is not None:   # left perturbation of E_v
            Jc.append(np.concatenate([J_pi, -J_pi @ so3.hat(p)], -1))
            ic.append(i_v - i_s + 6 * ov[:, None] + np.arange(6))
        Jc, ic = np.concatenate(Jc, -1), np.concatenate(ic, -1)
        JqW, JcW = np.swapaxes(Jq, 1, 2) @ Ww, np.swapaxes(Jc, 1, 2) @ Ww
        # Schur complement on the points: their blocks are 3 × 3 and independent, the cameras' system small.
        Hqq = np.zeros((M, 3, 3))
        np.add.at(Hqq, om, JqW @ Jq)
        Hqq += 1e-6 * np.eye(3)  # a point seen in nearly parallel rays stays solvable (1 km prior)
        gq = np.zeros((M, 3))
        np.add.at(gq, om, (JqW @ r[..., None])[..., 0])
        Hqc = np.zeros((M, 3, C))
        np.add.at(Hqc, (om[:, None, None], np.arange(3)[None, :, None], ic[:, None, :]), JqW @ Jc)
        Hcc = np.zeros((C, C))
        np.add.at(Hcc, (ic[:, :, None], ic[:, None, :]), JcW @ Jc)
        gc = np.zeros(C)
        np.add.at(gc, ic, (JcW @ r[..., None])[..., 0])
        prior = np.zeros(C)
        if Ps is not None:
            prior[:6] = Ps
            gc[:6] -= Ps * np.r_[rs, so3.log(Rs)]
        if Pv is not None:
            prior[i_v - i_s:] = np.tile(Pv, V)
            gc[i_v - i_s:] -= (np.concatenate([rv, so3.log(Rv)], axis=1) * Pv).ravel()
        Hcc[np.diag_indices(C)] += prior
        Hqq_inv = np.linalg.inv(Hqq)
        HiHqc = Hqq_inv @ Hqc                                      # (M, 3, C)
        S = Hcc - np.einsum("mic,mid->cd", Hqc, HiHqc)
        b = gc - np.einsum("mic,mi->c", HiHqc, gq)
        try:
            dc = scipy.linalg.cho_solve(scipy.linalg.cho_factor(S), b)
        except np.linalg.LinAlgError:
            dc = np.linalg.lstsq(S, b, rcond=None)[0]
        dq = np.einsum("mij,mj->mi", Hqq_inv, gq) - np.einsum("mic,c->mi", HiHqc, dc)
        q += dq
        if Ps is not None:
            R_step = so3.exp(dc[3:6])
            Rs, rs = R_step @ Rs, R_step @ rs + dc[:3]
        if Pv is not None:
            sv = dc[i_v - i_s:].reshape(V, 6)
            R_step = so3.exp(sv[:, 3:])
            Rv, rv = R_step @ Rv, np.einsum("vij,vj->vi", R_step, rv) + sv[:, :3]
        if max(np.abs(dq).max(initial=0.0), np.abs(dc).max()) < 1e-6:  # 1 µm, 1 µrad
            break
    _, p, front, r = forward()
    inl = (w >= 1.0) & front
    m2 = np.einsum("ni,nij,nj->n", r, Wc, r)
    d = np.sqrt(np.maximum(m2, 0.0))
    data_cost = float(np.sum(np.where(d <= huber, m2, 2 * huber * d - huber ** 2)[front]))
    prior = np.r_[Ps if Ps is not None else [], np.tile(Pv, V) if Pv is not None else []]
    delta = np.r_[np.r_[rs, so3.log(Rs)] if Ps is not None else [],
                  np.concatenate([rv, so3.log(Rv)], axis=1).ravel() if Pv is not None else []]
    log_ev = -0.5 * (data_cost + float(delta @ (prior * delta))) - 0.5 * np.linalg.slogdet(S)[1] \
        + 0.5 * float(np.sum(np.log(prior)))
    shared = None
    if Ps is not None:
        ds = np.r_[rs, so3.log(Rs)]
        shared = ViewCorrection(Rs, rs, S[:6, :6].copy(), float(ds @ (Ps * ds)), float("nan"),
                                int(inl.sum()))
    views = []
    for v in range(V):
        sel = inl & (ov == v)
        rms = float(np.sqrt(np.mean(np.sum(r[sel] ** 2, axis=-1)))) if sel.any() else float("nan")
        R_tot, r_tot = Rv[v] @ Rs, Rv[v] @ rs + rv[v]
        if Pv is not None:
            b = slice(i_v - i_s + 6 * v, i_v - i_s + 6 * v + 6)
            dv = np.r_[rv[v], so3.log(Rv[v])]
            info, m2 = S[b, b].copy(), float(dv @ (Pv * dv))
        else:
            info, m2 = S[:6, :6].copy(), 0.0
        views.append(ViewCorrection(R_tot, r_tot, info, m2, rms, int(sel.sum())))
    return Adjustment(q, shared, views, float(log_ev))


@dataclass(frozen=True)
class ViewResidual:
    """How well one view's stated camera pose agrees with the others (``SceneEstimator.view_residuals``)."""

    view: int
    """Index of the view."""
    parts: int
    """Parts in the view's correction (seen there and in another view); 0: not corrected."""
    correction_mm: float
    """Length of the correction's translation (mm, camera frame)."""
    correction_deg: float
    """Angle of the correction's rotation (degrees)."""
    mahalanobis2: float
    """The correction against the stated accuracy (χ²(6); NaN when not corrected)."""
    rms_px: float
    """Centres' residual after the correction (px; NaN when not corrected)."""
    found: float
    """Share of the parts known from other views that project into the view and were found there (NaN: too few
    to judge)."""
    left_out: bool
    """The view disagrees with the others and is not used."""


def consistent_shift(projected: np.ndarray, detected: np.ndarray, radius_px: float
                     ) -> tuple[np.ndarray, int, int, float]:
    """The image shift that best maps parts' projections ``projected (N, 2)`` onto detections ``detected (D, 2)``
    within ``radius_px``: ``(shift (2,), parts it explains, parts no shift explains, parts the median candidate
    explains)``, the last the level of chance in a crowded view. A view whose pose is wrong sees its parts all
    moved by about one shift; a view where parts are hidden sees them missing, not moved. Every
    projection-detection difference is a candidate (``N·D`` of them)."""
    P, Dt = np.asarray(projected, float).reshape(-1, 2), np.asarray(detected, float).reshape(-1, 2)
    if len(P) == 0 or len(Dt) == 0:
        return np.zeros(2), 0, 0, 0.0
    diff = Dt[None, :, :] - P[:, None, :]                                  # (N, D, 2)
    cand = diff.reshape(-1, 2)
    # explained[c, i]: part i has a detection within the radius once shifted by candidate c
    d = np.linalg.norm(diff[None, :, :, :] - cand[:, None, None, :], axis=-1)  # (C, N, D)
    near = d <= radius_px
    # about one to one: parts with a detection near, or detections with a part near, whichever are fewer
    count = np.minimum(near.any(axis=2).sum(axis=1), near.any(axis=1).sum(axis=1))
    near0 = np.linalg.norm(diff, axis=-1) <= radius_px
    zero = int(min(near0.any(axis=1).sum(), near0.any(axis=0).sum()))
    best = int(np.argmax(count))
    return cand[best], int(count[best]), zero, float(np.median(count))


def found_share(n_found: int, n_expected: int, n_detections: int, min_expected: int) -> float:
    """Share of parts found in a view: ``n_found / min(n_expected, n_detections)``; NaN with fewer than
    ``min_expected`` parts expected or fewer than 3 detections (nothing to judge by)."""
    if n_expected < min_expected or n_detections < 3:
        return float("nan")
    return n_found / min(n_expected, n_detections)
