"""Where runs live: a local folder, or a prefix in an object store.

    workdir = storage.run_path("gs://bucket/run")   # or "runs/x", "s3://b/run"

`run_path` gives a `pathlib.Path` for a local folder (expanded and resolved)
and an `etils.epath.Path` for `gs://` or `s3://`, never a local folder named
`gs:`. Both speak the same subset of pathlib (`/`, `exists`, `is_dir`,
`iterdir`, `read_text`, `write_text`, `open`, `mkdir`, `rename`), which is
all the code that writes a run uses, so checkpoints (orbax and tensorstore
talk to the store themselves), `config.json`, the metrics log, TensorBoard
events and the workdir lock land in the store.

Objects cannot be appended to, so `ObjectLog` keeps what it wrote and
rewrites the whole object when flushed (the metrics log and TensorBoard's
event files are small: a few MB over a long run).

A GCS emulator (fake-gcs-server, tests) is named by the standard
`STORAGE_EMULATOR_HOST`; `configure_object_store` derives from it what
tensorstore (`TENSORSTORE_GCS_HTTP_URL`, a test token) and gcsfs need.
"""

from __future__ import annotations

import io
import os
import shutil
import time
from pathlib import Path
from typing import Any

from nbs_jax.errors import NbsError

REMOTE_SCHEMES = ("gs://", "s3://")  # s3: wired, but refused while orbax cannot write it

RunPath = Any  # pathlib.Path | etils.epath.Path: the same pathlib subset


def is_remote(path: Any) -> bool:
    """Whether `path` names an object store (gs://, s3://)."""
    return str(path).startswith(REMOTE_SCHEMES)


def configure_object_store(environ: dict[str, str] | None = None) -> dict[str, str]:
    """Readies the object-store clients: fsspec's listings are never cached
    (tensorstore and other hosts write behind gcsfs's back, so a cached
    listing would miss their checkpoints and locks); with
    `STORAGE_EMULATOR_HOST` set, tensorstore and gcsfs are pointed at the
    emulator too. Returns the environment variables it set (values already
    set are kept).

    Must run before gcsfs is first imported: gcsfs reads
    GCSFS_EXPERIMENTAL_ZB_HNS_SUPPORT at import, and its bucket-type probe
    (a gRPC call that an emulator does not serve) would hang a minute."""
    import fsspec.config

    for protocol in ("gs", "gcs", "s3"):
        fsspec.config.conf.setdefault(protocol, {})["use_listings_cache"] = False
    env = os.environ if environ is None else environ
    host = env.get("STORAGE_EMULATOR_HOST", "")
    if not host:
        return {}
    url = host if "://" in host else f"http://{host}"
    wanted = {
        "TENSORSTORE_GCS_HTTP_URL": url,
        "GOOGLE_AUTH_TOKEN_FOR_TESTING": "emulator",  # tensorstore sends it as a bearer token
        "GCSFS_EXPERIMENTAL_ZB_HNS_SUPPORT": "false",
    }
    done = {k: v for k, v in wanted.items() if k not in env}
    env.update(done)
    return done


class StoreError(NbsError):
    """A read or write of the object store failed."""


def _orbax_supports(url: str) -> bool:
    """Whether orbax can address OCDBT array files under `url` (it builds the
    tensorstore spec itself, and its path normalisation may lose the `//`)."""
    from orbax.checkpoint._src.serialization import tensorstore_utils

    try:
        tensorstore_utils.build_kvstore_tspec(url, use_ocdbt=True)
    except ValueError:
        return False
    return True


def run_path(path: str | os.PathLike) -> RunPath:
    """A workdir or checkpoint path: resolved locally, or an object-store path.
    A store that this orbax-checkpoint cannot write arrays to is refused."""
    text = os.fspath(path)
    if is_remote(text) and not _orbax_supports(text.rstrip("/") + "/x"):
        from importlib.metadata import version

        raise StoreError(
            f"{text}: orbax-checkpoint {version('orbax-checkpoint')} cannot address array files "
            f"on {text.split('://')[0]}:// (its tensorstore spec keeps only gs:// paths); use "
            "gs:// or a file system that every host mounts"
        )
    if is_remote(text):
        configure_object_store()
        from etils import epath

        return epath.Path(text)
    return Path(text).expanduser().resolve()


def modified_time(path: RunPath) -> float:
    """The modification time that the store (or the file system) records for
    `path`, in seconds since the epoch."""
    if not is_remote(path):
        return Path(path).stat().st_mtime
    return _fsspec(path).modified(str(path)).timestamp()


