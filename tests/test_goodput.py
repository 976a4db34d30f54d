"""Goodput and badput by cause, the job record across runs, stragglers, and
`nbs train --profile` (nbs_jax.train.goodput)."""

import json
import os
import subprocess
import time
from types import SimpleNamespace

import jax.numpy as jnp
import pytest
from helpers import TINY_MODEL, train_command

from nbs_jax.errors import ConfigError
from nbs_jax.train import goodput as goodput_lib
from nbs_jax.train.goodput import (
    CAUSES,
    Goodput,
    JobRecord,
    StragglerWatch,
    metrics,
    parse_profile,
    summary_line,
)
from nbs_jax.train.writers import read_jsonl


def _accounted(figures):
    return figures["productive_s"] + sum(figures[f"{c}_s"] for c in CAUSES)


@pytest.fixture
def clock(monkeypatch):
    """goodput's wall clock, set by hand: `clock.now = ...`."""
    fake = SimpleNamespace(now=1000.0, perf_counter=time.perf_counter)
    fake.time = lambda: fake.now
    monkeypatch.setattr(goodput_lib, "time", fake)
    return fake


def test_productive_time_and_every_badput_cause_add_up_to_the_wall_time(clock):
    g = Goodput()
    g.add("init", 1.5)
    g.add("compile", 3.0)
    g.add("data", 0.25)
    g.add("checkpoint", -1.0)  # a clock that went back counts nothing
    with g.timed("eval"):
        time.sleep(0.01)
    for step in (2, 3, 4):
        g.step(step, 0.5)
    figures = g.figures(now=1020.0)
    assert figures["total_s"] == 20.0 and figures["productive_s"] == 1.5
    assert figures["checkpoint_s"] == 0.0 and figures["eval_s"] >= 0.01
    assert figures["other_s"] == pytest.approx(20.0 - 1.5 - 4.75 - figures["eval_s"])
    assert _accounted(figures) == pytest.approx(figures["total_s"], rel=1e-12)
    assert (g.last_step, g.steps) == (4, 3)
    shares = metrics(figures, "job/")
    assert set(shares) == {"job/goodput", *(f"job/badput/{c}" for c in CAUSES)}
    assert sum(shares.values()) == pytest.approx(1.0)
    assert all(0 <= v <= 1 for v in shares.values())
    line = summary_line(figures, figures)
    assert line.startswith("goodput 7.5% of this run's 20 s (badput: other 68.")  # largest first
    assert "compile 15.0%, init 7.5%, data 1.2%" in line and line.endswith("; job: 7.5% of 20 s")
    assert "checkpoint" not in line  # causes that took nothing are left out


def test_the_job_record_spans_segments_and_prices_the_lost_steps(tmp_path, clock):
    # A first run: 10 steps of 0.5 s, its last checkpoint at step 8, then it dies.
    first = Goodput()
    first.add("init", 2.0)
    first.add("compile", 3.0)
    for step in range(1, 11):
        first.step(step, 0.5)
    clock.now = 1020.0
    job = JobRecord(tmp_path, enabled=True).update(first)
    assert job["total_s"] == 20.0 and job["other_s"] == pytest.approx(10.0)

    # 30 s later, a second run resumes from step 8.
    clock.now = 1050.0
    second = Goodput()
    record = JobRecord(tmp_path, enabled=True)
    assert len(record.segments) == 1
    lost = record.lost_to_disruption(8)
    assert lost == pytest.approx(2 * 0.5)  # steps 9 and 10 at the mean step time
    assert record.lost_to_disruption(10) == 0.0 and record.lost_to_disruption(12) == 0.0
    second.add("preemption", lost)
    second.add("restore", 1.0)
    for step in (9, 10):
        second.step(step, 0.5)
    clock.now = 1060.0
    job = record.update(second)
    segments = json.loads((tmp_path / "goodput.json").read_text())["segments"]
    assert [s["last_step"] for s in segments] == [10, 10]
    # The job: both runs and the 30 s between them (other), since the first start.
    assert job["total_s"] == 60.0
    assert job["productive_s"] == pytest.approx(6.0)
    assert job["preemption_s"] == pytest.approx(1.0) and job["restore_s"] == pytest.approx(1.0)
    second_other = 10.0 - 1.0 - 1.0 - 1.0
    assert job["other_s"] == pytest.approx(10.0 + second_other + 30.0)
    assert _accounted(job) == pytest.approx(job["total_s"])
    assert JobRecord.job(segments, 1060.0) == pytest.approx(job)


def test_a_job_record_of_another_process_or_a_damaged_file(tmp_path, clock):
    JobRecord(tmp_path, enabled=False).update(Goodput())
    assert not (tmp_path / "goodput.json").exists()  # only process 0 writes it
    (tmp_path / "goodput.json").write_text('{"segm')
    record = JobRecord(tmp_path, enabled=True)
    assert record.segments == [] and record.lost_to_disruption(5) == 0.0  # the tally restarts


