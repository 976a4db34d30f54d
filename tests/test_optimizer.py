"""build_optimizer: schedule, LR groups, weight decay, clipping, config errors,
checkpointing of the state, and sharded updates equal to unsharded ones."""

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
import pytest
from jax.sharding import Mesh, PartitionSpec

from nbs_jax.config import base_config
from nbs_jax.errors import ConfigError
from nbs_jax.model import abstract_params
from nbs_jax.optim import build_optimizer, opt_state_logical_axes, warmup_cosine
from nbs_jax.optim.labels import path_str
from nbs_jax.optim.optimizer import resolve_ns_dtype


def small_config(**optim):
    c = base_config()
    c.resolution = (28, 28)
    c.model.size = "test"  # width 32, 2 heads, mlp 64
    c.model.depth = 1  # one block has every kind of block parameter; fewer leaves compile faster
    c.model.decoder.layers = (0, 0, 0, 0)
    c.model.pos_grid = 4
    c.model.decoder.features = 8
    c.model.decoder.out_channels = (4, 8, 8, 8)
    c.optim.warmup_steps = 10
    c.optim.total_steps = 100
    for k, v in optim.items():
        c.optim[k] = v
    return c


# The decoder modules the tests keep: one of each kind of conv (1x1, transposed,
# 3x3, output head) is enough, and fewer leaves keep compiles short.
DECODER_SUBSET = ("project_0", "resize_0", "layer_rn_0", "head_conv3")


@functools.cache
def boxed_shapes():
    """The real parameter tree (paths, shapes, logical axes) of a 1-block model."""
    tree = abstract_params(small_config())
    return {**tree, "decoder": {k: tree["decoder"][k] for k in DECODER_SUBSET}}


@functools.cache
def random_tree(seed: int, scale: float = 1.0):
    shapes = nn.unbox(boxed_shapes())
    leaves, treedef = jax.tree.flatten(shapes)
    rng = np.random.default_rng(seed)
    return treedef.unflatten(
        [jnp.asarray(scale * rng.standard_normal(x.shape), jnp.float32) for x in leaves]
    )


def flat(tree):
    return {path_str(p): x for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}


def test_warmup_cosine_values():
    peak, floor = 2e-3, 0.1
    s = warmup_cosine(peak, warmup_steps=100, total_steps=1100, end_lr_ratio=floor)
    np.testing.assert_allclose(
        [s(0), s(50), s(100), s(600), s(1100), s(5000)],
        [0.0, peak / 2, peak, peak * (1 + floor) / 2, peak * floor, peak * floor],
        rtol=1e-5,
    )
    assert all(s(i) >= s(i + 1) for i in range(100, 1100, 50))
    assert float(warmup_cosine(1.0, 0, 10)(0)) == pytest.approx(1.0)


def test_paper_schedule_from_base_config():
    c = base_config()
    _, schedules = build_optimizer(c, nn.unbox(abstract_params(small_config())))
    s = schedules["muon"]
    assert float(s(7000)) == pytest.approx(1.46e-4)
    assert float(s(3500)) == pytest.approx(0.73e-4)
    assert float(s(170_000)) == pytest.approx(0.0, abs=1e-12)
    assert resolve_ns_dtype(c.optim.muon.ns_dtype) == jnp.float32  # tests run on CPU


def _step(config, params, grads, steps=1):
    tx, schedules = build_optimizer(config, params)
    state = jax.jit(tx.init)(params)
    update = jax.jit(tx.update)
    for _ in range(steps):
        updates, state = update(grads, state, params)
    return updates, state, schedules


@pytest.fixture(scope="module")
def base_step():
    """One step of the default optimizer (no warmup), compiled once for several tests:
    (jitted update, params, grads, updates, state after the step)."""
    params, grads = random_tree(0), random_tree(1)
    tx, _ = build_optimizer(small_config(warmup_steps=0), params)
    update = jax.jit(tx.update)
    updates, state = update(grads, jax.jit(tx.init)(params), params)
    return update, params, grads, updates, state


def test_lr_multipliers_scale_their_groups(base_step):
    _, params, grads, u_base, s_base = base_step
    stage2 = small_config(warmup_steps=0, lr_multipliers=(("encoder", 0.1), ("encoder/norm", 0.5)))
    u_mult, s_mult, schedules = _step(stage2, params, grads)

    assert jax.tree.structure(s_base) == jax.tree.structure(s_mult)  # stages share state layout
    assert sorted(schedules) == [
        "adamw",
        "adamw/encoder",
        "adamw/encoder/norm",
        "muon/encoder",
    ]
    peak = float(schedules["adamw"](0))
    assert peak == pytest.approx(stage2.optim.peak_lr)
    assert float(schedules["muon/encoder"](0)) == pytest.approx(0.1 * peak)
    assert float(schedules["adamw/encoder/norm"](0)) == pytest.approx(0.5 * peak)
    for path, u in flat(u_mult).items():
        want = flat(u_base)[path]
        factor = (
            0.5 if path.startswith("encoder/norm/") else 0.1 if path.startswith("encoder/") else 1
        )
        np.testing.assert_allclose(u, factor * want, rtol=1e-5, atol=1e-12, err_msg=path)


