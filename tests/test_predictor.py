"""Predictor: sizes, the disparity scaling law, batching, input kinds, mono, errors."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import TINY_MODEL, random_params

from nbs_jax.checkpoint import save_checkpoint
from nbs_jax.config import load_config
from nbs_jax.data import io, sizing
from nbs_jax.errors import CheckpointError, ConfigError, DataError, InputError
from nbs_jax.inference import Prediction, Predictor
from nbs_jax.inference.predictor import as_rgb_float, model_forward

NATIVE = (28, 42)
TINY = [*TINY_MODEL, f"resolution={NATIVE}"]


@pytest.fixture(scope="module")
def tiny():
    config = load_config("nbs_tiny", TINY)
    return config, random_params(config), model_forward(config)


def model_predictor(tiny, **kwargs):
    config, params, forward = tiny  # one forward function: predictors share its jit cache
    return Predictor(forward, params, resolution=NATIVE, patch_size=14, **kwargs)


def images(h, w, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (h, w, 3), np.uint8), rng.integers(0, 256, (h, w, 3), np.uint8)


# --------------------------------------------------------------------------- oracles


def shift_oracle(params, left, right, max_shift=12):
    """The exact disparity of a pair whose right view is the left shifted by a
    constant: the shift with the least mean absolute difference, per image."""
    costs = jnp.stack(
        [
            jnp.abs(left - jnp.roll(right, s, axis=2))[:, :, max_shift:].mean(axis=(1, 2, 3))
            for s in range(max_shift)
        ]
    )
    shift = jnp.argmin(costs, axis=0).astype(jnp.float32)
    return jnp.broadcast_to(shift[:, None, None], left.shape[:3])


def width_oracle(params, left, right):
    """The model's parametrisation: a per-pixel fraction (here the red channel) times
    the width of the image the network sees."""
    return left[..., 0] * left.shape[2]


def shifted_pair(h, w, shift, seed=0):
    """left(x) = right(x - shift) on a random float texture."""
    texture = np.random.default_rng(seed).uniform(0, 1, (h, w + shift, 3)).astype(np.float32)
    return texture[:, :w], texture[:, shift : shift + w]


def downsample(image):
    h, w = image.shape[:2]
    return cv2.resize(image, (w // 2, h // 2), interpolation=cv2.INTER_AREA)


# --------------------------------------------------------------------------- sizes


@pytest.mark.parametrize("mode", ["resize", "pad", "fit"])
def test_output_has_the_input_size_for_odd_sizes(tiny, mode):
    predictor = model_predictor(tiny, resize_mode=mode)
    for h, w in [(23, 37), (31, 45), (15, 19)]:  # smaller, larger and much smaller than 28x42
        left, right = images(h, w)
        result = predictor(left, right)
        assert isinstance(result, Prediction)
        assert result.disparity.shape == result.valid.shape == (h, w)
        assert result.disparity.dtype == np.float32
        assert result.colored.shape == (h, w, 3) and result.colored.dtype == np.uint8
        assert result.depth is None
        if mode == "pad" and h > NATIVE[0]:  # centre-cropped rows were never seen
            assert not result.valid[0].any() and result.valid[h // 2].any()
        else:
            assert result.valid.all()
            assert np.all(result.disparity > 0)


# --------------------------------------------------------------------------- scaling law


@pytest.mark.parametrize(
    "mode, size", [("resize", (112, 168)), ("pad", (48, 80)), ("fit", (112, 168))]
)
def test_disparity_halves_with_the_image(mode, size):
    """A pair and its 2x-downsampled copy: disparities in the ratio 2:1, exactly,
    because the oracle is exact and 2x area downsampling keeps an even shift exact."""
    predictor = Predictor(shift_oracle, {}, resolution=(56, 84), patch_size=14, resize_mode=mode)
    left, right = shifted_pair(*size, shift=8)
    full = predictor(left, right)
    half = predictor(downsample(left), downsample(right))
    assert half.disparity.shape == (size[0] // 2, size[1] // 2)
    np.testing.assert_allclose(full.disparity, 8.0, rtol=1e-5)
    np.testing.assert_allclose(half.disparity, 4.0, rtol=1e-5)


def test_resize_mode_scales_a_disparity_field_by_width():
    """A field proportional to the network's input width comes back proportional to
    the original width: the full pair's map, downsampled, is twice the half pair's."""
    predictor = Predictor(width_oracle, {}, resolution=(56, 84), patch_size=14)
    h, w = 40, 60
    ramp = np.broadcast_to(np.linspace(0.1, 0.4, w, dtype=np.float32), (h, w))
    left = np.stack([ramp, np.zeros_like(ramp), np.zeros_like(ramp)], axis=-1)
    full = predictor(left, left).disparity
    half = predictor(downsample(left), downsample(left)).disparity
    np.testing.assert_allclose(full, ramp * w, rtol=0.02)
    np.testing.assert_allclose(downsample(full), 2 * half, rtol=0.02)


# --------------------------------------------------------------------------- batching


def test_batches_equal_single_pairs(tiny):
    single = model_predictor(tiny, batch_size=1)
    batched = model_predictor(tiny, batch_size=2)
    pairs = [images(23, 37, 0), images(31, 45, 1), images(28, 42, 2)]  # 2 batches, one padded
    results = batched([p[0] for p in pairs], [p[1] for p in pairs])
    assert len(results) == 3
    for (left, right), result in zip(pairs, results, strict=True):
        np.testing.assert_allclose(result.disparity, single(left, right).disparity, atol=1e-4)
    assert list(batched._compiled) == [(2, *NATIVE, 3)]  # one executable for every call
    stacked = batched(np.stack([pairs[0][0]] * 3), np.stack([pairs[0][1]] * 3))
    for result in stacked:
        np.testing.assert_allclose(result.disparity, results[0].disparity, atol=1e-5)


def test_gray_rgba_float_and_paths_are_converted(tiny, tmp_path):
    predictor = model_predictor(tiny)
    left, right = images(23, 37)
    reference = predictor(left, right).disparity
    rgba = np.concatenate([left, np.full((23, 37, 1), 7, np.uint8)], axis=-1)
    np.testing.assert_allclose(predictor(rgba, right).disparity, reference, atol=1e-5)
    np.testing.assert_allclose(
        predictor(left / np.float32(255), right / np.float32(255)).disparity, reference, atol=1e-4
    )
    gray_l, gray_r = left[..., 1], right[..., 1]
    as_rgb = predictor(np.repeat(gray_l[..., None], 3, -1), np.repeat(gray_r[..., None], 3, -1))
    np.testing.assert_allclose(predictor(gray_l, gray_r).disparity, as_rgb.disparity, atol=1e-5)
    np.testing.assert_allclose(
        predictor(gray_l[..., None], gray_r[..., None]).disparity, as_rgb.disparity, atol=1e-5
    )
    io.write_image(tmp_path / "im0.png", left)
    io.write_image(tmp_path / "im1.png", right)
    from_paths = predictor(str(tmp_path / "im0.png"), tmp_path / "im1.png").disparity
    np.testing.assert_allclose(from_paths, reference, atol=1e-5)


def test_as_rgb_float():
    np.testing.assert_allclose(as_rgb_float(np.full((2, 2), 65535, np.uint16), "x"), 1.0)
    np.testing.assert_allclose(as_rgb_float(np.full((2, 2, 1), 51.0), "x"), 0.2)  # 0-255 floats
    with pytest.raises(InputError, match="x: expected"):
        as_rgb_float(np.zeros((2, 2, 5), np.uint8), "x")


def test_mono_zeroes_the_right_image(tiny):
    predictor = model_predictor(tiny)
    left, right = images(23, 37)
    mono = predictor(left, right, mono=True).disparity
    np.testing.assert_allclose(mono, predictor(left, np.zeros_like(right)).disparity, atol=1e-6)
    np.testing.assert_allclose(predictor(left, mono=True).disparity, mono, atol=1e-6)
    assert np.abs(mono - predictor(left, right).disparity).max() > 1e-3


def test_depth_from_calibration(tmp_path):
    predictor = Predictor(shift_oracle, {}, resolution=(56, 84), patch_size=14, resize_mode="pad")
    left, right = shifted_pair(48, 80, shift=6)
    result = predictor(left, right, calib={"fx": 100.0, "baseline": 0.2, "doffs": 2.0})
    np.testing.assert_allclose(result.disparity, 6.0, rtol=1e-5)
    np.testing.assert_allclose(result.depth, 100.0 * 0.2 / 8.0, rtol=1e-5)
    calib = tmp_path / "calib.txt"  # Middlebury: baseline in millimetres
    calib.write_text("cam0=[100 0 40; 0 100 24; 0 0 1]\ncam1=[100 0 42; 0 100 24; 0 0 1]\n"
                     "doffs=2\nbaseline=200\nwidth=80\nheight=48\n")  # fmt: skip
    for result in predictor([left, left], [right, right], calib=calib):
        np.testing.assert_allclose(result.depth, 100.0 * 0.2 / 8.0, rtol=1e-5)
        assert result.calib["cx"] == 40.0


# --------------------------------------------------------------------------- checkpoints


def test_from_checkpoint_matches_the_live_model(tiny, tmp_path):
    config, params, _ = tiny
    save_checkpoint(tmp_path / "run", 3, params, config)
    loaded = Predictor.from_checkpoint(tmp_path / "run", attention="blocked")
    assert loaded.resolution == NATIVE and loaded.config.model.size == "test"
    left, right = images(23, 37)
    np.testing.assert_allclose(
        loaded(left, right).disparity, model_predictor(tiny)(left, right).disparity, atol=1e-4
    )
    wider = load_config("nbs_tiny", [*TINY, "model.width=48"])
    with pytest.raises(CheckpointError, match="does not match"):
        Predictor.from_checkpoint(tmp_path / "run", config=wider)
    with pytest.raises(CheckpointError, match="does not exist"):
        Predictor.from_checkpoint(tmp_path / "nowhere")
    for kernel, device in (("pallas_tpu", "TPU"), ("pallas_gpu", "GPU")):  # jax runs on cpu
        with pytest.raises(ConfigError, match=f"'{kernel}' needs a {device}"):
            Predictor.from_checkpoint(tmp_path / "run", attention=kernel)


def test_loading_a_checkpoint_logs_no_read_only_warning(tiny, tmp_path, caplog):
    """orbax's `WARNING:absl:Given directory is read only=...` on every load read as a
    fault; other absl warnings still come through."""
    import logging

    from nbs_jax.checkpoint import load_checkpoint, manager

    config, params, _ = tiny
    root = save_checkpoint(tmp_path / "run", 3, params, config).parent
    with caplog.at_level(logging.INFO):
        Predictor.from_checkpoint(tmp_path / "run")
        load_checkpoint(tmp_path / "run")
        with manager(root, read_only=True) as mngr:  # what the converter opens
            assert mngr.latest_step() == 3
        logging.getLogger("absl").warning("another warning")
    messages = [r.getMessage() for r in caplog.records]
    assert not [m for m in messages if "read only" in m], messages
    assert "another warning" in messages


# --------------------------------------------------------------------------- errors


def test_errors_name_the_input(tmp_path):
    predictor = Predictor(width_oracle, {}, resolution=(28, 42), patch_size=14)
    left, right = images(23, 37)
    with pytest.raises(InputError, match=r"differ in size: left image #0 is 37x23, .* 36x23"):
        predictor(left, right[:, :36])
    io.write_image(tmp_path / "a.png", left)
    io.write_image(tmp_path / "b.png", right[:20])
    with pytest.raises(InputError, match=r"a\.png is 37x23, .*b\.png is 37x20"):
        predictor(tmp_path / "a.png", tmp_path / "b.png")
    with pytest.raises(InputError, match="missing.png"):
        predictor(tmp_path / "missing.png", tmp_path / "b.png")
    (tmp_path / "corrupt.png").write_bytes(b"\x89PNG not really")
    with pytest.raises(DataError, match="corrupt.png"):
        predictor(tmp_path / "corrupt.png", tmp_path / "a.png")
    with pytest.raises(InputError, match=r"left image #1: image 13x9 is smaller than one 14x14"):
        predictor([left, left[:9, :13]], [right, right[:9, :13]])
    with pytest.raises(InputError, match="no right image"):
        predictor(left)
    with pytest.raises(InputError, match="2 left images but 1 right"):
        predictor([left, left], [right])
    with pytest.raises(InputError, match="baseline"):
        predictor(left, right, calib={"fx": 1.0})
    with pytest.raises(ConfigError, match="multiple of the patch size"):
        Predictor(width_oracle, {}, resolution=(30, 42), patch_size=14)
    with pytest.raises(ConfigError, match="resize_mode"):
        Predictor(width_oracle, {}, resolution=(28, 42), patch_size=14, resize_mode="crop")


# --------------------------------------------------------------------------- native high resolution


@pytest.mark.slow
def test_input_resolution_runs_a_large_odd_size_on_its_own_token_grid(tmp_path):
    """A tiny model at 407x561 (no multiple of 14): padded to 420x574, i.e.
    30x41 patches, 2460 joint tokens, with the positional grid resampled to it,
    the DPT tail in strips (tile_pixels lowered to reach it) and memory-linear
    attention; the result equals the model called directly on the padded pair,
    cropped back."""
    config = load_config(
        "nbs_tiny",
        [*TINY, "model.decoder.tile_pixels=100000", "model.decoder.tile_rows=96"],
    )
    params = random_params(config)
    save_checkpoint(tmp_path / "run", 1, params, config)
    predictor = Predictor.from_checkpoint(tmp_path / "run", resolution="input")
    assert predictor.resolution is None
    h, w = 407, 561
    left, right = images(h, w, seed=3)
    result = predictor(left, right)
    assert result.disparity.shape == result.valid.shape == (h, w)
    assert np.isfinite(result.disparity).all() and result.valid.all()
    assert list(predictor._compiled) == [(1, 420, 574, 3)]
    with pytest.raises(InputError, match=r"differ in size: left image #0 is 561x407, .* 560x407"):
        predictor(left, right[:, :-1])

    plan = sizing.fit_to((h, w), (420, 574), "pad")
    assert (plan.top, plan.left) == (6, 6)
    x, y = (sizing.apply(plan, im.astype(np.float32) / 255)[None] for im in (left, right))
    # The direct call without the strips: the same numbers (tests/test_model.py
    # compares the two paths at several sizes).
    untiled = load_config("nbs_tiny", [*TINY, "model.decoder.tile_pixels=0"])
    direct = jax.jit(model_forward(untiled, attention="rows"))(params, x, y)
    direct = np.asarray(direct)[0, plan.top : plan.top + h, plan.left : plan.left + w]
    np.testing.assert_allclose(result.disparity, direct, rtol=1e-5, atol=1e-4)

    # Pairs of two sizes in one batch run size by size, in order.
    batched = Predictor.from_checkpoint(tmp_path / "run", resolution="input", batch_size=2)
    pairs = [images(30, 44, seed=4), images(23, 37, seed=5), images(31, 45, seed=6)]
    out = batched([p[0] for p in pairs], [p[1] for p in pairs])
    assert [o.disparity.shape for o in out] == [(30, 44), (23, 37), (31, 45)]
    assert sorted(batched._compiled) == [(2, 28, 42, 3), (2, 42, 56, 3)]  # padded batches


def test_large_resolutions_get_a_memory_linear_attention(monkeypatch):
    from nbs_jax.inference import predictor

    assert load_config("nbs_vitl_966x546").model.attention == "auto"  # the default
    auto = load_config("nbs_vitl_966x546")
    assert predictor.inference_attention(auto, None, None) is None  # linear on CPU already
    config = load_config("nbs_vitl_966x546", ["model.attention=xla"])
    # On CPU a config's "xla" always becomes "auto" (its CPU formulation).
    assert predictor.inference_attention(config, None, None) == "auto"
    assert predictor.inference_attention(config, "input", None) == "auto"
    assert predictor.inference_attention(config, (2170, 3850), "xla") == "xla"  # asked for
    blocked = load_config("nbs_vitl_966x546", ["model.attention=blocked"])
    assert predictor.inference_attention(blocked, (2170, 3850), None) is None
    # Elsewhere only past XLA_MAX_TOKENS joint tokens, or per-input sizes.
    monkeypatch.setattr(predictor.jax, "default_backend", lambda: "gpu")
    assert predictor.inference_attention(config, None, None) is None  # 5382 tokens
    assert predictor.inference_attention(config, (2170, 3850), None) == "blocked"
    assert predictor.inference_attention(config, "input", None) == "blocked"
    assert predictor.inference_attention(auto, None, None) is None  # "xla" there
    assert predictor.inference_attention(auto, (2170, 3850), None) == "blocked"


def test_cpu_inference_tiles_the_decoder_tail_with_the_same_output():
    # A config that never tiles (0) gets row strips past CPU_TILE_PIXELS on
    # CPU: less host memory, the untiled model's output.
    from nbs_jax.inference.predictor import CPU_TILE_PIXELS
    from nbs_jax.model import build_model

    config = load_config(
        "nbs_tiny",
        # "xla" attention: no loop of its own, so the only loops are the strips'.
        [*TINY_MODEL, "resolution=(28,42)", "model.decoder.tile_pixels=0", "model.attention=xla"],
    )
    params = random_params(config)
    h, w = 14 * 40, 14 * 60
    assert h * w > CPU_TILE_PIXELS
    x = jax.random.uniform(jax.random.key(0), (1, h, w, 3))
    forward = jax.jit(model_forward(config))
    model = build_model(config)
    plain = jax.jit(lambda p, a, b: model.apply({"params": p}, a, b))
    assert "while" in forward.lower(params, x, x).as_text()  # the strips' loops
    assert "while" not in plain.lower(params, x, x).as_text()
    np.testing.assert_allclose(forward(params, x, x), plain(params, x, x), atol=1e-6)
