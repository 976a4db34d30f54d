"""`nbs compile`: will a config fit a TPU slice, and how fast can it be?

    nbs compile --config stage2_highres_1932x1330 --topology v5p:4x4x4 [--set ...]
        [--functions train_step,eval_step,forward] [--json] [--save FILE]

Compiles the config's train step, eval step and inference forward with the
real XLA:TPU compiler for the topology (libtpu, no TPU needed: `pip install
-e '.[tpu]'`) and prints per chip the HBM fit, compiled against ideal FLOPs,
collectives and a roofline bound (nbs_jax.aot.report). `--json` prints one
object per function; `--save` writes the serialized train-step executable.
"""

from __future__ import annotations

import argparse
import json
import sys

from nbs_jax.commands import add_overrides
from nbs_jax.config import load_config
from nbs_jax.errors import ConfigError

HELP = "compile a config's steps for a TPU topology from this host: HBM fit, FLOPs, collectives"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="config file or name in configs/")
    parser.add_argument(
        "--topology", required=True, help="TPU slice, e.g. v5e:2x2, v5p:4x4x4, v6e:16x16"
    )
    add_overrides(parser, "model.attention=pallas_tpu")
    parser.add_argument(
        "--functions",
        default="train_step,eval_step,forward",
        help="comma-separated subset of train_step, eval_step, forward",
    )
    parser.add_argument("--json", action="store_true", help="one JSON object per function")
    parser.add_argument("--save", metavar="FILE", help="write the serialized train step here")
    parser.add_argument("--hlo", metavar="DIR", help="write each function's optimized HLO here")


def run(args: argparse.Namespace) -> int:
    from nbs_jax.aot import report, topology

    functions = tuple(f.strip() for f in args.functions.split(",") if f.strip())
    unknown = [f for f in functions if f not in report.FUNCTIONS]
    if unknown or not functions:
        raise ConfigError(
            f"--functions must name some of {report.FUNCTIONS}, got {args.functions!r}"
        )
    topology.parse(args.topology)  # a bad name fails before the config loads
    topology.require_libtpu()
    config = load_config(args.config, args.overrides)
    for row in report.compile_config(
        config, args.topology, functions, save=args.save, hlo_dir=args.hlo
    ):
        if args.json:
            print(json.dumps(row))
        else:
            print(report.format_row(row))
        sys.stdout.flush()
    return 0
