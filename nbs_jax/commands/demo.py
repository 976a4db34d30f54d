"""`nbs demo`: the whole system on a laptop, with nothing to download.

    nbs demo [--workdir DIR] [--minutes M] [--set KEY=VALUE ...]

Trains a tiny NBS (`configs/demo_cpu.py`) on procedural stereo pairs on the
CPU, then compares it with a constant-disparity baseline and OpenCV's
StereoSGBM on held-out pairs, and writes `results.json`, `*_color.png` and
`loss_curve.png` into the workdir. Ctrl-C saves a checkpoint; the same
command resumes. The workdir is a checkpoint that `nbs predict` and `nbs eval`
take as is.
"""

from __future__ import annotations

import argparse

from nbs_jax.commands import add_overrides

HELP = "train a tiny NBS on CPU (~15 min), evaluate it against a constant and SGBM baseline"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--workdir", default="nbs_demo", metavar="DIR", help="run directory (default: nbs_demo)"
    )
    parser.add_argument(
        "--minutes",
        type=float,
        metavar="M",
        help="training budget on 2 CPU cores (default: the config's, 15); sets the step count, "
        "so a faster machine finishes sooner",
    )
    parser.add_argument(
        "--config", default="demo_cpu", metavar="FILE", help="config (default: demo_cpu)"
    )
    add_overrides(parser, "data.workers=0")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from nbs_jax import demo

    result = demo.run(
        args.workdir,
        args.minutes,
        config_path=args.config,
        overrides=args.overrides,
        progress=not args.no_progress,
    )
    return 0 if result.finished else 130
