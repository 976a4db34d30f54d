"""`nbs demo` end to end with a short budget, and its pure parts."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nbs_jax import demo, viz
from nbs_jax.config import load_config
from nbs_jax.errors import ConfigError
from nbs_jax.eval import baselines, probes


def test_plan_scales_every_length_with_the_budget():
    config = load_config("demo_cpu")
    same = demo.plan(config, config.demo.minutes)
    assert same.train.steps == config.train.steps
    assert same.optim.warmup_steps == config.optim.warmup_steps
    four = demo.plan(config, 4 * config.demo.minutes)
    assert four.train.steps == four.optim.total_steps == 4 * config.train.steps
    aux = config.loss.attention_aux.decay_steps
    assert four.loss.attention_aux.decay_steps == 4 * aux
    assert 0 < four.optim.warmup_steps < four.train.steps
    with pytest.raises(ConfigError, match="--minutes"):
        demo.plan(config, 0)


def test_fill_background_follows_the_kitti_devkit():
    nan = np.nan
    d = np.array(
        [
            [nan, nan, 5.0, nan, nan, 9.0, nan],  # border runs extend, holes take the min
            [nan, nan, nan, nan, nan, nan, nan],  # no value: filled along the column
            [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0],
        ],
        np.float32,
    )
    out = baselines.fill_background(d)
    np.testing.assert_array_equal(out[0], [5, 5, 5, 5, 5, 9, 9])
    np.testing.assert_array_equal(out[1], np.fmin(out[0], out[2]))
    np.testing.assert_array_equal(out[2], d[2])
    assert np.isnan(baselines.fill_background(np.full((2, 3), np.nan))).all()


def test_sgbm_finds_a_constant_shift():
    rng = np.random.default_rng(0)
    texture = (rng.random((48, 112, 3)) * 255).astype(np.uint8)
    left, right = texture[:, 16:96], texture[:, 22:102]  # right(x - 6) == left(x)
    params = baselines.SGBMParams.for_range(1, 16)
    assert params.num_disparities % 16 == 0 and params.min_disparity == 1
    d = baselines.sgbm_disparity(left, right, params)
    matched = np.isfinite(d)
    assert matched[:, 24:].mean() > 0.9  # the left band without a match is NaN
    assert np.median(np.abs(d[matched] - 6)) < 0.25


def test_demo_config_refuses_to_resume_a_different_run(tmp_path):
    config = demo.demo_config(tmp_path, 2.0)
    (tmp_path / "config.json").write_text(json.dumps(demo.config_to_dict(config)))
    assert demo.demo_config(tmp_path, 2.0).train.steps == config.train.steps
    with pytest.raises(ConfigError, match="demo.minutes 2.0 there, 3.0 now"):
        demo.demo_config(tmp_path, 3.0)


@pytest.mark.slow
def test_demo_trains_evaluates_and_leaves_a_usable_checkpoint(tmp_path):
    """A 2-minute budget: the loss falls, the model beats the constant predictor,
    results.json has the three rows, the workdir loads in the Predictor."""
    from nbs_jax.inference import Predictor

    # A record every 5 steps: the means over the first and last 50 steps are
    # steady enough to compare (one 25-step record is noisy at batch 8).
    result = demo.run(
        tmp_path,
        2.0,
        overrides=["train.log_every=5", "demo.probe_pairs=4"],
        progress=False,
        echo=lambda _: None,
    )
    assert result.finished

    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in records if "loss" in r]
    assert len(losses) >= 40
    assert np.mean(losses[-10:]) < np.mean(losses[:10])

    results = json.loads((tmp_path / "results.json").read_text())
    # Even 2 minutes (240 steps) of matching beat the constant predictor on
    # held-out pairs (15 minutes: see the README).
    model, constant = (results[row]["all"]["epe"] for row in ("model", "constant"))
    assert model < 0.95 * constant, (model, constant)
    for row in demo.ROWS:
        for region in demo.REGIONS:
            for key in ("epe", "bad1", "bad2", "bad4"):
                assert np.isfinite(results[row][region][key]), (row, region, key)
    assert results["sgbm"]["params"]["P2"] == 32 * 3 * results["sgbm"]["params"]["block_size"] ** 2
    assert 0 < results["sgbm"]["density"] < 1
    assert len(list(tmp_path.glob("*_color.png"))) == viz.FIGURE_PAIRS
    assert (tmp_path / "loss_curve.png").stat().st_size > 0

    # The probes: the harder set's three rows, the held-out scenes at 2x run
    # end to end at their own size, and the confidence's AUCs.
    assert set(results["hard"]) == set(demo.ROWS)
    assert np.isfinite(results["hard"]["model"]["all"]["epe"])
    at_2x = results["resolution"]["scales"]["2x"]
    assert at_2x["size"] == [128, 256] and at_2x["max_disp"] == 32
    for row in (*probes.MODES, "constant", "sgbm"):
        assert np.isfinite(at_2x[row]["all"]["epe"]), row
        assert np.isfinite(results["resolution"]["epe_ratio"][row]), row
    assert set(results["confidence"]) == {"demo", "dots", "hard"}
    for row in results["confidence"].values():
        assert row["pairs"] == 4 and row["oracle"] < row["random"]
        assert np.isfinite(row["lr-check"])

    predictor = Predictor.from_checkpoint(tmp_path)
    h, w = predictor.resolution
    pair = np.zeros((h, w, 3), np.uint8)
    assert predictor(pair, pair).disparity.shape == (h, w)


def test_the_expected_time_line_gives_the_minutes_that_fit():
    # The plan's steps scale with --minutes, so the fit is budget^2 / expected.
    line = demo.expected_minutes_line(0.87, 1800, 15.0)
    assert "0.87 s a step" in line and "takes about 26 min" in line
    assert "--minutes 8.6 would fit 15 minutes" in line
    assert "--minutes 15.0 would fit" in demo.expected_minutes_line(0.5, 1800, 15.0)
