"""Goodput and badput of a training job, and slow steps, as a pod user reads them.

The definitions are ml-goodput-measurement's: goodput is the share of the
job's wall time spent in productive training steps; the rest is badput, by
cause. Its cloud backends (Cloud Logging, Cloud Monitoring) cannot run
everywhere, so the same figures are computed here, from timings the loop
takes anyway:

    init        start-up: mesh, model, optimizer, data pipeline, state creation
    restore     reading the checkpoint that the run resumes from
    compile     the first step (compilation, and the first execution)
    data        waiting for the input pipeline
    checkpoint  the blocking part of saves
    eval        periodic evaluation
    preemption  progress lost to a disruption: steps computed after the last
                checkpoint of a run that died, which the resumed run redoes
    other       everything else (logging, profiling, host overhead)

One run of `nbs train` is a segment. `<workdir>/goodput.json` keeps every
segment's figures (updated at each log record, so a killed run leaves its
last ones), and the job's figures add them up: goodput over the wall time
since the job's first start, downtime between segments included (as
ml-goodput-measurement counts it). Times are process 0's clock.
"""

from __future__ import annotations

import contextlib
import json
import statistics
import time
from collections import deque
from collections.abc import Iterator
from typing import Any

from nbs_jax import storage

CAUSES = ("init", "restore", "compile", "data", "checkpoint", "eval", "preemption", "other")
RECORD_NAME = "goodput.json"


class Goodput:
    """This segment's productive time and badput by cause (seconds)."""

    def __init__(self, start: float | None = None):
        self.start = time.time() if start is None else start
        self.productive = 0.0
        self.badput = dict.fromkeys(CAUSES[:-1], 0.0)
        self.last_step: int | None = None
        self.steps = 0

    def add(self, cause: str, seconds: float) -> None:
        self.badput[cause] += max(seconds, 0.0)

    @contextlib.contextmanager
    def timed(self, cause: str) -> Iterator[None]:
        t = time.perf_counter()
        try:
            yield
        finally:
            self.add(cause, time.perf_counter() - t)

    def step(self, step: int, seconds: float) -> None:
        self.productive += max(seconds, 0.0)
        self.last_step, self.steps = step, self.steps + 1

    def figures(self, now: float | None = None) -> dict[str, float]:
        total = max((time.time() if now is None else now) - self.start, 1e-9)
        other = max(total - self.productive - sum(self.badput.values()), 0.0)
        return {
            "total_s": total,
            "productive_s": self.productive,
            **{f"{c}_s": v for c, v in self.badput.items()},
            "other_s": other,
        }


def metrics(figures: dict[str, float], prefix: str) -> dict[str, float]:
    """`{prefix}goodput` and `{prefix}badput/<cause>` as shares of the wall time."""
    total = figures["total_s"]
    out = {f"{prefix}goodput": figures["productive_s"] / total}
    out.update({f"{prefix}badput/{c}": figures[f"{c}_s"] / total for c in CAUSES})
    return out


class JobRecord:
    """`<workdir>/goodput.json`: the segments of the job so far (process 0 writes it)."""

    def __init__(self, workdir: Any, enabled: bool):
        self.path = storage.run_path(workdir) / RECORD_NAME
        self.enabled = enabled
        self.segments: list[dict[str, Any]] = []
        if enabled and self.path.exists():
            with contextlib.suppress(Exception):  # a damaged record restarts the tally
                self.segments = list(json.loads(self.path.read_text())["segments"])

    def lost_to_disruption(self, resumed_at: int) -> float:
        """Seconds of the last segment's steps after `resumed_at` (the restored
        checkpoint's step): what the run that died had computed and lost."""
        if not self.segments:
            return 0.0
        last = self.segments[-1]
        lost = max(int(last.get("last_step") or 0) - resumed_at, 0)
        steps = max(int(last.get("steps") or 0), 1)
        return lost * float(last.get("productive_s", 0.0)) / steps

    def update(self, goodput: Goodput) -> dict[str, float]:
        """Saves this segment's figures; returns the job's (all segments)."""
        now = time.time()
        current = {
            "start": goodput.start,
            "end": now,
            "last_step": goodput.last_step,
            "steps": goodput.steps,
            **goodput.figures(now),
        }
        if self.enabled:
            self.path.write_text(json.dumps({"segments": [*self.segments, current]}, indent=1))
        return self.job([*self.segments, current], now)

    @staticmethod
    def job(segments: list[dict[str, Any]], now: float) -> dict[str, float]:
        start = min(s["start"] for s in segments)
        total = max(now - start, 1e-9)
        out = {"total_s": total, "productive_s": 0.0, **{f"{c}_s": 0.0 for c in CAUSES}}
        for s in segments:
            for key in out:
                if key != "total_s":
                    out[key] += float(s.get(key, 0.0))
        # What lies between segments (a dead run's last seconds, the wait for
        # a new slice) is badput too: counted as other.
        accounted = out["productive_s"] + sum(out[f"{c}_s"] for c in CAUSES)
        out["other_s"] += max(total - accounted, 0.0)
        return out


def summary_line(segment: dict[str, float], job: dict[str, float]) -> str:
    causes = sorted(CAUSES, key=lambda c: -segment[f"{c}_s"])
    badput = ", ".join(
        f"{c} {segment[f'{c}_s'] / segment['total_s']:.1%}" for c in causes if segment[f"{c}_s"]
    )
    return (
        f"goodput {segment['productive_s'] / segment['total_s']:.1%} of this run's "
        f"{segment['total_s']:.0f} s (badput: {badput or 'none'}); job: "
        f"{job['productive_s'] / job['total_s']:.1%} of {job['total_s']:.0f} s"
    )


class StragglerWatch:
    """Flags a step slower than `factor` x the median of the last `window` steps.

    A step's time is the interval between the completions of consecutive
    steps, read one step behind (the host waits for step s-1 only after it has
    dispatched step s), so the device never waits for the host. A `factor` of
    0 turns it off: nothing is waited for or flagged."""

    MIN_STEPS = 5

    def __init__(self, factor: float, window: int = 100):
        self.factor = factor
        self.times: deque[float] = deque(maxlen=window)
        self._previous: tuple[int, Any] | None = None
        self._last_end: float | None = None

    def reset(self) -> None:
        """After a pause (a save, an eval, the compiling step): the next interval
        would include it, so it is not measured."""
        self._last_end = None

    def dispatched(self, step: int, handle: Any) -> tuple[int, float, float] | None:
        """Step `step` was dispatched (`handle`: any of its outputs). Returns
        (step, seconds, median) if the step before it was a straggler."""
        import jax

        if self.factor <= 0:
            return None
        out = None
        if self._previous is not None:
            done_step, done = self._previous
            jax.block_until_ready(done)
            now = time.perf_counter()
            if self._last_end is not None:
                seconds = now - self._last_end
                if len(self.times) >= self.MIN_STEPS:
                    median = statistics.median(self.times)
                    if seconds > self.factor * median:
                        out = (done_step, seconds, median)
                self.times.append(seconds)
            self._last_end = now
        self._previous = (step, handle)
        return out


def parse_profile(text: str) -> tuple[int, int] | None:
    """ "START:STOP" -> (START, STOP): trace from before step START to after step STOP."""
    from nbs_jax.errors import ConfigError

    if not text:
        return None
    try:
        start, stop = (int(v) for v in str(text).split(":"))
    except ValueError:
        raise ConfigError(f"train.profile must be 'START:STOP' (steps), got {text!r}") from None
    if not 1 <= start <= stop:
        raise ConfigError(f"train.profile needs 1 <= START <= STOP, got {text!r}")
    return start, stop
