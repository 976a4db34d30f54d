"""The compiled CPU attention kernel (nbs_jax/kernels), "fused_cpu" and "auto".

The session fixture builds the kernel on first use, as any process does,
into the session's own cache (tests/conftest.py sets $NBS_KERNELS_CACHE): a
few seconds of g++, once; without a compiler those tests skip. Each kernel
test runs every instruction set this CPU has (the others skip). The build,
lock and fallback tests use a stand-in compiler, and the calibration is
mocked except in its own test, so they cost little. The C++ core also runs
on its own, through attention_core_test.cc: natively, and cross-compiled for
aarch64 under qemu-aarch64 where the tools are installed."""

import functools
import json
import logging
import os
import shutil
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import qkv

from nbs_jax import kernels
from nbs_jax.errors import ConfigError
from nbs_jax.kernels import build, calibration
from nbs_jax.ops import attention
from nbs_jax.ops.attention import (
    auto_attention,
    fused_cpu_attention,
    get_attention,
    rows_attention,
    xla_attention,
)

KERNELS = os.path.dirname(kernels.__file__)


@pytest.fixture(scope="session")
def kernel():
    """The kernel, built from these sources into the session's cache and
    registered (where the default library was loaded first, that one stays
    registered; the loader has checked that it is built from these sources)."""
    if jax.default_backend() != "cpu":
        pytest.skip("the kernel is for XLA:CPU")
    if kernels.switched_off():
        pytest.skip(f"{kernels.SWITCH_ENV}=off: the kernel is turned off")
    try:
        build.compiler()
    except build.BuildError as e:
        pytest.skip(str(e))
    assert kernels.available(), kernels.unavailable_reason()
    return kernels.library()


@pytest.fixture(params=kernels.ISAS)
def isa(request, kernel):
    """Each instruction set, where this CPU runs it."""
    if request.param not in kernels.isas():
        pytest.skip(f"this CPU runs {kernels.isas()}, not {request.param}")
    return request.param


@pytest.fixture
def choice(monkeypatch):
    """Sets what the calibration ranks first, instead of measuring."""

    def rank(*names):
        monkeypatch.setattr(calibration, "ranking", lambda: names)

    return rank


# The references, jitted: one compile per shape instead of one per operation.
_xla = jax.jit(xla_attention)


@jax.jit
def _logsumexp(q, k):
    scores = jnp.einsum("bqhd,bkhd->bqhk", q, k) * q.shape[-1] ** -0.5
    return jax.nn.logsumexp(scores, axis=-1)


def _fused(isa, **options):
    return jax.jit(functools.partial(kernels.attention, isa=isa, **options))


def _assert_gradients_equal_xla(f, q, k, v):
    """Jitted gradients of f equal xla's, relative to their size."""
    cotangent = jax.random.normal(jax.random.key(9), q.shape)

    def grads(g):
        return jax.jit(jax.grad(lambda *a: (g(*a) * cotangent).sum(), argnums=(0, 1, 2)))

    for got, want in zip(grads(f)(q, k, v), grads(xla_attention)(q, k, v), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4 * float(jnp.abs(want).max()))


# (B, Nq, Nk, H, D): no length a multiple of the kernels' blocks or vectors,
# more keys than queries and fewer, head dims below, at and above a vector
# and one over 64 (several column panels). attention_core_test.cc runs more
# of them, and query blocks, against a float64 reference, for less.
SHAPES = [(2, 37, 53, 3, 64), (1, 130, 70, 2, 24), (1, 49, 100, 1, 128), (2, 5, 3, 2, 8)]


