"""`nbs train --config PATH --workdir DIR [--set k=v ...]`: train, or resume.

Rerunning the same command in the same workdir resumes from its latest
checkpoint. Multi-process runs (TPU pods, SLURM, the local launcher) call
`jax.distributed.initialize` first: see `nbs_jax.train.distributed` and the
scripts in `launch/`.
"""

from __future__ import annotations

import argparse

from nbs_jax.commands import add_overrides

HELP = "train a model (resumes automatically from the workdir's latest checkpoint)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="config file (configs/*.py) or name")
    parser.add_argument("--workdir", required=True, help="checkpoints, metrics.jsonl, tensorboard/")
    add_overrides(parser, "train.batch_size=64")
    parser.add_argument(
        "--start-over",
        action="store_true",
        help="start again from step 0 when every checkpoint of the workdir was moved aside as "
        "corrupt (they are kept); without it such a run stops",
    )
    parser.add_argument(
        "--profile",
        metavar="START:STOP",
        default=None,
        help="write a jax.profiler trace of steps START..STOP to <workdir>/profile "
        "(sets train.profile)",
    )
    dist = parser.add_argument_group(
        "multi-process",
        "unset values come from NBS_* environment variables, else JAX's auto-detection",
    )
    dist.add_argument(
        "--distributed",
        choices=("auto", "on", "off"),
        default="auto",
        help="call jax.distributed.initialize: auto = when the environment shows several processes",
    )
    dist.add_argument("--coordinator-address", default=None, help="host:port of process 0")
    dist.add_argument("--num-processes", type=int, default=None)
    dist.add_argument("--process-id", type=int, default=None)
    dist.add_argument(
        "--local-device-ids",
        default=None,
        help="comma-separated device ids this process uses (e.g. one GPU per process)",
    )


def run(args: argparse.Namespace) -> int:
    # Joining the cluster must precede any use of a JAX backend, so the heavy
    # imports (which may touch one) come after it.
    from nbs_jax.train.distributed import DistributedArgs, initialize

    ids = args.local_device_ids
    initialize(
        DistributedArgs.from_env(
            args.distributed,
            coordinator_address=args.coordinator_address,
            num_processes=args.num_processes,
            process_id=args.process_id,
            local_device_ids=tuple(int(i) for i in ids.split(",")) if ids else None,
        )
    )

    from nbs_jax.config import load_config
    from nbs_jax.train.loop import train

    overrides = list(args.overrides)
    if args.profile:
        overrides.append(f"train.profile={args.profile!r}")
    config = load_config(args.config, overrides)
    train(config, args.workdir, start_over=args.start_over)
    return 0
