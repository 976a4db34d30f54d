"""Helpers shared by the benchmarks: peak-memory probes (Linux /proc) and the matmul reference."""


def status_kib(field: str) -> int:
    """A memory field of /proc/self/status (VmRSS: now, VmHWM: peak since reset)."""
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(field + ":"))


def reset_peak_rss() -> bool:
    """Resets this process's peak RSS (Linux: clear_refs 5 resets VmHWM), so that a
    peak read afterwards excludes compilation and start-up."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def matmul_flops_per_s(dtype: str = "float32", width: int = 1024, repeats: int = 5) -> float:
    """FLOP/s of a transformer-MLP-shaped product, (tokens, D) @ (D, 4D), the
    reference that achieved FLOP/s are divided by (measured in the same process)."""
    import statistics
    import time

    import jax

    m, k, n = 5392, width, 4 * width
    a = jax.random.normal(jax.random.key(0), (m, k), dtype)
    b = jax.random.normal(jax.random.key(1), (k, n), dtype)
    f = jax.jit(lambda a, b: a @ b)
    f(a, b).block_until_ready()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        f(a, b).block_until_ready()
        times.append(time.perf_counter() - t)
    return 2 * m * k * n / statistics.median(times)
