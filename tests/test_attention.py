import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import qkv

from nbs_jax import kernels
from nbs_jax.errors import ConfigError
from nbs_jax.ops.attention import (
    IMPLEMENTATIONS,
    auto_attention,
    blocked_attention,
    get_attention,
    pallas_gpu_attention,
    pallas_tpu_attention,
    rows_attention,
    xla_attention,
)

# Every implementation that must equal "xla" (cudnn needs a GPU and fp16/bf16).
EXACT = {
    "rows": rows_attention,
    "blocked": blocked_attention,
    "auto": auto_attention,
}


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


def _blocked_grads(q, k, v, cotangent, **kwargs):
    f = functools.partial(blocked_attention, **kwargs)
    return jax.jit(jax.grad(lambda *a: (f(*a) * cotangent).sum(), argnums=(0, 1, 2)))


@pytest.mark.parametrize("nq,nk", [(70, 70), (20, 45)])
def test_blocked_remat_queries_same_outputs_and_gradients(nq, nk):
    q, k, v = qkv(2, nq, nk, 2, 8, seed=5)
    cotangent = jax.random.normal(jax.random.key(8), q.shape)
    f = functools.partial(blocked_attention, block_size=16)
    np.testing.assert_array_equal(
        jax.jit(functools.partial(f, remat_queries=True))(q, k, v), jax.jit(f)(q, k, v)
    )
    got = _blocked_grads(q, k, v, cotangent, block_size=16, remat_queries=True)(q, k, v)
    want = _blocked_grads(q, k, v, cotangent, block_size=16)(q, k, v)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g, w, rtol=1e-6, atol=1e-6)


def test_blocked_remat_queries_cuts_backward_memory():
    # Without it the backward stores every query block's key-step carries:
    # num_qb * num_kb * (B, H, qb, D + 2) floats, 1.3 MB here.
    q, k, v = qkv(1, 1024, 1024, 2, 8, seed=6)
    cotangent = jnp.ones_like(q)

    def temp(remat):
        fn = _blocked_grads(q, k, v, cotangent, block_size=64, remat_queries=remat)
        return fn.lower(q, k, v).compile().memory_analysis().temp_size_in_bytes

    stacked = 16 * 16 * 2 * 64 * 10 * 4
    assert temp(False) > stacked
    assert temp(True) < temp(False) - stacked // 2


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
    # Without the compiled kernel (tests/test_kernels.py tests "auto" with it).
    q, k, v = qkv(1, 64, 64, 2, 8, seed=3)
    f = functools.partial(auto_attention, block_size=16)
    with kernels.disabled():
        assert "while" in jax.jit(f).lower(q, k, v).as_text()  # rows' loop
        exported = jax.export.export(jax.jit(f), platforms=("cpu", "cuda"))(q, k, v)
    np.testing.assert_allclose(exported.call(q, k, v), xla_attention(q, k, v), atol=1e-5)


def test_get_attention_knows_every_implementation():
    assert set(IMPLEMENTATIONS) == {
        "xla",
        "rows",
        "blocked",
        "auto",
        "fused_cpu",
        "cudnn",
        "pallas_tpu",
        "pallas_gpu",
    }
    for name in IMPLEMENTATIONS:
        assert callable(get_attention(name, block_size=32))
        assert callable(get_attention(name, block_size=32, remat_queries=True))
    q, k, v = qkv(1, 70, 70, 2, 8)
    np.testing.assert_allclose(
        get_attention("rows", block_size=16)(q, k, v), xla_attention(q, k, v), atol=1e-5
    )


def test_unknown_implementation():
    # The message names every valid choice.
    with pytest.raises(ConfigError, match="model.attention.*pallas_tpu.*pallas_gpu.*'flashy'"):
        get_attention("flashy")


# The Pallas kernels in Pallas interpret mode, which runs them on CPU: slow, so
# small shapes (batch 1, 2 heads). Token counts that no block divides check the
# padding and the masking of padded keys.
PALLAS = {
    "pallas_tpu": functools.partial(pallas_tpu_attention, interpret=True),
    "pallas_gpu": functools.partial(pallas_gpu_attention, interpret=True),
}


