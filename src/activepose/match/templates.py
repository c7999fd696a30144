"""LINE-2D template bank of one part at the canonical distance z_r, its files, and its matcher.

The templates are rendered by :func:`activepose.match.build.render_templates` (views, features, dense
edge points, in-plane rolls). Matching screens, then scores. Every template is screened with its first
``screen_features`` features (well spread: farthest-point order) against a widely spread query (T = 9,
which also absorbs a few pixels of translation error); the best ``candidates`` are then scored with all
their features at the finer spread over a window of shifts. ``exhaustive=True`` scores every template in
full instead (plain LINE-2D). A coarse-to-fine rotation hierarchy is not used: a 15° roll moves the RoI's
rim by 13 px, more than a coarse spread forgives. Each of the top-k (more than ``nms_deg`` apart) is then
refined to the score-weighted mean of the scored templates within ``refine_deg`` of it, an estimate
between the grid points (~8.6° × 10°).

Files: ``np.savez_compressed`` with the arrays and a JSON header (format version, model hash, build
parameters); :meth:`TemplateBank.cached` keys them by model hash + parameters under
``cache_dir("templates")`` and rebuilds stale or unreadable files.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from activepose.errors import InputError

from ..geometry import so3
from ..geometry.camera import intrinsics
from . import line2d
from .build import TemplateConfig, render_templates
from .hypothesis import Match

__all__ = ["MatchParams", "TemplateBank", "StaleTemplateBank", "FORMAT_VERSION", "DEFAULT_Z_R", "DEFAULT_ROI_SIZE"]

log = logging.getLogger(__name__)

FORMAT_VERSION = 3
"""Bumped whenever the file layout or the meaning of a stored array changes (3: dense edge regions
outlined, ``meta["dense_fraction"]``)."""
DEFAULT_Z_R = 0.6
"""Canonical distance (m): mid-range of the bin cameras (0.4-0.8 m), so the templates' perspective is
close to the queries' (the RoI scale is set by ``TemplateConfig.fill``)."""
DEFAULT_ROI_SIZE = 128
"""Canonical RoI side l_r (px): more template detail than 96 or 64 on 640×480 views."""
_DEFAULT_CONFIG = TemplateConfig()


class StaleTemplateBank(InputError):
    """A template file that does not belong to the requested model/parameters or this code version."""


@dataclass(frozen=True)
class MatchParams:
    """How a query RoI is matched (not stored with the bank)."""

    screen_spread: int = 9
    """T of the screening pass over every template: wide, so that it also absorbs a few pixels of
    translation error without searching shifts."""
    screen_features: int = 32
    """Features per template in the screening pass (the first ones, which are well spread)."""
    screen_radius: int = 0
    """Shifts searched by the screening pass (px in the RoI; 0: the RoI centre only)."""
    screen_step: int = 4
    """Step of the screening pass's shift grid (px)."""
    candidates: int = 256
    """Templates kept by the screening pass and scored in full."""
    spread: int = 5
    """T of the full scoring: query orientations spread over T × T px."""
    search_radius: int = 4
    """Shifts searched by the full scoring around the screening pass's best shift (px)."""
    search_step: int = 2
    """Step of that shift grid (px)."""
    nms_deg: float = 10.0
    """Top-k results are more than this far apart (symmetry-aware), so they are distinct hypotheses; templates
    exactly this far apart (in-plane neighbours at a 10° step) count as one."""
    refine_deg: float = 16.0
    """Each result is refined to the score-weighted mean of the scored templates within this angle
    (symmetry-aware) of it: an estimate between grid points. 0 turns refinement off."""
    refine_temperature: float = 0.02
    """Weights ``exp((s - s_best) / temperature)``: how fast a lower score loses its say."""
    min_edge_pixels: int = 20
    """Queries with fewer oriented edge pixels return no match."""
    exhaustive: bool = False
    """Score every template in full (plain LINE-2D) instead of screening first."""
    backend: str = "numba"
    """``numba`` (fast path) or ``reference`` (plain numpy) scoring."""

    def __post_init__(self):
        if self.backend not in ("numba", "reference"):
            raise InputError(f"backend must be 'numba' or 'reference', got {self.backend!r}")
        if self.candidates < 1:
            raise InputError(f"candidates must be >= 1, got {self.candidates}")


