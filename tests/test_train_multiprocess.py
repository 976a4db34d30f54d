"""Two processes x four CPU devices (launch/local_multiprocess.py, gloo) train
exactly like one process with eight devices.

The two-process run uses the hybrid mesh (`mesh.dcn_data=-1`: data parallel
across processes, FSDP and sequence parallelism inside each: 13 tokens per
view, padded to 14 and split 2 ways); the one-process run lays the same
(data=2, fsdp=2, sequence=2) mesh over its eight devices; a second two-process
run puts the sequence axis across the processes instead (`mesh.dcn_sequence=2`).
The global batches hold the same
pairs (the pipeline's stream is sharded per process and reassembled with
`jax.make_array_from_process_local_data`), so the losses agree up to the
order of floating-point sums.

Process 1 starts compiling the train step 40 s after process 0 (a
`sitecustomize` delays it), as on a loaded host. gloo waits a fixed 30 s for
a collective's peers, so this run failed with "Gloo context initialization
failed" before `distributed.in_step` made every process wait for the others'
compilation.
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import TINY_MODEL, train_command

from nbs_jax.train.writers import read_jsonl

REPO = Path(__file__).resolve().parent.parent
STEPS = 5
OVERRIDES = [
    *TINY_MODEL,
    "resolution=(28,56)",
    "data.train=(('synthetic:1000@seed=5,max_disp=12', 1.0),)",
    "data.workers=0",
    "train.batch_size=8",
    f"train.steps={STEPS}",
    "train.log_every=1",
    "optim.warmup_steps=2",
    f"optim.total_steps={STEPS}",
    "mesh.fsdp=2",
    "mesh.sequence=2",
    "checkpoint.every=100",
    "eval.every=0",
]


DELAY_S = 40  # > gloo's fixed 30 s

LATE_COMPILER = f"""
import os
if os.environ.get("NBS_PROCESS_ID") == "1":
    import time
    import nbs_jax.train.loop as loop

    def late(*args, _make=loop.make_train_step, **kwargs):
        time.sleep({DELAY_S})
        return _make(*args, **kwargs)

    loop.make_train_step = late
"""


def _train(workdir, *extra):
    return train_command(workdir, [*OVERRIDES, *extra])


def _launch(tmp_path, workdir, *extra, env=None):
    """Two processes x four devices training into `workdir`; returns the logs."""
    launcher = [sys.executable, str(REPO / "launch" / "local_multiprocess.py")]
    proc = subprocess.run(
        [
            *launcher,
            "--processes",
            "2",
            "--devices",
            "4",
            "--log-dir",
            str(tmp_path / "logs"),
            "--timeout",
            "900",
            "--",
            *_train(workdir, *extra),
        ],  # fmt: skip
        env=env,
        capture_output=True,
        text=True,
        timeout=1000,
    )
    logs = "\n".join(p.read_text() for p in sorted((tmp_path / "logs").glob("proc_*.log")))
    assert proc.returncode == 0, proc.stdout + proc.stderr + logs
    return logs


@pytest.fixture(scope="module")
def one_process(tmp_path_factory):
    """Metrics of the one-process run on the same (data=2, fsdp=2, sequence=2) mesh."""
    single = tmp_path_factory.mktemp("single")
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8")
    proc = subprocess.run(_train(single), env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return [r for r in read_jsonl(single / "metrics.jsonl") if "loss" in r]


def _assert_same_training(workdir, one_process):
    a = [r for r in read_jsonl(workdir / "metrics.jsonl") if "loss" in r]
    b = one_process
    assert [r["step"] for r in a] == [r["step"] for r in b] == list(range(1, STEPS + 1))
    for ra, rb in zip(a, b, strict=True):
        for key, rel in (("loss", 1e-5), ("gt_disparity_mean", 1e-6), ("grad_norm", 1e-4),
                         ("param_norm", 1e-5)):  # fmt: skip
            assert ra[key] == pytest.approx(rb[key], rel=rel), (ra["step"], key)


@pytest.mark.slow
def test_two_processes_match_one_process(tmp_path, one_process):
    multi = tmp_path / "multi"
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(LATE_COMPILER)
    path = os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")])
    logs = _launch(tmp_path, multi, "mesh.dcn_data=-1", env=dict(os.environ, PYTHONPATH=path))
    assert "mesh(data=2, fsdp=2, sequence=2, tensor=1) over 8 devices in 2 process(es)" in logs
    _assert_same_training(multi, one_process)
    # Both processes wrote their data iterator state into the shared checkpoint.
    data = multi / "checkpoints" / str(STEPS) / "data"
    assert sorted(p.name for p in data.glob("process_*.json")) == [
        "process_0-of-2.json",
        "process_1-of-2.json",
    ]


@pytest.mark.slow
def test_sequence_axis_across_processes(tmp_path, one_process):
    # mesh.dcn_sequence=2: each process holds one half of every view's tokens
    # and the same batch rows as the other, so both must read the same
    # samples (nbs_jax.train.partitioning.process_batch_slice); K/V all-gathers
    # cross the process boundary.
    multi = tmp_path / "multi"
    logs = _launch(tmp_path, multi, "mesh.sequence=1", "mesh.dcn_sequence=2")
    assert "mesh(data=2, fsdp=2, sequence=2, tensor=1) over 8 devices in 2 process(es)" in logs
    _assert_same_training(multi, one_process)
