import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import TINY_MODEL, random_params
from jax.sharding import PartitionSpec as P

from nbs_jax.config import load_config
from nbs_jax.errors import ConfigError, InputError
from nbs_jax.model import (
    abstract_params,
    build_model,
    count_params,
    init_params,
    param_logical_axes,
)
from nbs_jax.model.config import default_decoder_layers, global_layers
from nbs_jax.model.dpt import INIT_ERROR_SCALE, MIN_ERROR_SCALE


def tiny_config(*overrides):
    return load_config(
        "nbs_tiny",
        ["model.size=test", "resolution=(56, 84)", "model.layerscale_init=1.0", *overrides],
    )


@pytest.fixture(scope="module")
def tiny():
    config = tiny_config()
    return config, build_model(config), init_params(config, jax.random.key(0))


@pytest.fixture(scope="module")
def params(tiny):
    # Attention schedules, attention kernels, dtypes and remat change no
    # parameter, so every variant below reuses one initialisation.
    return tiny[2]


def images(shape, seed=0):
    k1, k2 = jax.random.split(jax.random.key(seed))
    return jax.random.uniform(k1, shape), jax.random.uniform(k2, shape)


def test_vitl_parameter_count_matches_paper():
    n = count_params(abstract_params(load_config("nbs_vitl_966x546")))
    assert abs(n - 351.5e6) / 351.5e6 < 0.015, n


def test_highres_config_has_296_grid():
    params = abstract_params(load_config("nbs_vitl_1932x1330"))
    assert params["encoder"]["pos_embed"].shape == (296, 296, 1024)


@pytest.mark.parametrize("hw", [(56, 84), (70, 42), (28, 28), (42, 126)])
def test_shapes_and_range_at_several_resolutions(tiny, hw):
    config, model, params = tiny
    left, right = images((2, *hw, 3))
    disp = jax.jit(model.apply)({"params": params}, left, right)
    assert disp.shape == (2, *hw) and disp.dtype == jnp.float32
    assert bool(jnp.all(disp >= 0)) and bool(jnp.all(disp <= hw[1]))


def test_initial_disparity_is_small(tiny):
    config, model, params = tiny
    disp = jax.jit(model.apply)({"params": params}, *images((1, 56, 84, 3)))
    expected = config.model.decoder.init_disparity * 84
    np.testing.assert_allclose(np.asarray(disp), expected, rtol=0.2)


@pytest.mark.parametrize("hw", [(57, 84), (56, 90), (7, 7)])
def test_non_multiple_of_patch_size_is_rejected(tiny, hw):
    config, model, params = tiny
    with pytest.raises(InputError, match="patch"):
        jax.jit(model.apply)({"params": params}, *images((1, *hw, 3)))


def test_mismatched_views_are_rejected(tiny):
    config, model, params = tiny
    with pytest.raises(InputError, match="differ"):
        jax.jit(model.apply)(
            {"params": params}, jnp.zeros((1, 56, 84, 3)), jnp.zeros((1, 56, 70, 3))
        )


def _grad_wrt_right(config, params):
    model = build_model(config)
    left, right = images((1, 56, 84, 3), seed=3)
    return jax.grad(lambda r: jax.jit(model.apply)({"params": params}, left, r).sum())(right)


def test_local_layers_leak_nothing_across_views(params):
    grad = _grad_wrt_right(tiny_config("model.attention_schedule=all_local"), params)
    assert float(jnp.abs(grad).max()) == 0.0


def test_global_layers_read_the_right_view(params):
    grad = _grad_wrt_right(tiny_config(), params)
    assert float(jnp.abs(grad).max()) > 0.0


def _slot_tokens(config, params, a, b):
    """Tokens of image `a` when it sits in slot 0, and when it sits in slot 1."""
    enc = build_model(config).encoder
    run = jax.jit(lambda x: enc.apply({"params": params["encoder"]}, x, (enc.config.depth - 1,))[0])
    first = run(jnp.stack([a, b], axis=1))[:, 0]
    second = run(jnp.stack([b, a], axis=1))[:, 1]
    return first, second


def test_view_embedding_breaks_symmetry(params):
    a, b = images((1, 56, 84, 3), seed=5)
    schedule = "model.attention_schedule=all_global"
    # Without a view embedding, global attention is permutation-equivariant:
    # a token cannot tell which image it came from.
    no_view = {
        **params,
        "encoder": {k: v for k, v in params["encoder"].items() if k != "view_embed"},
    }
    config = tiny_config(schedule, "model.view_embedding=False")
    first, second = _slot_tokens(config, no_view, a, b)
    np.testing.assert_allclose(first, second, atol=1e-5)
    first, second = _slot_tokens(tiny_config(schedule), params, a, b)
    assert float(jnp.abs(first - second).max()) > 1e-3


def test_mono_mode_runs_with_a_zero_right_image(tiny):
    config, model, params = tiny
    left, _ = images((1, 56, 84, 3))
    disp = jax.jit(model.apply)({"params": params}, left, jnp.zeros_like(left))
    assert bool(jnp.all(jnp.isfinite(disp)))


