"""The camera stage: each view's pose corrected by the parts it sees, and views that disagree with the others left
out (:mod:`.cameras`, ``CameraConfig``).

Functions over an :class:`~activepose.estimate.observations.Observations` table, run by
:meth:`SceneEstimator.add_view` after the translation stage.
"""

from __future__ import annotations

import logging

import numpy as np

from activepose.geometry import se3

from .cameras import ViewCorrection, bundle_adjust, consistent_shift, found_share
from .config import SceneConfig
from .observations import Observations
from .refit import refit

__all__ = ["reference_depth", "expected_in_view", "check_views", "correct_cameras"]

_LOG = logging.getLogger(__name__)


def _supported(obs: Observations, w: int) -> np.ndarray:
    """Live objects seen in at least two views other than ``w``: their position does not rest on ``w``."""
    alive = np.flatnonzero(obs.alive)
    if len(alive) == 0:
        return alive
    seen = obs.det[alive] >= 0
    others = seen.sum(axis=1) - (seen[:, w] if w < obs.n_views else 0)
    return alive[others >= 2]


def reference_depth(obs: Observations, T_w_c: np.ndarray, K: np.ndarray, config: SceneConfig) -> float:
    """Depth (m) at which a new view's centres get the camera's share of their covariance: the median depth of the
    known parts in front of it, else the workspace's centre, else ``CameraConfig.depth_m``."""
    T_c_w = se3.inv_T(T_w_c)
    alive = np.flatnonzero(obs.alive)
    if len(alive):
        z = obs.t[alive] @ T_c_w[2, :3] + T_c_w[2, 3]
        z = z[z > 1e-3]
        if len(z):
            return float(np.median(z))
    ws = config.association.workspace
    if ws is not None:
        z = float(np.mean(np.asarray(ws, float), axis=0) @ T_c_w[2, :3] + T_c_w[2, 3])
        if z > 1e-3:
            return z
    return config.camera.depth_m


def expected_in_view(obs: Observations, w: int) -> tuple[np.ndarray, np.ndarray]:
    """``(expected, found)`` object ids: the objects seen in two other views that project into view ``w``, in front
    of it; those of them that hold a detection of ``w``."""
    objs = _supported(obs, w)
    if len(objs) == 0:
        return objs, objs
    z, uv = obs.project(objs)
    size = 2.0 * obs.K[w, :2, 2] + 1.0
    inside = (z[:, w] > 1e-6) & np.all((uv[:, w] >= 0) & (uv[:, w] <= size - 1), axis=-1)
    exp = objs[inside]
    return exp, exp[obs.det[exp, w] >= 0]


def check_views(obs: Observations, config: SceneConfig, found: dict[int, float], diameter: float) -> list[int]:
    """Leave out every view in which fewer than ``CameraConfig.min_found`` of the parts known from the others are
    found where they project and one image shift would explain many more (:func:`consistent_shift`: twice as
    many, four or more, half of those it could, well above chance): its pose is wrong, or the bin moved. Objects
    left with fewer than two views are dissolved and the rest refitted. ``found`` (view -> share) is updated.
    Returns the views left out now.

    The shift test keeps a view where parts are missing for other reasons (a dense pile hiding them, a part the
    networks do not know) from being taken for one whose pose is wrong: there the parts are missing, not moved."""
    cam = config.camera
    out = []
    for w in range(obs.n_views):
        if obs.left_out[w]:
            continue
        exp, got = expected_in_view(obs, w)
        found[w] = share = found_share(len(got), len(exp), len(obs.meas[w]), cam.min_expected)
        if not (np.isfinite(share) and share < cam.min_found):
            continue
        z, uv = obs.project(exp)
        radius = 0.15 * diameter * obs.K[w, 0, 0] / float(np.median(z[:, w]))  # px, at the parts' depth
        shift, moved, still, chance = consistent_shift(uv[:, w], obs.meas[w].u, radius)
        # well above what any shift explains in a crowded pile by chance, and half of what could be found
        need = max(4, 2 * still, 2 * chance + 2, 0.5 * min(len(exp), len(obs.meas[w])))
        if np.linalg.norm(shift) > 2 * radius and moved >= need:
            out.append(w)
    for w in out:
        touched = obs.leave_out(w)
        few = [o for o in touched if (obs.det[o] >= 0).sum() < 2]
        for o in few:
            obs.dissolve(o)
        rest = np.array([o for o in touched if obs.alive[o]], dtype=int)
        if len(rest):
            refit(obs, rest, config)
    return out


_HELD = 1e-9
"""σ (m and rad) that holds a correction at the stated pose: the stated poses' model in :func:`correct_cameras`."""


def _held_evidence(q_w, u, W, valid, T_c_w, K) -> float:
    """Log evidence of the cameras as stated (``T_c_w (V, 4, 4)``), the points refitted: ``-½`` their robust cost."""
    return bundle_adjust(q_w, u, W, valid, T_c_w[:, :3, :3], T_c_w[:, :3, 3], K, (_HELD, _HELD)).log_evidence


