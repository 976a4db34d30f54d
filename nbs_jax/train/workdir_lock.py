"""One run per workdir: a lock that `nbs train` and `nbs demo` hold while they run.

On a local or NFS path the lock is `<workdir>/.nbs.lock`, held with an
exclusive `fcntl.flock` for the life of the process, and the file names the
holder (host, pid and the pid's start time, command, a random token). The
kernel drops a flock when its process dies, however it dies, so a lock left
by a run that is gone is free again: the next run takes it over and warns
with the old holder's line. On the holder's own host it first checks that
the recorded process is really gone (same pid *and* same start time: a
reused pid is not the holder); where flock is not shared between hosts (some
NFS setups) that check is the only guard. A second run on a workdir in use
stops at once with the holder's line.

On an object store (`gs://`, `s3://`: no POSIX locks) the lock is
`<workdir>/nbs.lock.json`, kept alive by a heartbeat: the holder rewrites it
every `HEARTBEAT_S` seconds, and a run refuses while the lock is younger
than `STALE_S`, unless the holder ran on this host and its process is gone
(a rerun after a crash need not wait). Its age comes from the store's own clock (the lock object's
modification time against that of an object written just now), never from
host clocks, which differ between hosts. A run that takes a lock reads it
back after a moment and gives way if another run's token is there instead.

A lock that cannot be kept stops its run: when the heartbeat fails for so
long that another run could take the lock as stale, or finds another run's
token, `WorkdirLock.check()` (the training loop calls it every step) raises
`WorkdirLost`, and every failed beat is a warning. Leaving removes the lock
only if it still holds this run's token.

In a multi-host run only process 0 takes the lock.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import socket
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from nbs_jax import storage
from nbs_jax.errors import NbsError

LOCK_NAME = ".nbs.lock"
REMOTE_LOCK_NAME = "nbs.lock.json"
CLOCK_NAME = "nbs.lock.clock"  # written to read the store's current time
HEARTBEAT_S = 30.0
STALE_S = 120.0
SETTLE_S = 2.0  # between taking an object-store lock and reading it back


class WorkdirBusy(NbsError):
    """Another run holds the workdir."""


class WorkdirLost(NbsError):
    """This run could not keep its workdir lock: it stops before another run
    takes the workdir over (exit 75: rerun to resume from the last checkpoint)."""

    exit_code = 75


def _pid_start(pid: int) -> str | None:
    """The start time of process `pid` in clock ticks since boot (Linux), which
    tells a live holder from another process that reuses its pid."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[1].split()[19]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _holder(command: str | None) -> dict[str, Any]:
    return {
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "pid_start": _pid_start(os.getpid()),
        "started": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "command": command or " ".join(sys.argv),
        "token": uuid.uuid4().hex,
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


def holder_still_runs(holder: dict[str, Any]) -> bool:
    """Whether the process that `holder` records runs on this host (a pid and,
    where recorded, its start time). False for another host: unknowable."""
    pid = holder.get("pid")
    if holder.get("host") != socket.gethostname() or not isinstance(pid, int):
        return False
    if not _alive(pid):
        return False
    recorded = holder.get("pid_start")
    return recorded is None or recorded == _pid_start(pid)


class WorkdirLock:
    """A held lock; `check()` raises `WorkdirLost` once it could not be kept."""

    def __init__(self, where: str):
        self.where = where
        self._lost: str | None = None

    def lose(self, reason: str) -> None:
        self._lost = reason

    def check(self) -> None:
        if self._lost is not None:
            raise WorkdirLost(
                f"the lock of workdir {self.where} was lost ({self._lost}); stopped so that two "
                "runs never write the same workdir. Rerun the same command to resume from the "
                "last checkpoint"
            )


@contextlib.contextmanager
def _local_lock(workdir: Path, command: str | None) -> Iterator[WorkdirLock]:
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
        if previous and holder_still_runs(previous):
            raise WorkdirBusy(
                f"workdir {workdir} is in use by another run ({describe(previous)}): its process "
                f"still runs on this host although the file lock is free (the lock file {path} "
                "was replaced?); stop it, or use another --workdir"
            )
        if previous:
            print(
                f"warning: workdir {workdir} was locked by a run that is gone "
                f"({describe(previous)}); taking it over",
                file=sys.stderr,
            )
        me = _holder(command)
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(me).encode(), 0)
        os.fsync(fd)
        yield WorkdirLock(str(workdir))
        # A clean exit leaves no holder behind, if the file is still ours.
        if _read(os.pread(fd, 1 << 16, 0).decode(errors="replace")).get("token") == me["token"]:
            os.ftruncate(fd, 0)
    finally:
        os.close(fd)  # closing drops the flock


