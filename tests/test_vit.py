"""The encoder's from-scratch options (nbs_jax.model.from_scratch): each changes
what it claims, and the defaults leave the paper's model exactly as it was."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import random_params

from nbs_jax.config import load_config
from nbs_jax.errors import ConfigError
from nbs_jax.model import abstract_params, build_model, count_params, init_params
from nbs_jax.model.attention import Attention
from nbs_jax.model.config import ModelConfig
from nbs_jax.model.from_scratch import apply_rope, relative_value_attention, rope_tables
from nbs_jax.ops.attention import xla_attention

BASE = ["model.size=test", "resolution=(56, 84)", "model.layerscale_init=1.0"]


def config(*overrides):
    return load_config("nbs_tiny", [*BASE, *overrides])


def images(seed=7):
    k1, k2 = jax.random.split(jax.random.key(seed))
    return jax.random.uniform(k1, (1, 56, 84, 3)), jax.random.uniform(k2, (1, 56, 84, 3))


def forward(cfg, params):
    return np.asarray(build_model(cfg).apply({"params": params}, *images()))


def test_default_model_is_unchanged():
    # Figures of the model before the options existed (commit 0188eeb): the
    # same initialisation from key 0 and the same output on the same inputs.
    cfg = config()
    params = init_params(cfg, jax.random.key(0))
    out = forward(cfg, params)
    assert count_params(params) == 2_498_593
    np.testing.assert_allclose(out.sum(), 19688.048828125, rtol=1e-5)
    np.testing.assert_allclose(
        out[0, ::19, ::29],
        [[4.20304, 4.19383, 4.19326], [4.19848, 4.19339, 4.18266], [4.20640, 4.17675, 4.18507]],
        atol=1e-4,
    )
    assert count_params(abstract_params(load_config("nbs_vitl_966x546"))) == 350_611_393


def _block_kernels(params, block="block_00"):
    attn = params["encoder"][block]["attn"]
    return {n: np.asarray(attn[n]["kernel"]) for n in ("query", "key", "value", "out")}


def test_mimetic_init_makes_qk_alpha_identity_and_vo_minus_beta_identity():
    alpha, beta = 1.5, 0.5
    cfg = config(f"model.init.mimetic_qk={alpha}", f"model.init.mimetic_vo={beta}")
    k = _block_kernels(init_params(cfg, jax.random.key(0)))
    d = k["query"].shape[0]
    qk = np.einsum("dhk,ehk->de", k["query"], k["key"])  # sum over heads of W_q^h W_k^hT
    vo = np.einsum("dhk,hke->de", k["value"], k["out"])  # sum over heads of W_v^h W_o^h
    off = ~np.eye(d, dtype=bool)
    np.testing.assert_allclose(np.diag(qk).mean(), alpha, rtol=0.05)
    assert np.sqrt((qk[off] ** 2).mean()) < 0.05 * alpha
    np.testing.assert_allclose(np.diag(vo).mean(), -beta, rtol=0.05)
    assert np.sqrt((vo[off] ** 2).mean()) < 0.05 * beta

    default = _block_kernels(init_params(config(), jax.random.key(0)))
    qk0 = np.einsum("dhk,ehk->de", default["query"], default["key"])
    assert abs(np.diag(qk0).mean()) < 0.01  # the default is not similarity attention


def test_mimetic_init_changes_no_parameter_shape():
    plain = jax.tree.map(lambda x: x.shape, nn.unbox(abstract_params(config())))
    mim = jax.tree.map(
        lambda x: x.shape, nn.unbox(abstract_params(config("model.init.mimetic_qk=1.0")))
    )
    assert plain == mim


def test_pos_and_view_embedding_init_scale():
    params = init_params(
        config("model.init.pos_embed_std=1.0", "model.init.view_embed_std=0.5"),
        jax.random.key(0),
    )
    np.testing.assert_allclose(np.std(params["encoder"]["pos_embed"]), 1.0, rtol=0.1)
    np.testing.assert_allclose(np.std(params["encoder"]["view_embed"]), 0.5, rtol=0.3)


def test_rope_logits_depend_only_on_the_relative_offset():
    h, w, prefix, hd = 4, 6, 2, 16
    cos, sin = rope_tables((h, w), prefix, hd, base=100.0)
    content = jax.random.normal(jax.random.key(0), (hd,))
    x = jnp.broadcast_to(content, (1, prefix + h * w, 1, hd))  # equal content everywhere
    q = np.asarray(apply_rope(x, cos, sin))[0, :, 0]
    np.testing.assert_allclose(q[:prefix], x[0, :prefix, 0], atol=1e-6)  # cls/registers unrotated
    logits = q[prefix:] @ q[prefix:].T
    pos = np.stack(np.meshgrid(np.arange(h), np.arange(w), indexing="ij"), -1).reshape(-1, 2)
    by_offset: dict = {}
    for i in range(h * w):
        for j in range(h * w):
            by_offset.setdefault(tuple(pos[i] - pos[j]), []).append(logits[i, j])
    spreads = [np.ptp(v) for v in by_offset.values()]
    assert max(spreads) < 1e-4 * np.abs(logits).max()
    # ... and it does depend on the offset: the same token is not the same at every distance.
    assert np.ptp([v[0] for v in by_offset.values()]) > 0.1 * np.abs(logits).max()


def test_rope_is_applied_per_view_in_the_joint_layout():
    # In a global layer both views are one sequence; each view is rotated by the
    # same table, so a left token and the right token at its position have
    # offset 0.
    h, w, prefix, hd = 2, 3, 1, 8
    cos, sin = rope_tables((h, w), prefix, hd, base=100.0)
    x = jax.random.normal(jax.random.key(1), (2, prefix + h * w, 4, hd))
    joint = apply_rope(x.reshape(1, -1, 4, hd), cos, sin).reshape(x.shape)
    np.testing.assert_allclose(joint, apply_rope(x, cos, sin), atol=1e-6)


def test_rope_values_carry_the_offset_read_from():
    # One-hot attention from query i to key j over equal values: the output is
    # the value rotated by pos_j - pos_i, the same for every pair at one offset.
    h, w, hd = 1, 8, 16
    cos, sin = rope_tables((h, w), 0, hd, base=100.0)
    c = jax.random.normal(jax.random.key(0), (hd,))
    v = jnp.broadcast_to(c, (1, w, 1, hd))

    def read(i: int, j: int) -> np.ndarray:
        q = jnp.zeros((1, w, 1, hd)).at[0, i, 0, 0].set(1.0)
        k = jnp.zeros((1, w, 1, hd)).at[0, j, 0, 0].set(1e4)  # logit 1e4/4 for (i, j) only
        return np.asarray(relative_value_attention(xla_attention, q, k, v, cos, sin))[0, i, 0]

    np.testing.assert_allclose(read(2, 2), c, atol=1e-5)  # offset 0: no rotation
    np.testing.assert_allclose(read(1, 4), read(3, 6), atol=1e-5)
    np.testing.assert_allclose(read(4, 1), read(6, 3), atol=1e-5)
    assert np.abs(read(1, 4) - read(1, 3)).max() > 0.05 * np.abs(c).max()
    assert np.abs(read(1, 4) - read(4, 1)).max() > 0.05 * np.abs(c).max()


def test_rope_values_needs_rope():
    with pytest.raises(ConfigError, match="model.rope=true"):
        build_model(config("model.rope_values=true"))
    cfg = config("model.rope=true")
    params = random_params(cfg)
    out = forward(config("model.rope=true", "model.rope_values=true"), params)
    assert np.isfinite(out).all() and np.abs(out - forward(cfg, params)).max() > 1e-2


def test_rope_only_positions_have_no_grid_yet_see_position_and_run_at_2x():
    """model.absolute_pos=false: no learned grid; RoPE alone tells tokens apart
    (on a pair that is the same in every column, the output still varies along
    x), and a pair at twice the size runs end to end at its own size."""
    with pytest.raises(ConfigError, match="model.rope=true"):
        build_model(config("model.absolute_pos=false"))
    cfg = config("model.rope=true", "model.absolute_pos=false")
    params = random_params(cfg)
    assert "pos_embed" not in params["encoder"]
    assert "pos_embed" in nn.unbox(abstract_params(config("model.rope=true")))["encoder"]
    column = jax.random.uniform(jax.random.key(3), (1, 56, 1, 3))
    flat = jnp.broadcast_to(column, (1, 56, 84, 3))
    out = np.asarray(build_model(cfg).apply({"params": params}, flat, flat))
    assert np.isfinite(out).all() and out.std(axis=2).mean() > 1e-3
    left, right = (jnp.repeat(jnp.repeat(x, 2, 1), 2, 2) for x in images())
    big = np.asarray(build_model(cfg).apply({"params": params}, left, right))
    assert big.shape == (1, 112, 168) and np.isfinite(big).all()


def _captured_logits(qk_norm, x):
    width = x.shape[-1]
    cfg = ModelConfig(width, 1, 2, 2 * width, qk_norm=qk_norm)
    attn = Attention(cfg, capture=True)
    x = x[:, None]  # one view
    params = attn.init(jax.random.key(0), x)
    _, state = attn.apply(params, x, mutable=["intermediates"])
    q, k = state["intermediates"]["qk"][0]
    return np.asarray(jnp.einsum("bqhd,bkhd->bhqk", q, k)) / np.sqrt(q.shape[-1]), params


def test_qk_norm_bounds_the_logit_scale():
    x = 1000.0 * jax.random.normal(jax.random.key(0), (1, 10, 32))
    hd = 16
    normed, params = _captured_logits(True, x)
    assert "query_norm" in params["params"] and "key_norm" in params["params"]
    assert np.abs(normed).max() <= np.sqrt(hd) * (1 + 1e-4)  # |q||k|/sqrt(hd), gains at 1
    plain, _ = _captured_logits(False, x)
    assert np.abs(plain).max() > 10 * np.sqrt(hd)  # without it the scale follows the input


def test_rope_and_qk_norm_change_the_network():
    # Fan-in scaled weights: at the default init attention is nearly uniform,
    # so any change to the logits hardly shows in the output.
    cfg = config()
    params = random_params(cfg)
    base = forward(cfg, params)
    with_norms = jax.tree.map(np.array, params)  # the same weights plus unit q/k gains
    for name, block in with_norms["encoder"].items():
        if name.startswith("block_"):
            hd = block["attn"]["query"]["kernel"].shape[-1]
            block["attn"]["query_norm"] = {"scale": np.ones(hd, np.float32)}
            block["attn"]["key_norm"] = {"scale": np.ones(hd, np.float32)}
    for option, params_o in (("model.rope=true", params), ("model.qk_norm=true", with_norms)):
        out = forward(config(option), params_o)
        assert np.isfinite(out).all() and np.abs(out - base).max() > 1e-2, option


@pytest.mark.parametrize("option", ["model.rope=true", "model.early_fusion=true"])
def test_options_read_the_right_view(option):
    cfg = config(option)
    params = init_params(cfg, jax.random.key(0))
    model = build_model(cfg)
    left, right = images()
    grad = jax.grad(lambda r: model.apply({"params": params}, left, r).sum())(right)
    assert float(jnp.abs(grad).sum()) > 0


def test_early_fusion_is_one_six_channel_patch_embedding():
    params = nn.unbox(abstract_params(config("model.early_fusion=true")))
    assert params["encoder"]["patch_embed"]["kernel"].shape[2] == 6
    assert "view_embed" not in params["encoder"]  # one view: nothing to tell apart
