"""Compiled kernels for XLA:CPU, called through the XLA FFI.

One so far: fused exact attention, forward and backward (attention_core.cc,
with attention_tiles.inc and attention_core.h; attention_cpu.cc wraps it for
the FFI), used by the "fused_cpu" attention of nbs_jax.ops.attention and, on
CPU where the calibration finds it fastest, by "auto".

One library runs on any CPU of its architecture: it holds AVX-512, AVX2+FMA
and generic kernels on x86-64 (NEON and generic on aarch64) and each call
runs the widest this CPU has, or the one $NBS_KERNELS_ISA (or `isa=`) names:
"generic", "avx2", "avx512" or "neon" (`isas()` lists this CPU's). The
kernels are written once and compiled per instruction set under target
pragmas, and picked at run time with `__builtin_cpu_supports`
(attention_core.cc): that needs only the compiler (g++ or clang++), where
Google Highway, which would do the same, is a dependency that a machine may
not have, for a dozen vector operations.

Built on first use. The first process that wants the kernel compiles it (g++,
a few seconds, one log line) into the per-user cache, `cache_dir()`:
$NBS_KERNELS_CACHE, else $XDG_CACHE_HOME/nbs_jax/kernels, else
~/.cache/nbs_jax/kernels; the library's name carries the hash of the sources
and of the compiler (its path and `--version`) and jaxlib's version, so a new
version of either gets its own build (nbs_jax.kernels.build; `python -m
nbs_jax.kernels.build` builds ahead of time). Without a compiler everything
runs in pure JAX, with one log line saying how to get the kernel.
$NBS_KERNELS_LIB names a library to load instead (never built);
NBS_KERNELS=off turns the kernel off (nothing is built or loaded). It is
loaded (ctypes) and registered with XLA (`jax.ffi.register_ffi_target`,
platform "cpu") lazily, once per process, the first time an attention asks
`available()`; a library built from another version of the sources is
refused.

A program lowered with the kernel holds XLA custom calls to the targets
`TARGET` and, under a gradient, `TARGET + "_bwd"`; a process that
deserializes and runs it must have registered them too (import
nbs_jax.kernels and call `load()`). `jax.export` refuses such custom calls by
default, and `nbs export` lowers with `disabled()`, so its bundles hold pure
JAX (see nbs_jax.inference.stablehlo_export).
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import hashlib
import logging
import os
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # jax is imported where it is used, not with this module
    import jax

log = logging.getLogger(__name__)

TARGET = "nbs_attention_f32"  # the forward; its backward is TARGET + "_bwd"
SYMBOLS = {"": "NbsAttentionF32", "_bwd": "NbsAttentionBwdF32"}  # target suffix -> handler
SOURCES = tuple(
    Path(__file__).with_name(name)
    for name in ("attention_core.h", "attention_core.cc", "attention_tiles.inc", "attention_cpu.cc")
)
LIBRARY_ENV = "NBS_KERNELS_LIB"
CACHE_ENV = "NBS_KERNELS_CACHE"
SWITCH_ENV = "NBS_KERNELS"
ISA_ENV = "NBS_KERNELS_ISA"
ISAS = ("generic", "avx2", "avx512", "neon")

_lock = threading.RLock()
_loaded: dict[str, tuple[Path, ctypes.CDLL]] = {}  # target -> (library, handle)
_failures: dict[str, str] = {}  # target -> why it is not loaded
_disabled = 0


def cache_dir() -> Path:
    """The per-user folder of built libraries and of the calibration:
    $NBS_KERNELS_CACHE, else $XDG_CACHE_HOME/nbs_jax/kernels, else
    ~/.cache/nbs_jax/kernels."""
    if env := os.environ.get(CACHE_ENV):
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "nbs_jax" / "kernels"


def source_hash() -> str | None:
    """The first 16 hex digits of the SHA-256 of the sources (None without them)."""
    digest = hashlib.sha256()
    try:
        for path in SOURCES:
            digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    except OSError:
        return None
    return digest.hexdigest()[:16]


def switched_off() -> bool:
    """Whether NBS_KERNELS=off (or 0, false, no) turns the kernel off."""
    return os.environ.get(SWITCH_ENV, "").strip().lower() in ("off", "0", "false", "no")


def _library() -> Path:
    """$NBS_KERNELS_LIB, else the cached build, compiled now if it is not
    there. Raises OSError or build.BuildError saying why there is none."""
    if env := os.environ.get(LIBRARY_ENV):
        return Path(env).expanduser()
    from nbs_jax.kernels import build

    return build.ensure()


def _open(path: Path) -> ctypes.CDLL:
    """The library at `path`, checked to be built from these sources; raises
    OSError with the reason otherwise."""
    if not path.is_file():
        raise OSError(f"no kernel library at {path}")
    lib = ctypes.CDLL(str(path))
    lib.NbsAttentionSourceHash.restype = ctypes.c_char_p
    lib.NbsAttentionIsas.restype = ctypes.c_char_p
    got, want = lib.NbsAttentionSourceHash().decode(), source_hash()
    if want is not None and got != want:
        raise OSError(
            f"{path} was built from another version of the kernel's sources ({got}, these are "
            f"{want}); rebuild it: python -m nbs_jax.kernels.build --output {path}"
        )
    return lib


def load(path: str | Path | None = None, *, target: str = TARGET) -> bool:
    """Loads the library at `path` (default: $NBS_KERNELS_LIB, else the cached
    build, compiled first if need be) and registers its handlers as the CPU
    FFI targets `target` and `target + "_bwd"`; once per target and process
    (a target already registered stays as it is). Returns whether `target` is
    usable; never raises. A failure is remembered per target, and logged
    where it is news (no compiler, a failed build)."""
    import jax

    from nbs_jax.kernels import build

    with _lock:
        if target in _loaded:
            return True
        if target in _failures:
            return False
        try:
            if path is None and switched_off():
                raise OSError(f"turned off ({SWITCH_ENV}=off)")
            path = Path(path) if path is not None else _library()
            lib = _open(path)
            for suffix, symbol in SYMBOLS.items():
                capsule = jax.ffi.pycapsule(getattr(lib, symbol))
                jax.ffi.register_ffi_target(target + suffix, capsule, platform="cpu")
        except build.BuildError as e:
            _failures[target] = str(e)
            log.warning("nbs_jax.kernels: %s", e)
            return False
        except (OSError, AttributeError, ValueError, RuntimeError) as e:
            _failures[target] = str(e)
            log.debug("nbs_jax.kernels: %s", e)
            return False
        _loaded[target] = (path, lib)
        log.info("nbs_jax.kernels: %s (%s) from %s", target, ",".join(isas(target)), path)
        return True


def library(target: str = TARGET) -> Path | None:
    """The library `target` was loaded from (None if it is not loaded)."""
    return _loaded[target][0] if target in _loaded else None


def isas(target: str = TARGET) -> tuple[str, ...]:
    """The instruction sets that `target`'s library runs on this CPU, widest
    first (empty if it is not loaded)."""
    if target not in _loaded:
        return ()
    return tuple(_loaded[target][1].NbsAttentionIsas().decode().split(","))


def isa(target: str = TARGET) -> str | None:
    """The instruction set `target`'s kernels run: $NBS_KERNELS_ISA where set,
    else the widest this CPU has (None if it is not loaded)."""
    if target not in _loaded:
        return None
    return _isa_attribute(None, target) or isas(target)[0]


def _isa_attribute(name: str | None, target: str) -> str:
    """The `isa` attribute of a call: `name`, else $NBS_KERNELS_ISA, else ""
    (the widest, chosen by the kernel at run time). Raises ValueError for one
    this CPU does not run."""
    source = f"isa={name!r}" if name is not None else f"{ISA_ENV}={os.environ.get(ISA_ENV)}"
    name = name if name is not None else os.environ.get(ISA_ENV, "")
    name = name.strip().lower()
    if name in ("", "auto"):
        return ""
    if name not in isas(target):
        runs = ", ".join(isas(target)) or "none: the kernel is not loaded"
        raise ValueError(f"{source}: this CPU runs {runs} (of {', '.join(ISAS)})")
    return name


def available() -> bool:
    """Whether the fused attention kernel can be used now (loads it, building
    it first if need be); False inside `disabled()`."""
    return not _disabled and load()


def is_disabled() -> bool:
    """Whether this is inside `disabled()`."""
    return bool(_disabled)


def unavailable_reason() -> str | None:
    """Why `available()` is False (None when it is True)."""
    if _disabled:
        return "disabled (nbs_jax.kernels.disabled)"
    if TARGET in _loaded:
        return None
    return _failures.get(TARGET, "not loaded yet")


@contextlib.contextmanager
def disabled() -> Iterator[None]:
    """Within it `available()` is False, so what is traced uses pure JAX (e.g.
    a program to serialize). Process-wide, not per thread. jax caches traces
    by function, not by this switch, so entering and leaving it clear jax's
    caches (`jax.clear_caches()`): a function traced before with the kernel
    is traced again without it, and vice versa."""
    import jax

    global _disabled
    _disabled += 1
    jax.clear_caches()
    try:
        yield
    finally:
        _disabled -= 1
        jax.clear_caches()


def attention(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    *,
    block_q: int = 0,
    max_threads: int = 0,
    isa: str | None = None,
    with_lse: bool = False,
    target: str = TARGET,
) -> jax.Array | tuple[jax.Array, jax.Array]:
    """The kernel on float32 q (..., Nq, H, D) and k, v (..., Nk, H, D), scale
    head_dim**-0.5; every leading axis is a batch axis (so vmap folds into it).
    Returns out, or (out, lse) with the logsumexp of each row of scaled
    scores, lse (..., Nq, H), where `with_lse`. `block_q`: query rows per
    tile (0: the kernel's default); `max_threads`: at most this many of XLA's
    intra-op threads (0: all); `isa`: see `isa()`. No gradient: see
    `fused_attention`. The target must be loaded."""
    import jax

    f32 = np.float32
    call = jax.ffi.ffi_call(
        target,
        (jax.ShapeDtypeStruct(q.shape, f32), jax.ShapeDtypeStruct(q.shape[:-1], f32)),
        vmap_method="broadcast_all",
    )
    out, lse = call(
        q,
        k,
        v,
        scale=f32(q.shape[-1] ** -0.5),
        block_q=np.int64(block_q),
        max_threads=np.int64(max_threads),
        isa=_isa_attribute(isa, target),
    )
    return (out, lse) if with_lse else out


def attention_backward(
    q: jax.Array,
    k: jax.Array,
    v: jax.Array,
    out: jax.Array,
    lse: jax.Array,
    dout: jax.Array,
    *,
    max_threads: int = 0,
    isa: str | None = None,
    target: str = TARGET,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(dq, dk, dv): the vjp of `attention` at q, k, v, given its out and lse
    and the cotangent dout, all float32 (the backward kernel, target +
    "_bwd")."""
    import jax

    f32 = np.float32
    call = jax.ffi.ffi_call(
        target + "_bwd",
        tuple(jax.ShapeDtypeStruct(x.shape, f32) for x in (q, k, v)),
        vmap_method="broadcast_all",
    )
    return call(
        q,
        k,
        v,
        out,
        lse,
        dout,
        scale=f32(q.shape[-1] ** -0.5),
        max_threads=np.int64(max_threads),
        isa=_isa_attribute(isa, target),
    )


def fused_attention(
    q: jax.Array, k: jax.Array, v: jax.Array, *, isa: str | None = None, target: str = TARGET
) -> jax.Array:
    """`attention`, differentiable: under a gradient its forward also keeps
    the logsumexp, from which the backward kernel recomputes the
    probabilities (`attention_backward`)."""
    return _differentiable()(q, k, v, isa, target)


@functools.cache
def _differentiable():
    # Built on first use, so that importing this module does not import jax.
    import jax

    @functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4))
    def fused(q, k, v, isa, target):
        return attention(q, k, v, isa=isa, target=target)

    def forward(q, k, v, isa, target):
        out, lse = attention(q, k, v, isa=isa, with_lse=True, target=target)
        return out, (q, k, v, out, lse)

    def backward(isa, target, residuals, cotangent):
        return attention_backward(*residuals, cotangent, isa=isa, target=target)

    fused.defvjp(forward, backward)
    return fused
