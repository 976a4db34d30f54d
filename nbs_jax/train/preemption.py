"""Stopping cleanly on SIGTERM (preemption) or Ctrl-C.

One process: a signal handler sets a flag; the loop checks it after every
step, writes a checkpoint and returns. A second Ctrl-C interrupts at once.

Several processes must stop at the *same* step, or the checkpoint's
collectives would hang. There JAX's preemption service (started by
`jax.distributed.initialize`) catches SIGTERM on any host and agrees on a
step with all of them; `multihost_utils.reached_preemption_sync_point` says
when it is reached. It must be asked at every step, which the loop does.
"""

from __future__ import annotations

import signal
import threading
from types import FrameType

import jax
from jax.experimental import multihost_utils


class PreemptionWatcher:
    """`with PreemptionWatcher() as w: ... if w.reached(step): save and stop`."""

    def __init__(self) -> None:
        self.signal_name: str | None = None
        self._previous: dict[int, object] = {}
        self._collective = jax.process_count() > 1

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        del frame
        if signum == signal.SIGINT and self.signal_name is not None:
            raise KeyboardInterrupt  # a second Ctrl-C: stop now
        self.signal_name = signal.Signals(signum).name

    def __enter__(self) -> PreemptionWatcher:
        # With several processes JAX's preemption notifier owns SIGTERM, and a
        # Ctrl-C on one host could not stop the others at the same step.
        if not self._collective and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()

    def reached(self, step: int) -> bool:
        """Whether to checkpoint and stop after `step` (ask after every step)."""
        if not self._collective:
            return self.signal_name is not None
        try:
            if multihost_utils.reached_preemption_sync_point(step):
                self.signal_name = "SIGTERM"
        except RuntimeError:  # the preemption service is disabled
            return False
        return self.signal_name is not None
