import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nbs_jax.attention import blocked_attention, get_attention, xla_attention
from nbs_jax.errors import ConfigError


def qkv(b, nq, nk, h, d, seed=0, dtype=jnp.float32):
    ks = jax.random.split(jax.random.key(seed), 3)
    return (
        jax.random.normal(ks[0], (b, nq, h, d), dtype),
        jax.random.normal(ks[1], (b, nk, h, d), dtype),
        jax.random.normal(ks[2], (b, nk, h, d), dtype),
    )


@pytest.mark.parametrize("n,block", [(64, 16), (70, 16), (33, 64), (5, 2)])
def test_blocked_equals_xla(n, block):
    q, k, v = qkv(2, n, n, 3, 8)
    np.testing.assert_allclose(
        blocked_attention(q, k, v, block_size=block), xla_attention(q, k, v), rtol=1e-5, atol=1e-5
    )


def test_blocked_equals_xla_for_cross_lengths():
    q, k, v = qkv(1, 20, 45, 2, 4)
    np.testing.assert_allclose(
        blocked_attention(q, k, v, block_size=8), xla_attention(q, k, v), rtol=1e-5, atol=1e-5
    )


def test_blocked_gradients_equal_xla():
    q, k, v = qkv(1, 40, 40, 2, 8, seed=1)
    loss = lambda f: jax.grad(lambda *a: (f(*a) ** 2).sum(), argnums=(0, 1, 2))(q, k, v)
    blocked = loss(lambda *args: blocked_attention(*args, block_size=16))
    for got, want in zip(blocked, loss(xla_attention), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


def test_matches_jax_reference():
    q, k, v = qkv(2, 17, 17, 2, 8, seed=2)
    ref = jax.nn.dot_product_attention(q, k, v, implementation="xla")
    np.testing.assert_allclose(xla_attention(q, k, v), ref, rtol=1e-5, atol=1e-5)


def test_bf16_blocked_close_to_fp32():
    q, k, v = qkv(1, 64, 64, 2, 16, seed=4)
    out = blocked_attention(*(x.astype(jnp.bfloat16) for x in (q, k, v)), block_size=16)
    assert out.dtype == jnp.bfloat16
    np.testing.assert_allclose(out.astype(jnp.float32), xla_attention(q, k, v), atol=0.05)


def test_unknown_implementation():
    with pytest.raises(ConfigError, match="model.attention"):
        get_attention("flashy")
