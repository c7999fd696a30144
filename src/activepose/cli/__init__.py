"""The activepose command: a thin layer over the library, one module per command.

Each command module has ``HELP`` (its line in ``activepose --help``), optionally ``USAGE``,
``add_arguments(parser)`` and ``run(args) -> int``. Only the command being run builds its arguments
(they import the library for their defaults), so ``activepose --help`` imports neither torch nor the library.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from ._common import POLICIES

__all__ = ["COMMANDS", "POLICIES", "build_parser", "main"]

COMMANDS = ("demo", "synth", "train", "templates", "estimate", "active", "evaluate", "model")
"""The subcommands, in the order ``--help`` lists them; each is the module of that name."""

log = logging.getLogger("activepose")


def _formatter(prog: str) -> argparse.HelpFormatter:
    return argparse.HelpFormatter(prog, max_help_position=30)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser of every command, or with ``only`` the arguments of that command alone (``""``: none)."""
    p = argparse.ArgumentParser(prog="activepose", formatter_class=_formatter,
                                description="Finds the 6D poses of the parts in a bin from RGB views with known "
                                "camera poses; chooses the next view.")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging and tracebacks")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        mod = importlib.import_module(f"{__name__}.{name}")
        sp = sub.add_parser(name, help=mod.HELP, description=mod.HELP, usage=getattr(mod, "USAGE", None),
                            formatter_class=_formatter)
        if only is None or only == name:
            mod.add_arguments(sp)
            sp.set_defaults(run=mod.run)
    return p


def _command(argv: list[str]) -> str:
    """The command named in ``argv`` (``""`` if none)."""
    return next((a for a in argv if a in COMMANDS), "")


def main(argv: list[str] | None = None) -> int:
    from activepose.errors import InputError

    argv = sys.argv[1:] if argv is None else list(argv)
    args = build_parser(_command(argv)).parse_args(argv)
    from rich.logging import RichHandler

    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(message)s",
                        handlers=[RichHandler(show_time=False, show_path=False)])
    try:
        return int(args.run(args) or 0)
    except (InputError, OSError) as e:  # bad input, or a path that cannot be read or written: the user can fix it
        if args.verbose:
            raise
        print(f"activepose {args.command}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"activepose {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception:  # anything else is a bug in activepose, not in the input
        log.exception("activepose %s failed: this is a bug in activepose. Please report it with the command line "
                      "and this traceback.", args.command)
        return 1
