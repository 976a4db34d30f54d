import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from nbs_jax.attention import (
    IMPLEMENTATIONS,
    auto_attention,
    blocked_attention,
    get_attention,
    rows_attention,
    xla_attention,
)
from nbs_jax.errors import ConfigError

# Every implementation that must equal "xla" (cudnn needs a GPU and fp16/bf16).
EXACT = {
    "rows": rows_attention,
    "blocked": blocked_attention,
    "auto": auto_attention,
}


def qkv(b, nq, nk, h, d, seed=0, dtype=jnp.float32):
    ks = jax.random.split(jax.random.key(seed), 3)
    return (
        jax.random.normal(ks[0], (b, nq, h, d), dtype),
        jax.random.normal(ks[1], (b, nk, h, d), dtype),
        jax.random.normal(ks[2], (b, nk, h, d), dtype),
    )


@pytest.mark.parametrize("name", sorted(EXACT))
@pytest.mark.parametrize(
    "nq,nk,block",
    [
        (64, 64, 16),  # blocks divide the length
        (70, 70, 16),  # padded last query block
        (33, 33, 64),  # one block
        (5, 5, 2),
        (20, 45, 8),  # cross lengths
        (300, 300, 256),  # two uneven blocks evened out
    ],
)
def test_equals_xla(name, nq, nk, block):
    q, k, v = qkv(2, nq, nk, 3, 8)
    got = jax.jit(functools.partial(EXACT[name], block_size=block))(q, k, v)
    np.testing.assert_allclose(got, xla_attention(q, k, v), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name", sorted(EXACT))
def test_gradients_equal_xla(name):
    q, k, v = qkv(2, 40, 40, 2, 8, seed=1)
    cotangent = jax.random.normal(jax.random.key(9), q.shape)

    def grads(f):
        # A random cotangent, so that no gradient term cancels by symmetry.
        return jax.grad(lambda *a: (f(*a) * cotangent).sum(), argnums=(0, 1, 2))(q, k, v)

    got = jax.jit(lambda: grads(functools.partial(EXACT[name], block_size=16)))()
    for g, want in zip(got, grads(xla_attention), strict=True):
        np.testing.assert_allclose(g, want, rtol=1e-5, atol=1e-5)


def test_matches_jax_reference():
    q, k, v = qkv(2, 17, 17, 2, 8, seed=2)
    ref = jax.nn.dot_product_attention(q, k, v, implementation="xla")
    np.testing.assert_allclose(xla_attention(q, k, v), ref, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("name", ["rows", "blocked"])
def test_bf16_close_to_fp32(name):
    q, k, v = qkv(1, 64, 64, 2, 16, seed=4)
    out = EXACT[name](*(x.astype(jnp.bfloat16) for x in (q, k, v)), block_size=16)
    assert out.dtype == jnp.bfloat16
    np.testing.assert_allclose(out.astype(jnp.float32), xla_attention(q, k, v), atol=0.05)


def test_rows_never_builds_the_score_matrix():
    # The point of "rows": no (Nq, Nk) buffer in the compiled program, only tiles.
    q, k, v = qkv(1, 512, 512, 2, 8)
    hlo = jax.jit(functools.partial(rows_attention, block_size=64)).lower(q, k, v).as_text()
    assert "512x512" not in hlo  # StableHLO spells shapes tensor<...x512x512xf32>
    assert "64x512" in hlo
    assert "512x512" in jax.jit(xla_attention).lower(q, k, v).as_text()


def test_auto_lowers_to_rows_on_cpu_and_exports_for_other_platforms():
    q, k, v = qkv(1, 64, 64, 2, 8, seed=3)
    f = functools.partial(auto_attention, block_size=16)
    assert "while" in jax.jit(f).lower(q, k, v).as_text()  # rows' loop
    exported = jax.export.export(jax.jit(f), platforms=("cpu", "cuda"))(q, k, v)
    np.testing.assert_allclose(exported.call(q, k, v), xla_attention(q, k, v), atol=1e-5)


def test_get_attention_knows_every_implementation():
    assert set(IMPLEMENTATIONS) == {"xla", "rows", "blocked", "auto", "cudnn"}
    for name in IMPLEMENTATIONS:
        assert callable(get_attention(name, block_size=32))
    q, k, v = qkv(1, 70, 70, 2, 8)
    np.testing.assert_allclose(
        get_attention("rows", block_size=16)(q, k, v), xla_attention(q, k, v), atol=1e-5
    )


def test_unknown_implementation():
    with pytest.raises(ConfigError, match="model.attention"):
        get_attention("flashy")
