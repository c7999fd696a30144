"""``activepose estimate``: the poses of a dataset scene's parts from given views."""

from __future__ import annotations

import contextlib
from pathlib import Path

from ._common import (
    add_measurements,
    add_part,
    check_output,
    dataset_model,
    index,
    int_list,
    open_recorder,
    pipeline_config,
    resolve_device,
)

HELP = "pose estimation of a dataset scene from given views"
USAGE = "activepose estimate --dataset DIR --scene S --views 0,7,14,21 --out CSV\n       [options]"


def add_scene(p) -> None:
    p.add_argument("--dataset", required=True, metavar="DIR", help="BOP-layout dataset folder")
    p.add_argument("--scene", type=index, required=True, metavar="S", help="scene id")


def add_output(p) -> None:
    p.add_argument("--out", required=True, metavar="CSV", help="BOP results CSV; the JSON goes beside it")
    p.add_argument("--json", metavar="PATH", help="JSON output path (default: --out with .json)")
    p.add_argument("--seed", type=index, default=0, help="simulated measurements and the random policy")


def add_arguments(p) -> None:
    add_scene(p)
    p.add_argument("--views", type=int_list, required=True, metavar="V,V,...", help="view indices, e.g. 0,7,14,21")
    add_output(p)
    add_measurements(p)
    add_part(p)


def run(args) -> int:
    return run_session(args, args.views, len(args.views), "random")


def run_session(args, init_views, max_views: int, policy: str) -> int:
    """:func:`~activepose.pipeline.run_scene` with the command's flags (``estimate`` and ``active``)."""
    from rich.console import Console

    from activepose.io import output_lock
    from activepose.pipeline import run_scene

    config = pipeline_config(args)  # a bad --config fails here, before any work
    device = resolve_device(args)  # and --device cuda without CUDA
    out = check_output(args.out, "--out")
    check_output(args.json or out.with_suffix(".json"), "--json")
    recorder = open_recorder(args)  # --rerun / --viewer (active): a path that cannot be written stops here
    with recorder or contextlib.nullcontext():  # the recording is moved into place at the end, removed on an error
        dataset = Path(args.dataset)
        model = dataset_model(args, dataset)
        extra = dict(templates=not getattr(args, "no_templates", False), target=getattr(args, "target", None),
                     entropy_threshold=getattr(args, "entropy_threshold", None), seed=args.seed, recorder=recorder)
        with output_lock(out):  # a second run into the same CSV while this one runs is an error
            got = run_scene(dataset, args.scene, model, init_views, max_views, policy, args.measurements, config,
                            args.weights, out=args.out, json_path=args.json, device=device, **extra)
    res = got.result
    rrd = "" if recorder is None or recorder.path is None else f", recording {recorder.path}"
    Console(stderr=True).print(
        f"[green]wrote[/green] {got.csv} and {got.json}{rrd}: views {[got.scene.im_ids[v] for v in res.views]} "
        f"({res.stop_reason}), {len(res.estimator.objects())} parts, {res.seconds:.2f} s")
    return 0
