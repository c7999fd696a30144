"""The translation stage: objects refitted by Gauss-Newton over their observations, views failing the deletion
test taken out (paper §3.1)."""

from __future__ import annotations

import numpy as np

from .config import SceneConfig
from .observations import Observations
from .translation import deletion_chi2, gauss_newton

__all__ = ["refit"]


def refit(obs: Observations, objs: np.ndarray, config: SceneConfig) -> list[tuple[int, int]]:
    """Gauss-Newton on objects ``objs (m,)`` from their current estimates; then, one per object and round, the
    worst view failing the χ²(2) deletion gate (objects in three views or more) is taken out and the object
    refitted. A failing view holding a refined centre first gets its voted centre back
    (``RefineConfig.fallback``) and is judged again. Returns the ``(object, view)`` observations taken out."""
    rejected: list[tuple[int, int]] = []
    todo = objs
    for _ in range(2 * obs.n_views):  # each view may fall back to its voted centre once, then go
        u, W, cov, valid = obs.cells(todo)
        t, H, _cost, _it, ok = gauss_newton(obs.t[todo], u, W, valid, obs.R_c_w, obs.t_c_w, obs.K, config.max_iter)
        obs.t[todo[ok]] = t[ok]
        obs.H[todo[ok]] = H[ok]
        d2 = deletion_chi2(t, H, u, W, cov, valid, obs.R_c_w, obs.t_c_w, obs.K)
        d2 = np.where(np.isnan(d2), -np.inf, d2)
        worst = np.argmax(d2, axis=1)
        fail = ok & (d2[np.arange(len(todo)), worst] > config.deletion_gate) & (valid.sum(axis=1) >= 3)
        if not fail.any():
            break
        for o, w in zip(todo[fail], worst[fail], strict=True):
            o, w = int(o), int(w)
            if config.refine.fallback and obs.uses_refined_centre(o, w):
                obs.attach(o, w, obs.det[o, w])  # back to the voted centre, then judged again
                continue
            obs.release(o, w)
            obs.rejected[o].add(w)
            rejected.append((o, w))
        todo = todo[fail]
    return rejected
