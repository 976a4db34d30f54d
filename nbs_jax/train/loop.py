"""`train(config, workdir)`: the one training loop, from one CPU to many hosts.

    mesh + rules -> model, optimizer -> state (restored, or born sharded,
    optionally from init_from) -> for each step: this process's batch ->
    global arrays -> jitted step -> log / eval / checkpoint / preemption

Resuming is automatic: a workdir that holds a training checkpoint continues
from its latest step, with the parameters, optimizer state, data iterator
position and rng of that step (init_from is then ignored). The result equals
an uninterrupted run.

Metrics stay on the devices between records (no per-step host sync); at each
record, and before every checkpoint, the losses since the last check are read
and a non-finite one stops the run with the first bad step named. Nothing
after a bad step is ever saved, so the checkpoints left are good ones.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from nbs_jax.config import ConfigDict, save_config
from nbs_jax.data.pipeline import build_train_iterator, to_global_batch
from nbs_jax.errors import NbsError
from nbs_jax.eval.periodic import Evaluator
from nbs_jax.model import abstract_params, build_model
from nbs_jax.optim import build_optimizer
from nbs_jax.train import init_from as init_from_lib
from nbs_jax.train import mesh as mesh_lib
from nbs_jax.train import partitioning
from nbs_jax.train.checkpointer import TrainCheckpointer
from nbs_jax.train.preemption import PreemptionWatcher
from nbs_jax.train.state import TrainState, create_train_state, state_shardings
from nbs_jax.train.step import make_train_step
from nbs_jax.train.workdir_lock import workdir_lock
from nbs_jax.train.writers import MetricWriter


class NonFiniteLossError(NbsError):
    """The loss (or the updated parameters) became NaN or infinite."""


def tokens_per_pair(config: ConfigDict) -> int:
    """Encoder tokens of one stereo pair: 2 views x (cls + registers + patches)."""
    p = config.model.patch_size
    h, w = (int(v) for v in config.resolution)
    return 2 * (1 + config.model.num_registers + (h // p) * (w // p))


def _check_finite(history: list[tuple[int, dict[str, float]]], last_saved: int | None) -> None:
    for step, m in history:
        bad = [k for k in ("loss", "param_norm") if not np.isfinite(m[k])]
        if bad:
            kept = f"step {last_saved}" if last_saved is not None else "none yet"
            raise NonFiniteLossError(
                f"non-finite {' and '.join(bad)} at step {step} (loss {m['loss']}, grad_norm "
                f"{m['grad_norm']}); stopped without saving it. Last good checkpoint: {kept}"
            )


def _mean_record(history: list[tuple[int, dict[str, float]]]) -> dict[str, float]:
    """Mean of each metric over the steps since the last record."""
    keys = history[-1][1].keys()
    return {k: float(np.mean([m[k] for _, m in history])) for k in keys}


class _Throughput:
    """Step time, samples/s and tokens/s over the steps since the last record,
    leaving out the first (compiling) step and time spent on evals and saves."""

    def __init__(self, pairs: int, tokens: int):
        self.pairs, self.tokens = pairs, tokens
        self.start: float | None = None
        self.steps, self.data_wait, self.excluded = 0, 0.0, 0.0

    def begin(self) -> None:
        self.start = time.perf_counter()
        self.steps, self.data_wait, self.excluded = 0, 0.0, 0.0

    def step_done(self, data_wait: float) -> None:
        self.steps += 1
        self.data_wait += data_wait

    @contextlib.contextmanager
    def paused(self):
        t = time.perf_counter()
        try:
            yield
        finally:
            self.excluded += time.perf_counter() - t

    def record(self) -> dict[str, float]:
        """The window's figures (none before a timed step); starts a new window."""
        if self.start is None or not self.steps:
            return {}
        elapsed = time.perf_counter() - self.start - self.excluded
        out = {
            "step_time_s": elapsed / self.steps,
            "samples_per_s": self.pairs * self.steps / elapsed,
            "tokens_per_s": self.pairs * self.tokens * self.steps / elapsed,
            "data_wait_fraction": self.data_wait / elapsed,
        }
        self.begin()
        return out


# Steps timed after the first (compiling) one for `train`'s `on_step_time`.
PROBE_STEPS = 10


def train(
    config: ConfigDict,
    workdir: str | Path,
    on_step_time: Callable[[float], None] | None = None,
) -> TrainState:
    """Trains to `train.steps` in `workdir` (resuming from its newest checkpoint
    that restores); returns the final state. A SIGTERM or Ctrl-C saves the
    current step and returns early. The workdir is locked for the run
    (nbs_jax.train.workdir_lock): a second run on it stops at once.
    `on_step_time(seconds)` is called once, with the mean time of the
    PROBE_STEPS steps after the first (compiling) one."""
    workdir = Path(workdir).expanduser().resolve()
    with workdir_lock(workdir, primary=jax.process_index() == 0):
        return _train(config, workdir, on_step_time)


