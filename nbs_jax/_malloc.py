"""glibc malloc tuning for XLA:CPU, applied at process start.

XLA:CPU's runtime allocates its temporaries with malloc on every call; the
large ones (attention's N x N scores, tens to hundreds of MB) exceed glibc's
mmap threshold, so glibc maps them with mmap and unmaps them on free, and the
next call faults every page in again (millions of minor faults per forward,
issue 14). Three settings keep them in the heap instead:

- M_MMAP_MAX = 0: never serve an allocation with its own mmap;
- M_ARENA_MAX = 1: one arena, the sbrk heap. A thread's secondary arena is
  a 64 MB mmap'd heap that falls back to mmap for anything larger, which
  would defeat the first setting;
- M_TRIM_THRESHOLD = max: never give the top of the heap back on free, so the
  next call reuses the pages already faulted in.

The cost: freed memory stays in the process, so RSS after a peak does not
fall by itself; compiling a large model leaves hundreds of MB of freed heap
behind. `release_free_memory()` (malloc_trim) hands it back, once, after
compiling and before the first call.

Call `tune_malloc()` before jax is imported (`nbs` and the benchmarks do), so
that no thread has made its own arena yet. `NBS_MALLOC_TUNING=0` turns it
off, `=1` on; unset, the caller's default applies. `GLIBC_TUNABLES`, if set,
is left to take effect on its own.

Where it pays: large forwards (NBS-L at 966x546: 6.1 M page faults per
forward without it). Where it costs: one arena serialises the mallocs of the
training input pipeline's threads and XLA's, and `nbs demo` trained at 18.1 and
18.5 samples/s tuned against 21.6 and 20.7 without (two runs each, both
orders), so `nbs train` and `nbs demo` default to glibc's own settings.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

ENV_VAR = "NBS_MALLOC_TUNING"

# mallopt parameter numbers, from glibc's malloc.h.
M_TRIM_THRESHOLD = -1
M_MMAP_MAX = -4
M_ARENA_MAX = -8

# mallopt takes an int; glibc stores the trim threshold as a size_t, so -1
# becomes SIZE_MAX, "never trim".
SETTINGS = ((M_ARENA_MAX, 1), (M_MMAP_MAX, 0), (M_TRIM_THRESHOLD, -1))

_applied: bool | None = None


def _libc() -> ctypes.CDLL | None:
    try:
        return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None


def enabled(default: bool = True) -> bool:
    """What NBS_MALLOC_TUNING says ("0", "false", "no", "off" or "1", "true",
    "yes", "on"), `default` when it is unset or empty."""
    value = os.environ.get(ENV_VAR, "").strip().lower()
    if value in ("0", "false", "no", "off"):
        return False
    if value in ("1", "true", "yes", "on"):
        return True
    return default


def tune_malloc(default: bool = True) -> bool:
    """Applies the settings once per process, if `enabled(default)`. Returns
    whether they are in effect: False when off, or when this is not glibc
    (musl, macOS) or mallopt refused."""
    global _applied
    if _applied is not None:
        return _applied
    _applied = False
    if not enabled(default):
        return False
    mallopt = getattr(_libc(), "mallopt", None)
    if mallopt is None:  # not glibc
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    # mallopt returns 1 on success and 0 on error.
    _applied = all(mallopt(param, value) == 1 for param, value in SETTINGS)
    return _applied


def applied() -> bool:
    """Whether `tune_malloc()` has run in this process and succeeded."""
    return bool(_applied)


def release_free_memory() -> bool:
    """Returns the heap's free pages to the system (glibc malloc_trim), e.g. what
    compilation freed. The next allocations fault their pages in again, so call
    it once after compiling, not between calls. False where there is no glibc."""
    trim = getattr(_libc(), "malloc_trim", None)
    if trim is None:
        return False
    trim.argtypes = (ctypes.c_size_t,)
    trim(0)
    return True
