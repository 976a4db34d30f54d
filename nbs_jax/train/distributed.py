"""Joining a multi-process run (`jax.distributed.initialize`), and starting
new executables in step.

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

`in_step` exists for CPU clusters: gloo builds a communicator the
first time a collective runs and waits a fixed 30 s (hard-coded in XLA) for
its peers. On a loaded host one process can finish compiling the train step
more than 30 s after another, and the first one's collective then fails with
"Gloo context initialization failed: GetKeyValue() timed out". Compiling
ahead of time and meeting at a coordination-service barrier (which has no
such limit) before the first run removes that race on every backend.
"""

from __future__ import annotations

import dataclasses
import itertools
import os
from collections.abc import Callable
from typing import Any

import jax
from jax._src import distributed as jax_distributed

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


BARRIER_TIMEOUT_S = 3600  # compilation of a ViT-L step on a slow host takes minutes
_barrier_ids = itertools.count()


def barrier(name: str, timeout_s: float = BARRIER_TIMEOUT_S) -> None:
    """Waits until every process arrives; a no-op in a one-process run.

    It uses the coordination service, not a collective, so it costs no
    communicator and works before any executable has run.
    """
    client = jax_distributed.global_state.client
    if jax.process_count() == 1 or client is None:
        return
    # Every process calls barriers in the same order, so the counter agrees.
    client.wait_at_barrier(f"nbs:{name}:{next(_barrier_ids)}", int(timeout_s * 1000))


def all_gather_text(name: str, value: str, timeout_s: float = BARRIER_TIMEOUT_S) -> list[str]:
    """Every process's `value`, in process order; `[value]` in a one-process run.

    Through the coordination service's key-value store, like `barrier`: it
    needs no collective, so processes can agree on a decision (a restore
    verdict, a free-space check) before any of them enters a collective that
    the others would leave hanging."""
    client = jax_distributed.global_state.client
    if jax.process_count() == 1 or client is None:
        return [value]
    key = f"nbs:{name}:{next(_barrier_ids)}"
    client.key_value_set(f"{key}/{jax.process_index()}", value)
    return [
        client.blocking_key_value_get(f"{key}/{i}", int(timeout_s * 1000))
        for i in range(jax.process_count())
    ]


def in_step(jitted: Any) -> Callable[..., Any]:
    """`jitted`, except that in a multi-process run every new argument signature
    is compiled ahead of time and first run only once all processes have
    compiled it, so that their first collectives start together (see above).
    Wrap after `jax.distributed.initialize`; call under the function's mesh."""
    if jax.process_count() == 1:
        return jitted
    executables: dict[Any, Any] = {}

    def call(*args: Any) -> Any:
        leaves, tree = jax.tree.flatten(args)
        signature = tree, tuple((x.shape, x.dtype) for x in leaves)
        if signature not in executables:
            executables[signature] = jitted.lower(*args).compile()
            barrier("compiled")
        return executables[signature](*args)

    return call