def correct_cameras(obs: Observations, config: SceneConfig, corrections: dict[int, tuple[ViewCorrection, int]]
                    ) -> tuple[list[int], list[str]]:
    """Correct the stated poses of the views in use together with the positions of the parts seen in two of them
    or more (:func:`~activepose.estimate.cameras.bundle_adjust`, ``CameraConfig``'s priors), then refit the parts
    with the views' own tests. ``corrections`` (view -> (correction, parts)) is updated.

    Returns the views left out (own correction beyond ``CameraConfig.gate``) and notes for the user (errors that
    do not behave as stated: then nothing is corrected, or nothing left out)."""
    cam = config.camera
    views = np.flatnonzero(~obs.left_out)
    seen = (obs.det[:, views] >= 0).sum(axis=1)
    # Parts seen in three views or more: a wrong pairing of identical parts fits two views exactly wherever the
    # cameras are, and in a dense pile such ghosts pull a shared correction to millimetres from exact poses.
    objs = np.flatnonzero(obs.alive & (seen >= 3))
    if len(objs) < cam.min_parts:
        objs = np.flatnonzero(obs.alive & (seen >= 2))
    if len(objs) < cam.min_parts or len(views) < 2:
        return [], []
    valid = obs.det[np.ix_(objs, views)] >= 0
    W = np.zeros(valid.shape + (2, 2))
    for j, w in enumerate(views):
        W[:, j] = obs.own_information(objs, int(w))
    W[~valid] = np.eye(2)
    T_c_w = se3.inv_T(obs.T_w_c_stated[views])
    shared = cam.shared_sigma if min(cam.shared_sigma) > 0 else (0.0, 0.0)
    own = cam.own_sigma if min(cam.own_sigma) > 0 else (0.0, 0.0)
    if max(shared) == 0 and max(own) == 0:
        return [], []

    def adjust(scale):
        return bundle_adjust(obs.t[objs], obs.u[np.ix_(objs, views)], W, valid, T_c_w[:, :3, :3], T_c_w[:, :3, 3],
                             obs.K[views], (scale * shared[0], scale * shared[1]), own)

    ad = adjust(1.0)
    # A shared correction beyond its σ's expectation (χ²(6) mean 6) may mean a calibration worse than stated: the
    # user is told when the evidence clearly prefers a doubled σ (a Bayes factor over e²). The correction keeps the
    # stated σ: biases the cameras do not cause (transparent parts' centres, shifted alike in each view) prefer the
    # doubled σ too, and fitting them moves every part of such a bin by millimetres.
    wide = adjust(2.0) if ad.shared is not None and ad.shared.mahalanobis2 > 6.0 else None
    best = max(ad.log_evidence, wide.log_evidence if wide is not None else -np.inf)
    # The stated poses as a model of their own: the cameras are corrected only where a correction's Laplace
    # evidence beats theirs (it pays for the freedom it takes); with exact poses a correction fits the centres' noise.
    held = _held_evidence(obs.t[objs], obs.u[np.ix_(objs, views)], W, valid, T_c_w, obs.K[views])
    _LOG.debug("cameras: log evidence %.1f corrected (shared χ² %.1f), %.1f at best, %.1f as stated",
               ad.log_evidence, ad.shared.mahalanobis2 if ad.shared is not None else float("nan"), best, held)
    if held >= best:
        moved = [int(w) for w in views if not np.allclose(obs.T_w_c[w], obs.T_w_c_stated[w], rtol=0, atol=1e-12)]
        for w in moved:  # an earlier update's correction, no longer preferred
            obs.set_camera(w, se3.inv_T(obs.T_w_c_stated[w]))
        alive = np.flatnonzero(obs.alive & ((obs.det >= 0).sum(axis=1) >= 2)) if moved else []
        if len(alive):
            refit(obs, alive, config)
        return [], []
    notes_wide = ["the hand-eye calibration's error looks larger than stated (about twice its σ): state it "
                  "(--camera-sigma MM,DEG)"] if wide is not None and wide.log_evidence > ad.log_evidence + 2.0 else []
    parts = valid.sum(axis=0)
    judged = [j for j in range(len(views)) if parts[j] >= cam.min_parts]
    beyond = [j for j in judged if max(own) > 0 and ad.views[j].mahalanobis2 > cam.gate]
    notes = list(notes_wide)
    if ad.shared is not None and ad.shared.mahalanobis2 > cam.gate:
        # Larger than stated: a shared error still explains every view if their own corrections stay small;
        # errors of each view on its own do not, and a shared correction fitted to them is wrong.
        if max(own) == 0 or len(beyond) > len(judged) / 4:
            return [], [f"the camera poses' errors do not look like a hand-eye calibration's of the stated accuracy "
                        f"(χ² {ad.shared.mahalanobis2:.0f} > {cam.gate:.0f}); they are not corrected: if each view "
                        "errs on its own, set CameraConfig.view_sigma_mm / view_sigma_deg"]
        notes.append(f"the hand-eye calibration's error looks larger than stated (χ² {ad.shared.mahalanobis2:.0f} > "
                     f"{cam.gate:.0f}): state it (--camera-sigma MM,DEG)")
    if len(beyond) > len(views) / 4:
        notes.append(f"{len(beyond)} of {len(views)} views need corrections beyond their stated accuracy: "
                     "CameraConfig.view_sigma_mm / view_sigma_deg look too small")
        beyond = []
    out = [int(views[j]) for j in beyond]
    for j, w in enumerate(views):
        corrections[int(w)] = (ad.views[j], int(parts[j]))
        if j not in beyond:
            obs.set_camera(int(w), se3.make_T(ad.views[j].R, ad.views[j].rho) @ T_c_w[j])
    obs.t[objs] = ad.q_w
    for w in out:
        for o in obs.leave_out(w):
            if (obs.det[o] >= 0).sum() < 2:
                obs.dissolve(o)
    alive = np.flatnonzero(obs.alive & ((obs.det >= 0).sum(axis=1) >= 2))
    if len(alive):
        refit(obs, alive, config)
    return out, notes
