"""View-selection policies behind one interface, and the stopping rule (paper §4.2, DESIGN §4).

* :class:`NBVPolicy`: ``argmin`` over the remaining candidates of the predicted entropy
  (``equ_IG_max``); the scene objective sums ``h_6D`` over the parts (option: one target part).
* :class:`RandomPolicy`: a uniformly random remaining candidate.
* :class:`MaxDistancePolicy`: the remaining candidate farthest from every camera position visited.

Bad input never raises in the robot's loop: an empty candidate set gives ``Choice.index = None``
with the reason; candidates that see no part (all scores equal) fall back to Max-Distance.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import numpy as np

from activepose.errors import InputError

from .information import EdgePoints, InformationConfig, SceneBelief, current_entropy, predict_entropy

__all__ = ["Decision", "Choice", "Policy", "NBVConfig", "NBVPolicy", "RandomPolicy", "MaxDistancePolicy",
           "StoppingRule", "make_policy", "scene_objective", "farthest_candidate", "POLICIES"]

_LOG = logging.getLogger(__name__)

POLICIES = ("nbv", "nbv-occlusion", "random", "max-distance", "max-angle")
"""Names accepted by :func:`make_policy` (and ``activepose active --policy``)."""


@dataclass(frozen=True)
class Decision:
    """What a policy decides from. ``N`` candidates, ``M`` parts believed, ``V`` views visited."""

    belief: SceneBelief
    """The parts' current estimate, packed."""
    candidates: np.ndarray
    """``(N, 4, 4)`` candidate camera poses ``T_w_c``."""
    K: np.ndarray
    """``(N, 3, 3)`` their intrinsics."""
    remaining: np.ndarray
    """``(R,)`` indices of the candidates not visited yet."""
    visited: np.ndarray
    """``(V, 4, 4)`` camera poses already used."""
    visib: np.ndarray | None = None
    """``(N, M)`` predicted visible fraction of each part from each candidate, or ``None``."""


@dataclass(frozen=True)
class Choice:
    """A policy's answer."""

    index: int | None
    """Candidate to acquire next; ``None`` when there is nothing to choose."""
    scores: np.ndarray
    """``(N,)`` the policy's objective per candidate (lower is better; NaN where not scored)."""
    reason: str = ""
    """Why (fallbacks and refusals say so)."""


def scene_objective(h_6d: np.ndarray, ids: np.ndarray, target: int | None = None) -> np.ndarray:
    """Summed ``h_6D (..., M)`` over the parts, or the one with object id ``target``."""
    if target is not None:
        hit = np.flatnonzero(ids == target)
        if len(hit):
            return h_6d[..., hit[0]]
        _LOG.warning("target object %d is not in the estimate; scoring the whole scene", target)
    return np.nansum(h_6d, axis=-1)


def farthest_candidate(candidates: np.ndarray, remaining: np.ndarray, visited: np.ndarray,
                       metric: str = "position") -> tuple[int, np.ndarray]:
    """Remaining candidate farthest from its nearest visited camera, and the negated distances
    ``(N,)`` (lower is better, NaN where not remaining).

    ``metric="position"``: Euclidean distance between camera centres (metres). ``"angle"``: angle
    between optical axes (rad), i.e. the farthest *viewing direction*, whatever the distance.
    """
    if metric not in ("position", "angle"):
        raise InputError(f"metric must be 'position' or 'angle', got {metric!r}")
    scores = np.full(len(candidates), np.nan)
    if len(visited) == 0:
        d = np.zeros(len(remaining))
    elif metric == "position":
        d = np.linalg.norm(candidates[remaining, None, :3, 3] - visited[None, :, :3, 3], axis=-1).min(axis=1)
    else:
        cos = np.einsum("ri,vi->rv", candidates[remaining, :3, 2], visited[:, :3, 2])
        d = np.arccos(np.clip(cos, -1.0, 1.0)).min(axis=1)
    scores[remaining] = -d
    return int(remaining[int(np.argmax(d))]), scores


class Policy:
    """Interface: ``choose(decision) -> Choice``; ``needs_visibility`` asks the session for ``visib``."""

    name = "policy"
    needs_visibility = False

    def choose(self, decision: Decision) -> Choice:  # pragma: no cover - interface
        raise NotImplementedError

    def _empty(self, decision: Decision) -> Choice | None:
        if len(decision.remaining) == 0:
            _LOG.warning("%s: the candidate set is empty; nothing to choose", self.name)
            return Choice(None, np.full(len(decision.candidates), np.nan), "no candidate left")
        return None


class RandomPolicy(Policy):
    """A uniformly random remaining candidate (the state is the random stream)."""

    name = "random"

    def __init__(self, seed: int | None = 0):
        self.rng = np.random.default_rng(seed)

    def choose(self, decision: Decision) -> Choice:
        if (c := self._empty(decision)) is not None:
            return c
        i = int(self.rng.choice(decision.remaining))
        scores = np.full(len(decision.candidates), np.nan)
        scores[decision.remaining] = 0.0
        return Choice(i, scores, "random")


