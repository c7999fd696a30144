"""The activepose command: a thin layer over the library."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import replace
from pathlib import Path

__all__ = ["main"]

log = logging.getLogger("activepose")

# activepose.nbv.POLICIES (a test keeps them equal): importing the package would cost `--help` 0.5 s.
POLICIES = ("nbv", "nbv-occlusion", "random", "max-distance", "max-angle")
_REFERENCE_DEPTH_HELP = ("nbv: σ of the predicted measurements as REF / depth (m), as the learned front end's errors "
                         "scale (default: constant over depth, the paper's)")
_RESOLUTION_HELP = ("nbv: σ of the predicted measurements grows with a part's image size above PX (default, learned "
                    "measurements: the front end's crop resolution, 105 px for MEC-Net's 128 px crop of 1.22 × the "
                    "box; 0: off, the paper's)")


def _parts_range(text: str) -> tuple[int, int]:
    try:
        if "-" in text:
            a, b = text.split("-", 1)
            return int(a), int(b)
        return int(text), int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected N or MIN-MAX, got {text!r}") from None


def _load_model(args):
    from .objects import DEFAULT_PART, ObjectModel, builtin_part

    if getattr(args, "model", None):
        info = args.models_info
        if args.symmetry:
            info = json.loads(args.symmetry)
        return ObjectModel.from_file(args.model, models_info=info)
    return builtin_part(args.part or DEFAULT_PART)


def _cmd_model_list(args) -> int:
    from rich.console import Console
    from rich.table import Table

    from .objects import DEFAULT_PART, describe_parts

    t = Table(title="built-in parts")
    for col in ("name", "size (mm)", "symmetry", "description"):
        t.add_column(col)
    for d in describe_parts():
        name = d["name"] + (" (default)" if d["name"] == DEFAULT_PART else "")
        size = d["size_mm"]
        size = " × ".join(f"{v:.0f}" for v in size) if not isinstance(size, (int, float)) else f"{size:.0f}"
        t.add_row(name, size, str(d["symmetry"]), d["description"])
    Console().print(t)
    return 0


def _cmd_model_inspect(args) -> int:
    from rich.console import Console

    from .objects import ObjectModel, inspect_model, write_models_info

    report = inspect_model(args.file)
    con = Console()
    if args.json:
        con.print_json(json.dumps(report, default=str))
    else:
        ext = " × ".join(f"{v:.2f}" for v in report["extents_mm"])
        con.print(f"[bold]{report['name']}[/bold]  ({report['path']})")
        con.print(f"  diameter      {report['diameter_mm']:.3f} mm")
        con.print(f"  extents       {ext} mm")
        con.print(f"  mesh          {report['n_vertices']} vertices, {report['n_faces']} faces, "
                  f"{'watertight' if report['watertight'] else 'not watertight'}")
        c = report["centroid_mm"]
        off = float(sum(v * v for v in c) ** 0.5)
        con.print(f"  centroid      {c[0]:.2f}, {c[1]:.2f}, {c[2]:.2f} mm ({off:.1f} mm from the origin)")
        if off > 0.05 * report["diameter_mm"]:  # fandisk 8 %: its voted centres gained from the centroid
            con.print("  vote point    --vote-point centroid advised for training")
        det = report["detected"]
        con.print(f"  symmetry      {det['summary']}  ({det['n_rotations']} rotations, detected from the mesh)")
        if report.get("declared") is not None and report.get("agrees") is not None:
            verdict = "[green]agrees[/green]" if report["agrees"] else "[red]disagrees[/red]"
            con.print(f"  models_info   {verdict} with the declared symmetries")
    if args.write_info:
        model = ObjectModel.from_file(args.file, models_info=None, units=args.units)
        from .objects.symmetry import detect_symmetries

        sym = detect_symmetries(model)
        entry = model.to_models_info_entry()
        entry.update(sym.to_models_info())
        obj_id = model.obj_id or 1
        write_models_info({obj_id: entry}, args.write_info)
        log.info("wrote %s", args.write_info)
    return 0


def _cmd_model_preview(args) -> int:
    from PIL import Image

    from .objects import builtin_part
    from .render.preview import preview_image

    model = builtin_part(args.name) if not Path(args.name).exists() else _model_from_path(args.name)
    img = preview_image(model, size=args.size, backend=args.renderer)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp.png")
    Image.fromarray(img).save(tmp)
    tmp.replace(out)
    log.info("wrote %s", out)
    return 0


def _model_from_path(path):
    from .objects import ObjectModel

    return ObjectModel.from_file(path)


def _cmd_synth(args) -> int:
    from rich.console import Console

    from .synth import SynthConfig, generate_dataset

    model = _load_model(args)
    cfg = SynthConfig(scenes=args.scenes, views=args.views, parts=args.parts, width=args.width,
                      height=args.height, material=args.material, monochrome=args.monochrome,
                      seed=args.seed, renderer=args.renderer, image_format=args.image_format)
    summary = generate_dataset(model, args.out, cfg, workers=args.workers, overwrite=args.overwrite,
                               progress=not args.quiet)
    Console(stderr=True).print(
        f"[green]wrote[/green] {args.out}: {summary['scenes']} scenes, {summary['views']} views, "
        f"{summary['parts_total']} parts, {summary['s_per_view'] * 1000:.0f} ms per view "
        f"({summary['workers']} worker{'s' if summary['workers'] > 1 else ''})"
    )
    return 0


def _cmd_templates(args) -> int:
    from rich.console import Console

    from .match import TemplateBank, TemplateConfig

    model = _load_model(args)
    cfg = TemplateConfig(n_views=args.views, n_inplane=args.inplane, n_features=args.features,
                         prune_symmetric=not args.no_prune, renderer=args.renderer)
    bank = TemplateBank.build(model, args.z_r, args.roi_size, cfg, progress=not args.quiet)
    out = bank.save(args.out)
    Console(stderr=True).print(
        f"[green]wrote[/green] {out}: {len(bank)} templates ({bank.meta['n_views_kept']} views × {args.inplane} "
        f"rolls, symmetric views {'kept' if args.no_prune else 'pruned'}), z_r = {bank.z_r:.3f} m, "
        f"RoI {bank.roi_size} px, focal {bank.focal:.1f} px, {bank.meta['build_s']:.1f} s"
    )
    return 0


def _cmd_train(args) -> int:
    # torch is imported here, not at the top: `activepose --help` must not need it.
    from .detect.centernet import CenterNetConfig
    from .detect.train import train_detector
    from .net.checkpoint import export_weights
    from .net.data import CropSetConfig
    from .net.mecnet import MECNetConfig
    from .net.resnet import ResNetConfig
    from .net.train import TrainConfig, calibrate_checkpoint, train_mecnet

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    common = dict(device=args.device, threads=args.threads, seed=args.seed, progress=not args.quiet,
                  max_steps=args.max_steps)
    det_ck, mec_ck = out / "detector.pt", out / "mecnet.pt"
    data = args.data[0] if len(args.data) == 1 else args.data
    init = args.init
    if init and not Path(init).exists():
        from .net.checkpoint import shipped_weights

        if not shipped_weights(init).exists():
            raise ValueError(f"--init {init}: no such weights file, nor shipped weights of that name")
        init = shipped_weights(init)
    if args.net in ("detector", "both"):
        cfg = TrainConfig(minutes=args.detector_minutes, batch=args.detector_batch, **common)
        det_cfg = CenterNetConfig(encoder=ResNetConfig(width=args.detector_width, layers=args.detector_layers),
                                  input_scale=args.detector_scale)
        p = train_detector(data, det_ck, cfg, det_cfg, part=args.part,
                           resume=args.resume, init=init, crop=args.detector_crop)
        log.info("detector: %d steps in %.1f min -> %s", p["steps"], p["elapsed_s"] / 60, det_ck)
    if args.net in ("mecnet", "both"):
        cfg = TrainConfig(minutes=args.mecnet_minutes, batch=args.mecnet_batch, **common)
        net_cfg = MECNetConfig(encoder=ResNetConfig(width=args.width))
        crops = CropSetConfig(crop=net_cfg.crop)
        if args.box_jitter is not None:
            crops = replace(crops, box_jitter=args.box_jitter)
        p = train_mecnet(data, mec_ck, cfg, net_cfg, crops=crops, part=args.part, resume=args.resume,
                         cache=out / "crop_cache", init=init, loss_weights=args.mecnet_loss_weights,
                         vote_point=args.vote_point)
        log.info("MEC-Net: %d steps in %.1f min -> %s", p["steps"], p["elapsed_s"] / 60, mec_ck)
    if args.net == "calibrate":
        calibrate_checkpoint(args.data, mec_ck, cache=out / "crop_cache", progress=not args.quiet)
    if args.export:
        export_weights(det_ck, mec_ck, args.export)
        log.info("wrote weights %s (%.1f MB)", args.export, Path(args.export).stat().st_size / 1e6)
    return 0


def _four_blocks(text: str) -> tuple[int, ...]:
    got = _int_list(text)
    if len(got) != 4 or min(got) < 1:
        raise argparse.ArgumentTypeError(f"expected four block counts >= 1 (e.g. 2,2,2,2), got {text!r}")
    return got


def _int_list(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def _float_list(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def _box_jitter(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not 0.0 <= v <= 0.5:
        raise argparse.ArgumentTypeError(f"expected a share of the box size in [0, 0.5], got {text!r}")
    return v


def _three_floats(text: str) -> tuple[float, float, float]:
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) != 3:
        raise argparse.ArgumentTypeError(f"expected three comma-separated numbers, got {text!r}")
    return v


def _dataset_model(args, dataset: Path):
    """The part of a dataset: --part/--model, else the built-in part recorded by `activepose synth`,
    else its models/obj_000001.ply."""
    from .net.data import dataset_part
    from .objects import BUILTIN_PARTS, builtin_part

    if getattr(args, "model", None) or getattr(args, "part", None):
        return _load_model(args)
    name, _ = dataset_part(dataset)
    if name in BUILTIN_PARTS:
        return builtin_part(name)
    if (dataset / "models" / "obj_000001.ply").exists():
        return _model_from_path(dataset / "models" / "obj_000001.ply")
    return _load_model(args)


def _pipeline_config(args):
    from dataclasses import replace

    from .pipeline import PipelineConfig

    # an option the command lacks or the user left unset keeps PipelineConfig's default
    fields = {"score_knee": "refined_center_score_knee"}  # option name -> PipelineConfig field, where they differ
    given = {fields.get(a, a): getattr(args, a)
             for a in ("threads", "detector_flip", "probe_misses", "score_knee", "dissolve_interpenetrating",
                       "rescue_fit_ratio", "rescue_min_cost", "rescue_first_offsets", "match_threads")
             if getattr(args, a, None) is not None}
    if given.get("rescue_fit_ratio") == 0:  # 0: off
        given["rescue_fit_ratio"] = None
    cfg = PipelineConfig(**given)
    sigmas = getattr(args, "screen_sigmas", None)
    if sigmas is not None:  # 0: the full radius always
        cfg = replace(cfg, frontend=replace(cfg.frontend, screen_sigmas=sigmas or None))
    power = getattr(args, "occluded_sigma_power", None)
    if power is not None:
        cfg = replace(cfg, frontend=replace(cfg.frontend, occluded_sigma_power=power))
    if getattr(args, "resolution_px", None) == 0:  # NBV without the front end's resolution
        cfg = replace(cfg, frontend=replace(cfg.frontend, nbv_resolution=False))
    return cfg


def _information(args, frontend):
    """NBV's measurement model: ``--reference-depth``, ``--resolution-px`` (0: off; unset: the front end's)."""
    from .nbv import InformationConfig

    info = InformationConfig(reference_depth_m=getattr(args, "reference_depth", None),
                             resolution_px=getattr(args, "resolution_px", None) or None)
    return info if frontend is None else frontend.information(info)


def _frontend(args, model):
    from .pipeline import load_frontend

    return load_frontend(model, args.weights, _pipeline_config(args), progress=True)


def _run_session(args, views_init, max_views, policy_name) -> int:
    from rich.console import Console

    from .data.bop import load_scene, scene_dir
    from .match import TemplateBank
    from .nbv import (
        ActiveConfig,
        ActiveSession,
        EdgePoints,
        NBVConfig,
        StoppingRule,
        make_policy,
        write_results,
    )

    dataset = Path(args.dataset)
    model = _dataset_model(args, dataset)
    scene = load_scene(scene_dir(dataset, args.scene))
    V = len(scene.im_ids)
    bad = [v for v in views_init if not 0 <= v < V]
    if bad:
        raise ValueError(f"{dataset} scene {args.scene}: views {bad} out of range (the scene has {V} views: 0-{V - 1})")
    frontend = _frontend(args, model) if args.measurements == "learned" else None
    if getattr(args, "no_templates", False):
        edges = EdgePoints.from_model(model, args.edge_points)
    else:
        bank = frontend.bank if frontend is not None else TemplateBank.cached(model)
        edges = EdgePoints.from_bank(bank, args.edge_points, model.symmetries)
    occl = getattr(args, "occlusion_aware", False)
    info = _information(args, frontend)
    policy = make_policy(policy_name, edges, NBVConfig(information=info, target=getattr(args, "target", None),
                                                       occlusion_aware=occl),
                         seed=args.seed)
    visibility = None
    if policy.needs_visibility:
        from .nbv import VisibilityConfig, VisibilityPredictor
        from .nbv.visibility import scene_image_size
        from .synth import recorded_bin

        W, H = scene_image_size(scene)
        visibility = VisibilityPredictor(model, VisibilityConfig(width=W, height=H,
                                                                 bin=recorded_bin(dataset) or False))
    config = ActiveConfig(init_views=tuple(views_init),
                          stop=StoppingRule(max_views, getattr(args, "entropy_threshold", None)),
                          information=info, scene=_pipeline_config(args).scene_config())
    session = ActiveSession.from_scene(scene, model, policy, edges, config, args.measurements, seed=args.seed,
                                       visibility=visibility, frontend=frontend)
    failed = getattr(session.acquire, "failed", {})
    result = session.run(lambda r: log.info("views %s: entropy %.1f nats, %d parts, (5 mm, 10°) %.3f",
                                            [scene.im_ids[v] for v in r.views], r.entropy, r.n_objects,
                                            r.strict_rate))
    if failed and len(failed) == len(result.views):
        raise ValueError(f"{scene.path}: none of the views used could be read ({next(iter(failed.values()))}); "
                         "nothing written")
    out = Path(args.out)
    write_results(result, scene, args.scene, out, args.json, policy=policy_name, timings_ms=session.timings_ms(),
                  measurements=args.measurements)
    Console(stderr=True).print(
        f"[green]wrote[/green] {out} and {Path(args.json) if args.json else out.with_suffix('.json')}: "
        f"views {[scene.im_ids[v] for v in result.views]} ({result.stop_reason}), "
        f"{len(result.estimator.objects())} parts, {result.seconds:.2f} s")
    return 0


def _cmd_active(args) -> int:
    init = args.init if args.init else tuple(range(args.init_views))
    return _run_session(args, init, args.max_views, args.policy)


def _cmd_estimate(args) -> int:
    return _run_session(args, args.views, len(args.views), "random")


def _cmd_evaluate(args) -> int:
    from rich.console import Console

    from .data.bop import list_scenes
    from .pipeline import EvaluationConfig, evaluate_dataset, write_report

    loader = None
    if args.robi:
        from .data.robi import list_robi_scenes, load_robi_scene

        if not args.object:
            raise ValueError("--robi needs --object (e.g. Zigzag)")
        dataset = Path(args.robi)
        paths = list_robi_scenes(dataset, args.object)
        sensor = args.sensor

        def loader(p):
            return load_robi_scene(p, sensor=sensor)

        model = _load_model(args)
    else:
        dataset = Path(args.dataset)
        paths = list_scenes(dataset)
        model = _dataset_model(args, dataset)
    if args.scenes:
        paths = paths[: args.scenes]
    frontend = _frontend(args, model) if args.measurements == "learned" else None
    from .nbv import NBVConfig

    nbv = NBVConfig(information=_information(args, None))  # evaluate_dataset adds the front end's resolution
    cfg = EvaluationConfig(view_counts=args.view_counts, policies=tuple(args.policies), init_views=args.init_views,
                           max_views=args.max_views, seeds=args.seeds, measurements=args.measurements, nbv=nbv)
    result = evaluate_dataset(dataset, model, cfg, frontend, scenes=paths, loader=loader,
                              pipeline=_pipeline_config(args))
    written = write_report(result, args.out)
    console = Console()
    console.print(Path(written["report"]).read_text())
    console.print(f"[green]wrote[/green] {', '.join(str(p) for p in written.values())}")
    return 0


def _cmd_demo(args) -> int:
    from rich import box
    from rich.console import Console
    from rich.table import Table

    from .pipeline import DemoConfig, run_demo

    cfg = DemoConfig(part=args.part, parts=args.parts, init_views=args.init_views, max_views=args.max_views,
                     policy=args.policy, material=args.material, seed=args.seed, weights=args.weights,
                     threads=args.threads)
    # A log or pipe gets rich's 80 columns, which truncates the table: give it room there.
    console = Console(width=None if sys.stdout.isatty() else 120)
    console.print(f"[bold]activepose demo[/bold]: {cfg.parts} × {cfg.part} in a bin, 55 candidate views, "
                  f"{cfg.init_views} initial views, {cfg.policy} up to {cfg.max_views}")

    def step(r):
        chosen = "initial views" if r.chosen is None else f"view {r.chosen} chosen ({r.reason})"
        console.print(f"  {len(r.views)} views: {chosen}; {r.n_objects} parts; entropy {r.entropy:.1f} nats; "
                      f"ADD* {100 * r.add_rate:.1f} %, (5 mm, 10°) {100 * r.strict_rate:.1f} %")

    res = run_demo(args.out, cfg, progress=not args.quiet, log_step=step)
    t = Table(box=box.SIMPLE_HEAD, pad_edge=False,
              title=f"{len(res.parts)} parts estimated ({res.n_gt} in the bin), world frame, after "
              f"{len(res.views)} views")
    for col in ("id", "t_w_o mm", "rotvec °", "σt mm", "σR °", "views", "supp", "fit", "pick", "ADD* mm", "ok"):
        t.add_column(col, justify="right", no_wrap=True)
    for p in sorted(res.parts, key=lambda p: p.pose.id):
        ok = ("[yellow]no GT[/yellow]" if p.correct is None
              else "[green]yes[/green]" if p.correct else "[red]no[/red]")
        q = p.pose
        t.add_row(str(q.id), " ".join(f"{x:.0f}" for x in p.t_w_o_mm), " ".join(f"{x:.0f}" for x in p.rotvec_deg),
                  f"{q.sigma_t_mm:.1f}", f"{q.sigma_R_deg:.1f}", str(q.n_views), f"{q.support:.2f}",
                  "–" if q.alignment_cost != q.alignment_cost else f"{q.alignment_cost:.2f}",
                  "yes" if p.pick else "[yellow]no[/yellow]", "–" if p.add_mm != p.add_mm else f"{p.add_mm:.1f}",
                  ok)
    console.print(t)
    console.print("σt, σR: 1-σ along the most uncertain axis. supp: views with the part / views that should have "
                  "seen it (below 0.5 often a wrong pairing of identical parts, 'no GT', or a part first seen in the "
                  "last views). ok: within 5mm/10° of the ground truth.")
    console.print("fit: mean truncated chamfer cost of the pose on its views' edges (0 perfect, 2 nothing in place). "
                  "pick: support >= 0.5, fit <= 1.3 x and σt <= 2 x the bin's median, and no more than 5 % of its "
                  "volume inside a better-fitting estimate (activepose.estimate.confident, poses(confident=True)): "
                  "what to pick from.")
    ms = " · ".join(f"{k} {v:.0f}" for k, v in res.timings.items())
    console.print(f"per view (ms): {ms}")
    console.print(f"time: {res.seconds['total']:.1f} s (bin {res.seconds['dataset']:.1f} s, networks and templates "
                  f"{res.seconds['load']:.1f} s, active estimation {res.seconds['active']:.1f} s, pictures "
                  f"{res.seconds['pictures']:.1f} s)")
    for k in ("overlays", "curves", "results", "json"):
        console.print(f"[green]wrote[/green] {res.paths[k]}")
    return 0


def _add_part_args(a, part_help: str = "built-in part (default: the dataset's)") -> None:
    asrc = a.add_mutually_exclusive_group()
    asrc.add_argument("--part", help=part_help)
    asrc.add_argument("--model", help="PLY/STL/OBJ of the part")
    a.add_argument("--models-info", help="BOP models_info.json for --model")
    a.add_argument("--symmetry", help="symmetries for --model as a models_info entry in JSON")


def _add_learned_args(a) -> None:
    a.add_argument("--measurements", choices=["learned", "simulated"], default="learned",
                   help="learned: detector + MEC-Net + LINE-2D (default); simulated: from ground truth with the "
                   "view-dependent noise model")
    a.add_argument("--weights", help="weights from `activepose train --export` (default: the part's shipped ones)")
    a.add_argument("--detector-flip", action="store_true",
                   help="the detector also reads each frame mirrored and averages the two (twice its time)")
    a.add_argument("--probe-misses", action=argparse.BooleanOptionalAction, default=None,
                   help="measure a part with MEC-Net where the estimate puts it, in views whose detector missed it "
                   "(default: on)")
    a.add_argument("--dissolve-interpenetrating", action="store_true",
                   help="after each view from the third on, dissolve an estimate that shares more than 5 %% of its "
                   "volume with one that fits better (fewer false estimates; README 'Room')")
    a.add_argument("--rescue-fit-ratio", type=float, metavar="R",
                   help="refine a pose again from other translations, with orientations measured there, when "
                   "its edge fit is worse than R x the bin's median and than --rescue-min-cost (README 'Rescue'; "
                   "default: PipelineConfig.rescue_fit_ratio, 0.9; 0: off)")
    a.add_argument("--rescue-min-cost", type=float, metavar="C",
                   help="poses whose edge fit costs C or less are not rescued (0 perfect, 2 nothing in place; "
                   "default: PipelineConfig.rescue_min_cost, 1.0; 0: the ratio alone)")
    a.add_argument("--rescue-first-offsets", type=_float_list, metavar="F,F",
                   help="offsets about the fit (fractions of the part's diameter) the rescue also starts from in its "
                   "first round, e.g. 0.13,0.27: more poses found on large parts, for 1.8-3.3x the rescue's time "
                   "(default: none; README 'Rescue')")
    a.add_argument("--score-knee", type=float, default=0.0, metavar="S",
                   help="trust a refined centre less when its LINE-2D score is below S (0: off; large parts, "
                   "e.g. 0.7 for a 90 mm part; PipelineConfig.refined_center_score_knee)")
    a.add_argument("--screen-sigmas", type=float, metavar="N",
                   help="LINE-2D's screening search covers N σ of the translation estimate's image, at most ±16 px "
                   "(0: always ±16 px; default: FrontEndConfig.screen_sigmas)")
    a.add_argument("--occluded-sigma-power", type=float, metavar="P",
                   help="grow Σ_u of partly hidden detections by (frame's reference mask area / own) ** P: fewer "
                   "false estimates, some 4-view accuracy lost (0: off, the default; "
                   "FrontEndConfig.occluded_sigma_power)")
    a.add_argument("--threads", type=int, help="torch CPU threads")
    a.add_argument("--match-threads", type=int, metavar="N",
                   help="threads of LINE-2D and the multi-view alignment (default 2; the same poses for any N)")


def build_parser() -> argparse.ArgumentParser:
    from .objects.model import VOTE_POINTS
    from .synth.randomize import MATERIALS

    p = argparse.ArgumentParser(prog="activepose", description=__doc__.strip().split("\n")[0] + " "
                                "Finds 6D poses of parts in a bin from RGB views with known camera poses.")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    m = sub.add_parser("model", help="built-in parts and CAD model inspection")
    msub = m.add_subparsers(dest="model_command", required=True)
    ml = msub.add_parser("list", help="print the built-in parts")
    ml.set_defaults(func=_cmd_model_list)
    mi = msub.add_parser("inspect", help="diameter, extents and symmetries detected from the mesh")
    mi.add_argument("file", help="PLY/STL/OBJ mesh")
    mi.add_argument("--write-info", metavar="JSON", help="write a BOP models_info.json with the detected symmetries")
    mi.add_argument("--json", action="store_true", help="print the full report as JSON")
    mi.add_argument("--units", choices=["mm", "m", "auto"], default="auto", help="mesh units (default: auto)")
    mi.set_defaults(func=_cmd_model_inspect)
    mp = msub.add_parser("preview", help="picture of a part: matte, metal, transparent and its edge map")
    mp.add_argument("name", help="built-in part name or a mesh file")
    mp.add_argument("--out", required=True, help="PNG to write")
    mp.add_argument("--size", type=int, default=256, help="tile size in pixels")
    mp.add_argument("--renderer", choices=["auto", "gl", "tiny"], default="auto")
    mp.set_defaults(func=_cmd_model_preview)

    s = sub.add_parser("synth", help="physics-made synthetic bins rendered from many views (BOP layout)")
    src = s.add_mutually_exclusive_group()
    src.add_argument("--part", help="built-in part name (default: zigzag)")
    src.add_argument("--model", help="PLY/STL/OBJ of your own part (mm, BOP models_info.json beside it)")
    s.add_argument("--models-info", help="BOP models_info.json for --model (default: the one beside it)")
    s.add_argument("--symmetry", help='symmetries for --model as a models_info entry in JSON, e.g. '
                   '\'{"symmetries_continuous": [{"axis": [0,0,1], "offset": [0,0,0]}]}\'')
    s.add_argument("--scenes", type=int, default=2, help="number of bins (default 2)")
    s.add_argument("--views", type=int, default=8, help="views per bin, out of 55 candidates (default 8)")
    s.add_argument("--parts", type=_parts_range, default=(10, 20), help="parts per bin, N or MIN-MAX (default 10-20)")
    s.add_argument("--out", required=True, help="output dataset folder (must not exist, see --overwrite)")
    s.add_argument("--material", choices=MATERIALS, default="random", help="part material family")
    s.add_argument("--monochrome", action="store_true", help="grey images, like ROBI's Ensenso")
    s.add_argument("--width", type=int, default=640)
    s.add_argument("--height", type=int, default=480)
    s.add_argument("--seed", type=int, default=0, help="results are identical for the same seed")
    s.add_argument("--workers", type=int, default=1, help="parallel processes (one scene each)")
    s.add_argument("--renderer", choices=["auto", "gl", "tiny"], default="auto")
    s.add_argument("--image-format", choices=["jpg", "png"], default="jpg", help="rgb/ format (default jpg)")
    s.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=_cmd_synth)

    t = sub.add_parser("templates", help="build a part's LINE-2D template bank at the canonical distance")
    tsrc = t.add_mutually_exclusive_group()
    tsrc.add_argument("--part", help="built-in part name (default: zigzag)")
    tsrc.add_argument("--model", help="PLY/STL/OBJ of your own part (mm, BOP models_info.json beside it)")
    t.add_argument("--models-info", help="BOP models_info.json for --model (default: the one beside it)")
    t.add_argument("--symmetry", help="symmetries for --model as a models_info entry in JSON (see synth)")
    t.add_argument("--out", required=True, help="bank file to write (.npz, compressed)")
    t.add_argument("--z-r", type=float, default=0.6, help="canonical distance z_r in metres (default 0.6)")
    t.add_argument("--roi-size", type=int, default=128, help="canonical RoI side l_r in pixels (default 128)")
    t.add_argument("--views", type=int, default=642, help="view directions on the sphere (default 642)")
    t.add_argument("--inplane", type=int, default=36, help="in-plane rotations per view (default 36)")
    t.add_argument("--features", type=int, default=64, help="features per template (default 64)")
    t.add_argument("--no-prune", action="store_true", help="keep views that are symmetric copies of others")
    t.add_argument("--renderer", choices=["auto", "gl", "tiny"], default="auto")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.set_defaults(func=_cmd_templates)

    tr = sub.add_parser("train", help="train the detector and MEC-Net on a synthetic dataset (CPU-first)")
    tr.add_argument("--data", required=True, nargs="+",
                    help="BOP dataset(s) from `activepose synth` (10%% of each one's scenes held out); datasets "
                         "of several parts train networks for any part (\"generic\")")
    tr.add_argument("--out", required=True, help="folder for checkpoints (detector.pt, mecnet.pt) and caches")
    tr.add_argument("--part", help="part name (default: the one recorded in the dataset)")
    tr.add_argument("--net", choices=["both", "detector", "mecnet", "calibrate"], default="both",
                    help="what to train; calibrate: only refit Σ_u of the MEC-Net checkpoint in --out, on the "
                         "held-out scenes of every --data")
    tr.add_argument("--detector-minutes", type=float, default=20.0, help="detector wall-time budget (default 20)")
    tr.add_argument("--mecnet-minutes", type=float, default=35.0, help="MEC-Net wall-time budget (default 35)")
    tr.add_argument("--detector-batch", type=int, default=16)
    tr.add_argument("--detector-crop", type=int, default=None,
                    help="train the detector on random square windows of this many network-input px (a multiple "
                         "of 32) instead of whole frames: cheaper steps (default: whole frames)")
    tr.add_argument("--detector-scale", type=float, default=0.5,
                    help="image scale the detector sees (default 0.5; its heatmap has one cell per 4 / scale px)")
    tr.add_argument("--detector-width", type=int, default=32,
                    help="detector ResNet width (default 32, half; 64 full). --init needs the same width: another "
                         "one trains from scratch, without --init")
    tr.add_argument("--detector-layers", type=_four_blocks, default=(1, 1, 1, 1), metavar="A,B,C,D",
                    help="detector ResNet blocks per stage (default 1,1,1,1: ResNet-10; 2,2,2,2: ResNet-18). More "
                         "blocks than --init's start as the identity: the deeper detector starts as --init's")
    tr.add_argument("--mecnet-batch", type=int, default=32)
    tr.add_argument("--vote-point", choices=VOTE_POINTS, default="origin",
                    help="the point of the part MEC-Net's vector field points at: origin (default) or centroid "
                         "(the surface centroid: better for parts whose CAD origin is far from it)")
    tr.add_argument("--mecnet-loss-weights", type=_three_floats, default=(1.0, 1.0, 1.0), metavar="MASK,EDGE,FIELD",
                    help="weights of MEC-Net's mask, edge and vector-field losses (default 1,1,1)")
    tr.add_argument("--box-jitter", type=_box_jitter, default=None, metavar="F",
                    help="std of the offsets of MEC-Net's training boxes' sides, as a share of the box size "
                         "(default: CropSetConfig's, 0.06): how far off the detector's boxes it learns to read")
    tr.add_argument("--width", type=int, default=32, help="MEC-Net ResNet-18 width: 32 half (default), 64 full")
    tr.add_argument("--max-steps", type=int, default=None, help="stop after N steps (quick checks)")
    tr.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    tr.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--resume", action="store_true", help="continue from the checkpoints in --out")
    tr.add_argument("--init", metavar="PT", help="start from this weights file, or shipped weights by name (builtin, "
                                               "generic), instead of random: fine-tuning for a new part")
    tr.add_argument("--export", metavar="PT", help="write a weights file (both networks) for FramePredictor.load")
    tr.add_argument("--quiet", action="store_true", help="no progress bar")
    tr.set_defaults(func=_cmd_train)

    a = sub.add_parser("active", help="active pose estimation on a dataset scene: views chosen by nbv-occlusion "
                       "(default), nbv, random or max-distance")
    a.add_argument("--dataset", required=True, help="BOP-layout dataset folder (activepose synth --views 55)")
    a.add_argument("--scene", type=int, required=True, help="scene id; its views are the candidate set")
    ainit = a.add_mutually_exclusive_group()
    ainit.add_argument("--init-views", type=int, default=2, help="start from the first N views (default 2)")
    ainit.add_argument("--init", type=_int_list, help="start from these view indices instead, e.g. 3,17")
    a.add_argument("--max-views", type=int, default=6, help="view budget, initial views included (default 6)")
    a.add_argument("--policy", choices=list(POLICIES), default="nbv-occlusion",
                   help="default nbv-occlusion: nbv weighted by the visibility rendered from the current estimate (as "
                   "--occlusion-aware); max-distance: farthest camera centre; max-angle: farthest viewing direction")
    _add_learned_args(a)
    a.add_argument("--occlusion-aware", action="store_true",
                   help="nbv: weight predicted information by visibility rendered from the current estimate")
    a.add_argument("--target", type=int, help="nbv: reduce the entropy of this object id only")
    a.add_argument("--reference-depth", type=float, metavar="REF", help=_REFERENCE_DEPTH_HELP)
    a.add_argument("--resolution-px", type=float, metavar="PX", help=_RESOLUTION_HELP)
    a.add_argument("--entropy-threshold", type=float, help="stop once the summed entropy (nats) is below this")
    a.add_argument("--edge-points", type=int, default=32, help="template edge points per part and view (default 32)")
    a.add_argument("--no-templates", action="store_true",
                   help="orientation information from the model's surface points instead of the template bank's "
                   "edge points (no bank to build; less faithful)")
    _add_part_args(a)
    a.add_argument("--seed", type=int, default=0, help="simulated measurements and the random policy")
    a.add_argument("--out", required=True, help="BOP results CSV; the JSON goes beside it (see --json)")
    a.add_argument("--json", help="JSON output path (default: --out with .json)")
    a.set_defaults(func=_cmd_active)

    e = sub.add_parser("estimate", help="pose estimation of a dataset scene from given views")
    e.add_argument("--dataset", required=True, help="BOP-layout dataset folder")
    e.add_argument("--scene", type=int, required=True, help="scene id")
    e.add_argument("--views", type=_int_list, required=True, help="view indices, e.g. 0,7,14,21")
    _add_learned_args(e)
    _add_part_args(e)
    e.add_argument("--edge-points", type=int, default=32, help="template edge points per part and view (default 32)")
    e.add_argument("--seed", type=int, default=0, help="simulated measurements")
    e.add_argument("--out", required=True, help="BOP results CSV; the JSON goes beside it (see --json)")
    e.add_argument("--json", help="JSON output path (default: --out with .json)")
    e.set_defaults(func=_cmd_estimate)

    ev = sub.add_parser("evaluate", help="the paper's tables and curves for a dataset (markdown, CSV, PNG)")
    esrc = ev.add_mutually_exclusive_group(required=True)
    esrc.add_argument("--dataset", help="BOP-layout dataset folder")
    esrc.add_argument("--robi", help="ROBI dataset root (with --object, --sensor and --model)")
    ev.add_argument("--object", help="ROBI object folder, e.g. Zigzag")
    ev.add_argument("--sensor", default="Ensenso", choices=["Ensenso", "RealSense"], help="ROBI sensor")
    ev.add_argument("--scenes", type=int, help="evaluate only the first N scenes")
    ev.add_argument("--view-counts", type=_int_list, default=(4, 8), help="fixed view counts (default 4,8)")
    ev.add_argument("--policies", type=lambda t: [x for x in t.split(",") if x],
                    default=["nbv-occlusion", "nbv", "random", "max-distance"],
                    help="policies compared (default nbv-occlusion,nbv,random,max-distance; empty: none; known: "
                    f"{','.join(POLICIES)})")
    ev.add_argument("--init-views", type=int, default=2, help="initial views of the active runs (default 2)")
    ev.add_argument("--max-views", type=int, default=8, help="view budget of the active runs (default 8)")
    ev.add_argument("--seeds", type=int, default=1, help="seeds of the random policy (default 1)")
    ev.add_argument("--reference-depth", type=float, metavar="REF", help=_REFERENCE_DEPTH_HELP)
    ev.add_argument("--resolution-px", type=float, metavar="PX", help=_RESOLUTION_HELP)
    _add_learned_args(ev)
    _add_part_args(ev)
    ev.add_argument("--out", required=True, help="output folder (report.md, CSVs, PNGs)")
    ev.set_defaults(func=_cmd_evaluate)

    d = sub.add_parser("demo", help="the whole pipeline on a fresh synthetic bin of the default part (offline, CPU)")
    d.add_argument("--out", default="activepose-demo", help="output folder (default ./activepose-demo)")
    d.add_argument("--part", default="zigzag", help="built-in part with shipped weights (default zigzag)")
    d.add_argument("--parts", type=int, default=16, help="parts in the bin (default 16)")
    d.add_argument("--init-views", type=int, default=2, help="initial views (default 2)")
    d.add_argument("--max-views", type=int, default=6, help="view budget (default 6)")
    d.add_argument("--policy", choices=list(POLICIES), default="nbv-occlusion",
                   help="view policy (default nbv-occlusion)")
    d.add_argument("--material", choices=list(MATERIALS), default="random", help="part material (default random)")
    d.add_argument("--seed", type=int, default=7, help="seed of the bin (default 7)")
    d.add_argument("--weights", help="weights file (default: the part's shipped ones)")
    d.add_argument("--threads", type=int, help="torch CPU threads")
    d.add_argument("--quiet", action="store_true", help="no progress bars")
    d.set_defaults(func=_cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from rich.logging import RichHandler

    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(message)s",
                        handlers=[RichHandler(show_time=False, show_path=False)])
    try:
        return int(args.func(args) or 0)
    except (FileNotFoundError, FileExistsError, ValueError, KeyError) as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else str(e)
        log.error("%s", msg)
        if args.verbose:
            raise
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