@pytest.mark.parametrize(
    "name,nq,nk,d,block",
    [
        ("pallas_tpu", 70, 70, 16, 128),  # one 128 block, 58 padded keys
        ("pallas_tpu", 140, 140, 16, 128),  # two blocks, the second mostly padding
        ("pallas_tpu", 128, 128, 64, 128),  # no padding, no segment ids
        ("pallas_tpu", 20, 45, 16, 128),  # cross lengths
        ("pallas_gpu", 70, 70, 16, 32),  # three blocks, 26 padded keys
        ("pallas_gpu", 64, 64, 64, 32),  # blocks divide the length: no segment ids
        ("pallas_gpu", 45, 45, 24, 128),  # block capped at 64; head_dim padded to 32
        ("pallas_gpu", 20, 45, 16, 16),  # fewer queries than keys
    ],
)
def test_pallas_equals_xla(name, nq, nk, d, block):
    q, k, v = qkv(1, nq, nk, 2, d, seed=5)
    got = jax.jit(functools.partial(PALLAS[name], block_size=block))(q, k, v)
    assert got.shape == q.shape
    np.testing.assert_allclose(got, xla_attention(q, k, v), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize(
    "name,n,block",
    [("pallas_tpu", 70, 128), ("pallas_gpu", 70, 32)],  # both padded
)
def test_pallas_gradients_equal_xla(name, n, block):
    q, k, v = qkv(1, n, n, 2, 16, seed=6)
    cotangent = jax.random.normal(jax.random.key(8), q.shape)

    def grads(f):
        return jax.grad(lambda *a: (f(*a) * cotangent).sum(), argnums=(0, 1, 2))(q, k, v)

    got = jax.jit(lambda: grads(functools.partial(PALLAS[name], block_size=block)))()
    for g, want in zip(got, grads(xla_attention), strict=True):
        np.testing.assert_allclose(g, want, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("name,block", [("pallas_tpu", 128), ("pallas_gpu", 16)])
def test_pallas_bf16_close_to_fp32(name, block):
    q, k, v = qkv(1, 40, 40, 2, 16, seed=4)
    out = PALLAS[name](*(x.astype(jnp.bfloat16) for x in (q, k, v)), block_size=block)
    assert out.dtype == jnp.bfloat16
    np.testing.assert_allclose(out.astype(jnp.float32), xla_attention(q, k, v), atol=0.05)


@pytest.mark.parametrize("name,backend", [("pallas_tpu", "tpu"), ("pallas_gpu", "gpu")])
def test_pallas_refuses_other_backends(name, backend):
    if jax.default_backend() == backend:
        pytest.skip(f"runs on {backend}")
    q, k, v = qkv(1, 40, 40, 2, 16)
    with pytest.raises(ConfigError, match=f"{name}.*needs a {backend.upper()}"):
        jax.jit(get_attention(name))(q, k, v)


def test_pallas_block_sizes_are_checked():
    q, k, v = qkv(1, 40, 40, 2, 16)
    with pytest.raises(ConfigError, match="multiple of 128"):
        pallas_tpu_attention(q, k, v, block_size=64, interpret=True)
    with pytest.raises(ConfigError, match="power of two"):
        pallas_gpu_attention(q, k, v, block_size=48, interpret=True)
    with pytest.raises(ValueError, match="at least as many keys"):
        pallas_gpu_attention(*qkv(1, 45, 20, 2, 16), interpret=True)


@pytest.mark.parametrize("name,backend", [("pallas_tpu", "tpu"), ("pallas_gpu", "gpu")])
def test_model_attention_reaches_the_pallas_kernels(name, backend):
    """`model.attention` selects the kernels inside the encoder: off their
    hardware tracing the tiny encoder raises their ConfigError. (Its layers'
    odd token counts are the unit tests' above; a full interpreted encoder is
    too slow for this 2-core suite.)"""
    from nbs_jax.config import load_config
    from nbs_jax.model import build_encoder

    if jax.default_backend() == backend:
        pytest.skip(f"runs on {backend}")
    config = load_config("nbs_tiny", ["model.size=test", "resolution=(28, 42)"])
    images = jax.ShapeDtypeStruct((1, 2, 28, 42, 3), jnp.float32)
    encoder = build_encoder(config.model, attention=name)
    with pytest.raises(ConfigError, match=f"'{name}' needs a {backend.upper()}"):
        jax.eval_shape(lambda x: encoder.init(jax.random.key(0), x, (3,)), images)
