"""``activepose model list | inspect | preview``: the built-in parts and a CAD model's properties."""

from __future__ import annotations

import json
import logging
from pathlib import Path

from ._common import add_renderer, positive_int

HELP = "built-in parts and CAD model inspection"

log = logging.getLogger("activepose")


def add_arguments(p) -> None:
    sub = p.add_subparsers(dest="model_command", required=True)
    sub.add_parser("list", help="print the built-in parts").set_defaults(run=run_list)
    i = sub.add_parser("inspect", help="diameter, extents and symmetries detected from the mesh")
    i.add_argument("file", help="PLY/STL/OBJ mesh")
    i.add_argument("--write-info", metavar="JSON", help="write a BOP models_info.json with the detected symmetries")
    i.add_argument("--json", action="store_true", help="print the full report as JSON")
    i.add_argument("--units", choices=["mm", "m", "in", "auto"], default="auto", help="mesh units (default: auto)")
    i.set_defaults(run=run_inspect)
    v = sub.add_parser("preview", help="picture of a part: matte, metal, transparent and its edge map")
    v.add_argument("name", help="built-in part name or a mesh file")
    v.add_argument("--out", required=True, help="PNG to write")
    v.add_argument("--size", type=positive_int, default=256, help="tile size in pixels")
    add_renderer(v)
    v.set_defaults(run=run_preview)


def run(args) -> int:  # pragma: no cover - argparse always picks a subcommand's run
    raise SystemExit("activepose model: choose list, inspect or preview")


def run_list(args) -> int:
    from rich.console import Console
    from rich.table import Table

    from activepose.objects import DEFAULT_PART, describe_parts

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


def run_inspect(args) -> int:
    from rich.console import Console

    from activepose.objects import (
        ObjectModel,
        describe_inspection,
        detect_symmetries,
        inspect_model,
        write_models_info,
    )

    report = inspect_model(args.file)
    con = Console()
    if args.json:
        con.print_json(json.dumps(report, default=str))
    else:
        con.print(describe_inspection(report))
    if args.write_info:
        model = ObjectModel.from_file(args.file, models_info=None, units=args.units)
        entry = model.to_models_info_entry()
        entry.update(detect_symmetries(model).to_models_info())
        write_models_info({model.obj_id or 1: entry}, args.write_info)
        log.info("wrote %s", args.write_info)
    return 0


def run_preview(args) -> int:
    from PIL import Image

    from activepose.objects import ObjectModel, builtin_part
    from activepose.render.preview import preview_image

    model = ObjectModel.from_file(args.name) if Path(args.name).exists() else builtin_part(args.name)
    img = preview_image(model, size=args.size, backend=args.renderer)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp.png")
    Image.fromarray(img).save(tmp)
    tmp.replace(out)
    log.info("wrote %s", out)
    return 0
