"""PVNet-style RANSAC voting: a 2D centre mean and a 2×2 covariance from a unit vector field.

Each hypothesis is the intersection of the rays of two random mask pixels; every sampled mask pixel
votes for the hypotheses its vector points at (cosine above ``cos_threshold``). The good hypotheses
(votes ≥ ``good_ratio`` × the best) give a vote-weighted mean. Then, by default
(``covariance="fisher"``), the inlier rays of that mean are intersected by least squares, each ray's
residual measured as an angle: u = argmin Σ_p (n_p·(u − p) / d_p)², Σ_u = σ̂_θ² (Σ_p n_p n_pᵀ / d_p²)⁻¹,
with σ̂_θ the inliers' angular residual spread. Σ_u thus shrinks with more (and wider-spread) inliers
and grows when the rays are nearly parallel (a centre far outside the visible mask).
``covariance="spread"`` keeps PVNet's own choice, the vote-weighted spread of the good hypotheses
(independent of the number of inliers). A floor for the pixel quantisation is added either way.
Everything is in the pixel frame of the field (crop pixels); callers map it to image pixels.

:func:`vote` is batched torch; :func:`vote_from_samples_reference` is a slow loop version of the
same arithmetic, for tests.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from activepose.errors import InputError

__all__ = ["VoteConfig", "VoteResult", "vote", "vote_from_samples", "vote_from_samples_reference", "sample_votes"]


@dataclass(frozen=True)
class VoteConfig:
    """Parameters of the RANSAC voting."""

    max_pixels: int = 512
    """Mask pixels sampled per crop (voters and hypothesis seeds)."""
    hypotheses: int = 128
    """Hypotheses (pixel pairs) per crop."""
    cos_threshold: float = 0.99
    """A pixel votes for a hypothesis when its vector is within acos(0.99) ≈ 8° of the direction to it."""
    good_ratio: float = 0.8
    """Hypotheses with at least this share of the best vote count enter the mean and covariance."""
    min_pixels: int = 16
    """Fewer mask pixels than this: no centre (the result is marked invalid)."""
    mask_threshold: float = 0.5
    """Mask probability above which a pixel votes."""
    cov_floor_px: float = 0.25
    """Standard deviation (field pixels) added in quadrature to Σ_u: Σ_u is 0 for a perfect field,
    yet the centre is never known better than the pixel grid."""
    covariance: str = "fisher"
    """fisher: least-squares intersection of the inlier rays and its covariance; spread: PVNet's
    vote-weighted spread of the good hypotheses."""
    min_angle_deg: float = 0.5
    """Floor of the estimated angular residual σ̂_θ (a near-perfect field would claim zero error)."""
    min_ray_px: float = 4.0
    """Rays from pixels closer to the centre than this count as if this far: the field is ill-defined
    there, and without it a handful of pixels next to the centre would carry all the weight."""

    def __post_init__(self):
        if (self.max_pixels < 2 or self.hypotheses < 1 or not 0 < self.good_ratio <= 1
                or not 0 < self.cos_threshold < 1):
            raise InputError(f"bad voting parameters {self}")
        if self.covariance not in ("fisher", "spread"):
            raise InputError(f"covariance must be 'fisher' or 'spread', got {self.covariance!r}")


@dataclass
class VoteResult:
    """Voting output for B crops."""

    center: torch.Tensor
    """(B, 2) centre (x, y) in field pixels (NaN where invalid)."""
    cov: torch.Tensor
    """(B, 2, 2) covariance, field pixels² (NaN where invalid)."""
    inliers: torch.Tensor
    """(B,) votes of the best hypothesis."""
    valid: torch.Tensor
    """(B,) bool: enough mask pixels and at least one proper hypothesis."""


def sample_votes(prob: torch.Tensor, field: torch.Tensor, cfg: VoteConfig = VoteConfig(),
                 generator: torch.Generator | None = None):
    """Draw the voters and hypothesis pairs of each crop.

    ``prob (B, S, S)`` mask probability, ``field (B, 2, S, S)``. Returns ``points (B, P, 2)`` pixel
    (x, y), ``vectors (B, P, 2)`` unit, ``valid (B, P)`` bool and ``pairs (B, H, 2)`` indices into P.
    """
    if prob.ndim != 3 or field.ndim != 4 or field.shape[1] != 2 or field.shape[2:] != prob.shape[1:]:
        raise InputError(f"expected prob (B, S, S) and field (B, 2, S, S), got {tuple(prob.shape)}, "
                         f"{tuple(field.shape)}")
    B, S, W = prob.shape
    P = min(cfg.max_pixels, S * W)
    on = (prob > cfg.mask_threshold).reshape(B, -1)
    r = torch.rand(B, S * W, generator=generator, device=prob.device)
    r = torch.where(on, r, torch.full_like(r, -1.0))
    top, idx = r.topk(P, dim=1)  # random subset of the mask pixels, invalid ones sort last
    valid = top >= 0
    xs, ys = (idx % W).float(), (idx // W).float()
    points = torch.stack([xs, ys], -1)
    f = field.reshape(B, 2, -1).float()
    vec = torch.stack([f[:, 0].gather(1, idx), f[:, 1].gather(1, idx)], -1)
    vec = vec / vec.norm(dim=-1, keepdim=True).clamp(min=1e-6)
    # Pairs drawn uniformly from each crop's valid voters; crops with none draw from all (then masked).
    w = valid.float() + (~valid.any(1, keepdim=True)).float()
    pairs = torch.multinomial(w, 2 * cfg.hypotheses, replacement=True, generator=generator)
    return points, vec, valid, pairs.reshape(B, cfg.hypotheses, 2)


def vote_from_samples(points: torch.Tensor, vectors: torch.Tensor, valid: torch.Tensor, pairs: torch.Tensor,
                      cfg: VoteConfig = VoteConfig()) -> VoteResult:
    """Voting from drawn samples (see :func:`sample_votes`), batched."""
    B, P, _ = points.shape
    gi = pairs[..., 0]
    gj = pairs[..., 1]

    def take(a, g):
        return a.gather(1, g.unsqueeze(-1).expand(-1, -1, a.shape[-1]))

    pi, pj, vi, vj = take(points, gi), take(points, gj), take(vectors, gi), take(vectors, gj)
    # p_i + s v_i = p_j + t v_j, solved with 2D cross products.
    den = vi[..., 0] * vj[..., 1] - vi[..., 1] * vj[..., 0]
    dp = pj - pi
    ok = den.abs() > 1e-3  # nearly parallel rays: no intersection worth voting on
    den_safe = torch.where(ok, den, torch.ones_like(den))
    s = (dp[..., 0] * vj[..., 1] - dp[..., 1] * vj[..., 0]) / den_safe
    t = (dp[..., 0] * vi[..., 1] - dp[..., 1] * vi[..., 0]) / den_safe
    ok = ok & (s > 0) & (t > 0) & valid.gather(1, gi) & valid.gather(1, gj) & (gi != gj)
    hyp = pi + s.unsqueeze(-1) * vi  # (B, H, 2)

    votes = (_votes_for(hyp, points, vectors, cfg.cos_threshold) & valid.unsqueeze(1)).sum(-1).float()
    votes = torch.where(ok, votes, torch.zeros_like(votes))
    best = votes.max(1).values
    good = ok & (votes >= cfg.good_ratio * best.unsqueeze(1)) & (votes > 0)
    w = torch.where(good, votes, torch.zeros_like(votes))
    wsum = w.sum(1)
    enough = valid.sum(1) >= cfg.min_pixels
    res_valid = enough & (wsum > 0)
    wn = w / wsum.clamp(min=1e-9).unsqueeze(1)
    hyp0 = torch.where(good.unsqueeze(-1), hyp, torch.zeros_like(hyp))  # keep inf/NaN of bad ones out
    mean = (wn.unsqueeze(-1) * hyp0).sum(1)
    e = torch.where(good.unsqueeze(-1), hyp0 - mean.unsqueeze(1), torch.zeros_like(hyp0))
    cov = torch.einsum("bh,bhi,bhj->bij", wn, e, e)
    if cfg.covariance == "fisher":
        mean, cov, res_valid = _refine(mean, points, vectors, valid, res_valid, cfg)
    cov = cov + (cfg.cov_floor_px**2) * torch.eye(2, device=cov.device)
    nan = torch.full_like(mean, float("nan"))
    mean = torch.where(res_valid.unsqueeze(-1), mean, nan)
    cov = torch.where(res_valid.view(B, 1, 1), cov, torch.full_like(cov, float("nan")))
    return VoteResult(center=mean, cov=cov, inliers=best, valid=res_valid)


def _votes_for(hyp: torch.Tensor, points: torch.Tensor, vectors: torch.Tensor, cos_threshold: float) -> torch.Tensor:
    """``(B, H, P)`` bool: the vector of pixel p points at hypothesis h, cos(h − p, v_p) > ``cos_threshold`` (> 0).

    With d = h − p, ``a = d·v`` and ``b = d·n`` (``n`` the vector turned 90°) as (B, H, 2) × (B, 2, P) products:
    cos > c ⇔ a > 0 and (1 − c²) a² > c² b². No (B, H, P, 2) array of differences and no square root, which made
    this the voting's largest cost; each product is a difference of terms of the crop's size, so it is exact to
    ~1e-5 px whatever |d| (|d|² expanded the same way would lose the pixels next to the hypothesis)."""
    normals = torch.stack([-vectors[..., 1], vectors[..., 0]], -1)
    a = torch.baddbmm(-(points * vectors).sum(-1).unsqueeze(1), hyp, vectors.transpose(1, 2))
    b = torch.baddbmm(-(points * normals).sum(-1).unsqueeze(1), hyp, normals.transpose(1, 2))
    c2 = cos_threshold * cos_threshold
    return (a > 0) & ((1.0 - c2) * (a * a) > c2 * (b * b))


def _refine(u0, points, vectors, valid, ok, cfg: VoteConfig):
    """Least-squares intersection of the inlier rays of ``u0 (B, 2)`` with angular residuals."""
    d = u0.unsqueeze(1) - points  # (B, P, 2)
    cos = (d * vectors).sum(-1) / d.norm(dim=-1).clamp(min=1e-6)
    dist = d.norm(dim=-1).clamp(min=cfg.min_ray_px)
    inl = ((cos > cfg.cos_threshold) & valid).float()
    n = torch.stack([-vectors[..., 1], vectors[..., 0]], -1)  # ray normals
    w = inl / dist**2
    nn_ = n.unsqueeze(-1) * n.unsqueeze(-2)  # (B, P, 2, 2)
    A = (w[..., None, None] * nn_).sum(1)
    b = (w[..., None, None] * nn_ @ points.unsqueeze(-1)).sum(1).squeeze(-1)
    eye = torch.eye(2, device=A.device)
    tr = A.diagonal(dim1=-2, dim2=-1).sum(-1).clamp(min=1e-12)
    A = A + 1e-6 * tr[:, None, None] * eye  # parallel rays: huge, not infinite, variance along them
    u = torch.linalg.solve(A, b.unsqueeze(-1)).squeeze(-1)
    theta = (n * (u.unsqueeze(1) - points)).sum(-1) / dist
    m = inl.sum(1)
    var = (inl * theta**2).sum(1) / (m - 2).clamp(min=1.0)
    var = var.clamp(min=float(np.radians(cfg.min_angle_deg)) ** 2)
    cov = var[:, None, None] * torch.linalg.inv(A)
    ok = ok & (m >= 3)
    u = torch.where(ok.unsqueeze(-1), u, u0)
    return u, cov, ok


def vote(prob: torch.Tensor, field: torch.Tensor, cfg: VoteConfig = VoteConfig(),
         generator: torch.Generator | None = None) -> VoteResult:
    """Centre and covariance of each crop from ``prob (B, S, S)`` and ``field (B, 2, S, S)``."""
    with torch.no_grad():
        return vote_from_samples(*sample_votes(prob, field, cfg, generator), cfg=cfg)


def vote_from_samples_reference(points: np.ndarray, vectors: np.ndarray, valid: np.ndarray, pairs: np.ndarray,
                                cfg: VoteConfig = VoteConfig()) -> tuple[np.ndarray, np.ndarray, bool]:
    """Slow, loop-by-loop version of :func:`vote_from_samples` for one crop (``points (P, 2)`` ...).

    Returns ``(center (2,), cov (2, 2), valid)``.
    """
    hyps, votes = [], []
    for i, j in pairs:
        if i == j or not (valid[i] and valid[j]):
            continue
        vi, vj, dp = vectors[i], vectors[j], points[j] - points[i]
        den = vi[0] * vj[1] - vi[1] * vj[0]
        if abs(den) <= 1e-3:
            continue
        s = (dp[0] * vj[1] - dp[1] * vj[0]) / den
        t = (dp[0] * vi[1] - dp[1] * vi[0]) / den
        if s <= 0 or t <= 0:
            continue
        h = points[i] + s * vi
        n = 0
        for p, v, ok in zip(points, vectors, valid, strict=True):
            d = h - p
            if ok and np.dot(d, v) / max(np.linalg.norm(d), 1e-6) > cfg.cos_threshold:
                n += 1
        hyps.append(h)
        votes.append(float(n))
    if int(np.sum(valid)) < cfg.min_pixels or not votes or max(votes) <= 0:
        return np.full(2, np.nan), np.full((2, 2), np.nan), False
    hyps, votes = np.array(hyps), np.array(votes)
    keep = (votes >= cfg.good_ratio * votes.max()) & (votes > 0)
    w = votes[keep] / votes[keep].sum()
    mean = (w[:, None] * hyps[keep]).sum(0)
    e = hyps[keep] - mean
    cov = (w[:, None, None] * e[:, :, None] * e[:, None, :]).sum(0)
    if cfg.covariance == "fisher":
        A, b, rays = np.zeros((2, 2)), np.zeros(2), []
        for p, v, ok in zip(points, vectors, valid, strict=True):
            d = mean - p
            dist = max(np.linalg.norm(d), cfg.min_ray_px)
            if ok and np.dot(d, v) / max(np.linalg.norm(d), 1e-6) > cfg.cos_threshold:
                n = np.array([-v[1], v[0]])
                A += np.outer(n, n) / dist**2
                b += np.outer(n, n) @ p / dist**2
                rays.append((p, n, dist))
        if len(rays) < 3:
            return mean, cov + cfg.cov_floor_px**2 * np.eye(2), False
        A += 1e-6 * np.trace(A) * np.eye(2)
        u = np.linalg.solve(A, b)
        var = sum((n @ (u - p) / dist) ** 2 for p, n, dist in rays) / max(len(rays) - 2, 1)
        var = max(var, np.radians(cfg.min_angle_deg) ** 2)
        mean, cov = u, var * np.linalg.inv(A)
    return mean, cov + cfg.cov_floor_px**2 * np.eye(2), True
