"""``activepose evaluate``: the paper's tables and curves for a dataset (markdown, CSV, PNG)."""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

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
USAGE = "activepose evaluate (--dataset DIR | --robi DIR --object NAME) --out DIR\n       [options]"


def _policies(text: str) -> tuple[str, ...]:
    """``"nbv,random"`` → the policies; ``""`` or ``"none"``: no active runs."""
    if text.strip() in ("", "none"):
        return ()
    got = tuple(x.strip() for x in text.split(","))
    unknown = [x for x in got if x not in POLICIES]
    if not text.strip() or unknown:
        raise argparse.ArgumentTypeError(f"expected policies from {', '.join(POLICIES)} (or none), got {text!r}")
    return got


def add_arguments(p) -> None:
    from activepose.pipeline.evaluation import EvaluationConfig

    d = EvaluationConfig.__dataclass_fields__
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--dataset", metavar="DIR", help="BOP-layout dataset folder")
    g.add_argument("--robi", metavar="DIR", help="ROBI root (with --object, --part/--model)")
    p.add_argument("--object", metavar="NAME", help="ROBI object folder, e.g. Zigzag")
    p.add_argument("--sensor", default="Ensenso", choices=["Ensenso", "RealSense"], help="ROBI sensor")
    p.add_argument("--scenes", type=positive_int, metavar="N", help="evaluate only the first N scenes")
    p.add_argument("--view-counts", type=positive_int_list, default=d["view_counts"].default, metavar="N,N",
                   help="fixed view counts (default {})".format(",".join(map(str, d["view_counts"].default))))
    p.add_argument("--policies", type=_policies, default=d["policies"].default, metavar="P,P",
                   help="policies compared (default {}; empty: none)".format(",".join(d["policies"].default)))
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
        dataset = Path(args.robi)
        paths = list_robi_scenes(dataset, args.object)
        sensor = args.sensor

        def loader(p):
            return load_robi_scene(p, sensor=sensor)

        model = load_model(args)
    else:
        dataset = Path(args.dataset)
        paths = list_scenes(dataset)
        model = dataset_model(args, dataset)
    if args.scenes:
        paths = paths[: args.scenes]
    frontend = None
    if args.measurements == "learned":
        frontend = load_frontend(model, args.weights, config, progress=True, device=device)
    cfg = EvaluationConfig(view_counts=args.view_counts, policies=args.policies, init_views=args.init_views,
                           max_views=args.max_views, seeds=args.seeds, measurements=args.measurements)
    # Each finished bin is kept under the output: a stopped run resumes from them (same settings and weights).
    resume = Path(args.out) / ".resume"
    w = Path(args.weights) if args.weights else None
    key = {"weights": None if w is None else [str(w.resolve()), *([w.stat().st_size, w.stat().st_mtime_ns]
                                                                  if w.exists() else [])],
           "robi": [str(args.robi), args.object, args.sensor] if getattr(args, "robi", None) else None}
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
