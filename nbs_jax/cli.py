"""The `nbs` command line: subcommands live in `nbs_jax.commands.<name>`.

Each command module defines `HELP`, `add_arguments(parser)` and `run(args) -> int`.
Errors the user caused (`NbsError`) print as one line and exit with status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from nbs_jax._malloc import tune_malloc
from nbs_jax.errors import NbsError

COMMANDS = ("info", "train", "eval", "predict", "export", "convert", "data", "demo", "compile")
# Commands that keep glibc's malloc defaults unless NBS_MALLOC_TUNING=1: the
# tuning slows training's threads (nbs_jax/_malloc.py has the figures).
UNTUNED_COMMANDS = ("train", "demo")


def _load(name: str):
    try:
        return importlib.import_module(f"nbs_jax.commands.{name}")
    except ModuleNotFoundError as e:
        if e.name == f"nbs_jax.commands.{name}":
            return None
        raise


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="nbs", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        module = _load(name)
        if module is None:
            continue
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    # First, before build_parser imports the commands and with them jax: glibc
    # malloc tuning for XLA:CPU (nbs_jax/_malloc.py; NBS_MALLOC_TUNING=0 to opt out).
    argv = sys.argv[1:] if argv is None else list(argv)
    tune_malloc(default=not argv or argv[0] not in UNTUNED_COMMANDS)
    args = build_parser().parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except NbsError as e:
        print(f"nbs {args.command}: error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print(f"nbs {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
