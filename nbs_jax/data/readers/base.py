"""The shared shape of every dataset reader: index files at construction
(globbing only), decode one sample lazily in `__getitem__`.

A reader is a list of `Entry`s (plain strings, cheap to pickle into grain
workers) plus a `_load(entry)` that decodes one of them into a sample.
"""

from __future__ import annotations

import dataclasses
import inspect
import operator
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from nbs_jax.data.registry import parse_options
from nbs_jax.data.sample import Sample, make_sample
from nbs_jax.errors import ConfigError, DataError


@dataclasses.dataclass(frozen=True, slots=True)
class Entry:
    """The files of one sample. `extra` holds further files by role (masks, calib);
    optional ones are looked up when the sample is loaded, so that indexing a
    large set costs no stat() per optional file."""

    scene: str
    left: str
    right: str
    disparity: str
    extra: tuple[tuple[str, str], ...] = ()

    def file(self, role: str) -> str:
        """The file for `role`, whether or not it exists (for required files)."""
        return dict(self.extra)[role]

    def get(self, role: str) -> str | None:
        """The optional file for `role`, or None where the dataset does not have it."""
        path = dict(self.extra).get(role)
        return path if path is not None and os.path.exists(path) else None

    @property
    def paths(self) -> dict[str, str]:
        found = {role: path for role, path in self.extra if os.path.exists(path)}
        return {"left": self.left, "right": self.right, "disparity": self.disparity, **found}


def extras(**paths: Path | str | None) -> tuple[tuple[str, str], ...]:
    """Further files of a sample by role, as `Entry.extra`."""
    return tuple((k, str(v)) for k, v in paths.items() if v is not None)


class StereoReader:
    """Base class: subclasses set `dataset`, `layout` and implement `_index`, `_load`."""

    dataset: ClassVar[str]
    # One line that says where the files are expected, shown when none are found.
    layout: ClassVar[str]

    def __init__(self, root: str | Path):
        self.root = Path(root).expanduser()
        if not self.root.exists():
            raise DataError(f"{self.dataset}: data directory {self.root} does not exist")
        self.entries: list[Entry] = list(self._index())
        if not self.entries:
            raise DataError(
                f"{self.dataset}: no samples found under {self.root}; expected {self.layout}"
            )

    @classmethod
    def from_spec(cls, spec: str) -> StereoReader:
        """'PATH@key=value,...' -> cls(PATH, key=value, ...), with options checked."""
        path, options = parse_options(spec)
        params = inspect.signature(cls.__init__).parameters
        unknown = sorted(set(options) - set(params) - {"self", "root"})
        if unknown:
            known = [p for p in params if p not in ("self", "root")]
            raise ConfigError(
                f"{cls.dataset}: unknown option(s) {', '.join(unknown)}; "
                f"options: {', '.join(known) or 'none'}"
            )
        if not path:
            raise ConfigError(f"{cls.dataset}: data spec needs a path ({cls.dataset}:PATH)")
        return cls(path, **options)

    # -- to implement -------------------------------------------------------------------

    def _index(self) -> Iterable[Entry]:
        raise NotImplementedError

    def _load(self, entry: Entry) -> Sample:
        raise NotImplementedError

    # -- random access ------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, index: int) -> Sample:
        index = operator.index(index)
        if index < 0:
            index += len(self.entries)
        if not 0 <= index < len(self.entries):
            raise IndexError(f"{self.dataset}: index {index} out of range [0, {len(self)})")
        entry = self.entries[index]
        try:
            return self._load(entry)
        except DataError:
            raise
        except (OSError, ValueError, KeyError, IndexError) as e:
            # numpy/json/cv2 errors on a corrupt file: keep the file name in the message.
            raise DataError(f"{self.dataset}: cannot decode sample {entry.left}: {e!r}") from e

    def __repr__(self) -> str:
        return f"{type(self).__name__}(root={str(self.root)!r}, len={len(self)})"

    # -- helpers for subclasses ---------------------------------------------------------

    def _sample(
        self,
        entry: Entry,
        left: np.ndarray,
        right: np.ndarray,
        disparity: np.ndarray,
        valid: np.ndarray,
        *,
        nocc: np.ndarray | None = None,
        calib: Mapping[str, float] | None = None,
        dataset: str | None = None,
    ) -> Sample:
        return make_sample(
            left,
            right,
            disparity,
            valid,
            dataset=dataset or self.dataset,
            scene=entry.scene,
            paths=entry.paths,
            nocc=nocc,
            calib=calib,
        )

    def _relative(self, path: Path | str) -> str:
        try:
            return Path(path).relative_to(self.root).as_posix()
        except ValueError:
            return Path(path).as_posix()


def choose(name: str, value: Any, allowed: Iterable[str]) -> list[str]:
    """Option values like 'clean', 'final' or 'both'/'all' -> a checked list."""
    allowed = list(allowed)
    if isinstance(value, str):
        values = allowed if value in ("both", "all") else [v.strip() for v in value.split("+")]
    else:
        values = list(value)
    bad = [v for v in values if v not in allowed]
    if bad:
        raise ConfigError(f"option {name}={value!r}: {bad} not in {allowed} (or 'all')")
    return values


def depth_to_disparity(depth: np.ndarray, focal_times_baseline: float) -> np.ndarray:
    """disp = f * B / depth, with 0 where the depth is 0, negative or not finite."""
    depth = depth.astype(np.float32)
    ok = np.isfinite(depth) & (depth > 0)
    out = np.zeros_like(depth)
    np.divide(np.float32(focal_times_baseline), depth, out=out, where=ok)
    return out