def _nms_cosine(nms_deg: float) -> float:
    """The symmetric cosine above which NMS suppresses: templates exactly ``nms_deg`` apart (neighbours on a grid of
    that step) are suppressed whatever the last bit of their products says."""
    return float(np.cos(np.radians(nms_deg))) - 1e-9


def _nms_kernel():
    """The compiled NMS (:func:`~activepose.match._compiled.nms_symmetric`), or None without numba."""
    try:
        from . import _compiled
    except ImportError:  # pragma: no cover
        return None
    return _compiled.nms_symmetric


class TemplateBank:
    """Templates of one part at the canonical distance, with the LINE-2D matcher (screen, then score).

    Build with :meth:`build` (or :meth:`cached`), read with :meth:`load`. Arrays (N templates,
    F = ``n_features`` slots, V kept views):

    * ``R_c_o (N, 3, 3)``: template orientation (object at ``[0, 0, z_r]``);
    * ``offsets (N, F, 2) int16``: feature pixel (x, y) in the RoI (column, row from the top-left
      pixel); the object origin projects on the RoI centre ``((l_r - 1) / 2, (l_r - 1) / 2)``;
    * ``labels (N, F) uint8``: orientation bin 0..7; ``n_valid (N,)``: slots ``:n_valid`` are used;
    * ``source (N, F) uint8``: index of each feature in its view's list, so that
      ``points_o[view[n], source[n, f]]`` is the feature's 3D point (object frame, m);
    * ``view (N,)``, ``inplane (N,)``: view and roll index; ``view_dirs (V, 3)``;
    * ``points_o (V, F, 3) float32``; ``symmetries (S, 3, 3)`` of the part;
    * ``edge_points_o``, ``edge_tangents_o (V, P, 3) float32``, ``n_edge (V,)``: per view, ``n_edge``
      dense edge points (for the chamfer re-ranking) and unit edge tangents (kept in the file format, unused by the
      matcher) in the object frame;
    * ``distance (N,)``: the distance (m) each template was rendered at (``z_r``; differs only in
      the multi-scale bank).
    """

    def __init__(self, arrays: dict[str, np.ndarray], meta: dict, match_params: MatchParams = MatchParams()):
        self.meta = meta
        self._runs: dict = {}  # _grid_runs per map size, grid, shift and feature count
        self.R_c_o = np.asarray(arrays["R_c_o"], dtype=np.float64)
        self.offsets = np.ascontiguousarray(arrays["offsets"], dtype=np.int16)
        self.labels = np.ascontiguousarray(arrays["labels"], dtype=np.uint8)
        self.n_valid = np.ascontiguousarray(arrays["n_valid"], dtype=np.int32)
        self.source = np.asarray(arrays["source"], dtype=np.uint8)
        self.view = np.asarray(arrays["view"], dtype=np.int32)
        self.inplane = np.asarray(arrays["inplane"], dtype=np.int32)
        self.view_dirs = np.asarray(arrays["view_dirs"], dtype=np.float64)
        self.points_o = np.asarray(arrays["points_o"], dtype=np.float32)
        self.symmetries = np.asarray(arrays["symmetries"], dtype=np.float64)
        self.edge_points_o = np.asarray(arrays["edge_points_o"], dtype=np.float32)
        self.edge_tangents_o = np.asarray(arrays["edge_tangents_o"], dtype=np.float32)
        self.n_edge = np.asarray(arrays["n_edge"], dtype=np.int32)
        N, F = self.labels.shape
        self.distance = np.asarray(arrays.get("distance", np.full(N, float(meta["z_r"]))), dtype=np.float64)
        self.match_params = match_params
        if (self.R_c_o.shape != (N, 3, 3) or self.offsets.shape != (N, F, 2) or self.n_valid.shape != (N,)
                or self.source.shape != (N, F) or self.view.shape != (N,) or self.distance.shape != (N,)
                or self.edge_points_o.shape[0] != len(self.view_dirs) or self.n_edge.shape != (len(self.view_dirs),)
                or self.edge_tangents_o.shape != self.edge_points_o.shape):
            raise InputError("template bank arrays have inconsistent shapes")
        if N and (self.offsets.min() < 0 or self.offsets.max() >= self.roi_size):
            raise InputError(f"template feature offsets fall outside the {self.roi_size}² RoI")
        self._flat = line2d.flat_feature_index(self.offsets, self.labels, self.roi_size, self.roi_size)

    # ------------------------------------------------------------------ properties

    @property
    def z_r(self) -> float:
        """Canonical distance (m) of the templates."""
        return float(self.meta["z_r"])

    @property
    def dense_fraction(self) -> float:
        """Share of the templates' edge pixels that lay in dense regions (creases closer than
        ``config.dense_radius_mm``, outlined): > 0 for a part with a thread or knurling."""
        return float(self.meta.get("dense_fraction", 0.0))

    @property
    def roi_size(self) -> int:
        """RoI side l_r (px)."""
        return int(self.meta["roi_size"])

    @property
    def focal(self) -> float:
        """Template focal length (px)."""
        return float(self.meta["focal"])

    @property
    def K(self) -> np.ndarray:
        """``(3, 3)`` intrinsics of the template RoI (principal point at its centre)."""
        c = (self.roi_size - 1) / 2.0
        return intrinsics(self.focal, self.focal, c, c)

    @property
    def model_hash(self) -> str:
        return str(self.meta["model_hash"])

    def __len__(self) -> int:
        return len(self.R_c_o)

    def __repr__(self) -> str:
        return (f"TemplateBank({self.meta.get('model_name')!r}, {len(self)} templates, {len(self.view_dirs)} views, "
                f"z_r={self.z_r:.3f} m, roi={self.roi_size}, focal={self.focal:.1f} px)")

    def features(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Template ``n``'s features: offsets ``(F, 2)`` int (RoI px), labels ``(F,)``, 3D points ``(F, 3)`` m."""
        F = int(self.n_valid[n])
        pts = self.points_o[self.view[n], self.source[n, :F]]
        return self.offsets[n, :F].astype(np.int64), self.labels[n, :F].astype(np.int64), pts.astype(np.float64)

    # ------------------------------------------------------------------ building

    @staticmethod
    def cache_key(model, z_r: float, roi_size: int, config: TemplateConfig) -> str:
        """sha1 of everything the bank depends on: code format, model hash and parameters."""
        blob = json.dumps({"format": FORMAT_VERSION, "model_hash": model.model_hash, "z_r": round(float(z_r), 9),
                           "roi_size": int(roi_size), "config": config.key_dict()}, sort_keys=True, default=str)
        return hashlib.sha1(blob.encode()).hexdigest()

    @classmethod
    def build(cls, model, z_r: float = DEFAULT_Z_R, roi_size: int = DEFAULT_ROI_SIZE,
              config: TemplateConfig = _DEFAULT_CONFIG,
              progress: bool = False) -> TemplateBank:
        """Render the templates of ``model`` at ``t = [0, 0, z_r]`` (m) into ``roi_size²`` RoIs."""
        z_r, roi_size = float(z_r), int(roi_size)
        t0 = time.perf_counter()
        arrays, facts = render_templates(model, z_r, roi_size, config, progress)
        meta = {
            "format": FORMAT_VERSION, "model_hash": model.model_hash, "model_name": model.name,
            "z_r": z_r, "roi_size": roi_size, "focal": facts["focal"], "config": config.key_dict(),
            "cache_key": cls.cache_key(model, z_r, roi_size, config), "diameter": float(model.diameter),
            "n_views_kept": facts["n_views_kept"], "build_s": time.perf_counter() - t0, "render_s": facts["render_s"],
            "dense_fraction": facts["dense_fraction"],
        }
        bank = cls(arrays, meta)
        log.info("built %r in %.1f s (%d renders)", bank, meta["build_s"], meta["n_views_kept"])
        return bank

    # ------------------------------------------------------------------ files

    def _arrays(self) -> dict[str, np.ndarray]:
        return {"R_c_o": self.R_c_o, "offsets": self.offsets, "labels": self.labels, "n_valid": self.n_valid,
                "source": self.source, "view": self.view, "inplane": self.inplane, "view_dirs": self.view_dirs,
                "points_o": self.points_o, "symmetries": self.symmetries, "distance": self.distance,
                "edge_points_o": self.edge_points_o, "edge_tangents_o": self.edge_tangents_o, "n_edge": self.n_edge}

    def save(self, path: str | os.PathLike) -> Path:
        """Write a compressed ``.npz`` atomically (a reader never sees half a file)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        np.savez_compressed(buf, meta=np.array(json.dumps(self.meta)), **self._arrays())
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
        tmp.write_bytes(buf.getvalue())
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, model=None, expect_key: str | None = None) -> TemplateBank:
        """Read a bank written by :meth:`save`.

        Raises:
            FileNotFoundError: no such file.
            StaleTemplateBank: unreadable, written by another format version, built for another
                model (``model`` given: its ``model_hash`` must match) or other parameters
                (``expect_key`` given).
        """
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no template bank file")
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                arrays = {k: z[k] for k in z.files if k != "meta"}
        except Exception as e:  # zip, pickle or JSON damage all mean the same to the caller
            raise StaleTemplateBank(f"{path}: not a readable template bank ({type(e).__name__}: {e})") from e
        if meta.get("format") != FORMAT_VERSION:
            raise StaleTemplateBank(f"{path}: template format {meta.get('format')} but this code reads "
                                    f"{FORMAT_VERSION}; rebuild it (activepose templates ...)")
        if model is not None and meta.get("model_hash") != model.model_hash:
            raise StaleTemplateBank(f"{path}: built for model {meta.get('model_name')!r} (hash "
                                    f"{str(meta.get('model_hash'))[:12]}), not {model.name!r} (hash "
                                    f"{model.model_hash[:12]}); the mesh or its symmetries changed: rebuild it")
        if expect_key is not None and meta.get("cache_key") != expect_key:
            raise StaleTemplateBank(f"{path}: built with other parameters (key {str(meta.get('cache_key'))[:12]}, "
                                    f"expected {expect_key[:12]}); rebuild it")
        try:
            return cls(arrays, meta)
        except (KeyError, ValueError) as e:
            raise StaleTemplateBank(f"{path}: damaged template bank ({e})") from e

    @classmethod
    def cache_path(cls, model, z_r: float = DEFAULT_Z_R, roi_size: int = DEFAULT_ROI_SIZE,
                   config: TemplateConfig = _DEFAULT_CONFIG,
                   cache: str | os.PathLike | None = None) -> Path:
        from ..cache import cache_dir

        folder = Path(cache) if cache is not None else cache_dir("templates")
        safe = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in model.name)
        return folder / f"{safe}-{cls.cache_key(model, z_r, roi_size, config)[:16]}.npz"

    @classmethod
    def cached(cls, model, z_r: float = DEFAULT_Z_R, roi_size: int = DEFAULT_ROI_SIZE,
               config: TemplateConfig = _DEFAULT_CONFIG,
               cache: str | os.PathLike | None = None, progress: bool = False) -> TemplateBank:
        """The bank from the on-disk cache, built (and saved) when missing, stale or unreadable."""
        path = cls.cache_path(model, z_r, roi_size, config, cache)
        key = cls.cache_key(model, z_r, roi_size, config)
        if path.exists():
            try:
                return cls.load(path, model=model, expect_key=key)
            except StaleTemplateBank as e:
                log.warning("%s; rebuilding", e)
        bank = cls.build(model, z_r, roi_size, config, progress=progress)
        bank.save(path)
        return bank

    # ------------------------------------------------------------------ matching

    def _check_roi(self, edge_roi: np.ndarray) -> np.ndarray:
        edge_roi = np.asarray(edge_roi)
        if edge_roi.shape != (self.roi_size, self.roi_size):
            raise InputError(f"edge_roi must be ({self.roi_size}, {self.roi_size}) at the canonical scale, got "
                             f"{edge_roi.shape}; use estimate_orientation() for a full image")
        return edge_roi

    def responses(self, edge_roi: np.ndarray, params: MatchParams | None = None):
        """Full and screening response maps ``(8, l_r, l_r)`` of a query, and its count of oriented pixels."""
        p = params or self.match_params
        labels, _, _ = line2d.edge_orientations(edge_roi, self.line2d_params)
        n = int(np.count_nonzero(labels >= 0))
        full = line2d.spread_responses(labels, p.spread)
        screen = full if p.exhaustive else line2d.spread_responses(labels, p.screen_spread)
        return full, screen, n

    @property
    def line2d_params(self) -> line2d.Line2DParams:
        return line2d.Line2DParams(**self.meta["config"]["line2d"])

    def match(self, edge_roi: np.ndarray, top_k: int = 5, params: MatchParams | None = None,
              pool: np.ndarray | None = None) -> list[Match]:
        """Best ``top_k`` templates for an edge RoI already at canonical scale, best first.

        Args:
            edge_roi: ``(l_r, l_r)`` edge map (bool or float in [0, 1]); the object's projected
                centre near the RoI centre.

            pool: ``(M,)`` indices of the templates to search (default: every one), e.g. :meth:`near`'s.

        Returns:
            ``Match`` items (unpack as ``(R_c_o, score)``), more than ``nms_deg`` apart; ``[]`` when
            the RoI holds fewer than ``min_edge_pixels`` oriented edge pixels (logged).
        """
        p = params or self.match_params
        edge_roi = self._check_roi(edge_roi)
        full, screen, n_px = self.responses(edge_roi, p)
        return self.match_responses(full, screen, n_px, top_k, p, pool=pool)

    def match_responses(self, full: np.ndarray, screen: np.ndarray, n_px: int, top_k: int = 5,
                        params: MatchParams | None = None, shift=(0, 0), pool: np.ndarray | None = None) -> list[Match]:
        """:meth:`match` on precomputed response maps; ``shift`` (dx, dy) places the bank's RoI inside
        larger maps (the position there of the RoI's top-left pixel); ``pool``: the templates to search."""
        p = params or self.match_params
        if n_px < p.min_edge_pixels:
            log.info("no match: the edge RoI has %d oriented edge pixels (< %d)", n_px, p.min_edge_pixels)
            return []
        score = line2d.score_templates if p.backend == "numba" else line2d.score_templates_reference
        shift = np.asarray(shift, dtype=np.int64)
        win = line2d.window_offsets(p.search_radius, p.search_step)
        pool = np.arange(len(self)) if pool is None else np.unique(np.asarray(pool, np.int64))
        if len(pool) == 0:
            return []
        if p.exhaustive:
            idx = pool
            base = np.broadcast_to(shift, (len(idx), 2))
        else:
            whole = len(pool) == len(self)
            if p.screen_radius == 0 and whole and screen.shape[1:] == (self.roi_size, self.roi_size) \
                    and not shift.any():
                best = line2d.screen_templates(screen, self._flat, self.n_valid, p.screen_features, p.backend,
                                               validate=False)  # checked in __init__
                swin, best_d = np.zeros((1, 2), np.int64), np.zeros(len(self), np.int64)
            else:  # shifted, inside larger maps (multi-scale) or a pool: the general kernels
                swin = line2d.window_offsets(p.screen_radius, p.screen_step)
                best_of = line2d.best_scores if p.backend == "numba" else line2d.best_scores_reference
                grid = line2d.window_grid(swin) if p.backend == "numba" and whole else None
                if grid is not None:
                    run, inside = self._grid_runs(screen.shape[1:], swin, grid, shift, p.screen_features)
                    best, best_d = line2d.best_scores_grid(screen, run, inside, self.offsets, self.labels,
                                                           self.n_valid, pool, shift, swin, p.screen_features)
                else:
                    best, best_d = best_of(screen, self.offsets, self.labels, self.n_valid, pool, shift,
                                           swin, max_features=p.screen_features)
            n_c = min(p.candidates, len(pool))
            top = np.argpartition(-best, n_c - 1)[:n_c]
            idx = pool[top]
            base = swin[best_d[top]] + shift  # the best screening shift of the candidates alone
        s = score(full, self.offsets, self.labels, self.n_valid, idx, base, win)
        best_d = np.argmax(s, axis=1)
        best = s[np.arange(len(idx)), best_d]
        offs = base - shift + win[best_d]
        return self._top_k(idx, best, offs, top_k, p)

    def _grid_runs(self, size: tuple[int, int], window: np.ndarray, grid: tuple[int, int], shift: np.ndarray,
                   max_features: int):
        """:func:`~activepose.match.line2d.grid_runs` of this bank's templates, made once per map size, grid, shift
        and feature count (shared by the copies :meth:`with_params` makes)."""
        key = (*size, *grid, int(shift[0]), int(shift[1]), int(max_features))
        got = self._runs.get(key)
        if got is None:
            got = self._runs[key] = line2d.grid_runs(self.offsets, self.labels, self.n_valid, size[0], size[1],
                                                     window, shift, max_features)
        return got

    def near(self, R_c_o: np.ndarray, max_deg: float) -> np.ndarray:
        """Indices ``(M,)`` of the templates within ``max_deg`` of any of ``R_c_o (k, 3, 3)`` (template frame: the
        object at the RoI centre), over the part's symmetries: the pool of a search near known hypotheses."""
        R = np.asarray(R_c_o, float).reshape(-1, 3, 3)
        # tr(R_tᵀ R_h S) for every template t, hypothesis h and symmetry S: one (N, 9) @ (9, k S) product.
        Q = (R[:, None] @ np.swapaxes(self.symmetries, -1, -2)[None]).reshape(-1, 9)
        cos = (self.R_c_o.reshape(-1, 9) @ Q.T - 1.0) / 2.0
        return np.flatnonzero(cos.max(axis=1) > np.cos(np.radians(max_deg)))

    def _cos_to(self, R: np.ndarray, others: np.ndarray) -> np.ndarray:
        """``(M,)`` cosine of the symmetry-aware angle between ``R (3, 3)`` and each of ``others (M, 3, 3)``."""
        # tr(Rᵀ R' S) = <R' , R Sᵀ>_F: one (M, 9) @ (9, S) product scores every template and symmetry.
        Q = (R[None] @ np.swapaxes(self.symmetries, -1, -2)).reshape(-1, 9)
        return ((others.reshape(-1, 9) @ Q.T).max(axis=1) - 1.0) / 2.0

    def _nms_reference(self, R_ord: np.ndarray, top_k: int, nms_deg: float) -> list[int]:
        """Positions of the hypotheses ``R_ord (M, 3, 3)`` (best first) that greedy NMS keeps, best first: each
        accepted one suppresses everything after it within ``nms_deg`` (symmetry-aware; :func:`_nms_cosine`); at
        most ``top_k``."""
        chosen: list[int] = []
        cos_nms = _nms_cosine(nms_deg)
        # Suppression by each accepted hypothesis (one product each) gives the same result as testing each
        # candidate against the accepted ones (the symmetric angle is symmetric), without scanning hundreds of
        # candidates one numpy call at a time where a symmetric part's candidates collapse onto few orientations.
        suppressed = np.zeros(len(R_ord), dtype=bool)
        pos = 0
        while len(chosen) < top_k:
            free = np.flatnonzero(~suppressed[pos:])
            if len(free) == 0:
                break
            pos += int(free[0])
            chosen.append(pos)
            suppressed[pos] = True
            if nms_deg > 0:
                suppressed[pos:] |= self._cos_to(R_ord[pos], R_ord[pos:]) > cos_nms
        return chosen

    def _top_k(self, idx: np.ndarray, scores: np.ndarray, offs: np.ndarray, top_k: int, p: MatchParams) -> list[Match]:
        order = np.argsort(-scores, kind="stable")
        R_all = self.R_c_o[idx]
        kern = _nms_kernel() if p.backend == "numba" else None
        if kern is None:
            chosen = order[self._nms_reference(R_all[order], top_k, p.nms_deg)].tolist()
        else:
            pos = np.empty(max(top_k, 0), np.int64)
            n = kern(np.ascontiguousarray(R_all[order], np.float64), np.ascontiguousarray(self.symmetries, np.float64),
                     _nms_cosine(p.nms_deg), p.nms_deg > 0, int(top_k), pos)
            chosen = order[pos[:n]].tolist()
        R_out = R_all[chosen]
        if p.refine_deg > 0 and chosen:
            R_out = self._refine(R_out, R_all, scores, scores[chosen], p)
        return [Match(R_out[i], float(scores[o]), offs[o], int(idx[o]), view=int(self.view[idx[o]]),
                      distance=float(self.distance[idx[o]])) for i, o in enumerate(chosen)]

    def _refine(self, R_best: np.ndarray, R_all: np.ndarray, scores: np.ndarray, s_best: np.ndarray,
                p: MatchParams) -> np.ndarray:
        """Score-weighted means ``(k, 3, 3)`` of the scored templates near each of ``R_best (k, 3, 3)``."""
        k, S = len(R_best), len(self.symmetries)
        # tr(R_bᵀ R_m S) for every best b, scored template m and symmetry S, as one product.
        Q = (R_best[:, None] @ np.swapaxes(self.symmetries, -1, -2)[None]).reshape(k * S, 9)
        tr = (R_all.reshape(-1, 9) @ Q.T).reshape(len(R_all), k, S)
        sym = np.argmax(tr, axis=2)  # (M, k) closest symmetric copy
        cos = (np.take_along_axis(tr, sym[..., None], axis=2)[..., 0] - 1.0) / 2.0
        m_i, b_i = np.nonzero(cos > np.cos(np.radians(p.refine_deg)))
        aligned = R_all[m_i] @ self.symmetries[sym[m_i, b_i]]
        phi = so3.log(np.swapaxes(R_best[b_i], -1, -2) @ aligned)
        w = np.exp((scores[m_i] - s_best[b_i]) / p.refine_temperature)
        # Weighted mean in the tangent space at each best template (its neighbours are a few degrees off).
        num = np.zeros((k, 3))
        np.add.at(num, b_i, w[:, None] * phi)
        den = np.bincount(b_i, weights=w, minlength=k)
        return R_best @ so3.exp(num / np.maximum(den, 1e-12)[:, None])

    def with_params(self, **changes) -> TemplateBank:
        """The same bank (arrays shared) with other default :class:`MatchParams`."""
        b = object.__new__(TemplateBank)
        b.__dict__.update(self.__dict__)
        b.match_params = replace(self.match_params, **changes)
        return b
