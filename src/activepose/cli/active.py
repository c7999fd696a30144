"""``activepose active``: active pose estimation on a dataset scene, its views the candidates."""

from __future__ import annotations

from ._common import (
    POLICIES,
    add_measurements,
    add_part,
    add_recorder,
    index,
    int_list,
    non_negative_float,
    positive_int,
)
from .estimate import add_output, add_scene, run_session

HELP = "active pose estimation on a dataset scene, its views the candidates"
USAGE = ("activepose active --dataset DIR --scene S --out CSV\n"
         "       [--init-views N | --init V,V] [--max-views N] [--policy P] [options]")


def add_arguments(p) -> None:
    add_scene(p)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--init-views", type=positive_int, default=2, metavar="N",
                   help="start from the first N views (default 2)")
    g.add_argument("--init", type=int_list, metavar="V,V", help="start from these view indices instead, e.g. 3,17")
    p.add_argument("--max-views", type=positive_int, default=6, metavar="N", help="view budget, initial views included "
                   "(default 6)")
    p.add_argument("--policy", choices=POLICIES, default="nbv-occlusion",
                   metavar="P", help=f"{', '.join(POLICIES)} (default nbv-occlusion)")
    p.add_argument("--target", type=index, metavar="ID", help="nbv: reduce the entropy of this object id only")
    p.add_argument("--entropy-threshold", type=non_negative_float, metavar="H",
                   help="stop once the entropy (nats) is below H")
    p.add_argument("--no-templates", action="store_true", help="simulated: no template bank (surface points)")
    add_output(p)
    add_recorder(p)
    add_measurements(p)
    add_part(p)


def run(args) -> int:
    init = args.init if args.init else tuple(range(args.init_views))
    return run_session(args, init, args.max_views, args.policy)
