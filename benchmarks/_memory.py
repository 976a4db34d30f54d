"""Peak-memory probes shared by the benchmarks (Linux /proc)."""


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
