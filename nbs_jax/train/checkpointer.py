"""Training checkpoints: one orbax CheckpointManager under `<workdir>/checkpoints`.

Every save holds, per step directory (the layout of `nbs_jax.checkpoint`):

    params     the model parameters (sharded save)
    opt_state  the optimizer state (sharded save)
    data       the grain iterator state of every process (grain's handler)
    config     the full config (JSON)
    meta       step, mesh shape, process count, time (JSON)

Saves are asynchronous (`checkpoint.async_save`): the arrays are copied off
the devices, then written in the background while training goes on; the
grain state is written synchronously, so it is the state after exactly the
saved step. `checkpoint.every` is the save interval (the loop also saves at the end
and on preemption) and `checkpoint.keep`
the number of saves kept. Restoring takes the *current* run's shardings as
the target, so a checkpoint written on one mesh restores onto another
(orbax reads each shard it needs). A checkpoint saved with the other layer
layout (`model.scan_layers`, detected from the saved parameter names)
restores in its own layout and is stacked or unstacked on the devices, so
a run can switch layouts on resume. A multi-host run needs a filesystem that
all hosts share (e.g. GCS or NFS).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from jax.sharding import NamedSharding, PartitionSpec

from nbs_jax.checkpoint import CHECKPOINT_SUBDIR, manager, saved_tree
from nbs_jax.config import ConfigDict, config_to_dict
from nbs_jax.data.pipeline import restore_args, save_args
from nbs_jax.errors import CheckpointError, ConfigError
from nbs_jax.model.scan import LayoutError, layout_of, relayout
from nbs_jax.train import distributed
from nbs_jax.train.state import TrainState, with_shardings

TRAIN_ITEMS = ("params", "opt_state", "data", "config", "meta")


def _host_scalar_data(x: jax.Array) -> np.ndarray:
    """A replicated array's value, readable on every process."""
    return np.asarray(x.addressable_data(0))


def _replicated(value: np.ndarray, sharding: NamedSharding) -> jax.Array:
    value = np.asarray(value)
    return jax.make_array_from_callback(value.shape, sharding, lambda index: value[index])


class TrainCheckpointer:
    """Saves and restores the whole training state of a workdir."""

    def __init__(self, workdir: str | Path, config: ConfigDict):
        c = config.checkpoint
        if c.every < 1 or c.keep < 1:
            raise ConfigError(
                f"checkpoint.every and checkpoint.keep must be >= 1, got {c.every}, {c.keep}"
            )
        self.root = Path(workdir).expanduser().resolve() / CHECKPOINT_SUBDIR
        self.manager = manager(
            self.root,
            max_to_keep=int(c.keep),
            enable_async_checkpointing=bool(c.async_save),
        )
        self.last_saved: int | None = self.manager.latest_step()

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def save(
        self,
        state: TrainState,
        data_iterator: Any,
        config: ConfigDict,
        meta: dict[str, Any],
    ) -> None:
        """Saves `state` at its step (asynchronously with `checkpoint.async_save`)."""
        step = int(_host_scalar_data(state.step))
        meta = {
            **meta,
            "step": step,
            "time": time.time(),
            "process_count": jax.process_count(),
        }
        self.manager.save(
            step,
            args=ocp.args.Composite(
                params=ocp.args.StandardSave(state.params),
                opt_state=ocp.args.StandardSave(state.opt_state),
                data=save_args(data_iterator),
                config=ocp.args.JsonSave(config_to_dict(config)),
                meta=ocp.args.JsonSave(meta),
            ),
            force=True,  # the loop decides when (checkpoint.every, the end, preemption)
        )
        self.last_saved = step

    def restore(
        self,
        step: int,
        abstract: TrainState,
        shardings: TrainState,
        data_iterator: Any,
    ) -> tuple[TrainState, dict[str, Any]]:
        """The state saved at `step`, laid out by `shardings`; restores the data
        iterator in place. Returns (state, meta)."""
        directory = self.root / str(step)
        present = {p.name for p in directory.iterdir()} if directory.is_dir() else set()
        absent = [item for item in TRAIN_ITEMS if item not in present]
        if absent:
            raise CheckpointError(
                f"{directory} is not a training checkpoint (no {', '.join(absent)}); to start a "
                "new run from its parameters use init_from.checkpoint with a fresh workdir"
            )
        # A checkpoint of the other layer layout (model.scan_layers) restores in
        # its own layout, sharded as the current one would be, then converts.
        saved_layout = layout_of(saved_tree(directory / "params"))
        run_layout = layout_of(abstract.params)
        try:
            target = relayout(with_shardings(abstract, shardings), run_layout, saved_layout)
        except LayoutError as e:
            raise CheckpointError(
                f"{directory}: this run's model cannot take the checkpoint's layer layout ({e}); "
                "was it saved with another model.depth?"
            ) from e
        try:
            restored = self.manager.restore(
                step,
                args=ocp.args.Composite(
                    params=ocp.args.StandardRestore(target.params),
                    opt_state=ocp.args.StandardRestore(target.opt_state),
                    data=restore_args(data_iterator),
                    meta=ocp.args.JsonRestore(),
                ),
            )
        except CheckpointError:
            raise
        except Exception as e:  # orbax raises many types for a missing/corrupt or mismatched item
            raise CheckpointError(f"cannot restore the training state from {directory}: {e}") from e
        meta = dict(restored["meta"])
        params, opt_state = restored["params"], restored["opt_state"]
        if saved_layout != run_layout:
            # Not donated: stacked and unstacked leaves differ in shape, so XLA
            # could not reuse the buffers (it warns); both copies exist briefly.
            convert = jax.jit(
                lambda tree: relayout(tree, saved_layout, run_layout),
                out_shardings=(shardings.params, shardings.opt_state),
            )
            with jax.set_mesh(shardings.step.mesh):
                params, opt_state = distributed.in_step(convert)((params, opt_state))
        replicated = NamedSharding(shardings.step.mesh, PartitionSpec())
        state = TrainState(
            step=_replicated(np.asarray(meta["step"], np.int32), replicated),
            params=params,
            opt_state=opt_state,
        )
        return state, meta

    def wait(self) -> None:
        self.manager.wait_until_finished()

    def close(self) -> None:
        self.manager.wait_until_finished()
        self.manager.close()
