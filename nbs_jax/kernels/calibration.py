"""Which CPU attention "auto" runs: measured once per CPU and kernel build.

`choose(q_shape, k_shape)` is what nbs_jax.ops.attention.auto_attention asks,
at trace time, when it lowers for CPU: the fastest of "fused_cpu" (where the
kernel is available), "rows" and "xla" by `ranking()`, except that "xla" is
a candidate only where its (..., H, Nq, Nk) fp32 scores fit in
XLA_SCORES_LIMIT bytes, so that "auto" stays linear in memory on CPU (as
nbs_jax.inference.predictor's memory_linear_attention relies on). So "auto"
never runs the kernel where a pure-JAX attention is faster on this CPU, as a
kernel that is merely present would (the generic kernels, or a CPU whose
GEMMs XLA does better).

`ranking()` times each candidate, jitted, on SHAPE (a few hundred ms after
their compiles: a warm-up call each, then REPEATS round-robin rounds, the
median of each one's calls), in a thread of its own (outside any trace,
mesh or lowering context of the caller), and caches the result in
`cache_dir()/calibration.json` under a key of this CPU's model name
(/proc/cpuinfo), its core count, the kernel library (its name carries the
sources' and the compiler's hashes) and the instruction set it runs, and
jax's version; concurrent processes measure one at a time (a file lock), the
rest read the result. Delete the file to measure again.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import platform
import statistics
import threading
import time
from pathlib import Path

from nbs_jax import kernels

log = logging.getLogger(__name__)

# (batch, tokens, heads, head_dim): long enough rows that the score tiles
# leave L1 and XLA's (H, N, N) scores leave L2, as at NBS-L's 2696 and 5392
# tokens; small enough that a call takes ~10 ms.
SHAPE = (1, 1024, 2, 64)
REPEATS = 3
CANDIDATES = ("fused_cpu", "rows", "xla")
XLA_SCORES_LIMIT = 64 * 2**20
FILE = "calibration.json"

_lock = threading.Lock()
_rankings: dict[str, tuple[str, ...]] = {}  # key -> fastest first


@functools.cache  # read once: `auto` asks at every attention layer it traces
def cpu_model() -> str:
    """This CPU's model name from /proc/cpuinfo, else what `platform` says."""
    with contextlib.suppress(OSError):
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith(("model name", "hardware", "cpu model")):
                    return line.partition(":")[2].strip()
    return platform.processor() or platform.machine() or "unknown"


def key() -> str:
    """What a measurement holds for: CPU, cores, kernel build and ISA, jax."""
    import jax

    library = kernels.library()
    kernel = f"{library.name} {kernels.isa()}" if library is not None else "no kernel"
    return f"{cpu_model()} | {os.cpu_count()} cpus | {kernel} | jax {jax.__version__}"


def choose(q_shape: tuple[int, ...], k_shape: tuple[int, ...]) -> str:
    """The CPU attention "auto" runs on q and k of these shapes: the first of
    `ranking()` that may run there ("xla" only within XLA_SCORES_LIMIT)."""
    *batch, nq, heads, _ = q_shape
    scores = 4 * heads * nq * k_shape[-3]
    for axis in batch:
        scores *= axis
    for name in ranking():
        if name != "xla" or scores <= XLA_SCORES_LIMIT:
            return name
    return "rows"


def ranking() -> tuple[str, ...]:
    """The candidates ("fused_cpu" only where the kernel is available) from
    fastest to slowest on this CPU: from memory, else from the cache file,
    else measured (and stored)."""
    candidates = tuple(c for c in CANDIDATES if c != "fused_cpu" or kernels.available())
    k = key()
    with _lock:
        if k not in _rankings:
            _rankings[k] = _cached_or_measured(k, candidates)
        return _rankings[k]


def _cached_or_measured(k: str, candidates: tuple[str, ...]) -> tuple[str, ...]:
    from nbs_jax.kernels.build import _exclusive

    path = kernels.cache_dir() / FILE
    if (found := _read(path).get(k)) is not None:
        return tuple(found["ranking"])
    path.parent.mkdir(parents=True, exist_ok=True)
    with _exclusive(path.with_name(FILE + ".lock")):
        if (found := _read(path).get(k)) is not None:  # measured meanwhile
            return tuple(found["ranking"])
        try:
            seconds = _in_own_thread(lambda: measure(candidates))
        except Exception as e:  # whatever failed, the kernel is not to be trusted here
            log.warning("nbs_jax.kernels: timing CPU attention failed (%s); 'auto' runs 'rows'", e)
            return ("rows",)
        order = tuple(sorted(seconds, key=seconds.__getitem__))
        entries = _read(path)
        entries[k] = {
            "ranking": order,
            "ms": {name: round(s * 1e3, 3) for name, s in seconds.items()},
            "shape": SHAPE,
            "measured": time.strftime("%Y-%m-%d %H:%M:%S"),
        }
        tmp = path.with_name(f".{FILE}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(entries, indent=1) + "\n")
        os.replace(tmp, path)
    log.info(
        "nbs_jax.kernels: CPU attention on %s: %s; 'auto' runs %s (cached in %s)",
        SHAPE,
        ", ".join(f"{n} {s * 1e3:.1f} ms" for n, s in seconds.items()),
        order[0],
        path,
    )
    return order


def _read(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def _in_own_thread(fn):
    """fn() in a new thread: JAX's trace, mesh and lowering contexts are
    per thread, so that measures eagerly even when called while tracing."""
    result: dict = {}

    def run() -> None:
        try:
            result["value"] = fn()
        except BaseException as e:  # re-raised in the caller's thread
            result["error"] = e

    thread = threading.Thread(target=run, name="nbs-attention-calibration")
    thread.start()
    thread.join()
    if "error" in result:
        raise result["error"]
    return result["value"]


def measure(candidates: tuple[str, ...] = CANDIDATES) -> dict[str, float]:
    """Median seconds per call of each candidate on SHAPE (fp32, on the CPU)."""
    import jax
    import numpy as np

    from nbs_jax.ops.attention import rows_attention, xla_attention

    functions = {
        "fused_cpu": lambda q, k, v: kernels.attention(q, k, v),
        "rows": rows_attention,
        "xla": xla_attention,
    }
    cpu = jax.devices("cpu")[0]
    rng = np.random.default_rng(0)
    qkv = [jax.device_put(rng.standard_normal(SHAPE, np.float32), cpu) for _ in range(3)]
    jitted = {name: jax.jit(functions[name]) for name in candidates}
    for fn in jitted.values():
        jax.block_until_ready(fn(*qkv))  # compiles, and warms up
    times: dict[str, list[float]] = {name: [] for name in jitted}
    # Round-robin, so that a burst of load elsewhere falls on all of them.
    for _ in range(REPEATS):
        for name, fn in jitted.items():
            start = time.perf_counter()
            jax.block_until_ready(fn(*qkv))
            times[name].append(time.perf_counter() - start)
    return {name: statistics.median(t) for name, t in times.items()}