def _steps(watch, first, last, seconds, handle):
    """Dispatches steps first..last, each taking `seconds`; returns what was flagged."""
    flagged = []
    for step in range(first, last + 1):
        if (slow := watch.dispatched(step, handle)) is not None:
            flagged.append(slow)
        time.sleep(seconds)
    return flagged


def test_a_slow_step_is_flagged_with_its_number():
    handle = jnp.zeros(())
    watch = StragglerWatch(factor=3.0)
    normal = 0.05
    # Steps 1..7: the intervals of steps 2..6 fill the minimum history first.
    assert _steps(watch, 1, 7, normal, handle) == []
    assert len(watch.times) == StragglerWatch.MIN_STEPS
    assert _steps(watch, 8, 8, 0.5, handle) == []  # step 8 is slow...
    flagged = _steps(watch, 9, 11, normal, handle)  # ...and is read one step behind
    assert [s for s, _, _ in flagged] == [8], flagged
    _, seconds, median = flagged[0]
    assert seconds >= 0.5 and normal <= median < seconds / 3


def test_the_interval_after_a_pause_is_not_measured():
    handle = jnp.zeros(())
    watch = StragglerWatch(factor=3.0)
    assert _steps(watch, 1, 8, 0.05, handle) == []
    measured = len(watch.times)
    watch.reset()  # a save, an eval: the interval that holds it is no step's
    time.sleep(0.5)
    assert _steps(watch, 9, 9, 0.05, handle) == []
    assert len(watch.times) == measured
    assert _steps(watch, 10, 12, 0.05, handle) == []
    assert len(watch.times) == measured + 3


def test_parse_profile():
    assert parse_profile("2:3") == (2, 3)
    assert parse_profile("5:5") == (5, 5)
    assert parse_profile("") is None
    for bad in ("3:2", "x", "0:1", "2", "1:2:3", "a:b"):
        with pytest.raises(ConfigError, match="train.profile"):
            parse_profile(bad)


# The runs of tests/test_train_loop.py that save at steps 2 and 4 (the same
# programs, so the compilation cache serves both).
OVERRIDES = [
    *TINY_MODEL,
    "resolution=(28,56)",
    "data.train=(('synthetic:1000@seed=3,max_disp=12', 1.0),)",
    "data.workers=0",
    "data.augment.enabled=False",
    "train.batch_size=2",
    "train.steps=4",
    "train.log_every=1",
    "optim.warmup_steps=1",
    "optim.total_steps=4",
    "mesh.data=1",
    "mesh.fsdp=2",
    "checkpoint.every=2",
    "checkpoint.keep=3",
    "eval.every=0",
]


@pytest.mark.slow
def test_a_run_reports_goodput_and_writes_a_profile(tmp_path):
    command = [*train_command(tmp_path, [*OVERRIDES, "train.straggler_factor=3.0"])]
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    proc = subprocess.run(
        [*command, "--profile", "2:3"], env=env, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert f"profile of steps 2-3: {tmp_path / 'profile'}" in proc.stdout
    assert list((tmp_path / "profile").rglob("*.xplane.pb")), proc.stdout
    last = proc.stdout.strip().splitlines()[-1]
    assert last.startswith("goodput ") and "; job: " in last, proc.stdout

    records = [r for r in read_jsonl(tmp_path / "metrics.jsonl") if "loss" in r]
    assert [r["step"] for r in records] == [1, 2, 3, 4]
    for record in records:
        for key in ("goodput", "badput/compile", "job/goodput", "job/badput/other"):
            assert 0 <= record[key] <= 1, (key, record)
    (segment,) = json.loads((tmp_path / "goodput.json").read_text())["segments"]
    assert segment["last_step"] == 4 and segment["steps"] == 3  # the first step compiles
    assert _accounted(segment) == pytest.approx(segment["total_s"])
    # Writing the trace is not training: it is badput (other), not productive time.
    assert segment["other_s"] > segment["productive_s"], segment


def test_a_straggler_report_does_not_hide_its_steps_training_record(tmp_path):
    lines = [
        {"step": 1, "loss": 3.0},
        {"step": 2, "loss": 2.0},
        {"step": 3, "loss": 1.5},
        {"step": 2, "straggler_step_s": 0.9, "median_step_s": 0.1},  # read one step behind
        {"step": 3, "eval/all/epe": 4.0},
        {"step": 3, "loss": 1.4},  # a resumed run logs step 3 again: the last one counts
    ]
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in lines))
    records = read_jsonl(tmp_path / "metrics.jsonl")
    assert [r["step"] for r in records if "loss" in r] == [1, 2, 3]
    assert [r for r in records if r["step"] == 2] == [lines[1], lines[3]]
    assert [r for r in records if r["step"] == 3] == [lines[5], lines[4]]
