"""Where training metrics go: stdout (a tqdm bar and one line per record),
`<workdir>/metrics.jsonl` and TensorBoard event files (`<workdir>/tensorboard`).

On an object store (`gs://`, `s3://`) both are `storage.ObjectLog`s: the
object is rewritten at most every few seconds, at every checkpoint
(`flush`), and at the end.

Only process 0 writes. A resumed run appends to the same files; records of
steps after the restored checkpoint may then appear twice, the later one
being the run that continued.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from tqdm import tqdm

from nbs_jax import storage
from nbs_jax.errors import WriteFailure

# Shown on the stdout line, in this order, when present.
# (confidence_nll and error_scale: the confidence head's, nbs_jax.losses.)
_LINE_KEYS = (
    "loss",
    "l1",
    "gm",
    "confidence_nll",
    "error_scale",
    "grad_norm",
    "lr/muon",
    "lr/adamw",
)


def _fmt(value: float) -> str:
    if value != 0 and (abs(value) < 1e-3 or abs(value) >= 1e4):
        return f"{value:.3e}"
    return f"{value:.4g}"


class MetricWriter:
    def __init__(
        self,
        workdir: str | Path,
        *,
        enabled: bool,
        total_steps: int,
        start_step: int,
        progress_bar: bool = True,
        tensorboard: bool = True,
    ):
        self.enabled = enabled
        self.total_steps = total_steps
        self._jsonl = None
        self._tb = None
        self._bar = None
        if not enabled:
            return
        workdir = storage.run_path(workdir)
        self.directory = workdir
        self._jsonl = storage.open_log(workdir / "metrics.jsonl")
        if tensorboard:
            from tensorboardX import SummaryWriter  # heavy import; only when used

            storage.register_tensorboard_stores()
            self._tb = SummaryWriter(str(workdir / "tensorboard"))
        if progress_bar:
            self._bar = tqdm(
                total=total_steps,
                initial=start_step,
                desc="train",
                unit="step",
                dynamic_ncols=True,
                disable=None,  # no bar when stdout is not a terminal (batch logs)
            )

    def write(self, step: int, scalars: Mapping[str, float]) -> None:
        """One record: a JSONL line, TensorBoard scalars and a stdout line."""
        if not self.enabled:
            return
        clean = {k: float(v) for k, v in scalars.items()}
        record = {
            "step": int(step),
            **{k: (v if math.isfinite(v) else str(v)) for k, v in clean.items()},
        }
        try:
            self._jsonl.write(json.dumps(record) + "\n")
            self._jsonl.flush()
            if self._tb is not None:
                for key, value in clean.items():
                    self._tb.add_scalar(key, value, step)
                self._tb.flush()
        except (OSError, storage.StoreError) as e:
            raise WriteFailure(
                f"{getattr(e, 'strerror', None) or e} while writing the metrics of step {step} "
                f"to {self.directory}; the checkpoints are not affected: free space and rerun "
                "the same command to resume"
            ) from e
        shown = [k for k in _LINE_KEYS if k in clean] + [
            k for k in ("samples_per_s", "step_time_s") if k in clean
        ]
        if not shown:  # e.g. an eval record
            shown = sorted(clean)
        line = f"step {step}/{self.total_steps} " + " ".join(f"{k} {_fmt(clean[k])}" for k in shown)
        self.print(line)
        if self._bar is not None and "loss" in clean:  # tqdm itself shows the ETA
            postfix = {"loss": f"{clean['loss']:.4g}"}
            if "samples_per_s" in clean:
                postfix["samples/s"] = f"{clean['samples_per_s']:.1f}"
            self._bar.set_postfix(postfix, refresh=False)

    def flush(self) -> None:
        """Writes everything so far (on an object store, now rather than later)."""
        if self._jsonl is not None:
            storage.flush_log(self._jsonl)
        if self._tb is not None:
            self._tb.flush()

    def advance(self, steps: int = 1) -> None:
        if self._bar is not None:
            self._bar.update(steps)

    def print(self, text: str) -> None:
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.write(text, file=sys.stdout)
        else:
            print(text, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        if self._tb is not None:
            self._tb.close()
        if self._jsonl is not None:
            self._jsonl.close()
        self._bar = self._tb = self._jsonl = None


def _record_kind(record: Mapping[str, Any]) -> int:
    """A step's training record (0), its eval (1), or its straggler report (2)."""
    if any(k.startswith("eval/") for k in record):
        return 1
    return 2 if "straggler_step_s" in record else 0


def read_jsonl(path: str | Path) -> list[dict]:
    """Records of a metrics.jsonl; for steps logged twice (a resumed run), the
    last of each kind (training, eval, straggler), in that order per step."""
    by_key: dict[tuple[int, int], dict] = {}
    for line in storage.run_path(path).read_text().splitlines():
        if line.strip():
            record = json.loads(line)
            by_key[(record["step"], _record_kind(record))] = record
    return [by_key[k] for k in sorted(by_key)]
