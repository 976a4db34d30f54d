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
- a resume takes the newest checkpoint that restores (`restore_newest`). Why
  one does not decides what happens (nbs_jax.checkpoint.restore_failure_cause):
  only one whose files are missing, truncated or unparseable is moved aside to
  `<step>.corrupt-<time>` (never deleted) with a warning, and the next older
  one is tried. Out of memory, no permission, a storage error that
  `RESTORE_RETRY_DELAYS_S` retries did not clear, or a checkpoint written by
  other library versions stops the run with one line naming the checkpoint
  and the cause; nothing is moved. Neither is a checkpoint that reads but
  does not fit this run's model or optimizer.
- a workdir whose checkpoints were all moved aside never starts again from
  step 0 by itself: that takes `start_over=True` (`nbs train --start-over`).

Every process takes the same decisions (the free-space check, the restore
verdict, a move aside): each reports its own view through the coordination
service (`distributed.all_gather_text`) and all act on the worst one, so a
fault that one process sees stops or redirects them all, before any of them
enters a collective that the others would leave hanging.

The workdir may be on an object store (`gs://`, `s3://`, nbs_jax.storage):
there is no free space to check, and a move aside copies the objects.
"""

from __future__ import annotations

import contextlib
import errno
import json
import logging
import re
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp
from jax.sharding import NamedSharding, PartitionSpec

from nbs_jax import storage
from nbs_jax.checkpoint import (
    CHECKPOINT_SUBDIR,
    RESTORE_CAUSES,
    CorruptCheckpoint,
    RestoreFailure,
    library_versions,
    manager,
    read_meta,
    restore_failure_cause,
    saved_tree,
    version_mismatch,
)
from nbs_jax.config import ConfigDict, config_to_dict
from nbs_jax.data.pipeline import restore_args, save_args
from nbs_jax.errors import CheckpointError, ConfigError, WriteFailure, first_line
from nbs_jax.model.scan import LayoutError, layout_of, relayout
from nbs_jax.train import distributed
from nbs_jax.train.state import TrainState, with_shardings

TRAIN_ITEMS = ("params", "opt_state", "data", "config", "meta")
# Waits before each retry of a restore that failed with a transient storage error.
RESTORE_RETRY_DELAYS_S = (2.0, 10.0, 30.0)
_ASIDE = re.compile(r"^\d+\.corrupt-")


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
        self.root = storage.run_path(workdir) / CHECKPOINT_SUBDIR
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

    def _names(self) -> list[str]:
        return sorted(d.name for d in self.root.iterdir()) if self.root.is_dir() else []

    def _complete_steps(self) -> list[int]:
        """Steps whose directory is final (orbax renames a save into place
        only once it is whole)."""
        return sorted(int(n) for n in self._names() if n.isdigit())

    def moved_aside(self) -> list[str]:
        """Names of the checkpoints moved aside as corrupt (by any run)."""
        return [n for n in self._names() if _ASIDE.match(n)]

    def _write_failure(self, step: int, error: BaseException, reason: str) -> WriteFailure:
        """The one-line error of a failed save of `step`, its temporary files removed."""
        self._failed = True
        with contextlib.suppress(Exception):  # its writer threads stop before the cleanup
            self.manager.wait_until_finished()
        for tmp in self.root.glob(f"{step}.orbax-checkpoint-tmp*"):
            storage.rmtree(tmp)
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
        """Refuses a save that the free space cannot hold, before writing
        anything, on every process if any one of them is short."""
        done = self._complete_steps()
        short = None
        if done and not storage.is_remote(self.root):
            need = _directory_bytes(self.root / str(done[-1]))
            free = shutil.disk_usage(self.root).free
            if need > free:
                short = (
                    f"no space left on device ({free / 2**20:.1f} MiB free, the last checkpoint "
                    f"took {need / 2**20:.1f} MiB)"
                )
        views = distributed.all_gather_text(f"free-space-{step}", json.dumps(short))
        reasons = [(i, json.loads(v)) for i, v in enumerate(views)]
        reasons = [(i, r) for i, r in reasons if r]
        if not reasons:
            return
        index, reason = reasons[0]
        if len(views) > 1:
            reason = f"{reason} on process {index}"
        # An earlier asynchronous save that never completed ran out first.
        unfinished = self._pending is not None and any(
            self.root.glob(f"{self._pending}.orbax-checkpoint-tmp*")
        )
        raise self._write_failure(
            self._pending if unfinished else step, OSError(errno.ENOSPC, "no space"), reason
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
            "versions": library_versions(),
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
        self,
        abstract: TrainState,
        shardings: TrainState,
        data_iterator: Any,
        *,
        start_over: bool = False,
    ) -> tuple[int, TrainState, dict[str, Any]] | None:
        """(step, state, meta) of the newest checkpoint that restores, moving
        corrupt newer ones aside (see the module doc). None without
        checkpoints; with only moved-aside ones, an error unless `start_over`."""
        moved = []
        for step in sorted(self.manager.all_steps(), reverse=True):
            for attempt, delay in enumerate((*RESTORE_RETRY_DELAYS_S, None)):
                kind, message, restored = self._restore_agreed(
                    step, abstract, shardings, data_iterator
                )
                if kind != "transient" or delay is None:
                    break
                print(
                    f"warning: checkpoint {step}: {message}; retrying in {delay:g} s "
                    f"(try {attempt + 2} of {len(RESTORE_RETRY_DELAYS_S) + 1})",
                    file=sys.stderr,
                )
                time.sleep(delay)
            if kind == "ok":
                return step, *restored
            if kind == "corrupt":
                moved.append(self._move_aside(step, message))
                continue
            directory = self.root / str(step)
            if kind == "mismatch":
                raise CheckpointError(message)
            raise RestoreFailure(
                f"checkpoint {directory} was not restored, and nothing was moved: {message}",
                kind,
            )
        if moved and not start_over:
            raise CheckpointError(
                f"no checkpoint under {self.root} restores; moved aside (kept): "
                + "; ".join(moved)
                + ". Rerun with --start-over to start again from step 0"
            )
        aside = self.moved_aside()
        if aside and not start_over:
            raise CheckpointError(
                f"{self.root} holds no checkpoint that restores, only ones moved aside as "
                f"corrupt ({', '.join(aside)}), so this run would start again from step 0; "
                "rerun with --start-over to do that (they are kept), or use another --workdir"
            )
        if aside:
            print(
                f"warning: no checkpoint under {self.root} restores (moved aside, kept: "
                f"{', '.join(aside)}); starting again from step 0 (--start-over)",
                file=sys.stderr,
            )
        return None

    def _restore_agreed(self, step, abstract, shardings, data_iterator):
        """(kind, message, (state, meta) or None): this process's attempt at
        `step`, then the worst verdict over all processes. Kinds: ok, corrupt,
        transient, mismatch, or a cause of RESTORE_CAUSES. Checked in two
        rounds, so that no process enters orbax's collective restore when
        another already knows it cannot."""
        directory = self.root / str(step)
        restored = None
        try:
            target, layouts = self._check(step, abstract, shardings)
            verdict = ("ok", "")
        except Exception as e:
            verdict = self._verdict(directory, e)
        verdict = self._agree(f"restore-check-{step}", verdict)
        if verdict[0] == "ok":
            try:
                restored = self._read(step, target, layouts, shardings, data_iterator)
            except Exception as e:
                verdict = self._verdict(directory, e)
            verdict = self._agree(f"restore-read-{step}", verdict)
        return *verdict, (restored if verdict[0] == "ok" else None)

    @staticmethod
    def _verdict(directory, error: BaseException) -> tuple[str, str]:
        text = first_line(error)
        # Ours (a layout, a shape, a data-order mismatch), raised directly or
        # re-raised by orbax: the checkpoint reads but does not fit this run.
        ours = [e for e in (error, error.__cause__) if isinstance(e, CheckpointError)]
        if ours and not isinstance(ours[0], CorruptCheckpoint):
            return "mismatch", str(ours[0])
        cause = restore_failure_cause(error)
        if cause in ("corrupt", "unknown"):
            # Damage and an unknown error look alike when other library
            # versions wrote the files: never move those aside.
            mismatch = version_mismatch((read_meta(directory) or {}).get("versions"))
            if mismatch:
                return "version", f"{RESTORE_CAUSES['version']} ({mismatch}): {text}"
        if cause == "corrupt":
            return "corrupt", text
        return cause, f"{RESTORE_CAUSES[cause]} ({text})"

    @staticmethod
    def _agree(name: str, verdict: tuple[str, str]) -> tuple[str, str]:
        """The verdict that every process acts on: the gravest one reported
        (stop > retry > move aside > restored), naming the process that saw it."""
        views = distributed.all_gather_text(name, json.dumps(verdict))
        views = [tuple(json.loads(v)) for v in views]
        rank = {"ok": 0, "corrupt": 1, "transient": 2}
        index = max(range(len(views)), key=lambda i: (rank.get(views[i][0], 3), -i))
        kind, message = views[index]
        if len(views) > 1 and kind != "ok":
            message = f"{message} (seen by process {index})"
        return kind, message

    def _move_aside(self, step: int, reason: str) -> str:
        directory = self.root / str(step)
        aside = self.root / f"{step}.corrupt-{time.strftime('%Y%m%d-%H%M%S')}"
        if jax.process_index() == 0:
            storage.move(directory, aside)
        distributed.barrier(f"checkpoint-{step}-moved-aside")
        self.manager.reload()
        print(
            f"warning: checkpoint {step} does not restore, moved aside to {aside} ({reason}); "
            "trying the previous one",
            file=sys.stderr,
        )
        return f"{directory} -> {aside.name}: {reason}"

    def _check(self, step: int, abstract: TrainState, shardings: TrainState):
        """What can be checked of `step` without orbax's collective restore:
        its items, its metadata, and that it fits this run. Returns the
        restore target and the (saved, run) layer layouts."""
        directory = self.root / str(step)
        present = {p.name for p in directory.iterdir()} if directory.is_dir() else set()
        absent = [item for item in TRAIN_ITEMS if item not in present]
        if absent:
            raise CheckpointError(
                f"{directory} is not a training checkpoint (no {', '.join(absent)}); to start a "
                "new run from its parameters use init_from.checkpoint with a fresh workdir"
            )
        if read_meta(directory) is None:
            raise CorruptCheckpoint(f"the meta item of {directory} does not read")
        try:
            saved_params = saved_tree(directory / "params")
            saved_opt = saved_tree(directory / "opt_state")
        except CheckpointError as e:  # unreadable metadata: the files are damaged
            raise CorruptCheckpoint(str(e)) from e.__cause__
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
        return target, (saved_layout, run_layout)

    def _read(self, step, target, layouts, shardings, data_iterator):
        restored = self.manager.restore(
            step,
            args=ocp.args.Composite(
                params=ocp.args.StandardRestore(target.params),
                opt_state=ocp.args.StandardRestore(target.opt_state),
                data=restore_args(data_iterator),
                meta=ocp.args.JsonRestore(),
            ),
        )
        meta = dict(restored["meta"])
        params, opt_state = restored["params"], restored["opt_state"]
        saved_layout, run_layout = layouts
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

    def restore(
        self,
        step: int,
        abstract: TrainState,
        shardings: TrainState,
        data_iterator: Any,
    ) -> tuple[TrainState, dict[str, Any]]:
        """The state saved at `step`, laid out by `shardings`; restores the data
        iterator in place. Returns (state, meta). Raises CorruptCheckpoint,
        RestoreFailure or CheckpointError (see `restore_newest`)."""
        kind, message, restored = self._restore_agreed(step, abstract, shardings, data_iterator)
        if kind == "ok":
            return restored
        if kind == "corrupt":
            raise CorruptCheckpoint(f"cannot restore the training state from "
                                    f"{self.root / str(step)}: {message}")  # fmt: skip
        if kind == "mismatch":
            raise CheckpointError(message)
        raise RestoreFailure(message, kind)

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
