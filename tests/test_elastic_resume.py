"""A run checkpointed on one process count resumes on another, as a preempted
pod slice that comes back in another shape; and when only one process sees a
fault, every process takes the same decision.

Processes are real (launch/local_multiprocess.py, gloo CPU collectives). The
runs log their sample ids (`train.log_sample_ids`), so the tests check that
each step trains on exactly the samples of an uninterrupted run.
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import TINY_MODEL, train_command

from nbs_jax.train.writers import read_jsonl

REPO = Path(__file__).resolve().parent.parent
STEPS = 6
OVERRIDES = [
    *TINY_MODEL,
    "resolution=(28,56)",
    "data.train=(('synthetic:1000@seed=5,max_disp=12', 1.0),)",
    "data.workers=0",
    "train.batch_size=8",
    "train.log_every=1",
    "train.log_sample_ids=true",
    "optim.warmup_steps=2",
    f"optim.total_steps={STEPS}",
    "mesh.fsdp=2",
    "mesh.dcn_data=-1",
    "checkpoint.every=3",
    "eval.every=0",
]


def _run(tmp_path, workdir, processes, steps=STEPS, *extra, site=None, expect=0):
    """`nbs train` to `steps` on `processes` processes x (4 / processes) devices."""
    command = train_command(workdir, [*OVERRIDES, f"train.steps={steps}", *extra])
    env = dict(os.environ)
    if site is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(site), env.get("PYTHONPATH", "")])
    if processes == 1:
        env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
        proc = subprocess.run(command, env=env, capture_output=True, text=True, timeout=900)
        logs = proc.stdout + proc.stderr
    else:
        logs_dir = tmp_path / f"logs-{workdir.name}-{steps}"
        launcher = [sys.executable, str(REPO / "launch" / "local_multiprocess.py"),
                    "--processes", str(processes), "--devices", str(4 // processes),
                    "--log-dir", str(logs_dir), "--timeout", "900", "--", *command]  # fmt: skip
        proc = subprocess.run(launcher, env=env, capture_output=True, text=True, timeout=1000)
        logs = (
            proc.stdout
            + proc.stderr
            + "\n".join(p.read_text() for p in sorted(logs_dir.glob("proc_*.log")))
        )
    assert proc.returncode == expect, logs[-5000:]
    return logs


def _losses(workdir):
    return {r["step"]: r for r in read_jsonl(workdir / "metrics.jsonl") if "loss" in r}


def _samples(workdir):
    """{step: sorted global stream positions} over every process's sample log."""
    out: dict[int, list[int]] = {}
    for path in (workdir / "sample_ids").glob("*.jsonl"):
        for line in path.read_text().splitlines():
            record = json.loads(line)
            out.setdefault(record["step"], []).extend(row[0] for row in record["ids"])
    return {step: sorted(ids) for step, ids in out.items()}


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("uninterrupted")
    _run(workdir, workdir, 1)
    return workdir


@pytest.fixture(scope="module")
def two_processes_to_step_3(tmp_path_factory):
    """A workdir that 2 processes trained to step 3 (checkpoint 3), trained
    once for the tests that resume a copy of it."""
    root = tmp_path_factory.mktemp("two_processes")
    _run(root, root / "run", 2, steps=3)
    return root / "run"


def _first_half(tmp_path, processes, two_processes_to_step_3):
    """A workdir trained to step 3 on `processes` processes, for this test alone."""
    workdir = tmp_path / "run"
    if processes == 2:
        shutil.copytree(two_processes_to_step_3, workdir)
    else:
        _run(tmp_path, workdir, processes, steps=3)
    return workdir


