"""``activepose templates``: a part's LINE-2D template bank at the canonical distance."""

from __future__ import annotations

from dataclasses import replace

from ._common import RENDERERS, add_config, add_part, add_quiet, load_model, positive_float, positive_int

HELP = "build a part's LINE-2D template bank at the canonical distance"

# flag -> TemplateConfig field; unset, the field keeps --config's value (or the default)
FIELDS = {"views": "n_views", "inplane": "n_inplane", "features": "n_features", "renderer": "renderer"}


def add_arguments(p) -> None:
    from activepose.match import TemplateConfig
    from activepose.match.templates import DEFAULT_ROI_SIZE, DEFAULT_Z_R

    d = TemplateConfig()
    add_part(p, "built-in part name (default: zigzag)", dataset=False)
    p.add_argument("--out", required=True, metavar="NPZ", help="bank file to write (.npz, compressed)")
    p.add_argument("--z-r", type=positive_float, default=DEFAULT_Z_R,
                   help=f"canonical distance (m, default {DEFAULT_Z_R})")
    p.add_argument("--roi-size", type=positive_int, default=DEFAULT_ROI_SIZE,
                   help=f"canonical RoI side (px, default {DEFAULT_ROI_SIZE})")
    p.add_argument("--views", type=positive_int, help=f"view directions on the sphere (default {d.n_views})")
    p.add_argument("--inplane", type=positive_int, help=f"in-plane rotations per view (default {d.n_inplane})")
    p.add_argument("--features", type=positive_int, help=f"features per template (default {d.n_features})")
    p.add_argument("--no-prune", action="store_true", help="keep views that are symmetric copies of others")
    p.add_argument("--renderer", choices=RENDERERS, help="OpenGL, the CPU one, or auto (default)")
    add_config(p, "TemplateConfig")
    add_quiet(p)


def template_config(args):
    """The command's :class:`~activepose.match.TemplateConfig`: ``--config`` over its defaults, then the flags."""
    from activepose.config import load_config
    from activepose.match import TemplateConfig

    cfg = load_config(TemplateConfig, args.config) if args.config else TemplateConfig()
    cfg = replace(cfg, **{f: getattr(args, a) for a, f in FIELDS.items() if getattr(args, a) is not None})
    return replace(cfg, prune_symmetric=False) if args.no_prune else cfg


def run(args) -> int:
    from rich.console import Console

    from activepose.match import TemplateBank

    cfg = template_config(args)
    model = load_model(args)
    bank = TemplateBank.build(model, args.z_r, args.roi_size, cfg, progress=not args.quiet)
    out = bank.save(args.out)
    Console(stderr=True).print(
        f"[green]wrote[/green] {out}: {len(bank)} templates ({bank.meta['n_views_kept']} views × {cfg.n_inplane} "
        f"rolls, symmetric views {'pruned' if cfg.prune_symmetric else 'kept'}), z_r = {bank.z_r:.3f} m, "
        f"RoI {bank.roi_size} px, focal {bank.focal:.1f} px, {bank.meta['build_s']:.1f} s")
    return 0