def _train(
    config: ConfigDict, workdir: Path, on_step_time: Callable[[float], None] | None
) -> TrainState:
    primary = jax.process_index() == 0
    mesh = mesh_lib.make_mesh(config.mesh)
    rules = partitioning.logical_rules(config.mesh, mesh)
    model = build_model(config)

    # Shapes first: nothing is allocated until the state is born sharded.
    tx, schedules = build_optimizer(config, abstract_params(config, model))
    abstract, shardings = state_shardings(model, config, tx, mesh, rules)

    # Processes that hold the same batch rows (a sequence or tensor axis over
    # DCN) read the same samples.
    data_slice = partitioning.process_batch_slice(mesh, rules, int(config.train.batch_size))
    data = build_train_iterator(config, *data_slice)
    checkpoints = TrainCheckpointer(workdir, config)
    notes = [mesh_lib.describe(mesh), f"rules {rules}"]
    meta: dict[str, Any] = {"mesh": dict(mesh.shape)}
    restored = checkpoints.restore_newest(abstract, shardings, data)
    if restored is not None:
        start, state, saved_meta = restored
        notes.append(f"resumed from {checkpoints.root / str(start)}")
        meta["init_from"] = saved_meta.get("init_from")
    else:
        start = 0
        source = init_from_lib.load(config, abstract.params, shardings.params)
        if source is not None:
            notes.append(source.describe())
            meta["init_from"] = source.describe()
            state = create_train_state(
                model, config, tx, shardings, init_from_lib.merge_fn(source), source.loaded
            )
        else:
            state = create_train_state(model, config, tx, shardings)
        if primary:
            workdir.mkdir(parents=True, exist_ok=True)
            save_config(config, workdir / "config.json")

    total = int(config.train.steps)
    writer = MetricWriter(
        workdir,
        enabled=primary,
        total_steps=total,
        start_step=start,
        progress_bar=config.train.progress_bar,
        tensorboard=config.train.tensorboard,
    )
    for note in notes:
        writer.print(note)
    train_step = make_train_step(model, config, tx, schedules, mesh, rules, shardings)
    evaluator = (
        Evaluator(config, model, mesh, rules, shardings.params) if config.eval.every > 0 else None
    )
    batch_sharding = partitioning.batch_sharding(mesh, rules)
    log_every = max(int(config.train.log_every), 1)

    pending: list[tuple[int, dict[str, jax.Array]]] = []  # device metrics not yet read
    history: list[tuple[int, dict[str, float]]] = []  # read, not yet written
    throughput = _Throughput(pairs=int(config.train.batch_size), tokens=tokens_per_pair(config))

    def drain() -> None:
        nonlocal pending
        host = jax.device_get([m for _, m in pending])
        history.extend(
            (s, {k: float(v) for k, v in m.items()})
            for (s, _), m in zip(pending, host, strict=True)
        )
        pending = []
        _check_finite(history, checkpoints.last_saved)

    def save(step: int) -> None:
        drain()  # never save a state that follows a non-finite step
        with throughput.paused():
            checkpoints.save(state, data, config, meta)
        writer.print(f"checkpoint {checkpoints.root / str(step)}")

    step = start
    with contextlib.ExitStack() as cleanup:
        cleanup.callback(writer.close)
        cleanup.callback(checkpoints.close)  # waits for the last async save
        preemption = cleanup.enter_context(PreemptionWatcher())
        while step < total:
            t0 = time.perf_counter()
            local = next(data)
            data_wait = time.perf_counter() - t0
            state, metrics = train_step(state, to_global_batch(local, mesh, batch_sharding))
            step += 1
            pending.append((step, metrics))
            writer.advance()
            if throughput.start is None:  # the first step compiles: time from its end
                jax.block_until_ready(metrics)
                writer.print(f"first step (compilation included): {time.perf_counter() - t0:.1f} s")
                throughput.begin()
                probe = (step, time.perf_counter())
            else:
                throughput.step_done(data_wait)
            if on_step_time is not None and step == probe[0] + PROBE_STEPS:
                jax.block_until_ready(metrics)
                on_step_time((time.perf_counter() - probe[1]) / PROBE_STEPS)
                on_step_time = None

            if step % log_every == 0 or step == total:
                drain()
                record = _mean_record(history)
                history.clear()
                jax.block_until_ready(state.step)
                writer.write(step, {**record, **throughput.record()})

            if evaluator is not None and (step % config.eval.every == 0 or step == total):
                with throughput.paused():
                    writer.write(step, evaluator(state.params))

            if preemption.reached(step):
                save(step)
                writer.print(f"{preemption.signal_name}: saved step {step}, stopping")
                break
            if step % config.checkpoint.every == 0 or step == total:
                save(step)
    return state
