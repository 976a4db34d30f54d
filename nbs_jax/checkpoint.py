"""Checkpoints: an orbax CheckpointManager directory with named items.

Layout (one step directory per save, under `<workdir>/checkpoints/`):

    <step>/params      model parameters (StandardSave)
    <step>/opt_state   optimizer state (training checkpoints only)
    <step>/data        grain iterator state (training checkpoints only)
    <step>/config      the full config as JSON
    <step>/meta        step, wall time, anything else small (JSON)

Parameters are their own item, so that inference restores them without
knowing the optimizer, and a converted encoder is a checkpoint like any other.

Reading a workdir or a checkpoint root takes the newest step that restores:
a newer one whose files are unreadable is skipped with a warning (and left
where it is: reading never moves or deletes anything). A step directory
named explicitly is read or refused, never replaced by another.

Paths may be local or on an object store (`gs://`, `s3://`: nbs_jax.storage).

Why a restore failed decides what happens (`restore_failure_cause`): only
damage (missing, truncated or unparseable files) makes a checkpoint corrupt.
Running out of memory, a permission error, a transient I/O error that
retries did not clear, or a checkpoint written by other library versions
says so and leaves the checkpoint alone: it may well be good.
"""

from __future__ import annotations

import errno
import json
import logging
import re
import sys
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import numpy as np
import orbax.checkpoint as ocp
from etils import epath

from nbs_jax.config import ConfigDict, config_from_dict, config_to_dict
from nbs_jax.errors import CheckpointError, first_line
from nbs_jax.model.scan import layout_of, relayout
from nbs_jax.storage import RunPath, run_path

CHECKPOINT_SUBDIR = "checkpoints"


class CorruptCheckpoint(CheckpointError):
    """A checkpoint's files cannot be read back (truncated, half-deleted, bad JSON)."""


class RestoreFailure(CheckpointError):
    """A checkpoint that may be good could not be restored (out of memory, no
    permission, the store unreachable, other library versions): nothing was
    moved. `cause` is one of `RESTORE_CAUSES`."""

    def __init__(self, message: str, cause: str):
        super().__init__(message)
        self.cause = cause


# What each cause means to the user, and what to do about it.
RESTORE_CAUSES = {
    "memory": "out of memory while restoring; free host or device memory, or resume on a "
    "mesh with more devices (the checkpoint restores onto any mesh)",
    "permission": "permission denied; check the credentials and the access rights to the workdir",
    "transient": "the storage did not answer after retries; rerun once it is reachable",
    "version": "it was written by other library versions",
    "unknown": "an unexpected error; if its files are damaged, move it aside by hand and rerun",
}

_MEMORY = ("out of memory", "resource_exhausted: out of memory", "oom when allocating",
           "failed to allocate", "cannot allocate memory")  # fmt: skip
_PERMISSION = ("permission denied", "permission_denied", "access denied", "forbidden",
               "unauthenticated", "unauthorized", "invalid credentials",
               "insufficient permission")  # fmt: skip
_TRANSIENT = ("unavailable", "deadline_exceeded", "deadline exceeded", "timed out", "timeout",
              "connection reset", "connection refused", "connection aborted", "temporarily",
              "try again", "too many requests", "bad gateway", "resource_exhausted")  # fmt: skip
_PERMISSION_STATUSES = {401, 403}
_TRANSIENT_STATUSES = {408, 429, 500, 502, 503, 504}
# An HTTP status, where the text shows it to be one: "HTTP response code: 503"
# (tensorstore), "HTTP Error 403", "403 GET https://..." or "500 Internal
# Server Error" opening a message (google-cloud-storage, requests), "(503)"
# (botocore), ", 401" closing one (gcsfs). A number alone may be a step or a
# size: "checkpoints/500" is no status.
_HTTP_STATUS = re.compile(
    r"\bhttp\b\D{0,24}?\b(\d{3})\b|^\w+: (\d{3}) (?:get|put|post|head|delete|[a-z ]*error)\b"
    r"|\((\d{3})\)|, (\d{3})$"
)
# Paths and URLs are left out of what is matched: a workdir or a step named
# like a cause ("/runs/timeout-sweep", "/w/checkpoints/403") says nothing.
_PATH = re.compile(r"""(?:\b[a-z][a-z0-9+.-]*://|/)[^\s'"]*""")
_DAMAGE = ("data_loss", "not_found", "not found", "no such file", "does not exist", "corrupt",
           "truncat", "unexpected end", "end of file", "eof", "failed to decode", "error decoding",
           "decode", "parse", "expecting value", "unterminated", "invalid", "incomplete checkpoint",
           "checksum", "crc", "unpickl", "missing")  # fmt: skip
_TRANSIENT_ERRNOS = {errno.EIO, errno.EAGAIN, errno.ETIMEDOUT, errno.ECONNRESET, errno.EBUSY}


def _chain(error: BaseException | None):
    seen = set()
    while error is not None and id(error) not in seen:
        seen.add(id(error))
        yield error
        error = error.__cause__ or error.__context__


