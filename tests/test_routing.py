"""Routing targets, the routing diagnostic and the attention auxiliary loss."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import TINY_MODEL

from nbs_jax import routing
from nbs_jax.config import ConfigDict, load_config
from nbs_jax.model import build_model, init_params
from nbs_jax.train.step import make_loss_fn

P, H, W, PREFIX = 4, 2, 6, 2  # patch, token grid, cls + 1 register
N = PREFIX + H * W  # tokens per view


def constant_disparity(d, valid=None):
    disp = jnp.full((1, H * P, W * P), float(d))
    return disp, valid


def test_targets_of_a_whole_patch_shift_are_one_token():
    index, weight, ok = routing.routing_targets(*constant_disparity(2 * P), P, PREFIX)
    cols = np.arange(W)
    expected_ok = np.tile(cols >= 2, H)  # the match of the two leftmost columns is outside
    np.testing.assert_array_equal(np.asarray(ok[0]), expected_ok)
    rows = np.repeat(np.arange(H), W)
    expected = N + PREFIX + rows * W + np.tile(cols, H) - 2
    np.testing.assert_array_equal(np.asarray(index[0, :, 0])[expected_ok], expected[expected_ok])
    np.testing.assert_allclose(np.asarray(weight[0, :, 0])[expected_ok], 1.0)


def test_sub_patch_shift_splits_between_two_tokens():
    index, weight, ok = routing.routing_targets(*constant_disparity(1.5 * P), P, PREFIX)
    # column c matches c - 1.5: half on c - 2, half on c - 1
    np.testing.assert_allclose(np.asarray(weight[0][ok[0]]), 0.5)
    assert np.all(np.asarray(index[0, :, 1] - index[0, :, 0])[np.asarray(ok[0])] == 1)


def test_invalid_pixels_leave_a_token_without_target():
    disp = jnp.full((1, H * P, W * P), float(P))
    valid = jnp.ones_like(disp, bool).at[:, :P, P * 3 : P * 4].set(False)
    _, _, ok = routing.routing_targets(disp, valid, P, PREFIX)
    assert not bool(ok[0, 3]) and bool(ok[0, 4])


def _qk_routing_to(index, sharp: float):
    """q and k (1, 2N, 1, 2N) whose attention from left patch queries goes to `index`."""
    q = np.zeros((1, 2 * N, 1, 2 * N), np.float32)
    k = np.eye(2 * N, dtype=np.float32)[None, :, None, :]
    for t in range(H * W):
        q[0, PREFIX + t, 0, int(index[t])] = sharp
    return jnp.asarray(q), jnp.asarray(k)


def test_routing_mass_is_one_for_perfect_and_chance_for_uniform_attention():
    disp, valid = constant_disparity(P)
    index, _, ok = routing.routing_targets(disp, valid, P, PREFIX)
    perfect = _qk_routing_to(np.asarray(index[0, :, 0]), sharp=200.0)
    mass, chance = routing.routing_mass(perfect, disp, valid, P, PREFIX)
    np.testing.assert_allclose(np.asarray(mass), 1.0, atol=1e-4)
    uniform = (jnp.zeros((1, 2 * N, 3, 8)), jnp.zeros((1, 2 * N, 3, 8)))
    mass, chance = routing.routing_mass(uniform, disp, valid, P, PREFIX)
    np.testing.assert_allclose(np.asarray(mass), float(chance), rtol=1e-5)
    np.testing.assert_allclose(float(chance), 1 / (2 * N))

    loss_perfect = routing.attention_aux_loss(perfect, disp, valid, P, PREFIX)
    loss_uniform = routing.attention_aux_loss(uniform, disp, valid, P, PREFIX)
    assert float(loss_perfect) < 1e-3
    np.testing.assert_allclose(float(loss_uniform), np.log(2 * N), rtol=1e-5)


def test_aux_loss_gradient_moves_attention_to_the_target():
    disp, valid = constant_disparity(P)
    q0 = jax.random.normal(jax.random.key(0), (1, 2 * N, 1, 8)) * 0.1
    k = jax.random.normal(jax.random.key(1), (1, 2 * N, 1, 8))
    loss = lambda q: routing.attention_aux_loss((q, k), disp, valid, P, PREFIX)  # noqa: E731
    q1 = q0 - 0.5 * jax.grad(loss)(q0)
    before = routing.routing_mass((q0, k), disp, valid, P, PREFIX)[0]
    after = routing.routing_mass((q1, k), disp, valid, P, PREFIX)[0]
    assert float(loss(q1)) < float(loss(q0)) and float(after[0]) > float(before[0])


def test_aux_weight_decays_linearly_to_zero():
    aux = ConfigDict({"weight": 2.0, "decay_steps": 100, "head": 0, "final_weight": 0.0})
    got = [float(routing.aux_weight(aux, jnp.asarray(s))) for s in (0, 50, 100, 500)]
    np.testing.assert_allclose(got, [2.0, 1.0, 0.0, 0.0])
    constant = ConfigDict({"weight": 0.5, "decay_steps": 0, "head": 0})
    assert float(routing.aux_weight(constant, jnp.asarray(10**6))) == 0.5
    floor = ConfigDict({"weight": 2.0, "decay_steps": 100, "head": 0, "final_weight": 0.2})
    got = [float(routing.aux_weight(floor, jnp.asarray(s))) for s in (0, 50, 100, 500)]
    np.testing.assert_allclose(got, [2.0, 1.1, 0.2, 0.2])


@pytest.mark.parametrize("weight", [0.0, 1.0])
def test_loss_fn_adds_the_aux_term_only_when_on(weight):
    config = load_config(
        "nbs_tiny",
        [
            *TINY_MODEL,
            "resolution=(28,42)",
            "model.attention_schedule=(1,3)",
            f"loss.attention_aux.weight={weight}",
        ],  # fmt: skip
    )
    model = build_model(config)
    params = init_params(config, jax.random.key(0))
    rng = np.random.default_rng(0)
    batch = {
        "left": rng.integers(0, 256, (2, 28, 42, 3), dtype=np.uint8),
        "right": rng.integers(0, 256, (2, 28, 42, 3), dtype=np.uint8),
        "disparity": rng.uniform(1, 12, (2, 28, 42)).astype(np.float32),
        "valid": np.ones((2, 28, 42), bool),
    }
    loss, terms = make_loss_fn(model, config)(params, batch, jnp.asarray(0))
    if weight == 0:
        assert "attention_aux" not in terms
        np.testing.assert_allclose(float(loss), float(terms["l1"] + terms["gm"]), rtol=1e-6)
    else:
        # Near-uniform attention at init: the cross-entropy is about log(keys).
        keys = 2 * (1 + config.model.num_registers + 2 * 3)
        np.testing.assert_allclose(float(terms["attention_aux"]), np.log(keys), rtol=0.05)
        np.testing.assert_allclose(
            float(loss), float(terms["l1"] + terms["gm"] + terms["attention_aux"]), rtol=1e-5
        )
