"""``activepose evaluate``: the paper's tables and curves for a dataset (markdown, CSV, PNG)."""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from activepose.baselines.methods import OURS
from activepose.errors import InputError

from ._common import (
    POLICIES,
    add_measurements,
    add_part,
    add_ray,
    check_output,
    connect_ray,
    dataset_model,
    load_model,
    pipeline_config,
    positive_int,
    positive_int_list,
    resolve_device,
)

HELP = "the paper's tables and curves for a dataset (markdown, CSV, PNG)"
USAGE = "activepose evaluate (--dataset DIR | --robi/--tod DIR --object NAME)\n       --out DIR [options]"


def _policies(text: str) -> tuple[str, ...]:
    """``"nbv,random"`` → the policies; ``""`` or ``"none"``: no active runs."""
    if text.strip() in ("", "none"):
        return ()
    got = tuple(x.strip() for x in text.split(","))
    unknown = [x for x in got if x not in POLICIES]
    if not text.strip() or unknown:
        raise argparse.ArgumentTypeError(f"expected policies from {', '.join(POLICIES)} (or none), got {text!r}")
    return got


def _sensor(text: str) -> str:
    got = {"ensenso": "Ensenso", "realsense": "RealSense", "exact": "exact"}.get(text.strip().lower())
    if got is None:
        raise argparse.ArgumentTypeError(f"expected Ensenso, RealSense or exact, got {text!r}")
    return got


def _methods(text: str) -> tuple[str, ...]:
    from activepose.baselines import check_methods

    try:
        return check_methods(x.strip() for x in text.split(","))
    except InputError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _ablations(text: str) -> tuple[str, ...]:
    from activepose.pipeline.ablations import ABLATIONS

    got = tuple(x.strip() for x in text.split(",") if x.strip())
    unknown = [x for x in got if not all(y in ABLATIONS for y in x.split("+"))]
    if unknown or len(set(got)) != len(got):
        raise argparse.ArgumentTypeError(f"expected distinct ablations from {', '.join(ABLATIONS)}, got {text!r}")
    return got


def _without_bin(config):
    """``config`` without the synthetic bin as workspace, unless ``--config`` gave one: TOD's world is its capture
    table's frame, where that box is nowhere near the object, and a scene's single object needs no defence against
    pairing identical parts."""
    from dataclasses import replace

    from activepose.estimate.config import DEFAULT_WORKSPACE

    a = config.scene.association
    if a.workspace != DEFAULT_WORKSPACE:
        return config
    return replace(config, scene=replace(config.scene, association=replace(a, workspace=None)))


def add_arguments(p) -> None:
    from activepose.pipeline.evaluation import EvaluationConfig

    d = EvaluationConfig.__dataclass_fields__
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--dataset", metavar="DIR", help="BOP-layout dataset folder")
    g.add_argument("--robi", metavar="DIR", help="ROBI root (with --object, --part/--model)")
    g.add_argument("--tod", metavar="DIR", help="TOD (KeyPose) root (with --object, --model)")
    p.add_argument("--object", metavar="NAME", help="ROBI/TOD object: Zigzag, mug_0[/texture_5*]")
    p.add_argument("--sensor", default="Ensenso", type=_sensor, metavar="S",
                   help="ROBI camera, RGB-D depth: Ensenso|RealSense|exact")
    p.add_argument("--scenes", type=positive_int, metavar="N", help="evaluate only the first N scenes")
    p.add_argument("--view-counts", type=positive_int_list, default=d["view_counts"].default, metavar="N,N",
                   help="fixed view counts (default {})".format(",".join(map(str, d["view_counts"].default))))
    p.add_argument("--policies", type=_policies, default=d["policies"].default, metavar="P,P",
                   help="NBV policies (default: all; none: no active runs)")
    p.add_argument("--methods", type=_methods, default=(OURS,), metavar="M,M",
                   help="ours (default), cosypose-{line2d-multiscale,line2d-depth,pvnet}")
    p.add_argument("--pvnet-weights", metavar="PT", help="cosypose-pvnet's weights file (none are shipped)")
    p.add_argument("--ablations", type=_ablations, default=(), metavar="A,A",
                   help="ours with a switch off: edge,sequential,ray,mixture,align[+..]")
    p.add_argument("--init-views", type=positive_int, default=d["init_views"].default, metavar="N",
                   help=f"initial views of the active runs (default {d['init_views'].default})")
    p.add_argument("--max-views", type=positive_int, default=d["max_views"].default, metavar="N",
                   help=f"view budget of the active runs (default {d['max_views'].default})")
    p.add_argument("--seeds", type=positive_int, default=d["seeds"].default, metavar="N",
                   help="runs of the random policy")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder (report.md, CSVs, PNGs)")
    add_ray(p, "bins")
    add_measurements(p)
    add_part(p)


