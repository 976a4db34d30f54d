"""Signed disparity: `model.decoder.output = "signed"`, its range and init, and
negative ground truth through losses, metrics, the predictor, the CLI outputs
and a short training run on the procedural source's shifted principal point."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import TINY_MODEL, random_params

from nbs_jax.checkpoint import save_checkpoint
from nbs_jax.cli import main
from nbs_jax.config import load_config
from nbs_jax.data import io
from nbs_jax.data.synthetic import SyntheticStereo
from nbs_jax.errors import ConfigError
from nbs_jax.eval import metrics
from nbs_jax.inference.predictor import Predictor
from nbs_jax.losses import l1_loss, total_loss
from nbs_jax.model import build_model, count_params, init_params, is_signed

H, W = 28, 56
A = 0.25  # the default model.decoder.negative_range


def tiny(*overrides):
    return load_config("nbs_tiny", [*TINY_MODEL, f"resolution=({H},{W})", *overrides])


def images(seed=0, batch=2):
    rng = np.random.default_rng(seed)
    return [jnp.asarray(rng.uniform(size=(batch, H, W, 3)), jnp.float32) for _ in range(2)]


def with_head_bias(params, value: float):
    """The same parameters with the last conv's bias at `value` (and its kernel
    at 0), so the head's logit is `value` everywhere."""
    params = jax.tree.map(np.array, params)
    head = params["decoder"]["head_conv3"]
    head["bias"][:] = value
    head["kernel"][:] = 0
    return params


# --------------------------------------------------------------------------- the head


def test_positive_output_is_the_papers_head_bit_for_bit():
    config = tiny()
    assert config.model.decoder.output == "positive" and not is_signed(config)
    model = build_model(config)
    params = random_params(config)
    left, right = images()
    # The output must be exactly W * sigmoid(logit). (Also checked once against
    # the DPT of the commit before signed outputs: bit-identical outputs and init.)
    apply = jax.jit(lambda p, x, y: model.apply({"params": p}, x, y, capture_intermediates=True))
    out, state = apply(params, left, right)
    logit = state["intermediates"]["decoder"]["head_conv3"]["__call__"][0]
    np.testing.assert_array_equal(out, jax.nn.sigmoid(logit[..., 0].astype(jnp.float32)) * W)
    # The paper's init: bias = logit(init_disparity).
    fresh = init_params(config, jax.random.key(0))
    bias = fresh["decoder"]["head_conv3"]["bias"]
    np.testing.assert_array_equal(bias, np.float32(np.log(0.05 / 0.95)))


def test_signed_has_the_same_parameters_and_starts_at_init_disparity():
    positive, signed = tiny(), tiny("model.decoder.output=signed")
    p, s = init_params(positive, jax.random.key(0)), init_params(signed, jax.random.key(0))
    assert count_params(p) == count_params(s)
    assert jax.tree.structure(p) == jax.tree.structure(s)
    # Only the head's bias differs: sigmoid(b) = (init + a) / (1 + a).
    diff = jax.tree.map(lambda x, y: bool(np.any(x != y)), p, s)
    changed = [k for k, v in jax.tree_util.tree_leaves_with_path(diff) if v]
    assert [jax.tree_util.keystr(k) for k in changed] == ["['decoder']['head_conv3']['bias']"]
    b = float(s["decoder"]["head_conv3"]["bias"][0])
    assert 1 / (1 + np.exp(-b)) == pytest.approx((0.05 + A) / (1 + A), rel=1e-6)
    out = jax.jit(build_model(signed).apply)({"params": s}, *images())
    np.testing.assert_allclose(np.asarray(out), 0.05 * W, rtol=0.05)


@pytest.mark.parametrize("a", [0.25, 1.0])
def test_signed_range_is_minus_a_w_to_w(a):
    config = tiny("model.decoder.output=signed", f"model.decoder.negative_range={a}")
    model = build_model(config)
    apply = jax.jit(model.apply)
    params = random_params(config)
    low = apply({"params": with_head_bias(params, -40.0)}, *images())
    high = apply({"params": with_head_bias(params, 40.0)}, *images())
    np.testing.assert_allclose(np.asarray(low), -a * W, atol=1e-4)
    np.testing.assert_allclose(np.asarray(high), W, atol=1e-4)
    # The positive head saturates at 0 and W instead.
    positive = jax.jit(build_model(tiny()).apply)
    np.testing.assert_allclose(
        np.asarray(positive({"params": with_head_bias(params, -40.0)}, *images())), 0, atol=1e-4
    )
    mid = apply({"params": with_head_bias(params, 0.0)}, *images())
    np.testing.assert_allclose(np.asarray(mid), (1 + a) * W / 2 - a * W, rtol=1e-6)


