"""gs:// workdirs end to end, against a real GCS emulator (conftest.gcs_emulator):
train, kill -9, resume bit-exact, then eval, predict and export from the bucket.
Nothing may land in a local folder named `gs:`."""

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import fsspec
import numpy as np
import pytest
from helpers import TINY_MODEL, train_command

from nbs_jax import storage
from nbs_jax.cli import main
from nbs_jax.data import io
from nbs_jax.train.writers import read_jsonl

STEPS = 6
OVERRIDES = [
    *TINY_MODEL,
    "resolution=(28,56)",
    "data.train=(('synthetic:100@seed=3,max_disp=12', 1.0),)",
    "data.workers=0",
    "train.batch_size=2",
    f"train.steps={STEPS}",
    "train.log_every=1",
    "optim.warmup_steps=2",
    f"optim.total_steps={STEPS}",
    "checkpoint.every=2",
    "eval.every=0",
]

# Slows every step after the third, so that the test can kill the run between
# checkpoints 2 and 4 without a race.
SLOW_AFTER_3 = """
import time
import nbs_jax.train.loop as loop

_next = loop.to_global_batch
_count = [0]

def slow(*args, **kwargs):
    _count[0] += 1
    if _count[0] > 3:
        time.sleep(2.0)
    return _next(*args, **kwargs)

loop.to_global_batch = slow
"""


def _env(**extra):
    return dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=1", **extra)


def _losses(workdir):
    return {r["step"]: r["loss"] for r in read_jsonl(f"{workdir}/metrics.jsonl") if "loss" in r}


@pytest.mark.slow
def test_a_gs_workdir_trains_survives_kill_9_and_serves_eval_predict_export(
    gcs_bucket, tmp_path, monkeypatch
):
    monkeypatch.chdir(tmp_path)  # a local "gs:" folder would appear here
    fs = fsspec.filesystem("gs")
    reference = tmp_path / "reference"
    proc = subprocess.run(train_command(reference, OVERRIDES), env=_env(), capture_output=True,
                          text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]

    workdir = f"{gcs_bucket}/run"
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(SLOW_AFTER_3)
    killed = subprocess.Popen(
        train_command(workdir, OVERRIDES),
        env=_env(PYTHONPATH=os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")])),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    done = f"{gcs_bucket}/run/checkpoints/2/commit_success.txt"
    deadline = time.monotonic() + 600
    while killed.poll() is None and not fs.exists(done) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert killed.poll() is None, killed.stderr.read()[-3000:]
    killed.send_signal(signal.SIGKILL)
    killed.wait(timeout=60)
    killed.stderr.close()
    objects = fs.find(gcs_bucket)
    names = [o.split("/run/", 1)[1] for o in objects]
    assert "config.json" in names and "nbs.lock.json" in names  # a kill -9 leaves the lock
    assert any(n.startswith("tensorboard/events.out.tfevents") for n in names)
    assert not list(tmp_path.glob("gs:*")) and not Path("gs:").exists()

    # The rerun takes over the dead run's lock at once (same host, process gone)
    # and continues exactly: every loss equals the uninterrupted run's.
    # The resumed run also writes a profile and its sample ids to the bucket.
    extra = ["train.profile='5:6'", "train.log_sample_ids=true"]
    proc = subprocess.run(train_command(workdir, [*OVERRIDES, *extra]), env=_env(),
                          capture_output=True, text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "its process is gone" in proc.stderr
    assert f"resumed from {workdir}/checkpoints/" in proc.stdout
    assert "goodput" in proc.stdout.splitlines()[-1]
    want = _losses(reference)
    got = _losses(workdir)
    assert sorted(got) == list(range(1, STEPS + 1))
    assert [got[s] for s in sorted(got)] == [want[s] for s in sorted(want)]  # bit-exact
    assert not fs.exists(f"{workdir}/nbs.lock.json")  # a clean exit releases it
    steps = sorted(int(p.rsplit("/", 1)[1]) for p in fs.ls(f"{workdir}/checkpoints"))
    assert steps[-1] == STEPS
    names = [o.split("/run/", 1)[1] for o in fs.find(workdir)]
    assert any(n.startswith("profile/") and n.endswith(".xplane.pb") for n in names), names
    ids = storage.run_path(f"{workdir}/sample_ids/process_0-of-1.jsonl").read_text().splitlines()
    assert [json.loads(line)["step"] for line in ids][-1] == STEPS
    segments = json.loads(storage.run_path(f"{workdir}/goodput.json").read_text())["segments"]
    assert len(segments) == 2 and segments[-1]["last_step"] == STEPS

    # Inference from the bucket.
    rng = np.random.default_rng(0)
    images = tmp_path / "in"
    images.mkdir()
    for side in ("L", "R"):
        io.write_image(images / f"scene_{side}.png", rng.integers(0, 255, (28, 56, 3), np.uint8))
    out = tmp_path / "pred"
    argv = ["predict", "--checkpoint", workdir, str(images / "scene_L.png"),
            str(images / "scene_R.png"), "-o", str(out)]  # fmt: skip
    assert main(argv) == 0
    assert np.isfinite(io.read_pfm(out / "scene.pfm")).all()
    result = tmp_path / "eval.json"
    argv = ["eval", "--checkpoint", workdir, "--data", "synthetic:2@seed=9,max_disp=12",
            "--out", str(result), "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    assert json.loads(result.read_text())
    assert main(["export", "--checkpoint", workdir, "-o", str(tmp_path / "model.jax")]) == 0
    assert (tmp_path / "model.jax").stat().st_size > 0
    assert not list(tmp_path.glob("gs:*"))


@pytest.mark.slow
def test_nbs_demo_runs_in_a_gs_workdir(gcs_bucket, tmp_path, monkeypatch):
    from nbs_jax import demo

    monkeypatch.chdir(tmp_path)
    workdir = f"{gcs_bucket}/demo"
    result = demo.run(
        workdir,
        0.05,  # a handful of steps: what is tested is where things land
        overrides=["eval.samples=4", "demo.probe_pairs=2", "demo.resolution_scales=(1.0,)"],
        progress=False,
        echo=lambda _: None,
    )
    assert result.finished
    fs = fsspec.filesystem("gs")
    names = {o.split("/demo/", 1)[1] for o in fs.find(workdir)}
    assert {"results.json", "loss_curve.png", "config.json", "metrics.jsonl"} <= names
    assert any(n.startswith("eval/") for n in names) and any(
        n.startswith("checkpoints/") for n in names
    )
    assert all(str(f).startswith(workdir) for f in result.files)
    results = json.loads(storage.run_path(f"{workdir}/results.json").read_text())
    assert np.isfinite(results["model"]["all"]["epe"])
    assert not list(tmp_path.glob("gs:*"))
