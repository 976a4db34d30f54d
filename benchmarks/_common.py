"""Helpers shared by the benchmarks: peak-memory probes (Linux /proc), the matmul
reference, and the one-subprocess-per-case protocol of the compile-only ones."""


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


def cpu_model() -> str:
    """The CPU's model name (Linux /proc/cpuinfo), "unknown" elsewhere."""
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if "model name" in line)
    except (OSError, StopIteration):
        return "unknown"


def matmul_reference(dtype: str = "float32", width: int = 1024):
    """(jitted fn, args, FLOPs) of a transformer-MLP-shaped product, (tokens, D) @
    (D, 4D), the reference that achieved FLOP/s are divided by."""
    import jax

    m, k, n = 5392, width, 4 * width
    a = jax.random.normal(jax.random.key(0), (m, k), dtype)
    b = jax.random.normal(jax.random.key(1), (k, n), dtype)
    return jax.jit(lambda a, b: a @ b), (a, b), 2 * m * k * n


def matmul_flops_per_s(dtype: str = "float32", width: int = 1024, repeats: int = 5) -> float:
    """FLOP/s of `matmul_reference` (measured in the same process)."""
    import statistics
    import time

    f, (a, b), flops = matmul_reference(dtype, width)
    f(a, b).block_until_ready()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        f(a, b).block_until_ready()
        times.append(time.perf_counter() - t)
    return flops / statistics.median(times)


def padded_wh(text: str, patch: int) -> tuple[int, int]:
    """ "WxH" rounded up to whole patches, as nbs_jax.data.sizing pads an input
    (3840x2160 runs as 3850x2170 with 14-px patches)."""
    w, h = (int(v) for v in text.lower().split("x"))
    return -(-w // patch) * patch, -(-h // patch) * patch


def emit_row(row: dict) -> None:
    """A child's result, on the line `run_child` reads back."""
    import json

    print("ROW " + json.dumps(row), flush=True)


def run_child(cmd: list[str], env: dict[str, str], label: str) -> dict | None:
    """Runs one case in a fresh process and returns its `emit_row` row; on
    failure prints `label` with the tail of its output and returns None."""
    import json
    import subprocess

    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    rows = [line[4:] for line in proc.stdout.splitlines() if line.startswith("ROW ")]
    if proc.returncode or not rows:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        print(f"{label}: failed: {' | '.join(tail)}", flush=True)
        return None
    return json.loads(rows[0])


def append_jsonl(path: str | None, row: dict) -> None:
    if path:
        import json

        with open(path, "a") as f:
            f.write(json.dumps(row) + "\n")
