"""A checkpoint written before the `nbs_jax.model` package existed still loads,
predicts the same disparity, and resumes training in the other layer layout.

tests/data/old_checkpoint is a workdir of `nbs train` (the tiny test model at
28x56, 2 steps, batch 2) written by the code before the refactor, and
old_checkpoint_output.npz its forward pass on a fixed pair, computed then.
"""

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
from helpers import train_command

from nbs_jax.checkpoint import load_checkpoint
from nbs_jax.inference import Predictor
from nbs_jax.model import build_model
from nbs_jax.model.scan import stack_layers

DATA = Path(__file__).parent / "data"
OLD = DATA / "old_checkpoint"


def _reference():
    ref = np.load(DATA / "old_checkpoint_output.npz")
    return ref["left"], ref["right"], ref["disparity"]


def test_old_checkpoint_gives_the_old_output_in_both_layouts():
    left, right, want = _reference()
    config, params = load_checkpoint(OLD)
    unrolled = build_model(config).apply({"params": params}, left, right)
    np.testing.assert_allclose(np.asarray(unrolled), want, rtol=1e-5, atol=1e-5)
    scanned = build_model(config, scan_layers=True)
    stacked = stack_layers(params, scanned.encoder.segments())
    out = scanned.apply({"params": stacked}, left, right)
    np.testing.assert_allclose(np.asarray(out), want, rtol=1e-5, atol=1e-5)


def test_old_checkpoint_predicts():
    left, right, want = _reference()
    predictor = Predictor.from_checkpoint(OLD)
    as_uint8 = lambda x: (x[0] * 255).round().astype(np.uint8)
    (prediction,) = predictor([as_uint8(left)], [as_uint8(right)])
    disparity = np.asarray(prediction.disparity)
    assert disparity.shape == want.shape[1:] and np.isfinite(disparity).all()
    assert prediction.confidence is None and prediction.error_scale is None  # no head
    # uint8 rounding of the images moves the output by a little, not more.
    np.testing.assert_allclose(disparity, want[0], atol=0.05 * float(np.abs(want).max()))


def test_old_checkpoint_resumes_training_scanned(tmp_path):
    workdir = tmp_path / "run"
    shutil.copytree(OLD, workdir)
    config = load_checkpoint(OLD)[0]
    overrides = [
        f"{key}={value!r}" if isinstance(value, str) else f"{key}={value}"
        for key, value in (
            ("model.size", config.model.size),
            ("model.pos_grid", config.model.pos_grid),
            ("model.decoder.features", config.model.decoder.features),
            ("model.decoder.out_channels", tuple(config.model.decoder.out_channels)),
            ("resolution", tuple(config.resolution)),
            ("train.batch_size", config.train.batch_size),
            ("data.workers", 0),
            ("eval.every", 0),
            ("checkpoint.every", 1),
            ("train.steps", 3),
            ("train.tensorboard", False),
            ("train.progress_bar", False),
            ("model.scan_layers", True),  # restored in the other layout
        )
    ]
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=1"}
    proc = subprocess.run(
        train_command(workdir, overrides), env=env, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "resum" in (proc.stdout + proc.stderr).lower()
    config, params = load_checkpoint(workdir / "checkpoints" / "3")
    assert config.model.scan_layers and "blocks_00_03" in params["encoder"]