def test_bad_decoder_output_config_is_refused():
    with pytest.raises(ConfigError, match="model.decoder.output must be one of"):
        build_model(tiny("model.decoder.output=negative"))
    with pytest.raises(ConfigError, match="negative_range must be > 0"):
        build_model(tiny("model.decoder.output=signed", "model.decoder.negative_range=0.0"))
    with pytest.raises(ConfigError, match=r"init_disparity must lie in \(0, 1\)"):
        build_model(tiny("model.decoder.init_disparity=-0.1"))
    # A signed head may start below zero, within (-a, 1).
    build_model(tiny("model.decoder.output=signed", "model.decoder.init_disparity=-0.1"))


# --------------------------------------------------------------------------- losses and metrics


def signed_case():
    rng = np.random.default_rng(0)
    gt = rng.uniform(-8, 8, (3, 10, 12)).astype(np.float32)
    pred = gt + rng.normal(0, 2, gt.shape).astype(np.float32)
    valid = rng.uniform(size=gt.shape) > 0.1
    return pred, gt, valid


def test_losses_supervise_negative_gt_only_when_signed():
    pred, gt, valid = signed_case()
    err = np.abs(pred - gt)
    pooled = {"reduction": "pooled"}
    signed = l1_loss(pred, gt, valid, reduction="pooled", signed=True)
    positive = l1_loss(pred, gt, valid, reduction="pooled")
    np.testing.assert_allclose(signed, err[valid].mean(), rtol=1e-5)
    np.testing.assert_allclose(positive, err[valid & (gt > 0)].mean(), rtol=1e-5)
    _, terms = total_loss(pred, gt, valid, pooled, signed=True)
    np.testing.assert_allclose(terms["valid_fraction"], valid.mean(), rtol=1e-6)


def test_metrics_score_negative_gt_when_signed():
    pred, gt, valid = signed_case()
    signed = metrics.stereo_sums(pred, gt, valid, signed=True)["all"]
    positive = metrics.stereo_sums(pred, gt, valid)["all"]
    assert signed["pixels"] == valid.sum()
    assert positive["pixels"] == (valid & (gt > 0)).sum()
    err = np.abs(pred - gt)[valid]
    np.testing.assert_allclose(signed["abs_err"], err.sum(), rtol=1e-6)
    # Mirroring the sign of everything changes no metric: D1 uses |gt|.
    mirrored = metrics.stereo_sums(-pred, -gt, valid, signed=True)["all"]
    assert mirrored == signed
    # The jax version used inside training agrees.
    jax_sums = metrics.batch_metrics_jax(pred, gt, valid, signed=True)["all"]
    for key in ("pixels", "abs_err", "bad1", "d1"):
        np.testing.assert_allclose(float(jnp.sum(jax_sums[key])), signed[key], rtol=1e-5)


def test_d1_relative_threshold_uses_the_magnitude():
    gt = np.array([[-40.0, -100.0, 40.0, 100.0]])
    pred = gt + np.array([[4.0, 4.0, 4.0, 4.0]])  # 4 px > 3 px; > 5 % of 40, < 5 % of 100
    sums = metrics.disparity_sums(pred, gt, np.ones_like(gt, bool))
    assert sums["d1"] == 2


# --------------------------------------------------------------------------- predictor and CLI


def test_predictor_keeps_negative_predictions_of_a_signed_model():
    config = tiny("model.decoder.output=signed")

    def apply(params, left, right):
        return jnp.broadcast_to(params, left.shape[:3])

    disparity = np.linspace(-5, 5, H * W, dtype=np.float32).reshape(H, W)
    signed = Predictor(apply, jnp.asarray(disparity), resolution=(H, W), patch_size=14,
                       config=config)  # fmt: skip
    result = signed(np.zeros((H, W, 3), np.float32), np.zeros((H, W, 3), np.float32))
    np.testing.assert_array_equal(result.valid, np.isfinite(disparity))
    positive = Predictor(apply, jnp.asarray(disparity), resolution=(H, W), patch_size=14)
    result = positive(np.zeros((H, W, 3), np.float32), np.zeros((H, W, 3), np.float32))
    np.testing.assert_array_equal(result.valid, disparity > 0)


