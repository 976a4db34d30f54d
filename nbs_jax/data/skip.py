"""`SkipBad`: one corrupt file in millions must not stop a training run.

With `data.skip_bad`, the pipeline wraps each source in `SkipBad`. A sample whose
decode raises `DataError` is replaced by another index, chosen by a fixed hash
of (index, attempt) so that the data order stays deterministic and the same in
every worker. The replacement records what it stands in for in
`meta["skipped"]`, so the main process can count skips that happened inside
grain worker processes; `num_skipped` counts them in this process.
"""

from __future__ import annotations

import collections
import logging
import operator
import random

from nbs_jax.data.sample import Sample, Source
from nbs_jax.errors import DataError

log = logging.getLogger(__name__)


class SkipBad:
    """Random-access source that substitutes samples that fail to decode."""

    def __init__(self, source: Source, max_attempts: int = 32):
        self.source = source
        self.max_attempts = max_attempts
        self.num_skipped = 0
        self.recent_errors: collections.deque[str] = collections.deque(maxlen=16)

    def __len__(self) -> int:
        return len(self.source)

    def substitute(self, index: int, attempt: int) -> int:
        """The index tried on `attempt` (>= 1) after `index` failed: fixed per (index, attempt)."""
        return random.Random(index * 1_000_003 + attempt).randrange(len(self.source))

    def __getitem__(self, index: int) -> Sample:
        index = operator.index(index)
        skipped: list[dict] = []
        candidate = index
        for attempt in range(self.max_attempts):
            if attempt:
                candidate = self.substitute(index, attempt)
            try:
                sample = self.source[candidate]
            except DataError as e:
                self.num_skipped += 1
                self.recent_errors.append(str(e))
                skipped.append({"index": candidate, "error": str(e)})
                log.warning(
                    "skipping bad sample %d (%d skipped so far): %s", candidate, self.num_skipped, e
                )
                continue
            if skipped:
                sample = dict(sample)
                sample["meta"] = {**sample["meta"], "skipped": skipped}
            return sample  # type: ignore[return-value]
        raise DataError(
            f"{self.max_attempts} samples in a row failed to decode, starting at index {index}; "
            f"the data is likely unusable. Last error: {skipped[-1]['error']}"
        )

    def __repr__(self) -> str:
        return f"SkipBad({self.source!r}, skipped={self.num_skipped})"
