"""`train(config, workdir)`: the one training loop, from one CPU to many hosts.

    mesh + rules -> model, optimizer -> state (restored, or born sharded,
    optionally from init_from) -> for each step: this process's batch ->
    global arrays -> jitted step -> log / eval / checkpoint / preemption

Resuming is automatic: a workdir that holds a training checkpoint continues
from its latest step, with the parameters, optimizer state, data iterator
position and rng of that step (init_from is then ignored). The result equals
an uninterrupted run.

Metrics stay on the devices between records; at each record, and before
every checkpoint, the losses since the last check are read and a non-finite
one stops the run with the first bad step named. Nothing after a bad step is
ever saved, so the checkpoints left are good ones.

The workdir may be on an object store (`gs://bucket/run`, nbs_jax.storage):
checkpoints, config.json, the metrics log, TensorBoard events and the lock
all go there. The run may resume on another mesh or process count (the
checkpointer reshards, nbs_jax.data.state remaps the data order).

What a pod user watches (nbs_jax.train.goodput): goodput and badput by cause
in every record and a summary line at the end; steps slower than
`train.straggler_factor` x the median, logged with their step and time; and
`train.profile="START:STOP"`, a jax.profiler trace of those steps in
`<workdir>/profile` (xprof, or TensorBoard's profile plugin).
"""

from __future__ import annotations

import contextlib
import json
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from nbs_jax import storage
from nbs_jax.config import ConfigDict, save_config
from nbs_jax.data.pipeline import build_train_iterator, to_global_batch
from nbs_jax.errors import NbsError
from nbs_jax.eval.periodic import Evaluator
from nbs_jax.model import abstract_params, build_model
from nbs_jax.optim import build_optimizer
from nbs_jax.train import goodput as goodput_lib
from nbs_jax.train import init_from as init_from_lib
from nbs_jax.train import mesh as mesh_lib
from nbs_jax.train import partitioning
from nbs_jax.train.checkpointer import TrainCheckpointer
from nbs_jax.train.preemption import PreemptionWatcher
from nbs_jax.train.state import TrainState, create_train_state, state_shardings
from nbs_jax.train.step import make_train_step
from nbs_jax.train.workdir_lock import WorkdirLock, workdir_lock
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
    *,
    start_over: bool = False,
) -> TrainState:
    """Trains to `train.steps` in `workdir` (resuming from its newest checkpoint
    that restores); returns the final state. A SIGTERM or Ctrl-C saves the
    current step and returns early. The workdir is locked for the run
    (nbs_jax.train.workdir_lock): a second run on it stops at once. A workdir
    whose checkpoints were all moved aside as corrupt starts again from step 0
    only with `start_over`. `on_step_time(seconds)` is called once, with the
    mean time of the PROBE_STEPS steps after the first (compiling) one."""
    goodput = goodput_lib.Goodput()
    workdir = storage.run_path(workdir)
    with workdir_lock(workdir, primary=jax.process_index() == 0) as lock:
        return _train(config, workdir, on_step_time, start_over, lock, goodput)


class _SampleLog:
    """`<workdir>/sample_ids/process_<i>-of-<n>.jsonl` (`train.log_sample_ids`):
    per step, this process's samples as (global position, dataset, index)."""

    def __init__(self, workdir, enabled: bool):
        self._file = None
        if not enabled:
            return
        name = f"process_{jax.process_index()}-of-{jax.process_count()}.jsonl"
        self._file = storage.open_log(workdir / "sample_ids" / name)

    def write(self, step: int, ids: np.ndarray | None) -> None:
        if self._file is not None and ids is not None:
            self._file.write(json.dumps({"step": step, "ids": np.asarray(ids).tolist()}) + "\n")

    def flush(self) -> None:
        if self._file is not None:
            storage.flush_log(self._file)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()


class _Profile:
    """A jax.profiler trace from before step `start` to after step `stop`,
    written to `<workdir>/profile` (through a local folder on an object store).
    `before` and `after` return the seconds they spent starting or stopping
    and writing the trace: badput (other), not step time."""

    def __init__(self, workdir, steps: tuple[int, int] | None, echo: Callable[[str], None]):
        self.workdir, self.steps, self.echo = workdir, steps, echo
        self._local: str | None = None

    def before(self, step: int) -> float:
        if self.steps is None or step != self.steps[0]:
            return 0.0
        started = time.perf_counter()
        remote = storage.is_remote(self.workdir)
        self._local = tempfile.mkdtemp(prefix="nbs-profile-") if remote else None
        target = self._local or str(self.workdir / "profile")
        jax.profiler.start_trace(target)
        return time.perf_counter() - started

    def after(self, step: int, handle: Any) -> float:
        if self.steps is None or step != self.steps[1]:
            return 0.0
        jax.block_until_ready(handle)  # the step itself is step time
        started = time.perf_counter()
        jax.profiler.stop_trace()
        target = self.workdir / "profile"
        if self._local is not None:
            storage.upload_tree(Path(self._local), target)
            shutil.rmtree(self._local, ignore_errors=True)
        self.echo(f"profile of steps {self.steps[0]}-{self.steps[1]}: {target}")
        return time.perf_counter() - started


