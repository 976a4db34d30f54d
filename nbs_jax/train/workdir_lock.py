"""One run per workdir: a lock that `nbs train` and `nbs demo` hold while they run.

On a local or NFS path the lock is `<workdir>/.nbs.lock`, held with an
exclusive `fcntl.flock` for the life of the process, and the file names the
holder (host, pid, start time, command). The kernel drops a flock when its
process dies, however it dies, so a lock left by a run that is gone is free
again: the next run takes it over and warns with the old holder's line. A
second run on a workdir in use stops at once with that line.

On an object store (`gs://`, `s3://`: no POSIX locks), the best available is
a heartbeat: the holder rewrites `<workdir>/nbs.lock.json` every
`HEARTBEAT_S` seconds, and a run refuses while another run's heartbeat is
younger than `STALE_S`. Two runs starting within the same second can still
both win; a store with conditional writes (GCS generation preconditions)
would close that gap, which the epath API used here does not expose.

In a multi-host run only process 0 takes the lock.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import logging
import os
import socket
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from nbs_jax.errors import NbsError

log = logging.getLogger(__name__)

LOCK_NAME = ".nbs.lock"
REMOTE_LOCK_NAME = "nbs.lock.json"
HEARTBEAT_S = 30.0
STALE_S = 120.0

_held: set[str] = set()  # workdirs this process holds (re-entrant: demo -> train)


class WorkdirBusy(NbsError):
    """Another run holds the workdir."""


def _holder(command: str | None) -> dict[str, Any]:
    return {
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "started": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "time": time.time(),
        "command": command or " ".join(sys.argv),
    }


def describe(holder: dict[str, Any]) -> str:
    return (
        f"host {holder.get('host', '?')}, pid {holder.get('pid', '?')}, started "
        f"{holder.get('started', '?')}: {holder.get('command', '?')}"
    )


def _read(text: str) -> dict[str, Any]:
    try:
        data = json.loads(text)
    except json.JSONDecodeError:
        return {}
    return data if isinstance(data, dict) else {}


def _is_remote(workdir: str) -> bool:
    return "://" in workdir


@contextlib.contextmanager
def _local_lock(workdir: Path, command: str | None) -> Iterator[None]:
    workdir.mkdir(parents=True, exist_ok=True)
    path = workdir / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno not in (errno.EWOULDBLOCK, errno.EACCES, errno.EAGAIN):
                raise
            holder = _read(os.pread(fd, 1 << 16, 0).decode(errors="replace"))
            raise WorkdirBusy(
                f"workdir {workdir} is in use by another run ({describe(holder)}); wait for it, "
                "stop it, or use another --workdir"
            ) from None
        previous = _read(os.pread(fd, 1 << 16, 0).decode(errors="replace"))
        if previous:
            log.warning("taking over the lock of %s, no longer running", describe(previous))
            print(
                f"warning: workdir {workdir} was locked by a run that is gone "
                f"({describe(previous)}); taking it over",
                file=sys.stderr,
            )
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(_holder(command)).encode(), 0)
        os.fsync(fd)
        yield
        os.ftruncate(fd, 0)  # a clean exit leaves no holder behind
    finally:
        os.close(fd)  # closing drops the flock


@contextlib.contextmanager
def _remote_lock(workdir: str, command: str | None) -> Iterator[None]:
    from etils import epath

    path = epath.Path(workdir) / REMOTE_LOCK_NAME
    if path.exists():
        holder = _read(path.read_text())
        age = time.time() - float(holder.get("heartbeat", 0))
        if holder and age < STALE_S:
            raise WorkdirBusy(
                f"workdir {workdir} is in use by another run ({describe(holder)}, heartbeat "
                f"{age:.0f} s ago); wait for it, stop it, or use another --workdir"
            )
        if holder:
            print(f"warning: taking over the stale lock of {describe(holder)}", file=sys.stderr)
    me = _holder(command)
    stop = threading.Event()

    def write() -> None:
        path.write_text(json.dumps({**me, "heartbeat": time.time()}))

    def beat() -> None:
        while not stop.wait(HEARTBEAT_S):
            write()

    path.parent.mkdir(parents=True, exist_ok=True)
    write()  # held from here on
    thread = threading.Thread(target=beat, name="nbs-workdir-heartbeat", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(timeout=5)
        with contextlib.suppress(Exception):
            path.unlink()


@contextlib.contextmanager
def workdir_lock(workdir: str | Path, command: str | None = None, primary: bool = True):
    """Holds the workdir for this run (see the module doc); re-entrant within a
    process, a no-op on processes other than the primary one."""
    key = str(workdir) if _is_remote(str(workdir)) else str(Path(workdir).expanduser().resolve())
    if not primary or key in _held:
        yield
        return
    lock = _remote_lock(key, command) if _is_remote(key) else _local_lock(Path(key), command)
    with lock:
        _held.add(key)
        try:
            yield
        finally:
            _held.discard(key)