def create_exclusive(path: RunPath, data: bytes) -> bool:
    """Writes `data` to `path` only if nothing is there, atomically where the
    store can (GCS: an `ifGenerationMatch=0` upload); False if it existed."""
    if not is_remote(path):
        try:
            with open(path, "xb") as f:
                f.write(data)
        except FileExistsError:
            return False
        return True
    try:
        _fsspec(path).pipe_file(str(path), data, mode="create")
    except FileExistsError:
        return False
    except TypeError:  # a filesystem without exclusive creation: check, then write
        if path.exists():
            return False
        path.write_bytes(data)
    return True


def rmtree(path: RunPath) -> None:
    if is_remote(path):
        path.rmtree()
    else:
        shutil.rmtree(path, ignore_errors=True)


def move(source: RunPath, dest: RunPath) -> None:
    """Renames a file or a directory (on an object store: copies every object,
    then deletes the originals)."""
    if is_remote(source):
        fs = _fsspec(source)
        fs.mv(str(source), str(dest), recursive=True)
    else:
        Path(source).rename(dest)


def _fsspec(path: RunPath):
    import fsspec

    return fsspec.filesystem(str(path).split("://", 1)[0])


def upload_tree(local: Path, dest: RunPath) -> list[RunPath]:
    """Copies every file under the local folder `local` to `dest` (a local path
    or a store prefix), keeping relative paths; returns the destinations."""
    written = []
    for path in sorted(Path(local).rglob("*")):
        if path.is_file():
            target = dest / str(path.relative_to(local))
            if not is_remote(target):
                Path(target).parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(path.read_bytes())
            written.append(target)
    return written


class ObjectLog(io.RawIOBase):
    """An append-only file on an object store: writes are buffered and the whole
    object is rewritten at `flush()` (at most every `min_interval_s`, unless
    forced) and at `close()`. Opening an existing object continues it."""

    def __init__(self, path: RunPath, *, keep_existing: bool = True, min_interval_s: float = 10.0):
        super().__init__()
        self.path, self.name = path, str(path)
        self.min_interval_s = min_interval_s
        self._data = bytearray(path.read_bytes() if keep_existing and path.exists() else b"")
        self._dirty, self._last = False, 0.0

    def writable(self) -> bool:
        return True

    def write(self, data: bytes | str) -> int:
        raw = data.encode() if isinstance(data, str) else bytes(data)
        self._data += raw
        self._dirty = True
        return len(data)

    def flush(self, force: bool = False) -> None:
        if self.closed or not self._dirty:
            return
        if not force and time.monotonic() - self._last < self.min_interval_s:
            return
        try:
            self.path.write_bytes(bytes(self._data))
        except Exception as e:
            raise StoreError(f"cannot write {self.path}: {e}") from e
        self._dirty, self._last = False, time.monotonic()

    def close(self) -> None:
        if not self.closed:
            self.flush(force=True)
        super().close()


class _EventWriter:
    """tensorboardX's record writer for object stores, through the same store
    client as everything else (tensorboardX's own gs:// writer uses a second
    client, google-cloud-storage, with its own credentials)."""

    def __init__(self, path: str):
        self._log = ObjectLog(run_path(path), keep_existing=False)

    def write(self, data: bytes) -> None:
        self._log.write(data)

    def flush(self) -> None:
        self._log.flush()

    def close(self) -> None:
        self._log.close()


class _EventWriterFactory:
    def open(self, path: str) -> _EventWriter:
        return _EventWriter(path)

    def directory_check(self, path: str) -> None:
        del path  # object stores have no directories to create


def register_tensorboard_stores() -> None:
    """Routes tensorboardX's gs:// and s3:// event files through `ObjectLog`."""
    from tensorboardX import record_writer

    for scheme in REMOTE_SCHEMES:
        record_writer.register_writer_factory(scheme.split(":")[0], _EventWriterFactory())


def open_log(path: RunPath):
    """An append-only text log at `path`: a line-buffered local file, or an
    `ObjectLog` on a store. A resumed run continues it."""
    if is_remote(path):
        return ObjectLog(path)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    return open(path, "a", buffering=1)  # noqa: SIM115


def flush_log(log) -> None:
    """Writes out what `open_log`'s log holds, now (an ObjectLog's flush is
    otherwise throttled)."""
    if isinstance(log, ObjectLog):
        log.flush(force=True)
    else:
        log.flush()
