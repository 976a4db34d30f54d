"""`nbs` subcommands: one module each, defining `add_arguments(parser)` and `run(args)`."""

from __future__ import annotations

import argparse


def add_overrides(parser: argparse.ArgumentParser, example: str = "") -> None:
    """`--set KEY=VALUE` (repeatable) into `args.overrides`, for `load_config`."""
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value (repeatable)"
        + (f", e.g. --set {example}" if example else ""),
    )
