#!/usr/bin/env python
"""Run N CPU processes of one command on this machine, as one JAX cluster.

    python launch/local_multiprocess.py --processes 2 --devices 2 -- \\
        nbs train --config configs/train_tiny_cpu.py --workdir runs/mp

Process i gets `NBS_COORDINATOR_ADDRESS=127.0.0.1:PORT`, `NBS_NUM_PROCESSES=N`,
`NBS_PROCESS_ID=i`, `JAX_PLATFORMS=cpu` and
`XLA_FLAGS=--xla_force_host_platform_device_count=D`; `nbs train` then calls
`jax.distributed.initialize(coordinator_address=..., num_processes=N,
process_id=i)` with gloo CPU collectives, exactly the code path of a pod. It
is how a multi-host run is tested on one machine (tests/test_train_multiprocess.py).

Output of process i is prefixed with `[i]` (or written to `--log-dir`/proc_i.log).
SIGINT/SIGTERM are forwarded to every process; if one process fails, the
others are stopped. The exit status is the first non-zero one, else 0.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def process_env(
    index: int, processes: int, devices: int, port: int, base: dict[str, str] | None = None
) -> dict[str, str]:
    env = dict(os.environ if base is None else base)
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "host_platform_device_count" not in f]
    env.update(
        NBS_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
        NBS_NUM_PROCESSES=str(processes),
        NBS_PROCESS_ID=str(index),
        JAX_PLATFORMS="cpu",
        XLA_FLAGS=" ".join([*flags, f"--xla_force_host_platform_device_count={devices}"]),
    )
    return env


def _pump(stream, prefix: str, sink) -> None:
    for line in iter(stream.readline, b""):
        sink.write(prefix + line.decode(errors="replace"))
        sink.flush()
    stream.close()


def launch(
    command: Sequence[str],
    processes: int,
    devices: int = 1,
    port: int | None = None,
    log_dir: str | Path | None = None,
    timeout: float | None = None,
) -> int:
    """Runs `command` as `processes` cooperating processes; returns the exit status."""
    if processes < 1 or devices < 1:
        raise SystemExit("--processes and --devices must be >= 1")
    port = port or free_port()
    procs, pumps, logs = [], [], []
    for i in range(processes):
        env = process_env(i, processes, devices, port)
        if log_dir is not None:
            Path(log_dir).mkdir(parents=True, exist_ok=True)
            log = open(Path(log_dir) / f"proc_{i}.log", "wb")  # noqa: SIM115
            logs.append(log)
            procs.append(subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT))
        else:
            p = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
            procs.append(p)
            t = threading.Thread(target=_pump, args=(p.stdout, f"[{i}] ", sys.stdout), daemon=True)
            t.start()
            pumps.append(t)

    def forward(signum, frame):
        del frame
        for p in procs:
            if p.poll() is None:
                p.send_signal(signum)

    previous = {s: signal.signal(s, forward) for s in (signal.SIGINT, signal.SIGTERM)}
    deadline = None if timeout is None else time.monotonic() + timeout
    status = 0
    try:
        while any(p.poll() is None for p in procs):
            failed = [p.returncode for p in procs if p.returncode not in (None, 0)]
            if failed or (deadline is not None and time.monotonic() > deadline):
                status = failed[0] if failed else 124
                for p in procs:  # one failure would leave the others waiting forever
                    if p.poll() is None:
                        p.terminate()
                break
            time.sleep(0.1)
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        status = status or next((p.returncode for p in procs if p.returncode), 0)
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        for t in pumps:
            t.join(timeout=5)
        for log in logs:
            log.close()
    return status


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--processes", "-n", type=int, default=2, help="number of processes")
    parser.add_argument("--devices", "-d", type=int, default=1, help="CPU devices per process")
    parser.add_argument("--port", type=int, default=None, help="coordinator port (default: free)")
    parser.add_argument("--log-dir", default=None, help="write proc_<i>.log files instead")
    parser.add_argument("--timeout", type=float, default=None, help="seconds before stopping all")
    parser.add_argument("command", nargs=argparse.REMAINDER, help="-- command and its arguments")
    args = parser.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("give the command to run after --")
    return launch(command, args.processes, args.devices, args.port, args.log_dir, args.timeout)


if __name__ == "__main__":
    sys.exit(main())
