"""Joining a multi-process run: `jax.distributed.initialize`, and nothing else.

JAX's own runtime does the work (coordination service, XLA collectives over
ICI/NCCL/gloo). This module only decides whether to call it, and with what:

- explicit values (the `nbs train` flags, or the `NBS_COORDINATOR_ADDRESS`,
  `NBS_NUM_PROCESSES`, `NBS_PROCESS_ID` and `NBS_LOCAL_DEVICE_IDS`
  environment variables that `launch/local_multiprocess.py` sets) are passed
  through;
- anything left unset is auto-detected by JAX itself (Cloud TPU metadata,
  SLURM, Open MPI), which is what the TPU and SLURM launchers rely on.

`mode="auto"` initialises when the environment says there are several
processes (explicit values, `JAX_COORDINATOR_ADDRESS`, SLURM with more than
one task, Open MPI with more than one rank); "on" always; "off" never.
"""

from __future__ import annotations

import dataclasses
import os

import jax

from nbs_jax.errors import ConfigError

MODES = ("auto", "on", "off")


@dataclasses.dataclass(frozen=True)
class DistributedArgs:
    mode: str = "auto"
    coordinator_address: str | None = None
    num_processes: int | None = None
    process_id: int | None = None
    local_device_ids: tuple[int, ...] | None = None

    @classmethod
    def from_env(cls, mode: str = "auto", **explicit) -> DistributedArgs:
        """Explicit values (None = unset) win over the NBS_* environment variables."""
        env = os.environ

        def pick(key, name, parse):
            if explicit.get(key) is not None:
                return explicit[key]
            text = env.get(name)
            if text in (None, ""):
                return None
            try:
                return parse(text)
            except ValueError as e:
                raise ConfigError(f"environment variable {name}={text!r} is malformed") from e

        return cls(
            mode=mode,
            coordinator_address=pick("coordinator_address", "NBS_COORDINATOR_ADDRESS", str),
            num_processes=pick("num_processes", "NBS_NUM_PROCESSES", int),
            process_id=pick("process_id", "NBS_PROCESS_ID", int),
            local_device_ids=pick(
                "local_device_ids",
                "NBS_LOCAL_DEVICE_IDS",
                lambda t: tuple(int(i) for i in t.split(",")),
            ),
        )


def _env_int(name: str) -> int:
    try:
        return int(os.environ.get(name, "1"))
    except ValueError:
        return 1


def wanted(args: DistributedArgs) -> bool:
    """Whether this process should join a multi-process run."""
    if args.mode not in MODES:
        raise ConfigError(f"--distributed must be one of {MODES}, got {args.mode!r}")
    if args.mode != "auto":
        return args.mode == "on"
    if args.coordinator_address or (args.num_processes or 1) > 1:
        return True
    if os.environ.get("JAX_COORDINATOR_ADDRESS"):
        return True
    return _env_int("SLURM_NTASKS") > 1 or _env_int("OMPI_COMM_WORLD_SIZE") > 1


def initialize(args: DistributedArgs) -> bool:
    """Calls `jax.distributed.initialize` if `wanted(args)`; returns whether it did.

    Must run before anything touches a JAX backend.
    """
    if not wanted(args) or jax.distributed.is_initialized():
        return False
    # CPU processes exchange collectives over gloo (the GPU/TPU clients ignore this).
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=args.coordinator_address,
        num_processes=args.num_processes,
        process_id=args.process_id,
        local_device_ids=list(args.local_device_ids) if args.local_device_ids else None,
    )
    return True
