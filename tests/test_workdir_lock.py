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


def test_object_store_workdirs_use_a_heartbeat(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(lock_lib, "_is_remote", lambda workdir: True)
    path = tmp_path / lock_lib.REMOTE_LOCK_NAME
    fresh = {
        "host": "h",
        "pid": 1,
        "started": "now",
        "command": "nbs train",
        "heartbeat": time.time(),
    }
    path.write_text(json.dumps(fresh))
    with pytest.raises(WorkdirBusy, match="heartbeat 0 s ago"):
        with workdir_lock(str(tmp_path)):
            pass
    path.write_text(json.dumps({**fresh, "heartbeat": time.time() - 10 * lock_lib.STALE_S}))
    with workdir_lock(str(tmp_path), command="mine"):
        assert json.loads(path.read_text())["command"] == "mine"
    assert "taking over the stale lock" in capsys.readouterr().err
    assert not path.exists()
