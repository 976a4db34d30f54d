"""Optional compiled kernels for XLA:CPU, called through the XLA FFI.

One so far: fused exact attention (attention_cpu.cc), used by the "fused_cpu"
and, on CPU, the "auto" attention of nbs_jax.ops.attention. It is built on demand,
never at import:

    python -m nbs_jax.kernels.build     # g++ -O3 -march=native, see nbs_jax/kernels/build.py

and loaded (ctypes) and registered with XLA (`jax.ffi.register_ffi_target`,
platform "cpu") lazily, once per process, the first time an attention asks
`available()`. The library lives at `library_path()`: $NBS_KERNELS_LIB if set,
else nbs_jax/kernels/_lib/libnbs_attention_cpu.so (git-ignored). A library
that is missing, fails to load, or was built from another version of the
source is not used: `available()` is False and `unavailable_reason()` says why.

A program lowered with the kernel holds an XLA custom call to the target
`TARGET`; a process that deserializes and runs it must have registered it
too (import nbs_jax.kernels and call `load()`). `jax.export` refuses such
custom calls by default, and `nbs export` lowers with `disabled()`, so its
bundles hold pure JAX (see nbs_jax.inference.stablehlo_export).
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import logging
import os
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

TARGET = "nbs_attention_f32"
SYMBOL = "NbsAttentionF32"
SOURCE = Path(__file__).with_name("attention_cpu.cc")
LIBRARY_NAME = "libnbs_attention_cpu.so"
LIBRARY_ENV = "NBS_KERNELS_LIB"

_lock = threading.Lock()
_loaded: dict[str, tuple[Path, ctypes.CDLL]] = {}  # target -> (library, handle)
_failures: dict[Path, str] = {}  # library -> why it is not used
_disabled = 0


def library_path() -> Path:
    """Where the library is built and loaded from: $NBS_KERNELS_LIB, else the
    package's _lib/ folder."""
    if env := os.environ.get(LIBRARY_ENV):
        return Path(env).expanduser()
    return Path(__file__).with_name("_lib") / LIBRARY_NAME


def source_hash() -> str | None:
    """The first 16 hex digits of the source's SHA-256 (None without the source)."""
    try:
        return hashlib.sha256(SOURCE.read_bytes()).hexdigest()[:16]
    except OSError:
        return None


def cpu_fingerprint() -> str:
    """The first 16 hex digits of the SHA-256 of this CPU's feature flags
    (Linux /proc/cpuinfo), "unknown" where they cannot be read. A -march=native
    library records its build CPU's, and runs only where they are the same."""
    try:
        with open("/proc/cpuinfo") as f:
            line = next((x for x in f if x.startswith(("flags", "Features"))), "")
    except OSError:
        return "unknown"
    flags = " ".join(sorted(line.partition(":")[2].split()))
    return hashlib.sha256(flags.encode()).hexdigest()[:16] if flags else "unknown"


def _open(path: Path) -> ctypes.CDLL:
    """The library at `path`, checked to be built from this source; raises
    OSError with the reason otherwise."""
    if not path.is_file():
        raise OSError(f"no kernel library at {path} (build it: python -m nbs_jax.kernels.build)")
    lib = ctypes.CDLL(str(path))
    lib.NbsAttentionSourceHash.restype = ctypes.c_char_p
    lib.NbsAttentionVariant.restype = ctypes.c_char_p
    got, want = lib.NbsAttentionSourceHash().decode(), source_hash()
    if want is not None and got != want:
        raise OSError(
            f"{path} was built from another version of {SOURCE.name} ({got}, this one is "
            f"{want}); rebuild it: python -m nbs_jax.kernels.build"
        )
    # A -march=native build may use any instruction this CPU has: elsewhere it
    # could die of SIGILL, so it is refused instead.
    lib.NbsAttentionCpu.restype = ctypes.c_char_p
    built_for, here = lib.NbsAttentionCpu().decode(), cpu_fingerprint()
    if built_for not in ("any", here):
        raise OSError(
            f"{path} was built with -march=native on a CPU with other instruction sets "
            f"({built_for}, this one is {here}); rebuild it here, or build the portable "
            "one: python -m nbs_jax.kernels.build --generic"
        )
    return lib


def load(path: str | Path | None = None, *, target: str = TARGET) -> bool:
    """Loads the library at `path` (default `library_path()`) and registers its
    handler as the CPU FFI target `target`; once per target and process (a
    target already registered stays as it is). Returns whether `target` is
    usable; never raises. A failure is remembered per library path and
    logged once."""
    import jax

    with _lock:
        if target in _loaded:
            return True
        path = Path(path) if path is not None else library_path()
        if path in _failures:
            return False
        try:
            lib = _open(path)
            capsule = jax.ffi.pycapsule(getattr(lib, SYMBOL))
            jax.ffi.register_ffi_target(target, capsule, platform="cpu")
        except (OSError, AttributeError, ValueError, RuntimeError) as e:
            _failures[path] = str(e)
            log.debug("nbs_jax.kernels: %s", e)
            return False
        _loaded[target] = (path, lib)
        log.info("nbs_jax.kernels: %s (%s) from %s", target, variant(target), path)
        return True


def variant(target: str = TARGET) -> str | None:
    """ "avx512" or "generic": the kernels compiled into `target`'s library."""
    if target not in _loaded:
        return None
    return _loaded[target][1].NbsAttentionVariant().decode()


def available() -> bool:
    """Whether the fused attention kernel can be used now (loads it if needed);
    False inside `disabled()`."""
    return not _disabled and load()


def unavailable_reason() -> str | None:
    """Why `available()` is False (None when it is True)."""
    if _disabled:
        return "disabled (nbs_jax.kernels.disabled)"
    if TARGET in _loaded:
        return None
    return _failures.get(library_path(), "not loaded yet")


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


def attention(q, k, v, *, block_q: int = 0, max_threads: int = 0, target: str = TARGET):
    """The kernel on float32 q (..., Nq, H, D) and k, v (..., Nk, H, D), scale
    head_dim**-0.5; every leading axis is a batch axis (so vmap folds into it).
    `block_q`: query rows per tile (0: the kernel's default); `max_threads`:
    at most this many of XLA's intra-op threads (0: all). No gradient: see
    nbs_jax.ops.attention.fused_cpu_attention. The target must be loaded."""
    import jax

    call = jax.ffi.ffi_call(
        target, jax.ShapeDtypeStruct(q.shape, q.dtype), vmap_method="broadcast_all"
    )
    return call(
        q,
        k,
        v,
        scale=np.float32(q.shape[-1] ** -0.5),
        block_q=np.int64(block_q),
        max_threads=np.int64(max_threads),
    )
