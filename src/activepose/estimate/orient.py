"""The orientation stage: each new (object, view) observation's orientation measurement into the object's mixture.

Orientations come with the view's :class:`~activepose.estimate.Measurements` or, when it carries none, from the
view's :class:`~activepose.estimate.ViewMeasurer` at the object's current translation (the canonical re-crop needs
it). A measurer may refine the centre too (:attr:`Orientation.u`): the observation then uses it, with σ from the
part's size (:class:`~activepose.estimate.RefineConfig`), and the object's translation is refitted.
"""

from __future__ import annotations

import logging

import numpy as np

from activepose.errors import InputError
from activepose.geometry import so3

from .config import SceneConfig
from .measurer import Orientation, call_each
from .observations import Observations
from .refit import refit

__all__ = ["forget_stale_orientations", "add_orientations", "adopt_refined_centre", "local_priors"]

_LOG = logging.getLogger(__name__)


def forget_stale_orientations(obs: Observations, config: SceneConfig) -> None:
    """Measured orientations whose translation moved more than ``OrientationConfig.reorient_mm`` since: taken
    out of the mixture and marked to be asked again."""
    asked = obs.alive[:, None] & (obs.det >= 0) & obs.tried
    if obs.n_views:
        asked &= np.array([[(obs.measurers[w] is not None or bool(obs.probes[w])) and obs.meas[w].R_c_o is None
                            for w in range(obs.n_views)]])
    limit = 1e-3 * config.orientation.reorient_mm
    moved = np.linalg.norm(obs.t[:, None, :] - obs.t_asked, axis=-1) > limit
    cells = np.argwhere(asked & moved)
    if len(cells) == 0:
        return
    has = cells[:, 1] < obs.bank.n_slots
    has[has] = obs.bank.assign[cells[has, 0], cells[has, 1]] >= 0
    if has.any():
        obs.bank.remove(cells[has, 0], cells[has, 1])
    obs.tried[cells[:, 0], cells[:, 1]] = False


def add_orientations(obs: Observations, cells: np.ndarray, config: SceneConfig, refined_sigma_px: float) -> None:
    """Ask for the orientation of observation cells ``(object, view) (n, 2)`` once each and add what comes to the
    mixtures; objects given a refined centre are refitted (``refined_sigma_px``: its σ)."""
    if len(cells) == 0:
        return
    obs.tried[cells[:, 0], cells[:, 1]] = True
    obs.t_asked[cells[:, 0], cells[:, 1]] = obs.t[cells[:, 0]]
    objs, slots, Ms, scores = [], [], [], []
    refined: list[int] = []
    views = np.unique(cells[:, 1])
    who = {(int(o), int(w)): obs.measurer_of(int(w), int(obs.det[o, w]))
           for w in views if obs.meas[w].R_c_o is None for o in cells[cells[:, 1] == w, 0]}
    asks = [cell for cell, m in who.items() if m is not None]
    priors = local_priors(obs, np.unique([o for o, _ in asks]), config) if asks else {}

    def ask(cell):  # the measurers change no state the next one reads, so they may run at once
        o, w = cell
        measurer, d = who[cell]
        t_c, cov_c = obs.R_c_w[w] @ obs.t[o] + obs.t_c_w[w], obs.R_c_w[w] @ np.linalg.inv(obs.H[o]) @ obs.R_c_w[w].T
        prior = priors.get(o)
        if prior is None or not getattr(measurer, "searches_near", False):
            return measurer.orient(d, t_c, cov_c)
        R_w_o, max_deg, min_score = prior
        return measurer.orient(d, t_c, cov_c, near=(obs.R_c_w[w] @ R_w_o, max_deg, min_score))

    answers = dict(zip(asks, call_each(ask, asks, config.callback_threads), strict=True))
    for w in views:
        sel = cells[cells[:, 1] == w, 0]
        dets = obs.det[sel, w]
        meas = obs.meas[w]
        if meas.R_c_o is not None:
            objs.append(sel)
            slots.append(np.full(len(sel), w))
            Ms.append(obs.T_w_c[w, :3, :3] @ meas.R_c_o[dets])
            scores.append(np.ones(len(sel)) if meas.score is None else meas.score[dets])
            continue
        for o, d in zip(sel, dets, strict=True):
            if (int(o), int(w)) not in answers:
                continue
            got, err = answers[int(o), int(w)]
            # The measurer is the caller's code (re-crop + template matching): whatever it does
            # wrong costs this one measurement, not the update half-applied.
            try:
                if err is not None:
                    raise err
                if got is None:
                    continue
                got = Orientation(*got)
                R_c_o = so3.check_rotation(np.asarray(got.R_c_o, dtype=float), "orient().R_c_o")
                score = float(got.score)
                if R_c_o.shape != (3, 3) or not (np.isfinite(score) and score > 0):
                    raise InputError(f"need a (3, 3) rotation and a score > 0, got {R_c_o.shape} and {score}")
                if got.u is not None and adopt_refined_centre(obs, int(o), int(w), int(d), got.u, config,
                                                            refined_sigma_px):
                    refined.append(int(o))
            except Exception as exc:  # any failure of user code is logged and skipped
                _LOG.warning("view %d detection %d: orientation measurement failed, skipped: %s", w, d, exc)
                continue
            objs.append(np.array([o]))
            slots.append(np.array([w]))
            Ms.append((obs.T_w_c[w, :3, :3] @ R_c_o)[None])
            scores.append(np.array([score]))
    if objs:
        obs.bank.add(np.concatenate(objs), np.concatenate(slots), np.concatenate(Ms), np.concatenate(scores))
    if refined:
        # Views failing the deletion test now go back to the pool (for the next views' new objects).
        refit(obs, np.unique(refined), config)


def local_priors(obs: Observations, objs: np.ndarray, config: SceneConfig) -> dict[int, tuple]:
    """``object -> (R_w_o (k, 3, 3), max_deg, min_score)`` for the objects whose orientation is settled enough to
    search near it (``OrientationConfig.local_deg``): the components holding at least a tenth of the weight, and
    the score a match near them needs before the whole bank is searched instead."""
    oc = config.orientation
    if oc.local_deg is None or len(objs) == 0:
        return {}
    out = {}
    for o, comps in zip(objs, obs.bank.components_of(objs), strict=True):
        if not comps or comps[0].weight < oc.local_weight or len(comps[0].measurements) < 2:
            continue
        keep = [c for c in comps if c.weight >= 0.1]
        mean_score = comps[0].score / len(comps[0].measurements)
        out[int(o)] = (np.stack([c.R_w_o for c in keep]), oc.local_deg, oc.local_score_ratio * mean_score)
    return out


def adopt_refined_centre(obs: Observations, o: int, w: int, d: int, u_new, config: SceneConfig,
                       sigma_px: float) -> bool:
    """Use the refined centre ``u_new (2,)`` px for observation ``(o, w)`` (detection ``d``), with σ ``sigma_px``,
    if it passes ``RefineConfig.center_gate`` against the voted centre; whether it was used."""
    u_new = np.asarray(u_new, dtype=float).reshape(-1)
    if u_new.shape != (2,) or not np.all(np.isfinite(u_new)):
        return False
    m = obs.meas[w]
    e = u_new - m.u[d]
    if float(e @ np.linalg.solve(m.cov_u[d], e)) > config.refine.center_gate:
        return False
    obs.set_centre(o, w, u_new, sigma_px ** 2)
    return True
