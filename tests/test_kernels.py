"""The compiled CPU attention kernel (nbs_jax/kernels) and "fused_cpu".

The session fixture builds the kernel into a temporary folder (a few seconds
of g++) and registers it; without a compiler those tests skip. The fallback
tests need no compiler."""

import functools
import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import qkv

from nbs_jax import kernels
from nbs_jax.errors import ConfigError
from nbs_jax.kernels import build
from nbs_jax.ops import attention
from nbs_jax.ops.attention import (
    auto_attention,
    fused_cpu_attention,
    get_attention,
    rows_attention,
    xla_attention,
)

GENERIC_TARGET = "nbs_attention_f32_generic_test"


def _build_or_skip(tmp_path_factory, **options):
    if jax.default_backend() != "cpu":
        pytest.skip("the kernel is for XLA:CPU")
    try:
        build.compiler()
    except build.BuildError as e:
        pytest.skip(str(e))
    return build.build(tmp_path_factory.mktemp("kernels") / kernels.LIBRARY_NAME, **options)


@pytest.fixture(scope="session")
def kernel(tmp_path_factory):
    """The kernel built from this source (-march=native) and registered.
    (Where the default library was loaded first, that one stays registered;
    the loader has checked that it is built from the same source.)"""
    path = _build_or_skip(tmp_path_factory)
    assert kernels.load(path), kernels.unavailable_reason()
    return path


@pytest.fixture(scope="session")
def generic_kernel(tmp_path_factory):
    """The plain-loop kernels (no AVX-512), registered under their own target."""
    path = _build_or_skip(tmp_path_factory, generic=True)
    assert kernels.load(path, target=GENERIC_TARGET)
    assert kernels.variant(GENERIC_TARGET) == "generic"
    return path


def _assert_fused_gradients_equal_xla(q, k, v):
    """Jitted gradients of fused_cpu (whatever runs it) equal xla's within 1e-5."""
    cotangent = jax.random.normal(jax.random.key(9), q.shape)

    def grads(f):
        return jax.grad(lambda *a: (f(*a) * cotangent).sum(), argnums=(0, 1, 2))(q, k, v)

    # block_size 16: the backward's "rows" loops over several query blocks.
    got = jax.jit(lambda: grads(functools.partial(fused_cpu_attention, block_size=16)))()
    for g, want in zip(got, grads(xla_attention), strict=True):
        np.testing.assert_allclose(g, want, rtol=1e-5, atol=1e-5)


# (B, Nq, Nk, H, D): no length a multiple of the kernel's blocks (48 query
# rows, 16 and 64 keys), cross lengths both ways, head dims that are and are
# not multiples of 16 and one over 64 (two column passes in PV).
SHAPES = [
    (2, 37, 53, 3, 64),
    (2, 37, 37, 3, 32),
    (1, 53, 37, 2, 64),
    (1, 130, 70, 2, 24),
    (1, 49, 100, 1, 128),
    (2, 5, 3, 2, 8),
]


