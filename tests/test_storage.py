"""nbs_jax.storage: paths, the emulator's variables, and objects rewritten whole."""

from pathlib import Path

import pytest

from nbs_jax import storage
from nbs_jax.errors import NbsError


def test_local_paths_resolve_and_store_paths_stay_urls(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert storage.run_path("runs/x") == tmp_path / "runs" / "x"
    assert isinstance(storage.run_path("runs/x"), Path)
    path = storage.run_path("gs://bucket/runs/x")
    assert str(path / "checkpoints") == "gs://bucket/runs/x/checkpoints"
    assert storage.is_remote(path) and not storage.is_remote(tmp_path)


def test_s3_is_refused_in_one_line_while_orbax_cannot_write_it():
    with pytest.raises(NbsError, match=r"cannot address array files on s3://") as refused:
        storage.run_path("s3://bucket/run")
    assert "\n" not in str(refused.value)


def test_the_emulator_variable_points_tensorstore_and_gcsfs_at_it():
    env = {"STORAGE_EMULATOR_HOST": "127.0.0.1:4443", "GCSFS_EXPERIMENTAL_ZB_HNS_SUPPORT": "true"}
    done = storage.configure_object_store(env)
    assert env["TENSORSTORE_GCS_HTTP_URL"] == "http://127.0.0.1:4443"
    assert env["GOOGLE_AUTH_TOKEN_FOR_TESTING"]
    assert env["GCSFS_EXPERIMENTAL_ZB_HNS_SUPPORT"] == "true"  # what the user set is kept
    assert set(done) == {"TENSORSTORE_GCS_HTTP_URL", "GOOGLE_AUTH_TOKEN_FOR_TESTING"}
    assert storage.configure_object_store({}) == {}  # no emulator: nothing set


def test_an_object_log_rewrites_the_object_and_continues_it(gcs_bucket):
    path = storage.run_path(f"{gcs_bucket}/metrics.jsonl")
    log = storage.ObjectLog(path, min_interval_s=3600)
    log.write("a\n")
    log.flush(force=True)
    log.write("b\n")
    log.flush()  # throttled: not yet written
    assert path.read_text() == "a\n"
    log.close()
    assert path.read_text() == "a\nb\n"
    again = storage.ObjectLog(path)  # a resumed run appends
    again.write("c\n")
    again.close()
    assert path.read_text() == "a\nb\nc\n"
    assert storage.upload_tree(Path(__file__).parent / "data" / "old_checkpoint", storage.run_path(
        f"{gcs_bucket}/copy"))  # fmt: skip
    assert storage.run_path(f"{gcs_bucket}/copy/config.json").exists()


def test_exclusive_creation_lets_one_writer_win(gcs_bucket, tmp_path):
    for path in (storage.run_path(f"{gcs_bucket}/lock"), tmp_path / "lock"):
        assert storage.create_exclusive(path, b"first")
        assert not storage.create_exclusive(path, b"second")
        assert path.read_text() == "first"
