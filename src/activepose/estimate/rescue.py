"""The rescue of a badly fitting pose (:class:`~activepose.estimate.RescueConfig`): the pose refiner started again
from other translations, with orientations measured anew at each start, the best fit kept.

A translation 15–35 mm off (a crop re-cut in the wrong place, a voted centre 10–20 px off) gives wrong orientations,
and the refiner, started there, stays in that basin. The first round starts from the object's centres refitted
without the views that may pull them (:func:`view_starts`) or, where there are none, from offsets about the fit;
the second round from offsets about the best start when it fit better.
"""

from __future__ import annotations

import itertools
import logging

import numpy as np

from .alignment import MISS, AlignedPose, PoseAlignment, cached
from .measurer import call_each
from .observations import Observations
from .orientation import Component
from .translation import gauss_newton

__all__ = ["view_starts", "PoseRescue"]

_LOG = logging.getLogger(__name__)


def view_starts(obs: Observations, o: int, max_iter: int) -> list[np.ndarray]:
    """Vote points ``(3,)`` for object ``o``: its centres refitted without one view (3 or more views), without two
    (4 or 5 views) and on the voted centres alone (with their own covariances), each further than 2 mm from the fit
    and from the others."""
    views = obs.views_of(o)
    u, W, _cov, valid = obs.cells(np.array([o]))
    drops = [(w,) for w in views] if len(views) >= 3 else []
    if 4 <= len(views) <= 5:
        drops += list(itertools.combinations(views, 2))
    cases = []  # (u, W, valid) of each refit, all fitted in one batched call
    for d in drops:
        v = valid.copy()
        v[0, list(d)] = False
        cases.append((u, W, v))
    voted = np.array([obs.meas[w].u[obs.det[o, w]] for w in views])
    if not np.array_equal(voted, u[0, views]):
        uv, Wv = u.copy(), W.copy()
        uv[0, views] = voted
        Wv[0, views] = np.linalg.inv(np.array([obs.meas[w].cov_u[obs.det[o, w]] for w in views]))
        cases.append((uv, Wv, valid))
    if not cases:
        return []
    u_all, W_all, valid_all = (np.concatenate(x) for x in zip(*cases, strict=True))
    t, _H, _cost, _it, ok = gauss_newton(np.repeat(obs.t[o][None], len(cases), axis=0), u_all, W_all, valid_all,
                                         obs.R_c_w, obs.t_c_w, obs.K, max_iter)
    starts: list[np.ndarray] = []
    for q in t[ok]:
        if np.linalg.norm(q - obs.t[o]) > 2e-3 and all(np.linalg.norm(q - p) > 2e-3 for p in starts):
            starts.append(q)
    return starts


class PoseRescue:
    """Rescued poses over a :class:`PoseAlignment`, cached per object like it."""

    def __init__(self, alignment: PoseAlignment):
        self.alignment = alignment
        self.cache: dict[int, tuple] = {}  # object -> (key, AlignedPose or None)

    def pose(self, o: int, comps: tuple[Component, ...], first: AlignedPose | None) -> AlignedPose | None:
        """``first`` (the refiner's pose of object ``o``), or a pose refined from another start that fits better by
        ``RescueConfig.margin``."""
        al = self.alignment
        obs, config, center_o = al.obs, al.config, al.center_o
        inputs = al.inputs(o, comps)
        if inputs is None or first is None:
            return first
        if (hit := cached(self.cache, o, inputs.key)) is not MISS:
            return hit
        best = first
        limit = (1.0 - config.rescue.margin) * first.cost  # what a start's pose must beat to replace the first
        try:
            maps = al.edge_views(inputs.views)
            # each start is matched as the one point it is (a zero covariance): the starts do the searching
            cov = np.zeros((3, 3))

            def offsets(fractions):
                return [s * m * al.diameter * e for m in fractions for e in np.eye(3) for s in (-1, 1)]

            steps = offsets(config.rescue.offsets)
            center = obs.t[o].copy()

            def from_start(start):  # the starts are independent of each other, so call_each may run them at once
                found = al.orientations_at(inputs.views, start, cov)
                return al.align_from(np.concatenate([inputs.hypotheses, *found]), start, maps, start)

            starts = view_starts(obs, o, config.max_iter) if config.rescue.view_starts else []
            if starts:
                starts += [center + dt for dt in offsets(config.rescue.first_offsets)]
            for _ in range(2):
                improved = None
                starts = starts or [center + dt for dt in steps]
                for res, err in call_each(from_start, starts, config.callback_threads):
                    if err is not None:
                        raise err
                    if res is not None and res.cost < min(best.cost, limit):
                        best, improved = res, res.t_w_o + res.R_w_o @ center_o
                if improved is None:
                    break
                center, starts = improved, []
        except Exception as exc:
            _LOG.warning("object %d: rescue refinement failed, its first refinement is kept: %s", o, exc)
        self.cache[o] = (inputs.key, best)
        return best