class MaxDistancePolicy(Policy):
    """The remaining candidate farthest from the cameras already visited.

    The paper's "farthest from previous observations" does not say in what space; ``metric``
    picks camera positions (default) or viewing directions (``"angle"``).
    """

    def __init__(self, metric: str = "position"):
        if metric not in ("position", "angle"):
            raise InputError(f"metric must be 'position' or 'angle', got {metric!r}")
        self.metric = metric
        self.name = "max-distance" if metric == "position" else "max-angle"

    def choose(self, decision: Decision) -> Choice:
        if (c := self._empty(decision)) is not None:
            return c
        i, scores = farthest_candidate(decision.candidates, decision.remaining, decision.visited, self.metric)
        return Choice(i, scores, f"farthest from the visited cameras ({self.metric})")


@dataclass(frozen=True)
class NBVConfig:
    """Settings of :class:`NBVPolicy`."""

    information: InformationConfig = field(default_factory=InformationConfig)
    """Measurement models and entropy weights."""
    target: int | None = None
    """Object id to reduce the entropy of; ``None``: the sum over every part (scene-level)."""
    occlusion_aware: bool = False
    """Weight each candidate's predicted information by the predicted visibility (needs ``visib``)."""


class NBVPolicy(Policy):
    """``argmin`` of the predicted entropy over the remaining candidates (``equ_IG_max``)."""

    def __init__(self, edges: EdgePoints, config: NBVConfig = NBVConfig()):
        self.edges = edges
        self.config = config
        self.name = "nbv-occlusion" if config.occlusion_aware else "nbv"
        self.needs_visibility = config.occlusion_aware

    def predict(self, decision: Decision) -> np.ndarray:
        """Predicted scene objective ``(R,)`` after each remaining candidate."""
        rem = decision.remaining
        vis = decision.visib[rem] if (self.config.occlusion_aware and decision.visib is not None) else None
        if self.config.occlusion_aware and decision.visib is None:
            _LOG.warning("nbv: occlusion-aware scoring without a visibility prediction; assuming full visibility")
        pe = predict_entropy(decision.belief, decision.candidates[rem], decision.K[rem], self.edges,
                             self.config.information, vis)
        return scene_objective(pe.h_6d, decision.belief.ids, self.config.target)

    def choose(self, decision: Decision) -> Choice:
        if (c := self._empty(decision)) is not None:
            return c
        scores = np.full(len(decision.candidates), np.nan)
        if len(decision.belief) == 0:
            i, _ = farthest_candidate(decision.candidates, decision.remaining, decision.visited)
            _LOG.warning("nbv: no part estimated yet; falling back to the farthest candidate")
            return Choice(i, scores, "no part estimated: max-distance fallback")
        pred = self.predict(decision)
        scores[decision.remaining] = pred
        ok = np.isfinite(pred)
        now = float(scene_objective(current_entropy(decision.belief, self.config.information).h_6d,
                                    decision.belief.ids, self.config.target)[0])
        if not ok.any() or np.nanmax(pred) - np.nanmin(pred) < 1e-9 or np.nanmin(pred) >= now - 1e-12:
            i, _ = farthest_candidate(decision.candidates, decision.remaining, decision.visited)
            _LOG.warning("nbv: no candidate is predicted to see any part; falling back to the farthest candidate")
            return Choice(i, scores, "no informative candidate: max-distance fallback")
        return Choice(int(decision.remaining[int(np.nanargmin(np.where(ok, pred, np.nan)))]), scores,
                      "least predicted entropy")


@dataclass(frozen=True)
class StoppingRule:
    """When the active loop stops (paper: entropy threshold or a view budget)."""

    max_views: int = 6
    """Most views in all, the initial ones included."""
    entropy_threshold: float | None = None
    """Stop once the scene objective (nats) is at or below this; ``None``: budget only."""

    def __post_init__(self):
        if self.max_views < 1:
            raise InputError(f"StoppingRule.max_views must be >= 1, got {self.max_views}")

    def reason(self, n_views: int, entropy: float) -> str | None:
        """Why to stop now, or ``None`` to go on."""
        if n_views >= self.max_views:
            return f"view budget reached ({n_views}/{self.max_views})"
        if self.entropy_threshold is not None and np.isfinite(entropy) and entropy <= self.entropy_threshold:
            return f"entropy {entropy:.2f} nats <= threshold {self.entropy_threshold:.2f}"
        return None


def make_policy(name: str, edges: EdgePoints | None = None, config: NBVConfig = NBVConfig(),
                seed: int | None = 0) -> Policy:
    """``nbv`` (needs ``edges``), ``nbv-occlusion`` (``nbv`` with ``config.occlusion_aware``: it asks the
    session for the predicted visibility of the parts), ``random``, ``max-distance`` or ``max-angle``."""
    if name in ("nbv", "nbv-occlusion"):
        if edges is None:
            raise InputError(f"the {name} policy needs the part's edge points (EdgePoints.from_bank or from_model)")
        return NBVPolicy(edges, replace(config, occlusion_aware=True) if name == "nbv-occlusion" else config)
    if name == "random":
        return RandomPolicy(seed)
    if name == "max-distance":
        return MaxDistancePolicy()
    if name == "max-angle":
        return MaxDistancePolicy(metric="angle")
    raise InputError(f"unknown policy {name!r}; choose one of {', '.join(POLICIES)}")
