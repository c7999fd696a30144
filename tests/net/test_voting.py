"""RANSAC voting: fast (batched) vs loop reference, known centres, covariance vs inliers."""

import numpy as np
import pytest
import torch

from activepose.net.voting import VoteConfig, sample_votes, vote, vote_from_samples, vote_from_samples_reference

S = 64


def _field(center, outlier_share=0.0, noise_deg=0.0, radius=20.0, seed=0):
    """Disc mask around the centre (offset), unit vectors to ``center``, some random (outliers)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:S, 0:S].astype(float)
    mask = (xx - 30) ** 2 + (yy - 34) ** 2 < radius**2
    ang = np.arctan2(center[1] - yy, center[0] - xx) + np.radians(noise_deg) * rng.standard_normal((S, S))
    out = rng.random((S, S)) < outlier_share
    ang = np.where(out, rng.uniform(-np.pi, np.pi, (S, S)), ang)
    field = np.stack([np.cos(ang), np.sin(ang)])
    return torch.tensor(mask[None], dtype=torch.float32), torch.tensor(field[None], dtype=torch.float32)


def test_fast_matches_reference_on_same_samples():
    cfg = VoteConfig(max_pixels=96, hypotheses=40)
    prob, field = _field((37.3, 25.8), outlier_share=0.3, noise_deg=3.0)
    pts, vec, valid, pairs = sample_votes(prob, field, cfg, generator=torch.Generator().manual_seed(1))
    fast = vote_from_samples(pts, vec, valid, pairs, cfg)
    c, cov, ok = vote_from_samples_reference(pts[0].double().numpy(), vec[0].double().numpy(), valid[0].numpy(),
                                             pairs[0].numpy(), cfg)
    assert ok and bool(fast.valid[0])
    np.testing.assert_allclose(fast.center[0].numpy(), c, atol=1e-3)
    np.testing.assert_allclose(fast.cov[0].numpy(), cov, atol=1e-3, rtol=1e-3)


# Inside the mask, and outside the crop (an occluded part): there the rays are nearly parallel, so the
# same 1° noise moves the intersection more, and the covariance must say so.
@pytest.mark.parametrize(("center", "tol"), [((31.2, 40.7), 0.5), ((70.0, -5.5), 3.0)])
def test_recovers_known_centre(center, tol):
    prob, field = _field(center, noise_deg=1.0)
    r = vote(prob, field, generator=torch.Generator().manual_seed(0))
    assert bool(r.valid[0])
    e = r.center[0].double().numpy() - np.array(center)
    assert np.linalg.norm(e) < tol
    assert e @ np.linalg.solve(r.cov[0].double().numpy(), e) < 13.8  # inside the 99.9 % ellipse
    exact = vote(*_field(center), generator=torch.Generator().manual_seed(0))
    np.testing.assert_allclose(exact.center[0].numpy(), center, atol=0.05)


def test_covariance_shrinks_with_more_inliers():
    # Fewer inliers: fewer voters sampled from the same mask, or more outlier vectors in it.
    cfg = VoteConfig(cov_floor_px=0.0)
    traces = []
    prob, field = _field((33.0, 30.0), noise_deg=4.0, radius=12.0, seed=2)
    for n in (48, 128, 400):
        r = vote(prob, field, VoteConfig(cov_floor_px=0.0, max_pixels=n), generator=torch.Generator().manual_seed(0))
        traces.append(float(torch.diagonal(r.cov[0]).sum()))
    assert traces[0] > 1.5 * traces[1] > 2.25 * traces[2]
    traces = []
    for share in (0.8, 0.5, 0.0):
        prob, field = _field((33.0, 30.0), outlier_share=share, noise_deg=4.0, seed=2)
        r = vote(prob, field, cfg, generator=torch.Generator().manual_seed(0))
        traces.append(float(torch.diagonal(r.cov[0]).sum()))
    assert traces[0] > 1.5 * traces[1] > 2.25 * traces[2]
    # PVNet's own hypothesis spread is offered too; it measures noise, not the number of inliers.
    spread = vote(prob, field, VoteConfig(covariance="spread"))
    assert bool(spread.valid[0]) and float(torch.diagonal(spread.cov[0]).sum()) > 0


def test_empty_mask_is_invalid_not_a_crash():
    prob = torch.zeros(2, S, S)
    prob[1, 10:30, 10:30] = 1
    field = torch.randn(2, 2, S, S)
    r = vote(prob, field)
    assert not bool(r.valid[0]) and torch.isnan(r.center[0]).all()
    with pytest.raises(ValueError):
        vote(prob, field[:, :1])


def so3_2d(angle):
    """``(N, 2, 2)`` rotations of the plane by ``angle (N,)`` rad."""
    c, s = torch.cos(angle), torch.sin(angle)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def test_expanded_vote_test_is_the_cosine_test():
    from activepose.net.voting import _votes_for

    g = torch.Generator().manual_seed(3)
    hyp = torch.rand(3, 300, 2, generator=g) * 200 - 40  # inside and outside a 128-pixel crop
    hyp[0, :5] = torch.tensor([1e4, -3e4])  # the far intersections of nearly parallel rays
    points = torch.rand(3, 300, 2, generator=g) * 128
    vectors = torch.nn.functional.normalize(torch.randn(3, 300, 2, generator=g), dim=-1)
    hyp[1, :20] = points[1, :20] + 7.0 * vectors[1, :20]  # hypotheses right on some pixels' rays
    # and a pixel or two from others, near the threshold's angle: there |d|² expanded would lose the answer
    turn = so3_2d(torch.rand(300, generator=g) * 0.3 - 0.15)
    hyp[2] = points[2] + (1.0 + torch.rand(300, 1, generator=g)) * (turn @ vectors[2, :, :, None])[..., 0]
    d = (hyp.unsqueeze(2) - points.unsqueeze(1)).double()
    cos = (d * vectors.unsqueeze(1).double()).sum(-1) / d.norm(dim=-1).clamp(min=1e-6)
    got = _votes_for(hyp, points, vectors, 0.99)
    assert got.sum() > 50
    differ = got != (cos > 0.99)
    assert torch.all((cos[differ] - 0.99).abs() < 1e-5)  # only where float32 cannot tell
    with pytest.raises(ValueError, match="voting parameters"):
        VoteConfig(cos_threshold=0.0)