@pytest.mark.slow
@pytest.mark.parametrize("before, after", [(2, 1), (1, 2)])
def test_resume_on_another_process_count_continues_the_same_run(
    tmp_path, uninterrupted, two_processes_to_step_3, before, after
):
    workdir = _first_half(tmp_path, before, two_processes_to_step_3)
    logs = _run(tmp_path, workdir, after)
    assert f"resumed from {workdir}/checkpoints/3" in logs
    assert f"data order remapped from {before} to {after} process(es)" in logs
    want, got = _losses(uninterrupted), _losses(workdir)
    assert sorted(got) == sorted(want) == list(range(1, STEPS + 1))
    for step in range(1, STEPS + 1):  # the same batches, summed in another order
        for key, rel in (("loss", 1e-5), ("grad_norm", 1e-4), ("param_norm", 1e-5)):
            assert got[step][key] == pytest.approx(want[step][key], rel=rel), (step, key)
    # Every step saw exactly the uninterrupted run's samples: none skipped or repeated.
    seen = _samples(workdir)
    assert seen == _samples(uninterrupted)
    assert seen[4] == list(range(3 * 8, 4 * 8))  # step 4 takes stream positions 24..31


@pytest.mark.slow
def test_a_global_batch_the_new_process_count_cannot_keep_is_refused(
    tmp_path, two_processes_to_step_3
):
    workdir = _first_half(tmp_path, 2, two_processes_to_step_3)
    logs = _run(tmp_path, workdir, 1, STEPS, "train.batch_size=4", expect=2)
    line = [x for x in logs.splitlines() if "error" in x][-1]
    assert "global_batch=8" in line and "global_batch=4" in line


# Process 1 alone sees a fault (a test double of its disk or its reads).
FAULTS = """
import os
if os.environ.get("NBS_PROCESS_ID") == "1":
    fault = os.environ["NBS_TEST_FAULT"]
    import nbs_jax.train.checkpointer as checkpointer
    if fault == "disk-full":
        import shutil
        real = shutil.disk_usage
        checkpointer.shutil = type("shutil", (), {
            "disk_usage": staticmethod(lambda p: real(p)._replace(free=1000)),
        })
    elif fault == "unreadable-4":
        real_tree = checkpointer.saved_tree
        def saved_tree(item):
            if "/checkpoints/4/" in str(item) + "/":
                raise checkpointer.CheckpointError(f"cannot read the parameter metadata of {item}")
            return real_tree(item)
        checkpointer.saved_tree = saved_tree
"""


@pytest.fixture
def faults(tmp_path):
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(FAULTS)
    return site


@pytest.mark.slow
def test_a_disk_full_that_one_process_sees_stops_every_process(tmp_path, faults, monkeypatch):
    monkeypatch.setenv("NBS_TEST_FAULT", "disk-full")
    workdir = tmp_path / "run"
    # The check needs a previous checkpoint: the second save (step 6) is refused.
    logs = _run(tmp_path, workdir, 2, STEPS, site=faults, expect=75)
    refusals = [x for x in logs.splitlines() if "no space left on device" in x]
    assert len(refusals) >= 2 and all("on process 1" in x for x in refusals)  # both processes
    assert "checkpoint 6" in refusals[0]
    assert sorted(p.name for p in (workdir / "checkpoints").iterdir()) == ["3"]


@pytest.mark.slow
def test_a_checkpoint_that_one_process_cannot_read_is_moved_aside_by_all(
    tmp_path, faults, monkeypatch
):
    workdir = tmp_path / "run"
    _run(tmp_path, workdir, 2, 4, "checkpoint.every=2", "checkpoint.keep=3")
    monkeypatch.setenv("NBS_TEST_FAULT", "unreadable-4")
    logs = _run(tmp_path, workdir, 2, STEPS, "checkpoint.every=2", "checkpoint.keep=3",
                site=faults)  # fmt: skip
    assert "checkpoint 4 does not restore, moved aside" in logs and "seen by process 1" in logs
    assert logs.count(f"resumed from {workdir}/checkpoints/2") == 1  # process 0 prints
    names = sorted(p.name for p in (workdir / "checkpoints").iterdir())
    assert any(n.startswith("4.corrupt-") for n in names) and str(STEPS) in names