def _train(
    config: ConfigDict,
    workdir,
    on_step_time: Callable[[float], None] | None,
    start_over: bool,
    lock: WorkdirLock,
    goodput: goodput_lib.Goodput,
) -> TrainState:
    primary = jax.process_index() == 0
    profile_steps = goodput_lib.parse_profile(config.train.profile)
    init_started = time.perf_counter()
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
    with goodput.timed("restore"):
        restored = checkpoints.restore_newest(abstract, shardings, data, start_over=start_over)
    job = goodput_lib.JobRecord(workdir, enabled=primary)
    if restored is not None:
        start, state, saved_meta = restored
        notes.append(f"resumed from {checkpoints.root / str(start)}")
        if data.remapped_from is not None:
            notes.append(
                f"data order remapped from {data.remapped_from} to {jax.process_count()} "
                "process(es), same global batch"
            )
        meta["init_from"] = saved_meta.get("init_from")
        goodput.add("preemption", job.lost_to_disruption(start))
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
            if not storage.is_remote(workdir):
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
    samples = _SampleLog(workdir, bool(config.train.log_sample_ids))
    profile = _Profile(workdir, profile_steps, writer.print)
    stragglers = goodput_lib.StragglerWatch(float(config.train.straggler_factor))
    goodput.add("init", time.perf_counter() - init_started - goodput.badput["restore"])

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

    def goodput_record() -> dict[str, float]:
        segment = goodput.figures()
        totals = job.update(goodput)
        return {**goodput_lib.metrics(segment, ""), **goodput_lib.metrics(totals, "job/")}

    def save(step: int) -> None:
        drain()  # never save a state that follows a non-finite step
        with throughput.paused(), goodput.timed("checkpoint"):
            checkpoints.save(state, data, config, meta)
            writer.flush()
            samples.flush()
        writer.print(f"checkpoint {checkpoints.root / str(step)}")

    step = start
    with contextlib.ExitStack() as cleanup:
        cleanup.callback(writer.close)
        cleanup.callback(samples.close)
        cleanup.callback(checkpoints.close)  # waits for the last async save
        preemption = cleanup.enter_context(PreemptionWatcher())
        while step < total:
            lock.check()
            t0 = time.perf_counter()
            local = next(data)
            data_wait = time.perf_counter() - t0
            goodput.add("data", data_wait)
            profiling = profile.before(step + 1)
            if profiling:
                stragglers.reset()  # the interval that holds it is no step's
            state, metrics = train_step(state, to_global_batch(local, mesh, batch_sharding))
            step += 1
            samples.write(step, data.last_ids)
            pending.append((step, metrics))
            writer.advance()
            if slow := stragglers.dispatched(step, metrics):
                slow_step, seconds, median = slow
                writer.print(
                    f"straggler: step {slow_step} took {seconds:.3f} s, "
                    f"{seconds / median:.1f} x the median step ({median:.3f} s)"
                )
                writer.write(slow_step, {"straggler_step_s": seconds, "median_step_s": median})
            stopped = profile.after(step, metrics)
            if stopped:
                stragglers.reset()
            profiling += stopped  # badput (other): left out of the step's time
            if throughput.start is None:  # the first step compiles: time from its end
                jax.block_until_ready(metrics)
                compiled = time.perf_counter() - t0
                goodput.add("compile", compiled - data_wait - profiling)
                writer.print(f"first step (compilation included): {compiled:.1f} s")
                throughput.begin()
                stragglers.reset()
                probe = (step, time.perf_counter())
            else:
                throughput.step_done(data_wait)
                throughput.excluded += profiling
                goodput.step(step, time.perf_counter() - t0 - data_wait - profiling)
            if on_step_time is not None and step == probe[0] + PROBE_STEPS:
                jax.block_until_ready(metrics)
                on_step_time((time.perf_counter() - probe[1]) / PROBE_STEPS)
                on_step_time = None

            if step % log_every == 0 or step == total:
                drain()
                record = _mean_record(history)
                history.clear()
                jax.block_until_ready(state.step)
                writer.write(step, {**record, **throughput.record(), **goodput_record()})

            if evaluator is not None and (step % config.eval.every == 0 or step == total):
                with throughput.paused(), goodput.timed("eval"):
                    writer.write(step, evaluator(state.params))
                stragglers.reset()

            if preemption.reached(step):
                save(step)
                writer.print(f"{preemption.signal_name}: saved step {step}, stopping")
                break
            if step % config.checkpoint.every == 0 or step == total:
                save(step)
                stragglers.reset()
        segment = goodput.figures()
        writer.print(goodput_lib.summary_line(segment, job.update(goodput)))
    return state
