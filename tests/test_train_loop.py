"""`nbs train` end to end, in subprocesses (so that SIGTERM is real): resume is
exact, SIGTERM leaves a restorable checkpoint, a non-finite loss stops the run.

Every run uses the same config and 2 CPU devices (FSDP over both, so the
checkpoints are sharded), so the persistent compilation cache of conftest.py
compiles each program once for all of them.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import TINY_MODEL, train_command

from nbs_jax.checkpoint import load_checkpoint
from nbs_jax.train.writers import read_jsonl

STEPS = 40
OVERRIDES = [
    *TINY_MODEL,
    "resolution=(28,56)",
    "data.train=(('synthetic:1000@seed=3,max_disp=12', 1.0),)",
    "data.workers=0",
    "data.augment.enabled=False",
    "train.batch_size=4",
    f"train.steps={STEPS}",
    "train.log_every=1",
    "optim.warmup_steps=5",
    f"optim.total_steps={STEPS}",
    "mesh.data=1",
    "mesh.fsdp=2",
    "checkpoint.every=10",
    "checkpoint.keep=2",
    "eval.every=0",
]


def _command(workdir, *extra):
    return train_command(workdir, [*OVERRIDES, *extra])


def _env():
    env = dict(os.environ)
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    return env


def _run(workdir, *extra, timeout=600):
    proc = subprocess.run(
        _command(workdir, *extra), env=_env(), capture_output=True, text=True, timeout=timeout
    )
    return proc


def _losses(workdir):
    return {r["step"]: r for r in read_jsonl(Path(workdir) / "metrics.jsonl") if "loss" in r}


def _data_state(workdir, step):
    path = Path(workdir) / "checkpoints" / str(step) / "data" / "process_0-of-1.json"
    return json.loads(path.read_text())


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    """STEPS steps without interruption (with an eval at the end)."""
    workdir = tmp_path_factory.mktemp("straight")
    proc = _run(workdir, f"eval.every={STEPS}", "eval.samples=4", "eval.batch_size=2")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return workdir


@pytest.fixture(scope="module")
def interrupted(tmp_path_factory):
    """The same run, sent SIGTERM once it has taken a few steps."""
    workdir = tmp_path_factory.mktemp("interrupted")
    proc = subprocess.Popen(
        _command(workdir), env=_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    metrics = workdir / "metrics.jsonl"
    deadline = time.monotonic() + 600
    while proc.poll() is None and time.monotonic() < deadline:
        if metrics.exists() and len(metrics.read_text().splitlines()) >= 3:
            proc.send_signal(signal.SIGTERM)
            break
        time.sleep(0.05)
    output, _ = proc.communicate(timeout=300)
    return workdir, proc.returncode, output


@pytest.mark.slow
def test_sigterm_leaves_a_restorable_checkpoint(interrupted):
    workdir, returncode, output = interrupted
    assert returncode == 0, output
    assert "SIGTERM: saved step" in output, output
    steps = sorted(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit())
    stopped = steps[-1]
    assert 3 <= stopped < STEPS, (steps, output)
    config, params = load_checkpoint(workdir)  # the inference loader accepts it
    assert config.train.steps == STEPS
    assert np.isfinite(params["encoder"]["pos_embed"]).all()
    assert _data_state(workdir, stopped)["nbs_data"]["global_batch"] == 4


@pytest.mark.slow
def test_resume_is_exact(straight, interrupted):
    workdir, _, _ = interrupted
    stopped = max(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit())
    proc = _run(workdir)  # the same command resumes
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert f"resumed from {workdir / 'checkpoints' / str(stopped)}" in proc.stdout

    # The same losses, and the same data (gt_disparity_mean fingerprints each batch).
    a, b = _losses(straight), _losses(workdir)
    assert sorted(a) == sorted(b) == list(range(1, STEPS + 1))
    for step in range(1, STEPS + 1):
        for key in ("loss", "gt_disparity_mean", "grad_norm"):
            assert a[step][key] == b[step][key], (step, key)
    # The same parameters and data iterator position at the end.
    _, params_a = load_checkpoint(straight)
    _, params_b = load_checkpoint(workdir)
    flat_a = {k: v for k, v in _flatten(params_a)}
    for key, value in _flatten(params_b):
        np.testing.assert_array_equal(value, flat_a[key], err_msg=key)
    assert _data_state(straight, STEPS) == _data_state(workdir, STEPS)


@pytest.mark.slow
def test_straight_run_logs_and_evaluates(straight):
    records = read_jsonl(straight / "metrics.jsonl")
    evals = [r for r in records if "eval/all/epe" in r]
    assert [r["step"] for r in evals] == [STEPS]
    assert np.isfinite(evals[0]["eval/all/epe"]) and 0 <= evals[0]["eval/noc/bad1"] <= 100
    last = [r for r in records if "loss" in r][-1]
    for key in ("grad_norm", "update_norm", "param_norm", "lr/muon", "lr/adamw", "samples_per_s",
                "tokens_per_s", "step_time_s"):  # fmt: skip
        assert key in last and np.isfinite(last[key]), key
    assert list((straight / "tensorboard").glob("events.out.tfevents.*"))
    assert json.loads((straight / "config.json").read_text())["train"]["steps"] == STEPS


@pytest.mark.slow
def test_non_finite_loss_stops_naming_the_step(tmp_path):
    # LR(0) = 0, so step 1 changes nothing and is saved; LR(1) = 1e24 overflows
    # the parameters' norm at step 2, which must be named and never saved.
    proc = _run(
        tmp_path,
        "optim.peak_lr=1e30",
        "optim.warmup_steps=1000000",
        "optim.total_steps=2000000",
        "checkpoint.every=1",
    )
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "nbs train: error: non-finite param_norm at step 2" in proc.stderr, proc.stderr
    assert "Last good checkpoint: step 1" in proc.stderr
    saved = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    assert saved == ["1"]


def test_bad_override_is_a_clean_error(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "nbs_jax",
            "train",
            "--config",
            "train_tiny_cpu",
            "--workdir",
            str(tmp_path),
            "--set",
            "train.stepz=3",
        ],  # fmt: skip
        env=_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 2
    assert "unknown config key 'train.stepz'" in proc.stderr


def _flatten(tree, prefix=""):
    for key, value in tree.items():
        if isinstance(value, dict):
            yield from _flatten(value, f"{prefix}{key}/")
        else:
            yield f"{prefix}{key}", np.asarray(value)


@pytest.mark.slow
def test_loss_falls_on_synthetic_data(tmp_path):
    # Two or three CPU minutes. The model starts near 0 px (0.2% of the width) on
    # pairs of 1-16 px disparity. In this budget it mostly learns the scale of the
    # disparities (L1 falls sharply); the gradient-matching term, which needs
    # actual matching, falls far more slowly (see `nbs demo` for longer runs).
    overrides = [
        "model.size=test", "model.width=64", "model.num_heads=4", "model.mlp_dim=128",
        "model.patch_size=8", "model.pos_grid=16", "model.decoder.features=16",
        "model.decoder.out_channels=(16,16,32,32)", "model.decoder.init_disparity=0.002",
        "resolution=(64,128)", "data.workers=0",
        "data.train=(('synthetic:100000@seed=0,max_disp=16,photometric=0', 1.0),)",
        "train.steps=250", "optim.total_steps=250", "optim.warmup_steps=10",
        "optim.peak_lr=1e-3", "train.log_every=5", "eval.every=0", "checkpoint.every=1000",
    ]  # fmt: skip
    sets = [a for item in overrides for a in ("--set", item)]
    command = [sys.executable, "-m", "nbs_jax", "train", "--config", "train_tiny_cpu",
               "--workdir", str(tmp_path), *sets]  # fmt: skip
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=1")
    proc = subprocess.run(command, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    records = [r for r in read_jsonl(tmp_path / "metrics.jsonl") if "loss" in r]
    first, last = records[0], records[-10:]
    for key, ratio in (("loss", 0.9), ("l1", 0.7)):
        late = float(np.mean([r[key] for r in last]))
        assert late < ratio * first[key], (key, first[key], late)


# Four steps of 2 pairs, saved at steps 2 and 4.
SHORT = [
    "train.batch_size=2",
    "train.steps=4",
    "optim.warmup_steps=1",
    "optim.total_steps=4",
    "checkpoint.every=2",
    "checkpoint.keep=3",
]


def _names(workdir):
    return sorted(os.listdir(Path(workdir) / "checkpoints"))


def _records(workdir):
    """Every line of metrics.jsonl (read_jsonl keeps the last of each step)."""
    text = (Path(workdir) / "metrics.jsonl").read_text()
    return [json.loads(line) for line in text.splitlines() if line.strip()]


@pytest.mark.slow
def test_a_workdir_whose_checkpoints_were_moved_aside_never_starts_from_step_0_by_itself(
    tmp_path,
):
    proc = _run(tmp_path, *SHORT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert _names(tmp_path) == ["2", "4"]
    for step in (2, 4):  # every checkpoint truncated
        (tmp_path / "checkpoints" / str(step) / "params" / "_sharding").write_text('{"trunc')
    trained = len(_records(tmp_path))

    # The run that finds them damaged moves them aside, and stops.
    proc = _run(tmp_path, *SHORT)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("nbs train: error: no checkpoint under"), proc.stderr
    assert "moved aside (kept)" in last and "--start-over" in last, last
    aside = _names(tmp_path)
    assert [n.split(".")[0] for n in aside] == ["2", "4"], aside
    assert all(".corrupt-" in n for n in aside), aside

    # A later run stops too, naming what it found.
    proc = _run(tmp_path, *SHORT)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert "only ones moved aside as corrupt" in last and "--start-over" in last, last
    assert all(name in last for name in aside), last
    assert _names(tmp_path) == aside  # no new step directory
    assert len(_records(tmp_path)) == trained  # and not one step trained

    # Starting over takes the flag; what was moved aside stays.
    proc = subprocess.run(
        [*_command(tmp_path, *SHORT), "--start-over"],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "starting again from step 0 (--start-over)" in proc.stderr, proc.stderr
    assert "resumed from" not in proc.stdout
    records = [r for r in _records(tmp_path)[trained:] if "loss" in r]
    assert [r["step"] for r in records] == [1, 2, 3, 4]
    assert _names(tmp_path) == sorted(["2", "4", *aside])  # the moved-aside ones kept