def store_age(path: Any) -> float:
    """Seconds since `path` was last written, by the store's own clock."""
    clock = path.parent / CLOCK_NAME
    clock.write_text(str(os.getpid()))
    try:
        return storage.modified_time(clock) - storage.modified_time(path)
    finally:
        with contextlib.suppress(Exception):
            clock.unlink()


@contextlib.contextmanager
def _remote_lock(workdir: str, command: str | None) -> Iterator[WorkdirLock]:
    path = storage.run_path(workdir) / REMOTE_LOCK_NAME
    if path.exists():
        holder = _read(path.read_text())
        age = store_age(path)
        # A holder on this host whose process is gone needs no wait to go stale.
        gone = holder.get("host") == socket.gethostname() and not holder_still_runs(holder)
        if holder and age < STALE_S and not gone:
            raise WorkdirBusy(
                f"workdir {workdir} is in use by another run ({describe(holder)}, heartbeat "
                f"{max(age, 0):.0f} s ago); wait for it, stop it, or use another --workdir"
            )
        if holder:
            why = "its process is gone" if gone else f"no heartbeat for {age:.0f} s"
            print(
                f"warning: taking over the stale lock of {describe(holder)} ({why})",
                file=sys.stderr,
            )
        with contextlib.suppress(FileNotFoundError):
            path.unlink()
    me = _holder(command)
    text = json.dumps(me)
    if not storage.create_exclusive(path, text.encode()):
        raise WorkdirBusy(
            f"workdir {workdir} was taken by another run at the same moment "
            f"({describe(_read(path.read_text()))}); wait for it, or use another --workdir"
        )
    time.sleep(SETTLE_S)  # two runs that took over one stale lock: the later one wins
    other = _read(path.read_text())
    if other.get("token") != me["token"]:
        raise WorkdirBusy(
            f"workdir {workdir} was taken by another run at the same moment ({describe(other)})"
        )
    lock = WorkdirLock(workdir)
    stop = threading.Event()

    def beat() -> None:
        last_ok = time.monotonic()
        while not stop.wait(HEARTBEAT_S):
            try:
                current = _read(path.read_text())
                if current.get("token") != me["token"]:
                    lock.lose(f"another run took it over: {describe(current)}")
                    return
                path.write_text(text)
                last_ok = time.monotonic()
            except Exception as e:
                down = time.monotonic() - last_ok
                print(
                    f"warning: the heartbeat of the lock {path} failed ({type(e).__name__}: {e}); "
                    f"no heartbeat for {down:.0f} s",
                    file=sys.stderr,
                )
                if down + HEARTBEAT_S >= STALE_S:
                    lock.lose(f"no heartbeat could be written for {down:.0f} s: {e}")
                    return

    thread = threading.Thread(target=beat, name="nbs-workdir-heartbeat", daemon=True)
    thread.start()
    try:
        yield lock
    finally:
        stop.set()
        thread.join(timeout=5)
        with contextlib.suppress(Exception):
            if _read(path.read_text()).get("token") == me["token"]:
                path.unlink()


_held: dict[str, WorkdirLock] = {}  # workdirs this process holds (re-entrant: demo -> train)


@contextlib.contextmanager
def workdir_lock(
    workdir: str | Path, command: str | None = None, primary: bool = True
) -> Iterator[WorkdirLock]:
    """Holds the workdir for this run (see the module doc); re-entrant within a
    process, a lock that never fails on processes other than the primary one."""
    key = str(storage.run_path(workdir))
    if not primary:
        yield WorkdirLock(key)
        return
    if key in _held:
        yield _held[key]
        return
    remote = storage.is_remote(key)
    with _remote_lock(key, command) if remote else _local_lock(Path(key), command) as lock:
        _held[key] = lock
        try:
            yield lock
        finally:
            _held.pop(key, None)