def run(args) -> int:
    from rich.console import Console

    from activepose.data.bop import list_scenes
    from activepose.pipeline import EvaluationConfig, evaluate_dataset, load_frontend, write_report

    config = pipeline_config(args)  # a bad --config fails here, before any work
    device = resolve_device(args)  # and --device cuda without CUDA
    check_output(args.out, "--out", folder=True)
    connect_ray(args)  # and a --ray address where no cluster answers
    loader = None
    if args.robi:
        from activepose.data.robi import list_robi_scenes, load_robi_scene

        if not args.object:
            raise InputError("--robi needs --object (e.g. Zigzag)")
        if args.sensor == "exact":
            raise InputError("--sensor exact: ROBI's images come from Ensenso or RealSense")
        dataset = Path(args.robi)
        paths = list_robi_scenes(dataset, args.object)
        sensor = args.sensor

        def loader(p):
            return load_robi_scene(p, sensor=sensor)

        model = load_model(args)
    elif args.tod:
        import functools

        from activepose.data.tod import list_tod_scenes, load_tod_scene

        if not args.object or not (args.model or args.part):
            raise InputError("--tod needs --object (e.g. mug_0) and --model (the object's mesh, in the frame of its "
                             "keypoints)")
        dataset = Path(args.tod)
        paths = list_tod_scenes(dataset, args.object)
        if not paths:
            raise InputError(f"{dataset}: no TOD sequences of --object {args.object}")
        loader = functools.partial(load_tod_scene, object_file=args.model)
        loader(paths[0])  # a folder out of TOD's layout fails here, before any work
        model = load_model(args)
        config = _without_bin(config)
    else:
        dataset = Path(args.dataset)
        paths = list_scenes(dataset)
        model = dataset_model(args, dataset)
    if args.scenes:
        paths = paths[: args.scenes]
    depth = None if args.robi else {"Ensenso": "ensenso", "RealSense": "realsense", "exact": None}[args.sensor]
    cfg = EvaluationConfig(view_counts=args.view_counts, policies=args.policies, init_views=args.init_views,
                           max_views=args.max_views, seeds=args.seeds, measurements=args.measurements,
                           methods=tuple(m for m in args.methods if m != OURS), ablations=args.ablations,
                           depth_sensor=depth, pvnet_weights=args.pvnet_weights)
    from activepose.baselines.methods import require

    require(cfg.methods, model, cfg.pvnet_weights)  # before the front end loads
    frontend = None
    if args.measurements == "learned":
        frontend = load_frontend(model, args.weights, config, progress=True, device=device)
    # Each finished bin is kept under the output: a stopped run resumes from them (same settings and weights).
    resume = Path(args.out) / ".resume"
    w = Path(args.weights) if args.weights else None
    key = {"weights": None if w is None else [str(w.resolve()), *([w.stat().st_size, w.stat().st_mtime_ns]
                                                                  if w.exists() else [])],
           "robi": [str(args.robi), args.object, args.sensor] if getattr(args, "robi", None) else None}
    if getattr(args, "tod", None):
        key["tod"] = [str(args.tod), args.object]
    if args.pvnet_weights and Path(args.pvnet_weights).exists():  # retrained in place: the kept bins are stale
        pw = Path(args.pvnet_weights)
        key["pvnet_weights"] = [str(pw.resolve()), pw.stat().st_size, pw.stat().st_mtime_ns]
    from activepose.io import output_lock

    with output_lock(args.out):
        recipe = None
        if args.ray is not None and frontend is not None:  # each Ray worker loads the same front end once
            import functools

            recipe = functools.partial(load_frontend, model, args.weights, config, device=device)
        result = evaluate_dataset(dataset, model, cfg, frontend, scenes=paths, loader=loader, pipeline=config,
                                  resume_dir=resume, resume_key=key, ray=args.ray, frontend_recipe=recipe)
        written = write_report(result, args.out)
        shutil.rmtree(resume, ignore_errors=True)
    console = Console()
    console.print(Path(written["report"]).read_text())
    console.print(f"[green]wrote[/green] {', '.join(str(p) for p in written.values())}")
    return 0