def restore_failure_cause(error: BaseException) -> str:
    """Why a restore raised `error`: "corrupt" (the files are damaged),
    "memory", "permission", "transient" or "unknown". Checked in that order of
    precedence, memory first: what is not positively damage is never called
    damage, so a good checkpoint is never moved aside."""
    chain = list(_chain(error))
    texts = [_PATH.sub("<path>", f"{type(e).__name__}: {e}".lower()) for e in chain]
    statuses = {int(s) for t in texts for found in _HTTP_STATUS.findall(t) for s in found if s}

    def has(needles) -> bool:
        return any(n in t for t in texts for n in needles)

    if any(isinstance(e, MemoryError) for e in chain) or has(_MEMORY):
        return "memory"
    if any(isinstance(e, PermissionError) for e in chain) or has(_PERMISSION):
        return "permission"
    if statuses & _PERMISSION_STATUSES:
        return "permission"
    if any(isinstance(e, ConnectionError | TimeoutError) for e in chain) or any(
        isinstance(e, OSError) and e.errno in _TRANSIENT_ERRNOS for e in chain
    ):
        return "transient"
    if has(_TRANSIENT) or statuses & _TRANSIENT_STATUSES:
        return "transient"
    if any(isinstance(e, CorruptCheckpoint | FileNotFoundError | json.JSONDecodeError | EOFError)
           for e in chain) or has(_DAMAGE):  # fmt: skip
        return "corrupt"
    return "unknown"


def restore_error(what: str, error: BaseException) -> CheckpointError:
    """`what` failed with `error`: a CorruptCheckpoint if the files are damaged,
    else a RestoreFailure that names the cause (see `restore_failure_cause`)."""
    cause = restore_failure_cause(error)
    if cause == "corrupt":
        detail = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        return CorruptCheckpoint(f"{what}: {detail}")
    return RestoreFailure(f"{what}: {RESTORE_CAUSES[cause]} ({first_line(error)})", cause)


# Libraries whose file formats a checkpoint depends on (saved in its meta).
_FORMAT_PACKAGES = ("orbax-checkpoint", "tensorstore", "grain", "jax")