def test_bf16_forward_is_close_to_fp32(tiny):
    config, model, params = tiny
    left, right = images((1, 56, 84, 3))
    fp32 = jax.jit(model.apply)({"params": params}, left, right)
    bf16 = jax.jit(build_model(config, dtype=jnp.bfloat16).apply)({"params": params}, left, right)
    assert bf16.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(bf16), np.asarray(fp32), rtol=0.05, atol=0.05)


def test_blocked_attention_model_equals_xla_model(tiny):
    config, model, params = tiny
    left, right = images((1, 56, 84, 3))
    xla = jax.jit(model.apply)({"params": params}, left, right)
    blocked = build_model(config, attention="blocked", attention_block_size=16)
    np.testing.assert_allclose(
        np.asarray(jax.jit(blocked.apply)({"params": params}, left, right)),
        np.asarray(xla),
        rtol=1e-5,
        atol=1e-5,
    )


def test_decoder_strips_equal_the_whole_tail(tiny):
    """Past tile_pixels the DPT's full-resolution tail runs in row strips with a
    halo; strips that divide neither the 8x grid's 32 rows nor the output's 56
    give the map of the whole tail."""
    config, model, params = tiny
    left, right = images((1, 56, 84, 3))
    strips = build_model(tiny_config("model.decoder.tile_pixels=1", "model.decoder.tile_rows=12"))
    assert strips.decoder.tile_pixels == 1
    assert model.decoder.tile_pixels == 4_194_304  # the default, 2048^2: not tiled here
    expected = jax.jit(model.apply)({"params": params}, left, right)
    tiled = jax.jit(strips.apply)({"params": params}, left, right)
    np.testing.assert_allclose(np.asarray(tiled), np.asarray(expected), rtol=1e-6, atol=1e-5)


def test_image_guide_feeds_the_left_image_to_the_head_whole_or_in_strips():
    """model.decoder.image_guide: a full-resolution convolution of the left
    image enters the head beside head_conv1's output; strips (with their halo)
    give the map of the whole tail, and the image reaches the output by that
    path too, not only through the encoder."""
    cfg = tiny_config("model.decoder.image_guide=4", "model.decoder.confidence=true")
    params = random_params(cfg)
    assert params["decoder"]["guide_conv"]["kernel"].shape == (3, 3, 3, 4)
    f = params["decoder"]["head_conv1"]["kernel"].shape[-1]
    assert params["decoder"]["head_conv2"]["kernel"].shape[2] == f + 4
    assert params["decoder"]["scale_conv2"]["kernel"].shape[2] == f + 4
    left, right = images((1, 56, 84, 3))
    whole = jax.jit(build_model(cfg).apply, static_argnames="log_scale")
    strips = build_model(
        tiny_config(
            "model.decoder.image_guide=4",
            "model.decoder.confidence=true",
            "model.decoder.tile_pixels=1",
            "model.decoder.tile_rows=12",
        )
    )
    expected = whole({"params": params}, left, right, log_scale=True)
    tiled = jax.jit(strips.apply, static_argnames="log_scale")(
        {"params": params}, left, right, log_scale=True
    )
    for a, b in zip(tiled, expected, strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-5)
    blind = jax.tree.map(np.array, params)
    blind["decoder"]["guide_conv"]["kernel"][:] = 0
    without = whole({"params": blind}, left, right, log_scale=True)
    assert np.abs(np.asarray(without[0]) - np.asarray(expected[0])).max() > 1e-3


def test_remat_gives_the_same_gradients(tiny):
    config, model, params = tiny
    left, right = images((1, 28, 42, 3))
    grads = lambda m: jax.jit(jax.grad(lambda p: m.apply({"params": p}, left, right).mean()))(
        params
    )
    for a, b in zip(
        jax.tree.leaves(grads(model)),
        jax.tree.leaves(grads(build_model(config, remat=True))),
        strict=True,
    ):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize(
    "extra",
    [
        (),
        ("model.decoder.output=signed",),
        ("model.decoder.tile_pixels=1", "model.decoder.tile_rows=12"),  # strips
    ],
)
def test_decoder_remat_same_params_outputs_and_gradients(tiny, extra):
    """model.decoder.remat rematerialises the fusion blocks and the head (or
    each strip of the tiled tail): the parameter tree, the outputs and the
    gradients are the plain decoder's."""
    _, _, params = tiny
    plain, remat = (
        build_model(tiny_config(*extra, f"model.decoder.remat={on}")) for on in (False, True)
    )
    assert remat.decoder.remat and not plain.decoder.remat
    config = tiny_config(*extra, "model.decoder.remat=true")
    shapes = jax.tree.map(jnp.shape, init_params(config, jax.random.key(0), remat))
    assert shapes == jax.tree.map(jnp.shape, params)
    left, right = images((1, 56, 84, 3), seed=3)
    out = lambda m: jax.jit(m.apply)({"params": params}, left, right)
    np.testing.assert_allclose(np.asarray(out(remat)), np.asarray(out(plain)), rtol=1e-6, atol=1e-6)
    weights = jax.random.uniform(jax.random.key(4), left.shape[:3])
    grads = lambda m: jax.jit(
        jax.grad(lambda p: (m.apply({"params": p}, left, right) * weights).mean())
    )(params)
    for a, b in zip(jax.tree.leaves(grads(remat)), jax.tree.leaves(grads(plain)), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)


