"""``activepose demo``: the whole pipeline on a freshly made bin of the default part, offline, on CPU.

A physics bin of identical parts is rendered from the 55 candidate views; the active loop starts from
the first 2 views and lets next-best-view choose the next ones up to 6, with the learned front end
(detector + MEC-Net + LINE-2D) and the shipped weights. Written to the output folder: the dataset,
the BOP results CSV + JSON, overlays of the estimated contours on each view used (green correct, red
wrong, as in the paper's figures) and accuracy and entropy against the number of views.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from activepose.geometry import se3, so3

from .estimator import PartPose, PipelineConfig, load_frontend

__all__ = ["DemoConfig", "DemoPart", "DemoResult", "run_demo"]

_LOG = logging.getLogger(__name__)


@dataclass(frozen=True)
class DemoConfig:
    """Settings of :func:`run_demo`."""

    part: str = "zigzag"
    """Built-in part (it needs shipped weights, or ``weights``)."""
    parts: int = 16
    """Parts dropped into the bin."""
    init_views: int = 2
    """Initial views (the first ones of the candidate list)."""
    max_views: int = 6
    """View budget, initial views included."""
    policy: str = "nbv-occlusion"
    """nbv-occlusion (NBV weighted by the visibility rendered from the estimate, the bin included), nbv (the
    paper's), random, max-distance or max-angle."""
    material: str = "random"
    """matte, metal, transparent or random (one draw per bin)."""
    seed: int = 7
    """Seed of the bin (physics drop, materials, view order)."""
    weights: str | None = None
    """Weights file (``None``: the shipped weights of ``part``)."""
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    """The pipeline's settings (threads, front end, estimator, NBV's measurement model)."""


@dataclass(frozen=True)
class DemoPart:
    """One estimated part and its verdict against the ground truth, for the printed table."""

    pose: PartPose
    """The estimate (world frame)."""
    correct: bool | None
    """Within (5 mm, 10°) of its matched ground truth; ``None`` when it matches none (a false positive)."""
    add_mm: float
    """ADD* to the matched ground truth (mm; NaN without a match)."""
    pick: bool = True
    """What :func:`~activepose.estimate.confident` keeps, with the part's volume: what to pick from."""

    @property
    def t_w_o_mm(self) -> np.ndarray:
        return 1000.0 * self.pose.T_w_o[:3, 3]

    @property
    def rotvec_deg(self) -> np.ndarray:
        return np.degrees(so3.log(self.pose.T_w_o[:3, :3]))


@dataclass
class DemoResult:
    parts: list[DemoPart]
    steps: list
    """:class:`~activepose.nbv.StepRecord` per step."""
    views: list[int]
    """Views used, in order (indices into the candidate list)."""
    paths: dict[str, Path]
    seconds: dict[str, float]
    """``dataset``, ``load``, ``active``, ``pictures``, ``total``."""
    timings: dict[str, float] = field(default_factory=dict)
    """Mean ms per view and stage of the pipeline."""
    n_gt: int = 0
    """Parts in the bin."""


def run_demo(out_dir, config: DemoConfig = DemoConfig(), progress: bool = True, log_step=None,
             device="cpu", recorder=None) -> DemoResult:
    """Make a bin, estimate it actively, write results and pictures under ``out_dir``; the networks on ``device``
    (cpu, cuda or auto: :func:`~activepose.nn.device.resolve_device`); ``recorder``: a
    :class:`~activepose.pipeline.RerunRecorder` to log the views, estimates and choices to."""
    from activepose.data.bop import load_scene, scene_dir
    from activepose.estimate import confident
    from activepose.evaluate import match_estimates, within_5mm_10deg
    from activepose.nbv import (
        ActiveConfig,
        ActiveSession,
        EdgePoints,
        NBVConfig,
        StoppingRule,
        make_policy,
        scene_ground_truth,
        write_results,
    )
    from activepose.nn.device import resolve_device
    from activepose.objects import builtin_part
    from activepose.synth import SynthConfig, generate_dataset

    device = resolve_device(device)  # no CUDA: fail before the output folder is made
    t_all = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model = builtin_part(config.part)
    seconds: dict[str, float] = {}

    # Load first: a missing weights file should fail before a minute of rendering.
    t0 = time.perf_counter()
    pcfg = config.pipeline
    frontend = load_frontend(model, config.weights, pcfg, progress=progress, device=device)
    bank = frontend.bank
    frontend.warmup()
    seconds["load"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    data = out / "dataset"
    synth = SynthConfig(scenes=1, views=55, parts=(config.parts, config.parts), material=config.material,
                        seed=config.seed)
    generate_dataset(model, data, synth, overwrite=True, progress=progress)
    scene = load_scene(scene_dir(data, 0))
    seconds["dataset"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    edges = EdgePoints.from_bank(bank, pcfg.edge_points, model.symmetries)
    info = frontend.information(pcfg.information)
    policy = make_policy(config.policy, edges, NBVConfig(information=info), seed=config.seed)
    acfg = ActiveConfig(init_views=tuple(range(config.init_views)), stop=StoppingRule(config.max_views),
                        information=info, scene=pcfg.scene)
    visibility = None
    if policy.needs_visibility:
        from activepose.nbv import VisibilityConfig, VisibilityPredictor

        H, W = scene.rgb(0).shape[:2]
        visibility = VisibilityPredictor(model, VisibilityConfig(width=W, height=H, bin=synth.bin))
    session = ActiveSession.from_scene(scene, model, policy, edges, acfg, "learned", frontend=frontend,
                                       visibility=visibility, recorder=recorder)
    try:
        res = session.run(log_step)
    finally:
        if visibility is not None:
            visibility.release()
    seconds["active"] = time.perf_counter() - t0
    timings = session.timings_ms()

    # Which estimates are right: one-to-one matching to the ground truth (ADD*), then (5 mm, 10°).
    T_gt, visib = scene_ground_truth(scene)
    objs = res.estimator.objects()
    T_est = np.stack([o.T_w_o for o in objs]) if objs else np.zeros((0, 4, 4))
    match, err = match_estimates(T_est[:, :3, :3], T_est[:, :3, 3], T_gt[:, :3, :3], T_gt[:, :3, 3], model.points,
                                 model, model.diameter)
    est_gt = {int(e): g for g, e in enumerate(match) if e >= 0}
    pick = confident(objs, volume=session.volume)
    parts = []
    for i, o in enumerate(objs):
        g = est_gt.get(i)
        ok = None if g is None else bool(within_5mm_10deg(o.T_w_o[:3, :3], o.t_w_o, T_gt[g, :3, :3], T_gt[g, :3, 3],
                                                          model))
        parts.append(DemoPart(PartPose.of(o), ok, float("nan") if g is None else float(1000.0 * err[i, g]),
                              bool(pick[i])))

    t0 = time.perf_counter()
    paths = {"dataset": data, "results": out / "results.csv", "json": out / "results.json"}
    write_results(res, scene, 0, paths["results"], paths["json"], policy=config.policy,
                  timings_ms=timings)
    paths.update(_pictures(out, scene, model, res, parts, objs))
    seconds["pictures"] = time.perf_counter() - t0
    seconds["total"] = time.perf_counter() - t_all
    return DemoResult(parts, list(res.steps), list(res.views), paths, seconds, timings, n_gt=len(T_gt))


def _pictures(out: Path, scene, model, res, parts, objs) -> dict[str, Path]:
    from activepose.evaluate.report import plot_entropy_accuracy
    from activepose.render import make_renderer
    from activepose.render.overlay import draw_overlay, save_overlay_grid

    # A false positive is a wrong answer for the robot: drawn red like a wrong pose.
    status = ["correct" if p.correct else "wrong" for p in parts]
    images, titles = [], []
    H, W = scene.rgb(0).shape[:2]
    renderer = make_renderer("auto", W, H)
    try:
        for k, v in enumerate(res.views):
            T_c_o = np.stack([se3.inv_T(scene.T_w_c[v]) @ o.T_w_o for o in objs]) if objs else np.zeros((0, 4, 4))
            images.append(draw_overlay(scene.rgb(v), model, T_c_o, scene.K[v], status,
                                       labels=[str(p.pose.id) for p in parts], renderer=renderer))
            titles.append(f"view {scene.im_ids[v]}" + (" (initial)" if k < len(res.steps[0].views) else " (NBV)"))
    finally:
        release = getattr(renderer, "release", None)
        if release:
            release()
    paths = {"overlays": save_overlay_grid(images, out / "overlays.png", columns=3, titles=titles)}
    n = [len(r.views) for r in res.steps]
    paths["curves"] = plot_entropy_accuracy(n, [r.entropy for r in res.steps], [r.strict_rate for r in res.steps],
                                            [r.add_rate for r in res.steps], out / "accuracy_entropy.png",
                                            title=f"{model.name}: active estimation")
    return paths
