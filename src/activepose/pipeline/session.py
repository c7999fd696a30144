"""One scene of a dataset estimated from given views, or from views that a policy chooses: what
``activepose estimate`` and ``activepose active`` run. Writes the BOP results CSV and the JSON beside it."""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from activepose.errors import InputError

from .estimator import PipelineConfig, load_frontend

__all__ = ["SceneRun", "run_scene"]

_LOG = logging.getLogger(__name__)


@dataclass
class SceneRun:
    """What :func:`run_scene` did."""

    result: object
    """The session's :class:`~activepose.nbv.ActiveResult` (estimator, views used in order, steps)."""
    scene: object
    """The :class:`~activepose.data.bop.Scene` read."""
    csv: Path
    """The BOP results CSV written."""
    json: Path
    """The JSON written beside it (world poses, covariances, entropies, timings)."""


def run_scene(dataset, scene_id: int, model, init_views: Sequence[int], max_views: int, policy: str = "random",
              measurements: str = "learned", config: PipelineConfig | None = None, weights=None, *,
              out, json_path=None, templates: bool = True, target: int | None = None,
              entropy_threshold: float | None = None, seed: int = 0, log_step: Callable | None = None,
              device="cpu", recorder=None) -> SceneRun:
    """Estimate scene ``scene_id`` of the BOP-layout ``dataset`` from ``init_views`` (indices into its view
    list), then let ``policy`` (:data:`~activepose.nbv.POLICIES`) add views up to ``max_views``.

    ``measurements``: ``learned`` (the front end of ``weights``, default the part's shipped ones) or
    ``simulated`` (ground truth and the view-dependent noise model, drawn with ``seed``); ``config``: the
    pipeline's settings (default ``PipelineConfig()``); ``templates``: NBV's
    orientation information from the template bank's edge points (else the model's surface points, no bank
    to build); ``target``: a part id whose entropy NBV reduces; ``entropy_threshold``: stop below it (nats).
    ``out``: the results CSV; ``json_path`` (default: ``out`` with ``.json``). Each step is logged, and given
    to ``log_step(StepRecord)``. ``device``: where the networks run (cpu, cuda or auto; see
    :func:`~activepose.nn.device.resolve_device`); ``recorder``: a :class:`~activepose.pipeline.RerunRecorder` to log
    the views, estimates and choices to. Raises ``InputError`` for views out of range, ``cuda`` without
    CUDA, and when no view could be read."""
    from activepose.data.bop import load_scene, scene_dir
    from activepose.match import TemplateBank
    from activepose.nbv import (
        ActiveConfig,
        ActiveSession,
        EdgePoints,
        NBVConfig,
        StoppingRule,
        make_policy,
        write_results,
    )

    config = PipelineConfig() if config is None else config
    dataset = Path(dataset)
    scene = load_scene(scene_dir(dataset, scene_id))
    V = len(scene.im_ids)
    bad = [v for v in init_views if not 0 <= v < V]
    if bad:
        raise InputError(f"{dataset} scene {scene_id}: views {bad} out of range (the scene has {V} views: "
                         f"0-{V - 1}; --views)")
    frontend = None
    if measurements == "learned":
        frontend = load_frontend(model, weights, config, progress=True, device=device)
    if templates:
        bank = frontend.bank if frontend is not None else TemplateBank.cached(model)
        edges = EdgePoints.from_bank(bank, config.edge_points, model.symmetries)
    else:
        edges = EdgePoints.from_model(model, config.edge_points)
    info = config.information if frontend is None else frontend.information(config.information)
    chooser = make_policy(policy, edges, NBVConfig(information=info, target=target), seed=seed)
    visibility = None
    if chooser.needs_visibility:
        from activepose.nbv import VisibilityConfig, VisibilityPredictor
        from activepose.nbv.visibility import scene_image_size
        from activepose.synth import recorded_bin

        W, H = scene_image_size(scene)
        visibility = VisibilityPredictor(model, VisibilityConfig(width=W, height=H,
                                                                 bin=recorded_bin(dataset) or False))
    active = ActiveConfig(init_views=tuple(init_views), stop=StoppingRule(max_views, entropy_threshold),
                          information=info, scene=config.scene)
    session = ActiveSession.from_scene(scene, model, chooser, edges, active, measurements, seed=seed,
                                       visibility=visibility, frontend=frontend, recorder=recorder)

    def step(r):
        _LOG.info("views %s: entropy %.1f nats, %d parts, (5 mm, 10°) %.3f", [scene.im_ids[v] for v in r.views],
                  r.entropy, r.n_objects, r.strict_rate)
        if log_step is not None:
            log_step(r)

    try:
        result = session.run(step)
    finally:
        if visibility is not None:
            visibility.release()
    failed = getattr(session.acquire, "failed", {})
    if failed and len(failed) == len(result.views):
        raise InputError(f"{scene.path}: none of the views used could be read ({next(iter(failed.values()))}); "
                         "nothing written")
    out = Path(out)
    json_path = out.with_suffix(".json") if json_path is None else Path(json_path)
    write_results(result, scene, scene_id, out, json_path, policy=policy, timings_ms=session.timings_ms(),
                  measurements=measurements, skipped=failed)
    return SceneRun(result, scene, out, json_path)