@pytest.mark.parametrize("shape", SHAPES)
def test_kernel_equals_xla(isa, shape):
    q, k, v = qkv(*shape)
    out, lse = _fused(isa, with_lse=True)(q, k, v)
    np.testing.assert_allclose(out, _xla(q, k, v), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(lse, _logsumexp(q, k), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("shape", [(2, 37, 53, 3, 64), (1, 130, 70, 2, 24)])
def test_kernel_gradients_equal_xla(isa, shape):
    # Key blocks of 64 and query blocks of 96 or 64: some tiles are partial.
    f = functools.partial(kernels.fused_attention, isa=isa)
    _assert_gradients_equal_xla(f, *qkv(*shape, seed=3))


@pytest.mark.parametrize("block_q", [1, 7, 48, 1000])
def test_kernel_query_blocks(kernel, block_q):
    q, k, v = qkv(2, 37, 53, 3, 64, seed=1)
    got = _fused(None, block_q=block_q)(q, k, v)
    np.testing.assert_allclose(got, _xla(q, k, v), rtol=1e-5, atol=1e-5)


def test_kernel_one_thread(kernel):
    q, k, v = qkv(2, 37, 53, 3, 64, seed=1)
    got = _fused(None, max_threads=1)(q, k, v)
    np.testing.assert_allclose(got, _xla(q, k, v), rtol=1e-5, atol=1e-5)


def test_nan_propagates(isa):
    # A NaN query row gives a NaN output row, as xla's: the vectorised exp
    # must not clamp NaN away. The other rows are untouched.
    q, k, v = qkv(1, 20, 30, 2, 16, seed=4)
    q = q.at[0, 3, 1, 5].set(jnp.nan)
    out = np.asarray(_fused(isa)(q, k, v))
    assert np.isnan(out[0, 3, 1]).all()
    assert np.isfinite(np.delete(out.reshape(20 * 2, 16), 3 * 2 + 1, axis=0)).all()


def test_isa_override(kernel, monkeypatch):
    q, k, v = qkv(1, 16, 16, 1, 8)
    monkeypatch.setenv(kernels.ISA_ENV, "generic")
    assert kernels.isa() == "generic"
    assert 'isa = "generic"' in jax.jit(kernels.attention).lower(q, k, v).as_text()
    monkeypatch.delenv(kernels.ISA_ENV)
    assert kernels.isa() == kernels.isas()[0]
    missing = next(name for name in kernels.ISAS if name not in kernels.isas())
    with pytest.raises(ValueError, match=f"isa='{missing}': this CPU runs"):
        kernels.attention(q, k, v, isa=missing)


def test_fused_cpu_runs_both_kernels(kernel):
    q, k, v = qkv(2, 37, 53, 3, 64, seed=3)
    text = jax.jit(jax.grad(lambda *a: fused_cpu_attention(*a).sum(), (0, 1, 2))).lower(q, k, v)
    text = text.as_text()
    assert kernels.TARGET in text and kernels.TARGET + "_bwd" in text and "while" not in text
    _assert_gradients_equal_xla(fused_cpu_attention, q, k, v)


@pytest.mark.parametrize("fastest", ["fused_cpu", "rows", "xla"])
def test_auto_runs_what_the_calibration_ranks_first(kernel, choice, fastest):
    # Both outcomes of kernel against pure JAX (and xla where its scores are
    # small): auto never runs the slower.
    choice(fastest, *(name for name in calibration.CANDIDATES if name != fastest))
    q, k, v = qkv(1, 64, 64, 2, 8)
    text = jax.jit(functools.partial(auto_attention, block_size=16)).lower(q, k, v).as_text()
    assert (kernels.TARGET in text) == (fastest == "fused_cpu")
    assert ("while" in text) == (fastest == "rows")  # rows' loop
    np.testing.assert_allclose(jax.jit(auto_attention)(q, k, v), _xla(q, k, v), atol=1e-5)


def test_auto_keeps_xla_to_small_scores(choice):
    choice("xla", "rows")
    assert calibration.choose((1, 1024, 2, 64), (1, 1024, 2, 64)) == "xla"  # 8 MiB of scores
    assert calibration.choose((2, 2696, 16, 64), (2, 2696, 16, 64)) == "rows"  # 0.9 GiB
    choice("xla", "fused_cpu", "rows")
    assert calibration.choose((1, 5392, 16, 64), (1, 5392, 16, 64)) == "fused_cpu"


def test_auto_off_cpu_measures_nothing(monkeypatch):
    # The CPU branch of a program lowered for another platform is never run.
    monkeypatch.setattr(calibration, "ranking", lambda: pytest.fail("measured"))
    q, k, v = qkv(1, 64, 64, 2, 8)
    with attention.lowering_for(("cuda",)):
        jax.jit(lambda *a: auto_attention(*a)).trace(q, k, v)


def test_calibration_measures_once_and_caches(kernel, monkeypatch, tmp_path):
    monkeypatch.setenv(kernels.CACHE_ENV, str(tmp_path))
    monkeypatch.setattr(calibration, "SHAPE", (1, 64, 1, 16))
    monkeypatch.setattr(calibration, "REPEATS", 1)
    monkeypatch.setattr(calibration, "_rankings", {})
    # Measured while tracing (so in a thread of its own, outside the trace).
    jax.jit(lambda *a: auto_attention(*a)).trace(*qkv(1, 16, 16, 1, 8))
    entry = json.loads((tmp_path / calibration.FILE).read_text())[calibration.key()]
    assert sorted(entry["ranking"]) == sorted(calibration.CANDIDATES)
    assert set(entry["ms"]) == set(calibration.CANDIDATES)
    assert calibration.ranking() == tuple(entry["ranking"])
    # Another process (a fresh memory) reads the file instead of measuring.
    monkeypatch.setattr(calibration, "_rankings", {})
    monkeypatch.setattr(calibration, "measure", lambda *a: pytest.fail("measured again"))
    assert calibration.ranking() == tuple(entry["ranking"])


def test_vmap_folds_into_the_batch(kernel):
    q, k, v = qkv(2, 20, 30, 2, 16, seed=4)
    qs = jnp.stack([q, 2 * q, -q])
    got = jax.jit(jax.vmap(fused_cpu_attention, in_axes=(0, None, None)))(qs, k, v)
    want = jax.jit(jax.vmap(xla_attention, in_axes=(0, None, None)))(qs, k, v)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    # And the backward's operands (lse, the cotangent) with it.
    grads = [
        jax.jit(jax.grad(lambda q, f=f: jax.vmap(f, (0, None, None))(q, k, v).sum()))(qs)
        for f in (fused_cpu_attention, xla_attention)
    ]
    np.testing.assert_allclose(*grads, rtol=1e-4, atol=1e-5)


def test_bf16_runs_the_kernel_in_fp32(kernel):
    q, k, v = qkv(1, 40, 40, 2, 16, seed=5)
    low = [x.astype(jnp.bfloat16) for x in (q, k, v)]
    out = jax.jit(fused_cpu_attention)(*low)
    assert out.dtype == jnp.bfloat16
    want = _xla(*(x.astype(jnp.float32) for x in low)).astype(jnp.bfloat16)
    np.testing.assert_allclose(out.astype(jnp.float32), want.astype(jnp.float32), atol=1e-2)
    grads = jax.grad(lambda *a: fused_cpu_attention(*a).astype(jnp.float32).sum(), (0, 1, 2))
    assert all(g.dtype == jnp.bfloat16 for g in grads(*low))


def test_disabled_traces_pure_jax_and_exports(kernel, choice):
    choice("fused_cpu", "rows", "xla")
    q, k, v = qkv(1, 64, 64, 2, 8, seed=7)
    f = jax.jit(functools.partial(auto_attention, block_size=16))
    assert kernels.TARGET in f.lower(q, k, v).as_text()  # traced (and cached) with the kernel
    with pytest.raises(ValueError, match="custom call"):
        jax.export.export(f, platforms=("cpu",))(q, k, v)
    with kernels.disabled():
        assert not kernels.available()
        exported = jax.export.export(f, platforms=("cpu", "cuda"))(q, k, v)
    assert kernels.TARGET not in exported.mlir_module()
    assert "while" in exported.mlir_module()  # "rows", whatever the calibration says
    np.testing.assert_allclose(exported.call(q, k, v), _xla(q, k, v), atol=1e-5)
    assert kernels.TARGET in f.lower(q, k, v).as_text()  # the kernel again


def test_export_is_pure_jax_and_refuses_fused_cpu(kernel, choice):
    from helpers import EXPORT_NATIVE, EXPORT_TINY, random_params

    from nbs_jax.config import load_config
    from nbs_jax.inference.stablehlo_export import export_forward

    choice("fused_cpu", "rows", "xla")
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
    assert not kernels.load(kernel, target="nbs_attention_f32_stale_test")
    assert "rebuild" in kernels._failures["nbs_attention_f32_stale_test"]


# ----------------------------------------------------------------- no kernel


@pytest.fixture
def fresh_loader(monkeypatch, tmp_path):
    """The loader as in a new process, with an empty cache, not switched off."""
    monkeypatch.delenv(kernels.SWITCH_ENV, raising=False)
    monkeypatch.setattr(kernels, "_loaded", {})
    monkeypatch.setattr(kernels, "_failures", {})
    monkeypatch.setenv(kernels.CACHE_ENV, str(tmp_path / "cache"))
    monkeypatch.setattr(attention, "_warned_fallback", False)
    return tmp_path


def test_without_a_compiler_everything_is_pure_jax(fresh_loader, monkeypatch, caplog, choice):
    monkeypatch.delenv("CXX", raising=False)
    monkeypatch.setattr(build.shutil, "which", lambda name: None)
    q, k, v = qkv(2, 37, 53, 3, 64, seed=8)
    with caplog.at_level(logging.WARNING):
        got = jax.jit(fused_cpu_attention)(q, k, v)
        jax.jit(get_attention("fused_cpu", block_size=16))(q, k, v)
    # One line on how to get the kernel, one on fused_cpu's fallback.
    hints = [r for r in caplog.records if r.name == "nbs_jax.kernels"]
    assert len(hints) == 1 and "g++" in hints[0].getMessage()
    warnings = [r for r in caplog.records if "'fused_cpu'" in r.getMessage()]
    assert len(warnings) == 1
    assert not kernels.available() and "no C++ compiler" in kernels.unavailable_reason()
    np.testing.assert_allclose(got, _xla(q, k, v), rtol=1e-5, atol=1e-5)
    _assert_gradients_equal_xla(functools.partial(fused_cpu_attention, block_size=16), q, k, v)
    choice("rows", "xla")  # what the calibration offers without the kernel
    text = jax.jit(functools.partial(auto_attention, block_size=16)).lower(q, k, v).as_text()
    assert "while" in text and kernels.TARGET not in text


def test_switched_off_builds_nothing(fresh_loader, monkeypatch):
    monkeypatch.setenv(kernels.SWITCH_ENV, "off")
    monkeypatch.setattr(build, "ensure", lambda: pytest.fail("built"))
    assert not kernels.available() and "NBS_KERNELS=off" in kernels.unavailable_reason()


def test_explicit_library_is_never_built(fresh_loader, monkeypatch):
    monkeypatch.setenv(kernels.LIBRARY_ENV, str(fresh_loader / "missing.so"))
    monkeypatch.setattr(build, "ensure", lambda: pytest.fail("built"))
    assert not kernels.available() and "missing.so" in kernels.unavailable_reason()


# A stand-in compiler: logs each compile, sleeps (so that two overlap), and
# writes the output, or fails when $FAKE_CXX_FAIL is set.
FAKE_CXX = """\
#!/bin/sh
if [ "$1" = --version ]; then echo "fake c++ 1.0"; exit 0; fi
echo compile >> "$FAKE_CXX_LOG"
sleep 0.5
if [ -n "$FAKE_CXX_FAIL" ]; then echo "fake error: no" >&2; exit 1; fi
while [ $# -gt 1 ]; do [ "$1" = -o ] && echo library > "$2"; shift; done
"""


@pytest.fixture
def fake_cxx(monkeypatch, tmp_path):
    """CXX is the stand-in; returns a function giving how many compiles ran."""
    cxx = tmp_path / "fake-c++"
    cxx.write_text(FAKE_CXX)
    cxx.chmod(0o755)
    log = tmp_path / "compiles.log"
    monkeypatch.setenv("CXX", str(cxx))
    monkeypatch.setenv("FAKE_CXX_LOG", str(log))
    monkeypatch.setenv(kernels.CACHE_ENV, str(tmp_path / "cache"))
    return lambda: len(log.read_text().splitlines()) if log.exists() else 0


def test_build_on_first_use_is_cached_by_source_and_compiler(fake_cxx, caplog, monkeypatch):
    with caplog.at_level(logging.WARNING, logger="nbs_jax.kernels"):
        path = build.ensure()
        assert build.ensure() == path and fake_cxx() == 1
    assert [r.getMessage() for r in caplog.records] == [
        f"nbs_jax.kernels: compiling the fused CPU attention kernel into {path.parent} "
        "(once; a few seconds)"
    ]
    assert path.parent == kernels.cache_dir() and kernels.source_hash() in path.name
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name, path.name + ".lock"]
    # Another compiler gets its own build.
    monkeypatch.setenv("CXX", shutil.which("true"))
    assert build.cached_library() != path


def test_concurrent_first_uses_compile_once(fake_cxx):
    script = "from nbs_jax.kernels import build; print(build.ensure())"
    procs = [
        subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    paths = {p.communicate(timeout=120)[0].strip() for p in procs}
    assert all(p.returncode == 0 for p in procs)
    assert len(paths) == 1 and fake_cxx() == 1
    assert open(paths.pop()).read() == "library\n"


def test_a_failed_build_is_noted_and_not_retried(fake_cxx, monkeypatch):
    monkeypatch.setenv("FAKE_CXX_FAIL", "1")
    with pytest.raises(build.BuildError, match="fake error"):
        build.ensure()
    with pytest.raises(build.BuildError, match="earlier build .* failed"):
        build.ensure()
    assert fake_cxx() == 1 and not build.cached_library().exists()
    # The command retries, and a success clears the note.
    monkeypatch.delenv("FAKE_CXX_FAIL")
    assert build.main(["--quiet"]) == 0 and fake_cxx() == 2
    assert build.ensure().is_file()


def test_an_unwritable_cache_is_named(fake_cxx, monkeypatch, tmp_path):
    (tmp_path / "file").write_text("")
    monkeypatch.setenv(kernels.CACHE_ENV, str(tmp_path / "file" / "cache"))
    with pytest.raises(build.BuildError, match="cannot write .* set NBS_KERNELS_CACHE"):
        build.ensure()


def test_build_without_a_compiler(monkeypatch, tmp_path):
    monkeypatch.delenv("CXX", raising=False)
    monkeypatch.setattr(build.shutil, "which", lambda name: None)
    with pytest.raises(build.BuildError, match="no C.. compiler.*pure JAX"):
        build.build(tmp_path / "lib.so")
    assert build.main(["--output", str(tmp_path / "lib.so"), "--quiet"]) == 1
    assert not (tmp_path / "lib.so").exists()


def test_build_command_is_portable(kernel):
    cmd = build.command(kernels.cache_dir() / "x.so")
    assert not any(flag.startswith(("-march", "-mtune", "-mavx")) for flag in cmd)


# ----------------------------------------------------------------- the C++ core alone


def _run_core_test(tmp_path, cxx, runner=()):
    exe = tmp_path / "attention_core_test"
    sources = [os.path.join(KERNELS, n) for n in ("attention_core.cc", "attention_core_test.cc")]
    cmd = [cxx, "-O2", "-std=c++17", "-pthread", "-Wall", "-Wextra", "-Werror", *sources]
    subprocess.run([*cmd, "-o", str(exe)], check=True, capture_output=True, timeout=300)
    proc = subprocess.run([*runner, str(exe)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stdout.endswith("ok\n"), proc.stdout + proc.stderr
    return proc.stdout


def test_core_without_xla(tmp_path):
    try:
        cxx = build.compiler()
    except build.BuildError as e:
        pytest.skip(str(e))
    out = _run_core_test(tmp_path, cxx)
    assert out.count("generic ") == 6  # every case ran the generic kernels too


def test_core_on_aarch64_under_qemu(tmp_path):
    cxx, qemu = shutil.which("aarch64-linux-gnu-g++"), shutil.which("qemu-aarch64")
    if not (cxx and qemu):
        pytest.skip(
            textwrap.dedent("""\
            needs aarch64-linux-gnu-g++ and qemu-aarch64
            (Debian: apt-get install g++-aarch64-linux-gnu qemu-user)""")
        )
    out = _run_core_test(tmp_path, cxx, runner=(qemu, "-L", "/usr/aarch64-linux-gnu"))
    assert out.startswith("best: neon\n") and out.count("neon ") == 6
