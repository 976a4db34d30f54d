"""One run per workdir (nbs_jax.train.workdir_lock)."""

import json
import os
import subprocess
import time

import pytest
from helpers import TINY_MODEL, train_command

from nbs_jax.train import workdir_lock as lock_lib
from nbs_jax.train.workdir_lock import WorkdirBusy, workdir_lock


def test_a_second_run_on_a_workdir_in_use_refuses_naming_the_holder(tmp_path):
    with workdir_lock(tmp_path, command="nbs train --config first"):
        proc = subprocess.run(
            train_command(tmp_path, [*TINY_MODEL, "train.steps=2", "data.workers=0"]),
            capture_output=True,
            text=True,
            timeout=300,
        )
    assert proc.returncode == 2, proc.stderr[-2000:]
    line = proc.stderr.strip().splitlines()[-1]
    assert line.startswith("nbs train: error: workdir") and "in use by another run" in line
    assert f"pid {os.getpid()}" in line and "nbs train --config first" in line
    assert not (tmp_path / "checkpoints").exists() and not (tmp_path / "metrics.jsonl").exists()


def test_a_lock_left_by_a_dead_run_is_taken_over_with_a_warning(tmp_path, capsys):
    gone = {"host": "here", "pid": 999999, "started": "yesterday", "command": "nbs demo"}
    (tmp_path / lock_lib.LOCK_NAME).write_text(json.dumps(gone))  # no process holds it
    with workdir_lock(tmp_path, command="nbs train"):
        holder = json.loads((tmp_path / lock_lib.LOCK_NAME).read_text())
        assert holder["pid"] == os.getpid() and holder["command"] == "nbs train"
        with workdir_lock(tmp_path):  # re-entrant: nbs demo -> train
            pass
        with pytest.raises(WorkdirBusy, match=f"pid {os.getpid()}"):
            with lock_lib._local_lock(tmp_path, "another"):  # a second holder is refused
                pass
    err = capsys.readouterr().err
    assert "was locked by a run that is gone (host here, pid 999999" in err
    assert (tmp_path / lock_lib.LOCK_NAME).read_text() == ""  # released on exit


def test_a_free_flock_whose_recorded_holder_still_runs_here_is_not_taken(tmp_path):
    import socket

    alive = subprocess.Popen(["sleep", "60"])
    try:
        holder = {"host": socket.gethostname(), "pid": alive.pid, "command": "nbs train x",
                  "pid_start": lock_lib._pid_start(alive.pid)}  # fmt: skip
        (tmp_path / lock_lib.LOCK_NAME).write_text(json.dumps(holder))
        with pytest.raises(WorkdirBusy, match=f"pid {alive.pid}.*still runs on this host"):
            with workdir_lock(tmp_path):
                pass
        # The same pid with another start time is another process: taken over.
        (tmp_path / lock_lib.LOCK_NAME).write_text(json.dumps({**holder, "pid_start": "1"}))
        with workdir_lock(tmp_path):
            pass
    finally:
        alive.kill()


def test_leaving_removes_only_the_runs_own_lock(tmp_path):
    other = json.dumps({"host": "h", "pid": 1, "token": "someone-else"})
    with workdir_lock(tmp_path):
        (tmp_path / lock_lib.LOCK_NAME).write_text(other)  # replaced behind our back
    assert (tmp_path / lock_lib.LOCK_NAME).read_text() == other


@pytest.fixture
def fast_heartbeat(monkeypatch):
    monkeypatch.setattr(lock_lib, "HEARTBEAT_S", 0.3)
    monkeypatch.setattr(lock_lib, "STALE_S", 3.0)
    monkeypatch.setattr(lock_lib, "SETTLE_S", 0.2)


def test_object_store_lock_refuses_a_live_run_and_takes_a_stale_one(
    gcs_bucket, fast_heartbeat, capsys
):
    from nbs_jax import storage

    workdir = f"{gcs_bucket}/run"
    path = storage.run_path(workdir) / lock_lib.REMOTE_LOCK_NAME
    with workdir_lock(workdir, command="first"):
        assert json.loads(path.read_text())["command"] == "first"
        with pytest.raises(WorkdirBusy, match=r"in use by another run .*first, heartbeat \d+ s"):
            with lock_lib._remote_lock(workdir, "second"):
                pass
    assert not path.exists()  # released
    # A lock whose object the store last wrote long ago (by its own clock) is stale.
    path.write_text(json.dumps({"host": "h", "pid": 1, "command": "dead", "token": "t"}))
    time.sleep(lock_lib.STALE_S + 1.5)  # the store's timestamps have 1 s resolution
    with workdir_lock(workdir, command="mine"):
        assert json.loads(path.read_text())["command"] == "mine"
    assert "taking over the stale lock of host h, pid 1" in capsys.readouterr().err


def test_object_store_lock_is_lost_loudly_when_heartbeats_fail_or_another_run_takes_it(
    gcs_bucket, fast_heartbeat, monkeypatch, capsys
):
    from nbs_jax import storage

    workdir = f"{gcs_bucket}/run"
    path = storage.run_path(workdir) / lock_lib.REMOTE_LOCK_NAME
    with workdir_lock(workdir) as lock:
        lock.check()

        def unreachable(self, *args, **kwargs):
            raise OSError("503 Service Unavailable")

        with monkeypatch.context() as patch:
            patch.setattr(type(path), "write_text", unreachable)
            deadline = time.time() + 10
            while lock._lost is None and time.time() < deadline:
                time.sleep(0.1)
            with pytest.raises(lock_lib.WorkdirLost, match="no heartbeat could be written") as e:
                lock.check()
        assert e.value.exit_code == 75
    assert "the heartbeat of the lock" in capsys.readouterr().err
    # Another run's token in the lock: lost too, and leaving keeps their lock.
    with workdir_lock(workdir) as lock:
        theirs = json.dumps({"host": "h", "pid": 2, "command": "other", "token": "theirs"})
        path.write_text(theirs)
        time.sleep(1.0)
        with pytest.raises(lock_lib.WorkdirLost, match="another run took it over: host h"):
            lock.check()
    assert path.read_text() == theirs
