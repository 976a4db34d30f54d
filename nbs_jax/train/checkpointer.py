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

Nothing is lost to a bad disk or a bad file:

- a write that fails (no space left, a quota, a read-only disk), during a
  save or when an asynchronous save completes, becomes a `WriteFailure`
  naming the checkpoint, the directory and the last complete checkpoint; the
  half-written temporary directory is removed. A save that would not fit in
  the free space (estimated from the last checkpoint's size) is refused
  before anything is written.
- a resume takes the newest checkpoint that restores (`restore_newest`): one
  whose files are unreadable or truncated is moved aside to
  `<step>.corrupt-<time>` (never deleted) with a warning, and the next older
  one is tried. A checkpoint that reads fine but does not fit this run's
  model or optimizer is an error, not a corruption: it is left in place.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from jax.sharding import NamedSharding, PartitionSpec

from nbs_jax.checkpoint import CHECKPOINT_SUBDIR, CorruptCheckpoint, manager, saved_tree
from nbs_jax.config import ConfigDict, config_to_dict
from nbs_jax.data.pipeline import restore_args, save_args
from nbs_jax.errors import CheckpointError, ConfigError, WriteFailure
from nbs_jax.model.scan import LayoutError, layout_of, relayout
from nbs_jax.train import distributed
from nbs_jax.train.state import TrainState, with_shardings

TRAIN_ITEMS = ("params", "opt_state", "data", "config", "meta")


def _host_scalar_data(x: jax.Array) -> np.ndarray:
    """A replicated array's value, readable on every process."""
    return np.asarray(x.addressable_data(0))


_WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EFBIG, errno.EIO}
_WRITE_MESSAGES = {  # substrings of orbax / tensorstore errors -> what failed
    "no space left": "no space left on device",
    "resource_exhausted": "no space left on device",
    "quota": "disk quota exceeded",
    "read-only file system": "read-only file system",
    "file too large": "file too large",
    "error writing": "a write failed",
    "failed writing": "a write failed",
}


def write_failure_reason(error: BaseException) -> str | None:
    """What failed, if `error` (or one it was raised from) is a failed write."""
    while error is not None:
        if isinstance(error, OSError) and error.errno in _WRITE_ERRNOS:
            return {errno.ENOSPC: "no space left on device"}.get(
                error.errno, error.strerror or "a write failed"
            )
        text = str(error).lower()
        for needle, reason in _WRITE_MESSAGES.items():
            if needle in text:
                return reason
        error = error.__cause__ or error.__context__
    return None


class _QuietWriteFailures(logging.Filter):
    """orbax's writer threads log a failed write (and what fails after it in
    the same temporary save) as ERRORs with tracebacks before the save raises;
    `TrainCheckpointer` turns that into one line, so those records go."""

    def filter(self, record: logging.LogRecord) -> bool:
        text = record.getMessage()
        failed_write = write_failure_reason(Exception(text)) or ".orbax-checkpoint-tmp" in text
        return not ("raised an exception" in text and failed_write)


_QUIET = _QuietWriteFailures()


def _quiet_write_failures() -> None:
    """On the absl logger and on every root handler (records of orbax's own
    loggers reach the root's handlers without passing the absl logger)."""
    for target in (logging.getLogger("absl"), *logging.getLogger().handlers):
        if _QUIET not in target.filters:
            target.addFilter(_QUIET)


