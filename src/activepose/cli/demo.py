"""``activepose demo``: the whole pipeline on a fresh synthetic bin of a built-in part, offline, on CPU."""

from __future__ import annotations

import contextlib
import sys

from ._common import (
    POLICIES,
    add_config,
    add_device,
    add_recorder,
    open_recorder,
    pipeline_config,
    positive_int,
    resolve_device,
)

HELP = "the whole pipeline on a fresh synthetic bin of the default part (offline, CPU)"
USAGE = "activepose demo [--part NAME] [--policy P] [--out DIR] [options]"


def add_arguments(p) -> None:
    from activepose.pipeline.demo import DemoConfig
    from activepose.synth.randomize import MATERIALS

    d = DemoConfig()
    p.add_argument("--out", default="activepose-demo", metavar="DIR", help="output folder (default %(default)s)")
    p.add_argument("--part", default=d.part, metavar="NAME", help=f"built-in part (default {d.part})")
    p.add_argument("--parts", type=int, default=d.parts, metavar="N", help=f"parts in the bin (default {d.parts})")
    p.add_argument("--init-views", type=int, default=d.init_views, metavar="N",
                   help=f"initial views (default {d.init_views})")
    p.add_argument("--max-views", type=int, default=d.max_views, metavar="N",
                   help=f"view budget (default {d.max_views})")
    p.add_argument("--policy", choices=POLICIES, default=d.policy, metavar="P",
                   help=f"{', '.join(POLICIES)} (default {d.policy})")
    p.add_argument("--material", choices=MATERIALS, default=d.material, metavar="M",
                   help=f"{', '.join(MATERIALS)} (default {d.material})")
    p.add_argument("--seed", type=int, default=d.seed, help=f"seed of the bin (default {d.seed})")
    p.add_argument("--weights", metavar="PT", help="weights file (default: the part's shipped ones)")
    p.add_argument("--threads", type=positive_int, metavar="N", help="torch CPU threads")
    add_device(p)
    add_config(p)
    add_recorder(p)
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args) -> int:
    from rich import box
    from rich.console import Console
    from rich.table import Table

    from activepose.pipeline import DemoConfig, run_demo

    cfg = DemoConfig(part=args.part, parts=args.parts, init_views=args.init_views, max_views=args.max_views,
                     policy=args.policy, material=args.material, seed=args.seed, weights=args.weights,
                     pipeline=pipeline_config(args))
    device = resolve_device(args)  # --device cuda without CUDA: stop before the bin is made
    recorder = open_recorder(args)  # and a --rerun path that cannot be written
    # A log or pipe gets rich's 80 columns, which truncates the table: give it room there.
    console = Console(width=None if sys.stdout.isatty() else 120)
    console.print(f"[bold]activepose demo[/bold]: {cfg.parts} × {cfg.part} in a bin, 55 candidate views, "
                  f"{cfg.init_views} initial views, {cfg.policy} up to {cfg.max_views}")

    def step(r):
        chosen = "initial views" if r.chosen is None else f"view {r.chosen} chosen ({r.reason})"
        console.print(f"  {len(r.views)} views: {chosen}; {r.n_objects} parts; entropy {r.entropy:.1f} nats; "
                      f"ADD* {100 * r.add_rate:.1f} %, (5 mm, 10°) {100 * r.strict_rate:.1f} %")

    with recorder or contextlib.nullcontext():  # the recording is moved into place at the end, removed on an error
        res = run_demo(args.out, cfg, progress=not args.quiet, log_step=step, device=device, recorder=recorder)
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
    if recorder is not None and recorder.path is not None:
        console.print(f"[green]wrote[/green] {recorder.path} (rerun's recording)")
    return 0