def test_muon_lr_scale_only_touches_muon_params(base_step):
    _, params, grads, u1, _ = base_step
    c = small_config(warmup_steps=0)
    c.optim.muon.lr_scale = 3.0
    u3, _, schedules = _step(c, params, grads)
    assert float(schedules["muon"](0)) == pytest.approx(3 * float(schedules["adamw"](0)))
    muon_path = "encoder/block_00/mlp/fc1/kernel"
    np.testing.assert_allclose(flat(u3)[muon_path], 3 * flat(u1)[muon_path], rtol=1e-5)
    np.testing.assert_array_equal(flat(u3)["encoder/pos_embed"], flat(u1)["encoder/pos_embed"])


@pytest.mark.parametrize("optimizer", ["muon_adamw", "adamw"])
def test_weight_decay_is_decoupled_and_masked(optimizer):
    """With zero gradients both directions are zero, leaving -lr * wd * W on
    kernels and nothing on norms, biases, tokens and the positional grid."""
    params = random_tree(0)
    zeros = jax.tree.map(jnp.zeros_like, params)
    c = small_config(optimizer=optimizer, warmup_steps=0, weight_decay=0.3)
    updates, _, _ = _step(c, params, zeros)
    lr = c.optim.peak_lr
    for path, u in flat(updates).items():
        p = flat(params)[path]
        want = -lr * 0.3 * p if path.endswith("/kernel") else np.zeros_like(p)
        np.testing.assert_allclose(u, want, rtol=1e-5, atol=1e-12, err_msg=path)


def test_global_norm_clipping():
    params, grads = random_tree(0), random_tree(1, scale=100.0)
    norm = jax.jit(optax.tree.norm)
    gnorm = float(norm(grads))
    c = small_config(optimizer="adamw", clip_norm=2.0)
    _, state, _ = _step(c, params, grads)
    mu = optax.tree_utils.tree_get(state, "mu")
    # Adam's first moment after one step is (1 - b1) * the clipped gradient.
    np.testing.assert_allclose(float(norm(mu)), 0.1 * 2.0, rtol=1e-5)

    _, state, _ = _step(small_config(optimizer="adamw", clip_norm=0.0), params, grads)
    mu = optax.tree_utils.tree_get(state, "mu")
    np.testing.assert_allclose(float(norm(mu)), 0.1 * gnorm, rtol=1e-5)


@pytest.mark.parametrize(
    "key, value, match",
    [
        ("optimizer", "sgd", "optim.optimizer"),
        ("warmup_steps", 100, "optim.warmup_steps"),
        ("peak_lr", 0.0, "optim.peak_lr"),
        ("lr_multipliers", (("encoderr", 0.1),), "'encoderr' matches no parameter"),
        ("lr_multipliers", (("encoder", -1.0),), "must be >= 0"),
        ("lr_multipliers", ("encoder",), "path_prefix, multiplier"),
    ],
)
def test_bad_config_is_a_config_error(key, value, match):
    with pytest.raises(ConfigError, match=match):
        build_optimizer(small_config(**{key: value}), nn.unbox(boxed_shapes()))


def test_bad_muon_settings_are_config_errors():
    c = small_config()
    c.optim.muon.scale_rule = "spectral"
    with pytest.raises(ConfigError, match="optim.muon.scale_rule"):
        build_optimizer(c, nn.unbox(boxed_shapes()))
    c = small_config()
    c.optim.muon.ns_dtype = "float8"
    with pytest.raises(ConfigError, match="optim.muon.ns_dtype"):
        build_optimizer(c, nn.unbox(boxed_shapes()))