def library_versions() -> dict[str, str]:
    out = {}
    for name in _FORMAT_PACKAGES:
        try:
            out[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            out[name] = "absent"
    return out


def version_mismatch(saved: dict[str, str] | None) -> str | None:
    """ "orbax-checkpoint 0.11.36 (saved) vs 0.12.0 (here), ..." where the
    libraries that wrote a checkpoint differ from this process's; None if
    they agree or the checkpoint did not record them."""
    if not saved:
        return None
    here = library_versions()
    diffs = [f"{k} {saved[k]} (saved) vs {here[k]} (here)" for k in here
             if k in saved and saved[k] != here[k]]  # fmt: skip
    return ", ".join(diffs) or None


def read_meta(directory: RunPath) -> dict[str, Any] | None:
    """A step's `meta` item as a dict, or None if it does not read."""
    try:
        data = json.loads((directory / "meta" / "metadata").read_text())
    except Exception:
        return None
    return data if isinstance(data, dict) else None


def checkpoint_steps(path: str | Path) -> tuple[Path, list[int], bool]:
    """A workdir, a manager root, or a step directory -> (manager root, its
    steps newest first, whether `path` named one step)."""
    p = run_path(path)
    if not p.exists():
        raise CheckpointError(f"checkpoint path does not exist: {p}")
    if (p / CHECKPOINT_SUBDIR).is_dir():
        p = p / CHECKPOINT_SUBDIR
    if (p / "params").is_dir() and p.name.isdigit():
        return p.parent, [int(p.name)], True
    steps = sorted(int(d.name) for d in p.iterdir() if d.is_dir() and d.name.isdigit())
    steps = [s for s in steps if (p / str(s) / "params").is_dir()]
    if not steps:
        raise CheckpointError(f"no checkpoint with a 'params' item found under {p}")
    return p, steps[::-1], False


def find_checkpoint(path: str | Path) -> tuple[Path, int]:
    """A workdir, a manager root, or a step directory -> (manager root, newest step)."""
    root, steps, _ = checkpoint_steps(path)
    return root, steps[0]


def newest_restorable(path: str | Path, load: Any) -> Any:
    """`load(root, step)` of the newest step of `path` that is not corrupt
    (`CorruptCheckpoint`), warning about each newer one; an explicit step
    directory is not replaced."""
    root, steps, explicit = checkpoint_steps(path)
    skipped = []
    for step in steps:
        try:
            result = load(root, step)
        except CorruptCheckpoint as e:
            if explicit:
                raise
            skipped.append(f"{step} ({e})")
            print(f"warning: checkpoint {root / str(step)} does not restore: {e}", file=sys.stderr)
            continue
        if skipped:
            print(f"warning: using checkpoint {root / str(step)} instead", file=sys.stderr)
        return result
    raise CheckpointError(f"no checkpoint under {root} restores: " + "; ".join(skipped))


class _DropReadOnlyNotice(logging.Filter):
    """orbax's CheckpointManager logs `WARNING:absl:Given directory is read
    only=...` whenever it is opened with read_only=True, which is how we open
    checkpoints to read them; users take it for a fault. Only that record goes."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("Given directory is read only")


_READ_ONLY_NOTICE = _DropReadOnlyNotice()


def manager(root: str | Path, **options: Any) -> ocp.CheckpointManager:
    root = run_path(root)
    if not options.get("read_only"):
        return ocp.CheckpointManager(root, options=ocp.CheckpointManagerOptions(**options))
    options.update(create=False, save_interval_steps=0)
    absl_logger = logging.getLogger("absl")
    absl_logger.addFilter(_READ_ONLY_NOTICE)
    try:
        return ocp.CheckpointManager(root, options=ocp.CheckpointManagerOptions(**options))
    finally:
        absl_logger.removeFilter(_READ_ONLY_NOTICE)


def restore_items(root: Path, step: int, **items: Any) -> dict[str, Any]:
    """Restores the named items of one saved step, e.g. `params=StandardRestore()`.

    Reading needs no CheckpointManager (which would also log its read-only
    notice): a Checkpointer over the step directory restores the same items.
    """
    with ocp.Checkpointer(ocp.CompositeCheckpointHandler()) as checkpointer:
        return checkpointer.restore(root / str(step), args=ocp.args.Composite(**items))


def save_checkpoint(
    directory: str | Path,
    step: int,
    params: Any,
    config: ConfigDict,
    *,
    meta: dict | None = None,
) -> Path:
    """Writes a params-only checkpoint to `<directory>/checkpoints/<step>` (the
    converter's output, tests). Training writes the same layout with more items
    through its own manager."""
    root = run_path(directory) / CHECKPOINT_SUBDIR
    with manager(root, enable_async_checkpointing=False) as mngr:
        mngr.save(
            step,
            args=ocp.args.Composite(
                params=ocp.args.StandardSave(nn.unbox(params)),
                config=ocp.args.JsonSave(config_to_dict(config)),
                meta=ocp.args.JsonSave({"step": int(step), **(meta or {})}),
            ),
            force=True,
        )
        mngr.wait_until_finished()
    return root / str(step)


def _read_config(root: Path, step: int) -> ConfigDict:
    try:
        data = restore_items(root, step, config=ocp.args.JsonRestore())
    except Exception as e:  # orbax raises many types for a missing/corrupt item
        raise restore_error(f"cannot read the config of checkpoint {root / str(step)}", e) from e
    return config_from_dict(data["config"])


def load_config_from_checkpoint(path: str | Path) -> ConfigDict:
    """The config of the newest checkpoint of `path` that reads."""
    return newest_restorable(path, _read_config)


def check_tree_matches(expected: Any, actual: Any, what: str) -> None:
    """Raises a CheckpointError naming missing, unexpected and mis-shaped params."""
    exp = {
        jax.tree_util.keystr(k): v.shape for k, v in jax.tree_util.tree_leaves_with_path(expected)
    }
    got = {
        jax.tree_util.keystr(k): np.shape(v) for k, v in jax.tree_util.tree_leaves_with_path(actual)
    }
    missing = sorted(set(exp) - set(got))
    unexpected = sorted(set(got) - set(exp))
    shapes = sorted(k for k in set(exp) & set(got) if tuple(exp[k]) != tuple(got[k]))
    if missing or unexpected or shapes:
        lines = [f"{what} does not match the model of its config:"]
        lines += [f"  missing {k}" for k in missing[:20]]
        lines += [f"  unexpected {k}" for k in unexpected[:20]]
        lines += [f"  shape of {k}: checkpoint {got[k]} vs model {exp[k]}" for k in shapes[:20]]
        raise CheckpointError("\n".join(lines))


def saved_tree(item: str | Path) -> Any:
    """The nested metadata tree of a saved pytree item (names, shapes, dtypes),
    read without restoring any array."""
    try:
        return ocp.PyTreeCheckpointHandler().metadata(epath.Path(item)).tree
    except Exception as e:  # orbax raises many types for a missing/corrupt item
        raise CheckpointError(f"cannot read the parameter metadata of {item}: {e}") from e


def load_checkpoint(path: str | Path, config: ConfigDict | None = None) -> tuple[ConfigDict, Any]:
    """Restores (config, params) as host numpy arrays; validates them against
    the model that the (saved or given) config builds, after moving them to
    that model's layer layout (scanned or unrolled, `nbs_jax.model.scan`)."""
    from nbs_jax.model import abstract_params  # model imports config; avoid a cycle

    given = config

    def load(root: Path, step: int) -> tuple[ConfigDict, Any]:
        config = given or _read_config(root, step)
        expected = nn.unbox(abstract_params(config))
        try:
            restored = restore_items(root, step, params=ocp.args.StandardRestore())
        except Exception as e:
            raise restore_error(f"cannot restore params from {root / str(step)}", e) from e
        params = jax.tree.map(np.asarray, restored["params"])
        params = relayout(params, layout_of(params), layout_of(expected))
        check_tree_matches(expected, params, f"checkpoint {root / str(step)}")
        return config, params

    return newest_restorable(path, load)
