"""The data iterator's state in a checkpoint, restorable on another process count.

Each process writes `data/process_<i>-of-<n>.json` (grain's own file layout,
so checkpoints written through grain's handler restore too). A process
whose own file exists restores it. When the process count has changed (a
preempted slice that comes back in another shape), there is none: the state
is remapped instead.

Remapping is exact because of how the pipeline is built
(nbs_jax.data.pipeline): step s consumes global stream positions
[s*B, (s+1)*B) whatever the process count, process p of P taking positions
p, p+P, ... of that range, and grain's state counts batches of this process's
stream, the same number on every process that trained in lockstep. So every
saved process's grain state is the same, and it is the state of every new
process too; only the process fields of our own part change. The global
batch must stay the same (TrainIterator.set_state refuses another one).
"""

from __future__ import annotations

import dataclasses
import json
import re
from typing import Any

import orbax.checkpoint as ocp

from nbs_jax.checkpoint import CorruptCheckpoint
from nbs_jax.data.pipeline import STATE_KEY
from nbs_jax.errors import CheckpointError

_FILE = re.compile(r"process_(\d+)-of-(\d+)\.json$")


def _process() -> tuple[int, int]:
    import jax

    return jax.process_index(), jax.process_count()


def remap(states: dict[int, dict[str, Any]], count: int, index: int, new_count: int) -> dict:
    """The state that data slice `index` of `new_count` resumes with, from the
    states that `count` processes saved ({process index: state})."""
    missing = sorted(set(range(count)) - set(states))
    if missing:
        raise CorruptCheckpoint(f"the data state of process(es) {missing} of {count} is missing")
    grain_states = {json.dumps(s.get("grain"), sort_keys=True) for s in states.values()}
    if len(grain_states) != 1:
        raise CheckpointError(
            f"the {count} processes saved different data positions, so the data order cannot be "
            f"remapped onto {new_count} processes; resume with {count} processes"
        )
    ours = [s.get(STATE_KEY) or {} for s in states.values()]
    first = dict(states[0])
    first[STATE_KEY] = {
        **ours[0],
        "process_index": index,
        "process_count": new_count,
        # Skipped samples are one count for the run; process 0 carries it on.
        "num_skipped": sum(int(o.get("num_skipped", 0)) for o in ours) if index == 0 else 0,
    }
    return first


class DataStateHandler(ocp.CheckpointHandler):
    """Orbax handler of a `TrainIterator`'s state (see the module doc)."""

    def save(self, directory, args: DataStateSave) -> None:
        index, count = _process()
        state = json.dumps(args.item.get_state(), indent=1)
        (directory / f"process_{index}-of-{count}.json").write_text(state)

    def restore(self, directory, args: DataStateRestore):
        iterator = args.item
        index, count = _process()
        own = directory / f"process_{index}-of-{count}.json"
        if own.exists():
            state = json.loads(own.read_text())
        else:
            saved: dict[int, dict] = {}
            counts = set()
            for path in directory.iterdir():
                match = _FILE.match(path.name)
                if match:
                    saved[int(match[1])] = json.loads(path.read_text())
                    counts.add(int(match[2]))
            if len(counts) != 1:
                raise CorruptCheckpoint(
                    f"{directory} holds no readable data state (process files: {sorted(counts)})"
                )
            # The iterator's own slice (not always the process: processes that
            # share batch rows read the same slice, partitioning.process_batch_slice).
            info = iterator.info
            state = remap(saved, counts.pop(), info["process_index"], info["process_count"])
            iterator.remapped_from = len(saved)
        iterator.set_state(state)
        if hasattr(iterator, "start_prefetch"):
            iterator.start_prefetch()
        return iterator

    def structure(self, directory) -> None:
        return None

    def metadata(self, directory) -> None:
        return None

    def finalize(self, directory) -> None:
        pass

    def close(self) -> None:
        pass


@ocp.args.register_with_handler(DataStateHandler, for_save=True)
@dataclasses.dataclass
class DataStateSave(ocp.args.CheckpointArgs):
    item: Any


@ocp.args.register_with_handler(DataStateHandler, for_restore=True)
@dataclasses.dataclass
class DataStateRestore(ocp.args.CheckpointArgs):
    item: Any
