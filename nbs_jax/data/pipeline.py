"""grain input pipelines: the training mixture and the held-out evaluation source.

Training (`build_train_iterator`), as grain `MapDataset`s over sample indices,
so that all but the last step are index arithmetic:

1. per dataset: indices 0..n-1, shuffled with the dataset's own seed and
   repeated forever (a fresh shuffle every epoch);
2. a weighted mixture of the datasets (`data.train` weights);
3. a seeded global shuffle of the mixed stream, in windows of
   `data.shuffle_window` (the stream is infinite);
4. this process's shard `[process_index::process_count]`;
5. decode + augment each sample (`_Prepare`), with a numpy Generator seeded by
   (data.seed, position in the global stream): the same sample gets the same
   augmentation whatever the process or worker count;
6. batches of train.batch_size / process_count;
7. `data.workers` grain worker processes (`mp_prefetch`), each buffering
   `data.prefetch` batches.

Batches are numpy dicts: `left`, `right` uint8 (b, H, W, 3), `disparity`
float32 (b, H, W) (0 where invalid), `valid` bool (b, H, W), at (H, W) =
`config.resolution`. `to_global_batch` assembles them into global jax Arrays.

The iterator (`TrainIterator`) is a grain `DatasetIterator`: checkpoint it
with orbax (`save_args` / `restore_args`, through nbs_jax.data.state, which
also resumes on another process count). Its state records the worker count
and the pipeline's shape (global batch, the mixture's kinds, lengths and
weights, seed, crop); restoring into a pipeline that differs in any of them
raises CheckpointError, because grain would otherwise resume silently in a
different data order. Data paths and the process count may change.

Each batch's samples are identified by `TrainIterator.last_ids`: one row
(global stream position, dataset, index in the dataset) per sample.

With `data.skip_bad`, each source is wrapped in `nbs_jax.data.SkipBad`: an
undecodable sample is replaced by another one (deterministically), logged, and
counted in `TrainIterator.num_skipped` (saved with the state).
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import grain
import numpy as np

from nbs_jax.data.augment import AugmentParams, augment, crop_margin
from nbs_jax.data.registry import open_source, split_spec
from nbs_jax.data.skip import SkipBad
from nbs_jax.data.synthetic import SyntheticStereo
from nbs_jax.errors import CheckpointError, ConfigError

log = logging.getLogger(__name__)

_AUGMENT_STREAM = 0xA06  # keeps augmentation draws apart from other uses of data.seed
STATE_KEY = "nbs_data"  # our part of the iterator state (the rest is grain's)
BATCH_KEYS = ("left", "right", "disparity", "valid")


# ---------------------------------------------------------------------------
# Config parsing.


def parse_mixture(value: Any) -> tuple[tuple[str, float], ...]:
    """`data.train` -> ((spec, weight), ...). Accepts a spec string, a dict
    {spec: weight}, or a sequence of (spec, weight) pairs or bare specs."""
    if isinstance(value, str):
        items: list[Any] = [(value, 1.0)]
    elif isinstance(value, Mapping):
        items = list(value.items())
    elif isinstance(value, Sequence):
        items = [(v, 1.0) if isinstance(v, str) else v for v in value]
    else:
        raise ConfigError(f"data.train must be specs with weights, got {value!r}")
    out = []
    for item in items:
        if not (isinstance(item, Sequence) and len(item) == 2 and isinstance(item[0], str)):
            raise ConfigError(f"data.train entry {item!r} is not a (spec, weight) pair")
        spec, weight = item
        try:
            weight = float(weight)
        except (TypeError, ValueError) as e:
            raise ConfigError(f"data.train: weight of '{spec}' is not a number: {weight!r}") from e
        if not weight > 0:
            raise ConfigError(f"data.train: weight of '{spec}' must be > 0, got {weight}")
        out.append((spec, weight))
    if not out:
        raise ConfigError("data.train is empty")
    return tuple(out)


def open_train_source(spec: str, resolution: tuple[int, int], margin: int = 0):
    """Opens a training source; a synthetic spec without h/w renders at
    `resolution` plus `margin` pixels per axis. With the augmenter's
    `crop_margin`, the crop can then be taken at scale 1: a source of exactly
    the crop's size would be upscaled in every sample (by 1/16 at 64x128),
    so training would never see the renderer's native scale that a held-out
    set at `resolution` has."""
    kind, rest = split_spec(spec)
    if kind == "synthetic":
        _, _, options = rest.partition("@")
        keys = {item.split("=")[0].strip() for item in options.split(",") if item.strip()}
        size = (resolution[0] + margin, resolution[1] + margin)
        extra = [f"{k}={v}" for k, v in zip("hw", size, strict=True) if k not in keys]
        if extra:
            rest = f"{rest}{',' if options else '@'}{','.join(extra)}"
        return SyntheticStereo.from_spec(rest)
    return open_source(spec)


def local_batch_size(global_batch: int, process_count: int) -> int:
    if global_batch <= 0 or global_batch % process_count:
        raise ConfigError(
            f"train.batch_size={global_batch} must be a positive multiple of the "
            f"process count ({process_count})"
        )
    return global_batch // process_count


# ---------------------------------------------------------------------------
# Per-sample work (runs in grain workers; must pickle).


@dataclasses.dataclass(frozen=True)
class _Tag:
    """index -> (dataset id, index): what the mixture and shuffles move around."""

    dataset: int

    def __call__(self, index: int) -> tuple[int, int]:
        return self.dataset, int(index)


@dataclasses.dataclass(frozen=True)
class _Prepare:
    """(position k in this process's stream, (dataset, index)) -> a training sample."""

    sources: tuple[Any, ...]
    crop_hw: tuple[int, int]
    params: AugmentParams
    seed: int
    process_index: int
    process_count: int

    def __call__(self, k: int, token: tuple[int, int]) -> dict[str, np.ndarray]:
        dataset, index = token
        sample = self.sources[dataset][index]
        # Seeded by the position in the *global* stream: independent of how the
        # stream is split over processes and workers.
        position = k * self.process_count + self.process_index
        rng = np.random.default_rng([self.seed, _AUGMENT_STREAM, position])
        out = augment(sample, rng, self.crop_hw, self.params)
        valid = out["valid"]
        return {
            "left": out["left"],
            "right": out["right"],
            "disparity": np.where(valid, out["disparity"], 0).astype(np.float32),
            "valid": valid,
            "skipped": np.int32(len(sample.get("meta", {}).get("skipped", ()))),
            "sample_id": np.array([position, dataset, index], np.int64),
        }


def _init_worker(worker_index: int, worker_count: int) -> None:
    """Workers are the parallelism; OpenCV's own threads would oversubscribe the cores."""
    del worker_index, worker_count
    cv2.setNumThreads(1)


def _params(config) -> AugmentParams:
    params = AugmentParams.from_config(config.data.augment)
    if not params.enabled:  # a plain random crop
        params = dataclasses.replace(
            params,
            photometric_prob=0.0,
            eraser_prob=0.0,
            spatial_prob=0.0,
            yjitter=0,
            flip_prob=0.0,
        )
    return params


# ---------------------------------------------------------------------------
# The iterator and its checkpointable state.


class TrainIterator(grain.DatasetIterator):
    """Wraps grain's iterator: drops bookkeeping fields from batches, counts
    skipped samples, and guards the state against a differently built pipeline."""

    def __init__(self, parent: grain.DatasetIterator, info: dict[str, Any]):
        super().__init__(parent)
        self.info = info
        self.num_skipped = 0
        self.last_ids: np.ndarray | None = None  # (b, 3): position, dataset, index
        self.remapped_from: int | None = None  # process count of a remapped restore

    def __next__(self) -> dict[str, np.ndarray]:
        batch = next(self._parent)
        self.last_ids = batch.pop("sample_id")
        skipped = int(batch.pop("skipped").sum())
        if skipped:
            self.num_skipped += skipped
            log.warning("data: %d bad samples replaced (%d in total)", skipped, self.num_skipped)
        return batch

    def get_state(self) -> dict[str, Any]:
        return {
            STATE_KEY: {**self.info, "num_skipped": self.num_skipped},
            "grain": self._parent.get_state(),
        }

    def set_state(self, state: dict[str, Any]) -> None:
        saved = state.get(STATE_KEY) if isinstance(state, Mapping) else None
        if saved is None or "grain" not in state:
            raise CheckpointError("the data iterator state is not from nbs_jax.data.pipeline")
        for key, now in self.info.items():
            if key in ("process_index", "process_count"):
                continue  # nbs_jax.data.state remaps a state saved on another count
            then = saved.get(key)
            if _jsonable(then) != _jsonable(now):
                raise CheckpointError(
                    f"the data iterator state was saved with {key}={then!r}, but this pipeline "
                    f"has {key}={now!r}; restoring it would silently change the data order"
                    + (f" (set data.workers={then})" if key == "workers" else "")
                )
        self._parent.set_state(state["grain"])
        self.num_skipped = int(saved.get("num_skipped", 0))

    def __str__(self) -> str:
        return f"TrainIterator({self.info})"


def _jsonable(value: Any) -> Any:
    if isinstance(value, tuple | list):
        return [_jsonable(v) for v in value]
    return value


# nbs_jax.data.state imports orbax, which grain's workers (they unpickle this
# module) need not pay for: imported where a checkpoint is made.
def save_args(iterator: TrainIterator):
    """The orbax item that saves the iterator state."""
    from nbs_jax.data.state import DataStateSave

    return DataStateSave(item=iterator)


def restore_args(iterator: TrainIterator):
    """The orbax item that restores the state into a freshly built iterator."""
    from nbs_jax.data.state import DataStateRestore

    return DataStateRestore(item=iterator)


# ---------------------------------------------------------------------------
# Builders.


def build_train_dataset(config, process_index: int = 0, process_count: int = 1):
    """The training pipeline as a grain IterDataset (before the TrainIterator wrapper)."""
    if not 0 <= process_index < process_count:
        raise ConfigError(f"process_index {process_index} not in [0, {process_count})")
    d = config.data
    mixture = parse_mixture(d.train)
    crop_hw = tuple(int(v) for v in config.resolution)
    local_batch = local_batch_size(int(config.train.batch_size), process_count)
    sources = []
    margin = crop_margin(_params(config))
    for spec, _ in mixture:
        source = open_train_source(spec, crop_hw, margin)
        if len(source) == 0:
            raise ConfigError(f"data.train: source '{spec}' is empty")
        sources.append(SkipBad(source) if d.skip_bad else source)
    if d.shuffle_window <= 0:
        raise ConfigError(f"data.shuffle_window must be positive, got {d.shuffle_window}")
    if d.workers < 0 or d.threads < 1 or d.prefetch < 1:
        raise ConfigError(
            f"need data.workers >= 0, data.threads >= 1, data.prefetch >= 1; got "
            f"{d.workers}, {d.threads}, {d.prefetch}"
        )
    seeds = np.random.SeedSequence([int(d.seed), 0x5EED]).generate_state(len(sources) + 1)

    per_source = [
        grain.MapDataset.range(len(s)).map(_Tag(i)).shuffle(seed=int(seeds[i])).repeat()
        for i, s in enumerate(sources)
    ]
    ds = grain.MapDataset.mix(per_source, [w for _, w in mixture])
    ds = grain.experimental.WindowShuffleMapDataset(
        ds, window_size=int(d.shuffle_window), seed=int(seeds[-1])
    )
    ds = ds[process_index::process_count]
    prepare = _Prepare(
        sources=tuple(sources),
        crop_hw=crop_hw,
        params=_params(config),
        seed=int(d.seed),
        process_index=process_index,
        process_count=process_count,
    )
    # Batch before leaving the MapDataset: batch k is fixed by the index plan
    # alone, and workers each build whole batches.
    ds = ds.map_with_index(prepare).batch(local_batch, drop_remainder=True)
    it = ds.to_iter_dataset(
        grain.ReadOptions(num_threads=int(d.threads), prefetch_buffer_size=int(d.prefetch))
    )
    if d.workers > 0:
        it = it.mp_prefetch(
            grain.MultiprocessingOptions(
                num_workers=int(d.workers), per_worker_buffer_size=int(d.prefetch)
            ),
            worker_init_fn=_init_worker,
        )
    info = {
        "workers": int(d.workers),
        "process_index": process_index,
        "process_count": process_count,
        "global_batch": int(config.train.batch_size),
        "crop": list(crop_hw),
        # What fixes the order: kinds, lengths and weights, not paths (data may move).
        "mixture": [
            [split_spec(spec)[0], len(src), w]
            for (spec, w), src in zip(mixture, sources, strict=True)
        ],
        "seed": int(d.seed),
        "shuffle_window": int(d.shuffle_window),
    }
    return it, info


def build_train_iterator(config, process_index: int = 0, process_count: int = 1) -> TrainIterator:
    """An endless iterator of this process's batches (see the module docstring)."""
    dataset, info = build_train_dataset(config, process_index, process_count)
    return TrainIterator(iter(dataset), info)


@dataclasses.dataclass(frozen=True)
class _Head:
    """The first `n` samples of a source."""

    source: Any
    n: int

    def __len__(self) -> int:
        return min(self.n, len(self.source))

    def __getitem__(self, index: int):
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range [0, {len(self)})")
        return self.source[index]


def build_eval_source(config):
    """The held-out evaluation source of the `eval` section: `eval.data` (a spec),
    or "" for `eval.samples` synthetic pairs at `resolution` with seed
    `eval.seed` (disjoint from the training seeds). Samples are unaugmented, at
    their own size (fit them with `nbs_jax.data.sizing`). Bad files raise:
    skipping them would bias the metrics."""
    e = config.eval
    if e.samples <= 0:
        raise ConfigError(f"eval.samples must be positive, got {e.samples}")
    if not e.data:
        h, w = (int(v) for v in config.resolution)
        return SyntheticStereo(length=int(e.samples), seed=int(e.seed), height=h, width=w)
    return _Head(open_source(e.data), int(e.samples))


def to_global_batch(
    local_batch: Mapping[str, np.ndarray],
    mesh,
    sharding=None,
    batch_axes: Sequence[str] = ("data", "fsdp"),
):
    """Process-local numpy batch -> global jax Arrays, batch dim sharded over
    `batch_axes` of `mesh` (those it has), or over `sharding` if given."""
    import jax  # not at module level: grain workers unpickle this module

    if sharding is None:
        axes = tuple(a for a in batch_axes if a in mesh.axis_names)
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(axes or None))
    return {
        k: jax.make_array_from_process_local_data(sharding, np.asarray(v))
        for k, v in local_batch.items()
    }