def test_cli_writes_negative_disparities(tmp_path, capsys):
    config = tiny("model.decoder.output=signed")
    params = with_head_bias(random_params(config), -40.0)  # everything at -a W
    save_checkpoint(tmp_path / "run", 1, params, config)
    rng = np.random.default_rng(0)
    for name in ("scene_L.png", "scene_R.png"):
        io.write_image(tmp_path / name, rng.integers(0, 256, (H, W, 3), np.uint8))
    args = ["predict", "--checkpoint", str(tmp_path / "run"), str(tmp_path / "scene_L.png"),
            str(tmp_path / "scene_R.png")]  # fmt: skip
    assert main([*args, "-o", str(tmp_path / "a")]) == 0
    pfm = io.read_pfm(tmp_path / "a" / "scene.pfm")
    np.testing.assert_allclose(pfm, -A * W, atol=1e-3)  # PFM holds the sign
    # KITTI's PNG cannot: no disp16 without an offset, and the user is told.
    assert not (tmp_path / "a" / "scene_disp16.png").exists()
    assert "--disp16-offset" in capsys.readouterr().err
    assert main([*args, "-o", str(tmp_path / "b"), "--disp16-offset", "16"]) == 0
    decoded, valid = io.read_disp16(tmp_path / "b" / "scene_disp16.png", offset=16)
    assert valid.all()
    np.testing.assert_allclose(decoded, -A * W, atol=1 / 512)
    assert main([*args, "-o", str(tmp_path / "c"), "--disp16-offset", "8"]) == 2
    assert "below -offset (-8)" in capsys.readouterr().err


# --------------------------------------------------------------------------- training


@pytest.mark.slow
def test_tiny_signed_model_learns_negative_disparities():
    """~25 s: a 4-layer model, 150 Adam steps on the shifted-principal-point
    source (true disparity in [1, 10] px, offset 6 -> [-5, 4], ~80 % negative)
    through the real train step; held-out pixels with negative ground truth
    get negative predictions."""
    from nbs_jax.model import abstract_params
    from nbs_jax.optim import build_optimizer
    from nbs_jax.train import mesh as mesh_lib
    from nbs_jax.train import partitioning
    from nbs_jax.train.state import create_train_state, state_shardings
    from nbs_jax.train.step import make_eval_step, make_train_step

    steps = 150
    config = tiny("model.decoder.output=signed", "train.batch_size=8", "optim.optimizer=adamw",
                  "optim.peak_lr=2e-3", "optim.warmup_steps=10", f"optim.total_steps={steps}",
                  "mesh.data=1")  # fmt: skip
    mesh = mesh_lib.make_mesh(config.mesh, jax.devices()[:1])
    rules = partitioning.logical_rules(config.mesh, mesh)
    model = build_model(config)
    tx, schedules = build_optimizer(config, abstract_params(config, model))
    _, shardings = state_shardings(model, config, tx, mesh, rules)
    state = create_train_state(model, config, tx, shardings)
    step = make_train_step(model, config, tx, schedules, mesh, rules, shardings)

    def source(seed):
        return SyntheticStereo(length=128, seed=seed, height=H, width=W, min_disp=1,
                               max_disp=10, disp_offset=6, photometric=False)  # fmt: skip

    train = [source(0)[i] for i in range(128)]
    keys = ("left", "right", "disparity", "valid")
    for i in range(steps):
        chunk = train[(8 * i) % 128 : (8 * i) % 128 + 8]
        state, terms = step(state, {k: np.stack([s[k] for s in chunk]) for k in keys})
    assert np.isfinite(float(terms["loss"]))
    assert float(terms["gt_disparity_mean"]) < 0  # the monitor sees the negative gt too

    held = [source(99)[i] for i in range(16)]
    left, right = (np.stack([s[k] for s in held]).astype(np.float32) / 255 for k in keys[:2])
    gt = np.stack([s["disparity"] for s in held])
    pred = np.asarray(jax.jit(model.apply)({"params": state.params}, left, right))
    negative = gt < 0
    assert 0.5 < negative.mean() < 0.95
    # Measured: -3.2 px on negative-gt pixels (gt there -3.3), all of them
    # predicted negative, where the untrained head predicts +2.8 px everywhere.
    # (Held-out EPE 1.63 px vs the constant's 1.76: 150 steps learn little more
    # than the offset; this checks that the head and the loss reach below 0.)
    assert pred[negative].mean() < -1.0
    assert (pred[negative] < 0).mean() > 0.75
    # The periodic evaluation inside training scores the negative pixels too.
    evaluate = make_eval_step(model, mesh, rules, shardings.params)
    batch = {k: np.stack([s[k] for s in held[:8]]) for k in (*keys, "nocc")}
    sums = jax.device_get(evaluate(state.params, batch))["all"]
    assert float(np.sum(sums["pixels"])) == batch["valid"].sum()
    np.testing.assert_allclose(np.sum(sums["abs_err"]), np.abs(pred[:8] - gt[:8]).sum(), rtol=1e-4)