@pytest.mark.parametrize("shape", SHAPES)
def test_fused_equals_xla(kernel, shape):
    q, k, v = qkv(*shape)
    got = jax.jit(fused_cpu_attention)(q, k, v)
    np.testing.assert_allclose(got, xla_attention(q, k, v), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("block_q", [1, 7, 48, 1000])
def test_kernel_query_blocks(kernel, block_q):
    q, k, v = qkv(2, 37, 53, 3, 64, seed=1)
    got = jax.jit(functools.partial(kernels.attention, block_q=block_q))(q, k, v)
    np.testing.assert_allclose(got, xla_attention(q, k, v), rtol=1e-5, atol=1e-5)


def test_kernel_one_thread(kernel):
    q, k, v = qkv(1, 100, 90, 4, 64, seed=2)
    got = jax.jit(functools.partial(kernels.attention, max_threads=1))(q, k, v)
    np.testing.assert_allclose(got, xla_attention(q, k, v), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("shape", [(2, 37, 53, 3, 64), (2, 37, 37, 3, 32)])
def test_fused_gradients_equal_xla(kernel, shape):
    _assert_fused_gradients_equal_xla(*qkv(*shape, seed=3))


def test_fused_and_auto_lower_to_the_custom_call(kernel):
    q, k, v = qkv(1, 64, 64, 2, 8)
    for fn in (fused_cpu_attention, auto_attention, get_attention("auto")):
        text = jax.jit(fn).lower(q, k, v).as_text()
        assert kernels.TARGET in text and "while" not in text
    got = jax.jit(get_attention("auto"))(q, k, v)
    np.testing.assert_allclose(got, xla_attention(q, k, v), rtol=1e-5, atol=1e-5)


def test_vmap_folds_into_the_batch(kernel):
    q, k, v = qkv(2, 20, 30, 2, 16, seed=4)
    qs = jnp.stack([q, 2 * q, -q])
    got = jax.jit(jax.vmap(fused_cpu_attention, in_axes=(0, None, None)))(qs, k, v)
    want = jax.vmap(xla_attention, in_axes=(0, None, None))(qs, k, v)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_bf16_runs_the_kernel_in_fp32(kernel):
    q, k, v = qkv(1, 40, 40, 2, 16, seed=5)
    low = [x.astype(jnp.bfloat16) for x in (q, k, v)]
    out = jax.jit(fused_cpu_attention)(*low)
    assert out.dtype == jnp.bfloat16
    want = xla_attention(*(x.astype(jnp.float32) for x in low)).astype(jnp.bfloat16)
    np.testing.assert_allclose(out.astype(jnp.float32), want.astype(jnp.float32), atol=1e-2)
    grads = jax.grad(lambda *a: fused_cpu_attention(*a).astype(jnp.float32).sum(), (0, 1, 2))
    assert all(g.dtype == jnp.bfloat16 for g in grads(*low))


@pytest.mark.parametrize("shape", [(2, 37, 53, 3, 64), (1, 130, 70, 2, 24)])
def test_generic_kernels_equal_xla(generic_kernel, shape):
    q, k, v = qkv(*shape, seed=6)
    got = jax.jit(functools.partial(kernels.attention, target=GENERIC_TARGET))(q, k, v)
    np.testing.assert_allclose(got, xla_attention(q, k, v), rtol=1e-5, atol=1e-5)


def test_disabled_traces_pure_jax_and_exports(kernel):
    q, k, v = qkv(1, 64, 64, 2, 8, seed=7)
    f = jax.jit(functools.partial(auto_attention, block_size=16))
    assert kernels.TARGET in f.lower(q, k, v).as_text()  # traced (and cached) with the kernel
    with pytest.raises(ValueError, match="custom call"):
        jax.export.export(f, platforms=("cpu",))(q, k, v)
    with kernels.disabled():
        assert not kernels.available()
        exported = jax.export.export(f, platforms=("cpu", "cuda"))(q, k, v)
    assert kernels.TARGET not in exported.mlir_module()
    np.testing.assert_allclose(exported.call(q, k, v), xla_attention(q, k, v), atol=1e-5)
    assert kernels.TARGET in f.lower(q, k, v).as_text()  # the kernel again


def test_export_is_pure_jax_and_refuses_fused_cpu(kernel):
    from helpers import EXPORT_NATIVE, EXPORT_TINY, random_params

    from nbs_jax.config import load_config
    from nbs_jax.inference.stablehlo_export import export_forward

    config = load_config("nbs_tiny", EXPORT_TINY)
    with pytest.raises(ConfigError, match="fused_cpu"):
        export_forward(config, {}, batch=1, resolution=EXPORT_NATIVE, attention="fused_cpu")
    # "auto" with the kernel loaded: the module holds "rows", no custom call.
    exported = export_forward(
        config,
        random_params(config),
        batch=1,
        resolution=EXPORT_NATIVE,
        attention="auto",
        weights="separate",
        platforms=("cpu",),
    )
    assert kernels.TARGET not in exported.mlir_module()


@pytest.fixture
def no_library(monkeypatch, tmp_path):
    """The loader as in a process where nothing is built."""
    monkeypatch.setattr(kernels, "_loaded", {})
    monkeypatch.setattr(kernels, "_failures", {})
    monkeypatch.setenv(kernels.LIBRARY_ENV, str(tmp_path / "missing.so"))
    monkeypatch.setattr(attention, "_warned_fallback", False)


def test_fallback_without_library_equals_xla(no_library, caplog):
    q, k, v = qkv(2, 37, 53, 3, 64, seed=8)
    with caplog.at_level(logging.WARNING, logger="nbs_jax.ops.attention"):
        got = jax.jit(fused_cpu_attention)(q, k, v)
        jax.jit(get_attention("fused_cpu", block_size=16))(q, k, v)
    warnings = [r for r in caplog.records if "fused_cpu" in r.getMessage()]
    assert len(warnings) == 1 and "missing.so" in warnings[0].getMessage()
    assert not kernels.available() and "missing.so" in kernels.unavailable_reason()
    np.testing.assert_allclose(got, xla_attention(q, k, v), rtol=1e-5, atol=1e-5)
    _assert_fused_gradients_equal_xla(q, k, v)
    # "auto" is "rows" (its loop), silently.
    text = jax.jit(functools.partial(auto_attention, block_size=16)).lower(q, k, v).as_text()
    assert "while" in text and kernels.TARGET not in text


def test_rows_fallback_for_fp64(kernel):
    # The kernel is fp32; fp64 inputs keep their precision through "rows".
    with jax.enable_x64(True):
        q, k, v = qkv(1, 20, 20, 2, 8, dtype=jnp.float64)
        text = jax.jit(functools.partial(fused_cpu_attention, block_size=8)).lower(q, k, v)
        assert kernels.TARGET not in text.as_text()
        got = fused_cpu_attention(q, k, v, block_size=8)
        np.testing.assert_allclose(got, rows_attention(q, k, v, block_size=8), rtol=1e-12)


def test_stale_library_is_refused(kernel, monkeypatch):
    monkeypatch.setattr(kernels, "source_hash", lambda: "0123456789abcdef")
    monkeypatch.setattr(kernels, "_failures", {})
    assert not kernels.load(kernel, target="nbs_attention_f32_stale_test")
    assert "rebuild" in kernels._failures[kernel]


def test_native_library_is_refused_on_another_cpu(kernel, generic_kernel, monkeypatch):
    monkeypatch.setattr(kernels, "cpu_fingerprint", lambda: "fedcba9876543210")
    monkeypatch.setattr(kernels, "_failures", {})
    assert not kernels.load(kernel, target="nbs_attention_f32_other_cpu_test")
    assert "--generic" in kernels._failures[kernel]
    # The portable build runs anywhere.
    assert kernels.load(generic_kernel, target="nbs_attention_f32_generic_any_cpu_test")


def test_build_without_a_compiler(monkeypatch, tmp_path):
    monkeypatch.delenv("CXX", raising=False)
    monkeypatch.setattr(build.shutil, "which", lambda name: None)
    with pytest.raises(build.BuildError, match="no C.. compiler.*rows"):
        build.build(tmp_path / "lib.so")
    assert build.main(["--output", str(tmp_path / "lib.so"), "--quiet"]) == 1
    assert not (tmp_path / "lib.so").exists()