def test_state_leaves_mirror_params_and_get_their_logical_axes():
    params = nn.unbox(boxed_shapes())
    tx, _ = build_optimizer(small_config(), params)
    shapes = jax.eval_shape(tx.init, params)
    axes = opt_state_logical_axes(shapes, nn.get_partition_spec(boxed_shapes()))
    param_axes = flat(nn.get_partition_spec(boxed_shapes()))
    n_moments = 0
    for path, leaf in jax.tree_util.tree_flatten_with_path(shapes)[0]:
        names = path_str(path)
        owner = [p for p in param_axes if names.endswith("/" + p)]
        got = _at(axes, path)
        if owner:  # a momentum/moment of a parameter: its shape and its axes
            n_moments += 1
            assert leaf.shape == flat(params)[owner[0]].shape, names
            assert got == param_axes[owner[0]], names
        else:
            assert leaf.shape == () and got == PartitionSpec(), names
    n_params = len(param_axes)
    n_muon = 6
    assert n_moments == n_muon + 2 * (n_params - n_muon)  # Muon: mu; Adam: mu and nu


def _at(tree, path):
    for key in path:
        tree = (
            tree[key.key]
            if hasattr(key, "key")
            else (getattr(tree, key.name) if hasattr(key, "name") else tree[key.idx])
        )
    return tree


RULES = {
    "fsdp": (("embed", "fsdp"), ("conv_in", "fsdp")),
    # Not conv_out: the output conv has one channel, which no mesh axis divides.
    "tensor": (("heads", "tensor"), ("mlp", "tensor")),
    "fsdp_tensor": (("embed", "fsdp"), ("heads", "tensor"), ("mlp", "tensor"), ("conv_in", "fsdp")),
}


def _mesh():
    assert len(jax.devices()) == 8, "tests/conftest.py should give 8 CPU devices"
    return Mesh(np.array(jax.devices()).reshape(4, 2), ("fsdp", "tensor"))


def _shardings(tx, params, rules, mesh):
    param_axes = nn.get_partition_spec(boxed_shapes())
    state_axes = opt_state_logical_axes(jax.eval_shape(tx.init, params), param_axes)
    return (
        nn.logical_to_mesh_sharding(param_axes, mesh, rules),
        nn.logical_to_mesh_sharding(state_axes, mesh, rules),
    )


@pytest.mark.slow
@pytest.mark.parametrize("style", ["fsdp", "fsdp_tensor"])
def test_sharded_update_equals_unsharded(style, base_step):
    _, params, grads, updates, want_state = base_step
    tx, _ = build_optimizer(small_config(warmup_steps=0), params)
    mesh = _mesh()
    p_shard, s_shard = _shardings(tx, params, RULES[style], mesh)
    query = "encoder/block_00/attn/query/kernel"
    assert flat(p_shard)[query].spec != PartitionSpec(None, None, None)  # really sharded

    def step(params, grads, state):
        updates, state = tx.update(grads, state, params)
        return optax.apply_updates(params, updates), state

    put = lambda tree, s: jax.tree.map(jax.device_put, tree, s)
    state = jax.jit(tx.init, out_shardings=s_shard)(put(params, p_shard))
    sharded = jax.jit(step, out_shardings=(p_shard, s_shard))
    got_params, got_state = sharded(put(params, p_shard), put(grads, p_shard), state)

    want_params = optax.apply_updates(params, updates)
    assert flat(got_params)[query].sharding == flat(p_shard)[query]
    for a, b in zip(jax.tree.leaves(got_state), jax.tree.leaves(s_shard), strict=True):
        assert a.sharding.is_equivalent_to(b, a.ndim)
    for (path, a), b in zip(flat(got_params).items(), flat(want_params).values(), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=2e-6, rtol=1e-5, err_msg=path)
    for a, b in zip(jax.tree.leaves(got_state), jax.tree.leaves(want_state), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=2e-6, rtol=1e-5)


def test_state_checkpoint_round_trip(tmp_path, base_step):
    update, params, grads, _, state = base_step
    tx, _ = build_optimizer(small_config(warmup_steps=0), params)

    mesh = _mesh()
    _, s_shard = _shardings(tx, params, RULES["fsdp_tensor"], mesh)
    with ocp.CheckpointManager(tmp_path) as mngr:
        mngr.save(3, args=ocp.args.Composite(opt_state=ocp.args.StandardSave(state)))
        mngr.wait_until_finished()
        target = jax.tree.map(
            lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), state, s_shard
        )
        restored = mngr.restore(
            3, args=ocp.args.Composite(opt_state=ocp.args.StandardRestore(target))
        )["opt_state"]

    assert jax.tree.structure(restored) == jax.tree.structure(state)
    leaves = jax.tree.leaves(restored), jax.tree.leaves(state), jax.tree.leaves(s_shard)
    for a, b, s in zip(*leaves, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert a.sharding.is_equivalent_to(s, a.ndim)
    # The restored state continues training exactly like the original.
    u_orig, _ = update(grads, state, params)
    u_rest, _ = update(grads, jax.tree.map(np.asarray, restored), params)
    for a, b in zip(jax.tree.leaves(u_orig), jax.tree.leaves(u_rest), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
