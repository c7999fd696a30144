"""Orientation hypotheses of a part from a full-image edge map: canonical re-crop (:mod:`.roi`), LINE-2D
matching (:class:`~activepose.match.TemplateBank`), viewing-ray correction, then chamfer refinement and
re-ranking at image resolution (:mod:`.refine`)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .hypothesis import Match
from .refine import RerankParams
from .refine import rerank as rerank_matches
from .roi import _ray_rotation, canonical_side, check_translation, crop_edge_roi

__all__ = ["estimate_orientation"]


_DEFAULT_RERANK = object()


def estimate_orientation(edge_map: np.ndarray, t_c_o: np.ndarray, K: np.ndarray, bank, top_k: int = 5,
                         ray_correction: bool = True, warp: str = "homography", params=None,
                         rerank=_DEFAULT_RERANK, near=None) -> list:
    """Orientation hypotheses of the part at ``t_c_o`` from a full-image edge map (DESIGN §5).

    Canonical re-crop, :meth:`TemplateBank.match`, then ``R_c_o = R_ray · R_template``.

    Args:
        edge_map: ``(H, W)`` edge map (bool or float in [0, 1]), e.g. MEC-Net's for this part.
        t_c_o: ``(3,)`` translation estimate (m).
        K: ``(3, 3)`` intrinsics of the image.
        bank: a :class:`~activepose.match.TemplateBank`.
        ray_correction: apply ``R_ray`` (False only to measure what it is worth).
        params: :class:`~activepose.match.MatchParams` of the LINE-2D stage (None: the bank's).
        rerank: :class:`~activepose.match.refine.RerankParams` of the chamfer refinement and
            re-ranking of the top LINE-2D hypotheses at image resolution (default: its defaults;
            LINE-2D's own ``refine_deg`` is then turned off); None returns LINE-2D's own ranking.
        near: ``(R_c_o (k, 3, 3), max_deg)``: search only the templates within ``max_deg`` of these orientations
            (camera frame; :meth:`TemplateBank.near` after the viewing-ray correction), e.g. an object's
            hypotheses from earlier views; ``None``: the whole bank.

    Returns:
        ``Match`` items, best first, unpacking as ``(R_c_o, score)``; each also has ``offset_px``
        ``(2,)``, the image-pixel shift of the part's centre that matched best, and ``R_template``.
        ``[]`` when the RoI has no usable edges (logged).
    """
    if rerank is _DEFAULT_RERANK:
        rerank = RerankParams()
    t = check_translation(t_c_o)
    roi = crop_edge_roi(edge_map, t, K, bank.z_r, bank.roi_size, bank.focal, warp)
    if rerank:
        # The chamfer stage refines each hypothesis itself; LINE-2D's score-weighted mean of neighbouring
        # templates would only move its starting points (at ~2 ms for parts with many symmetries): off.
        params = replace(params or bank.match_params, refine_deg=0.0)
    R_ray = _ray_rotation(*t.tolist()) if ray_correction else np.eye(3)
    pool = None
    if near is not None:
        R_near, max_deg = near
        pool = bank.near(R_ray.T @ np.asarray(R_near, float).reshape(-1, 3, 3), max_deg)
    matches = bank.match(roi, top_k=max(top_k, rerank.candidates) if rerank else top_k, params=params, pool=pool)
    if not matches:
        return []
    step = canonical_side(t, K, bank.z_r, bank.roi_size, bank.focal) / bank.roi_size
    out = []
    for m in matches:
        out.append(Match(R_ray @ m.R_c_o, m.score, m.offset, m.template, R_template=m.R_c_o,
                         offset_px=m.offset * step, **{k: v for k, v in vars(m).items()
                                                       if k not in ("R_c_o", "score", "offset", "template")}))
    if rerank:
        return rerank_matches(edge_map, t, K, bank, out, rerank, top_k=top_k)
    return out[:top_k]