def _directory_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def _shapes(tree: Any) -> list[tuple[int, ...]]:
    return sorted(tuple(x.shape) for x in jax.tree.leaves(tree) if hasattr(x, "shape"))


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
        _quiet_write_failures()
        self.root = Path(workdir).expanduser().resolve() / CHECKPOINT_SUBDIR
        self.manager = manager(
            self.root,
            max_to_keep=int(c.keep),
            enable_async_checkpointing=bool(c.async_save),
        )
        self.last_saved: int | None = self.manager.latest_step()
        self._pending: int | None = None  # the step of a save that may still be writing
        self._failed = False

    def latest_step(self) -> int | None:
        return self.manager.latest_step()

    def _complete_steps(self) -> list[int]:
        """Steps whose directory is final (orbax renames a save into place
        only once it is whole)."""
        if not self.root.is_dir():
            return []
        return sorted(int(d.name) for d in self.root.iterdir() if d.is_dir() and d.name.isdigit())

    def _write_failure(self, step: int, error: BaseException, reason: str) -> WriteFailure:
        """The one-line error of a failed save of `step`, its temporary files removed."""
        self._failed = True
        with contextlib.suppress(Exception):  # its writer threads stop before the cleanup
            self.manager.wait_until_finished()
        for tmp in self.root.glob(f"{step}.orbax-checkpoint-tmp*"):
            shutil.rmtree(tmp, ignore_errors=True)
        done = [s for s in self._complete_steps() if s != step]
        safe = (
            f"the last complete checkpoint is {done[-1]} ({self.root / str(done[-1])})"
            if done
            else "no complete checkpoint exists yet"
        )
        return WriteFailure(
            f"{reason} while saving checkpoint {step} to {self.root}; {safe}; free space "
            "(or fix the disk) and rerun the same command to resume"
        )

    def _check_free_space(self, step: int) -> None:
        """Refuses a save that the free space cannot hold, before writing anything."""
        done = self._complete_steps()
        if not done or jax.process_index() != 0:
            return
        need = _directory_bytes(self.root / str(done[-1]))
        free = shutil.disk_usage(self.root).free
        if need > free:
            # An earlier asynchronous save that never completed ran out first.
            unfinished = self._pending is not None and any(
                self.root.glob(f"{self._pending}.orbax-checkpoint-tmp*")
            )
            raise self._write_failure(
                self._pending if unfinished else step,
                OSError(errno.ENOSPC, "no space"),
                f"no space left on device ({free / 2**20:.1f} MiB free, the last checkpoint "
                f"took {need / 2**20:.1f} MiB)",
            )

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
        if self._pending is not None and not self.manager.is_saving_in_progress():
            try:  # an asynchronous save that failed since: name it, not this one
                self.manager.check_for_errors()
            except Exception as e:
                reason = write_failure_reason(e)
                if reason is None:
                    raise
                raise self._write_failure(self._pending, e, reason) from e
        self._check_free_space(step)
        # An asynchronous save of an earlier step reports its failure when the
        # next one starts.
        earlier = self._pending if self.manager.is_saving_in_progress() else None
        try:
            self._save(step, state, data_iterator, config, meta)
        except WriteFailure:
            raise
        except Exception as e:
            failed = step if earlier is None else earlier
            reason = write_failure_reason(e)
            if reason is None:
                raise
            raise self._write_failure(failed, e, reason) from e
        self._pending = step
        self.last_saved = step

    def _save(self, step, state, data_iterator, config, meta) -> None:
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

    def restore_newest(
        self, abstract: TrainState, shardings: TrainState, data_iterator: Any
    ) -> tuple[int, TrainState, dict[str, Any]] | None:
        """(step, state, meta) of the newest checkpoint that restores, moving
        corrupt newer ones aside (see the module doc); None without checkpoints."""
        moved = []
        for step in sorted(self.manager.all_steps(), reverse=True):
            try:
                state, meta = self.restore(step, abstract, shardings, data_iterator)
            except CorruptCheckpoint as e:
                moved.append(self._move_aside(step, e))
                continue
            return step, state, meta
        if moved:
            raise CheckpointError(
                f"no checkpoint under {self.root} restores; moved aside (kept): " + "; ".join(moved)
            )
        return None

    def _move_aside(self, step: int, error: CheckpointError) -> str:
        directory = self.root / str(step)
        aside = self.root / f"{step}.corrupt-{time.strftime('%Y%m%d-%H%M%S')}"
        if jax.process_index() == 0:
            directory.rename(aside)
        distributed.barrier(f"checkpoint-{step}-moved-aside")
        self.manager.reload()
        line = f"{directory} -> {aside.name}: {error}"
        print(
            f"warning: checkpoint {step} does not restore, moved aside to {aside} ({error}); "
            "trying the previous one",
            file=sys.stderr,
        )
        return line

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
        try:
            saved_params = saved_tree(directory / "params")
            saved_opt = saved_tree(directory / "opt_state")
        except CheckpointError as e:  # unreadable metadata: the files are damaged
            raise CorruptCheckpoint(str(e)) from e
        # A checkpoint of the other layer layout (model.scan_layers) restores in
        # its own layout, sharded as the current one would be, then converts.
        saved_layout = layout_of(saved_params)
        run_layout = layout_of(abstract.params)
        try:
            target = relayout(with_shardings(abstract, shardings), run_layout, saved_layout)
        except LayoutError as e:
            raise CheckpointError(
                f"{directory}: this run's model cannot take the checkpoint's layer layout ({e}); "
                "was it saved with another model.depth?"
            ) from e
        # What reads fine but does not fit this run is a mismatch, not damage.
        if _shapes(saved_params) != _shapes(target.params) or _shapes(saved_opt) != _shapes(
            target.opt_state
        ):
            raise CheckpointError(
                f"{directory} does not fit this run's model or optimizer (its parameter or "
                "optimizer-state shapes differ); was it written with another config? Use "
                "another --workdir, or init_from.checkpoint for its parameters"
            )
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
        except Exception as e:  # orbax raises many types for a missing or corrupt item
            raise CorruptCheckpoint(
                f"cannot restore the training state from {directory}: {e}"
            ) from e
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
        try:
            self.manager.wait_until_finished()
        except Exception as e:
            reason = write_failure_reason(e)
            if reason is None or self._pending is None:
                raise
            raise self._write_failure(self._pending, e, reason) from e

    def close(self) -> None:
        try:
            self.wait()
        except WriteFailure:
            if not self._failed:
                raise
        finally:
            if not self._failed:
                self.manager.close()