def test_confidence_head_adds_a_log_scale_and_leaves_the_disparity_alone():
    """model.decoder.confidence adds scale_conv2/3 and nothing else; the disparity
    is the headless model's on the shared parameters; log b is in pixels (the
    head's start, log(5 % of W), gives b = 0.05 W + the 0.01 px floor); the
    tiled tail gives the same two maps."""
    small = [*TINY_MODEL, "resolution=(28, 42)"]
    head = [*small, "model.decoder.confidence=true"]
    strips = [*head, "model.decoder.tile_pixels=1", "model.decoder.tile_rows=12"]
    config = load_config("nbs_tiny", head)
    model, plain = build_model(config), build_model(load_config("nbs_tiny", small))
    tiled = build_model(load_config("nbs_tiny", strips))
    params = random_params(config)  # init_params compiles for ~30 s on 2 cores
    decoder = {k: v for k, v in params["decoder"].items() if not k.startswith("scale_")}
    assert set(params["decoder"]) - set(decoder) == {"scale_conv2", "scale_conv3"}
    shared = {**params, "decoder": decoder}
    start = {**params["decoder"]["scale_conv3"]}  # the initial head: a constant
    start["kernel"] = np.zeros_like(start["kernel"])
    start["bias"] = np.full_like(start["bias"], np.log(INIT_ERROR_SCALE))
    started = {**params, "decoder": {**params["decoder"], "scale_conv3": start}}
    left, right = images((2, 28, 42, 3))

    @jax.jit
    def run(params, shared, started):
        both = lambda m, p=params: m.apply({"params": p}, left, right, log_scale=True)
        alone = model.apply({"params": params}, left, right)
        headless = plain.apply({"params": shared}, left, right)
        return both(model), both(tiled), alone, headless, both(model, started)[1]

    (disparity, log_scale), (tiled_d, tiled_s), alone, headless, s0 = run(params, shared, started)
    assert disparity.shape == log_scale.shape == (2, 28, 42) and log_scale.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(alone), np.asarray(disparity))
    np.testing.assert_allclose(np.asarray(disparity), np.asarray(headless), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(tiled_d), np.asarray(disparity), rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(np.asarray(tiled_s), np.asarray(log_scale), rtol=1e-6, atol=1e-5)
    assert float(jnp.min(log_scale)) > np.log(MIN_ERROR_SCALE) and float(jnp.std(log_scale)) > 0
    b0 = INIT_ERROR_SCALE * 42 + MIN_ERROR_SCALE
    np.testing.assert_allclose(np.exp(np.asarray(s0)), b0, rtol=1e-5)
    with pytest.raises(ConfigError, match="confidence"):
        plain.apply({"params": shared}, left, right, log_scale=True)


def test_attention_remat_queries_reaches_the_encoder():
    # Off by default (the backward of every existing config is unchanged).
    assert not build_model(tiny_config()).config.attention_remat_queries
    on = build_model(tiny_config("model.attention_remat_queries=true"))
    assert on.config.attention_remat_queries


def test_schedules():
    assert global_layers("nbs", 24) == tuple(range(7, 24, 2))
    assert global_layers("da3", 24) == tuple(range(9, 24, 2))
    assert global_layers("nbs", 12) == (3, 5, 7, 9, 11)
    assert global_layers("all_local", 12) == ()
    assert global_layers((0, 5), 12) == (0, 5)
    with pytest.raises(ConfigError):
        global_layers("sometimes", 12)
    with pytest.raises(ConfigError):
        global_layers((12,), 12)


def test_decoder_layers():
    assert default_decoder_layers(24) == (4, 11, 17, 23)
    assert default_decoder_layers(12) == (2, 5, 8, 11)
    assert default_decoder_layers(4) == (0, 1, 2, 3)


def test_params_carry_logical_axes():
    axes = param_logical_axes(tiny_config())
    enc = axes["encoder"]
    assert enc["block_00"]["attn"]["query"]["kernel"] == P("embed", "heads", "head_dim")
    assert enc["block_00"]["attn"]["out"]["kernel"] == P("heads", "head_dim", "embed")
    assert enc["block_00"]["mlp"]["fc1"]["kernel"] == P("embed", "mlp")
    leaves = jax.tree.leaves(axes, is_leaf=lambda x: isinstance(x, P))
    assert leaves and all(isinstance(x, P) and len(x) for x in leaves)


def test_bad_model_config_names_the_key():
    with pytest.raises(ConfigError, match="model.size"):
        build_model(tiny_config("model.size=XXL"))
