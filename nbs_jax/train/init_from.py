"""Starting a run from another checkpoint: how training moves between stages.

    init_from.checkpoint  a workdir, checkpoint root or step dir ("" = random init)
    init_from.parts       parameter path prefixes such as ("encoder",); () or "all" = all
    init_from.pos_embed   "resample" a grid of another size, or "exact" (refuse)

Stage 1 takes the encoder of a converted DINOv2 checkpoint (`nbs convert
dinov2` writes `{"encoder": ...}`), stage 2 takes a whole stage-1 model and
resamples its 148x148 PE grid to 296x296, stage 3 takes a whole stage-1 model
as is. Parameters outside `parts` keep their fresh initialisation, and the
optimizer state always starts fresh (a new stage has a new schedule).

The selected parameters are restored straight into the shardings of the new
run (orbax partial restore), then merged into the fresh parameters inside the
jitted init: no host holds the whole model. Resampling is the antialiased
bicubic of `nbs_jax.model.pos_embed` (`resample_grid`, which `upsample_grid` wraps),
done on the device arrays. A checkpoint of the other layer layout (scanned
or unrolled, `model.scan_layers`) is matched and restored in its own layout,
and its layers are stacked or unstacked in that same jitted init.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import flax.traverse_util as traverse_util
import jax
import orbax.checkpoint as ocp
from jax.sharding import NamedSharding

from nbs_jax.checkpoint import find_checkpoint, saved_tree
from nbs_jax.config import ConfigDict
from nbs_jax.errors import CheckpointError, ConfigError
from nbs_jax.model.pos_embed import resample_grid
from nbs_jax.model.scan import Layout, LayoutError, layout_of, relayout

POS_EMBED = "encoder/pos_embed"
POS_EMBED_MODES = ("resample", "exact")


@dataclasses.dataclass(frozen=True)
class InitSource:
    """What `load` restored: the checkpoint step and its selected parameters."""

    path: Path
    step: int
    loaded: dict[str, jax.Array]  # flat: 'encoder/block_00/attn/query/kernel' -> array
    resampled: tuple[str, ...]  # paths whose grid is resampled in `merge`
    # (checkpoint's, model's) layer layout, nbs_jax.model.scan; `merge` converts.
    layouts: tuple[Layout, Layout] = (None, None)

    def describe(self) -> str:
        tops = sorted({p.split("/")[0] for p in self.loaded})
        text = f"init_from {self.path} (step {self.step}): "
        text += f"{len(self.loaded)} arrays of {', '.join(tops)}"
        if self.resampled:
            shape = self.loaded[self.resampled[0]].shape
            text += f"; {self.resampled[0]} resampled from {shape[0]}x{shape[1]}"
        if self.layouts[0] != self.layouts[1]:
            src, dst = (_layout_name(x) for x in self.layouts)
            text += f"; layers moved from the {src} to the {dst} layout"
        return text


def _layout_name(layout: Layout) -> str:
    return "unrolled" if layout is None else "scanned"


def _flat(tree: Any) -> dict[str, Any]:
    return traverse_util.flatten_dict(tree, sep="/")


def _prefixes(parts: Any) -> tuple[str, ...] | None:
    """None for all parameters, else the prefixes (whole path components)."""
    if isinstance(parts, str):
        parts = () if parts == "all" else (parts,)
    if not parts:
        return None
    prefixes = tuple(str(p).strip("/") for p in parts)
    if any(not p for p in prefixes):
        raise ConfigError(f"init_from.parts must be path prefixes (or () for all), got {parts!r}")
    return prefixes


def _matches(path: str, prefixes: tuple[str, ...] | None) -> bool:
    if prefixes is None:
        return True
    return any(path == p or path.startswith(p + "/") for p in prefixes)


def _listing(title: str, items: list[str], limit: int = 12) -> list[str]:
    if not items:
        return []
    more = f" (and {len(items) - limit} more)" if len(items) > limit else ""
    return [f"  {title}{more}:", *(f"    {i}" for i in items[:limit])]


def load(config: ConfigDict, abstract_params: Any, param_shardings: Any) -> InitSource | None:
    """Restores `init_from`'s parameters into the new run's shardings, or None
    without `init_from.checkpoint`. Raises CheckpointError naming missing or
    mis-shaped parameters, ConfigError for bad options."""
    c = config.init_from
    if not c.checkpoint:
        return None
    if c.pos_embed not in POS_EMBED_MODES:
        raise ConfigError(
            f"init_from.pos_embed must be one of {POS_EMBED_MODES}, got {c.pos_embed!r}"
        )
    prefixes = _prefixes(c.parts)
    root, step = find_checkpoint(c.checkpoint)
    item = root / str(step) / "params"
    saved_nested = saved_tree(item)
    saved = _flat(saved_nested)

    # Matched and restored in the checkpoint's layer layout; `merge` moves the
    # loaded arrays to the model's inside the jitted init.
    saved_layout, run_layout = layout_of(saved_nested), layout_of(abstract_params)
    try:
        target = _flat(relayout(abstract_params, run_layout, saved_layout))
        shardings = _flat(relayout(param_shardings, run_layout, saved_layout))
    except LayoutError as e:
        raise CheckpointError(
            f"init_from {item}: the model's layers cannot take the checkpoint's layout ({e}); "
            "was it saved by a model of another depth or decoder layers?"
        ) from e
    if prefixes is not None:
        for p in prefixes:
            if not any(_matches(path, (p,)) for path in target):
                tops = sorted({path.split("/")[0] for path in target})
                raise ConfigError(
                    f"init_from.parts: '{p}' matches no parameter (top level: {', '.join(tops)})"
                )
    wanted = [path for path in target if _matches(path, prefixes)]
    missing = [path for path in wanted if path not in saved]
    unexpected = [p for p in saved if _matches(p, prefixes) and p not in target]
    shapes, resampled = [], []
    for path in wanted:
        if path not in saved:
            continue
        have, want = tuple(saved[path].shape), tuple(target[path].shape)
        if have == want:
            continue
        grid_change = path == POS_EMBED and len(have) == 3 and have[2] == want[2]
        if grid_change and c.pos_embed == "resample":
            resampled.append(path)
        else:
            shapes.append(f"{path}: checkpoint {have} vs model {want}")
    if missing or unexpected or shapes:
        hint = ""
        if missing and prefixes is None:
            hint = " (set init_from.parts to the prefixes it has, e.g. ('encoder',))"
        lines = [f"init_from {root / str(step)} does not fit this model{hint}:"]
        lines += _listing("missing from the checkpoint", missing)
        lines += _listing("in the checkpoint, not in the model", unexpected)
        lines += _listing("shapes", shapes)
        if any(s.startswith(POS_EMBED) for s in shapes) and c.pos_embed == "exact":
            lines.append("  (init_from.pos_embed='resample' resamples the PE grid)")
        raise CheckpointError("\n".join(lines))

    layouts = (saved_layout, run_layout)
    if saved_layout != run_layout:
        try:  # a layout change moves whole stacks: parts must not split one
            chosen = traverse_util.unflatten_dict({p: target[p] for p in wanted}, sep="/")
            relayout(chosen, saved_layout, run_layout)
        except LayoutError as e:
            names = [_layout_name(x) for x in layouts]
            raise CheckpointError(
                f"init_from.parts {c.parts!r} select only some of the encoder's layers, which "
                f"cannot move from the checkpoint's {names[0]} layout to the model's "
                f"{names[1]} one ({e}); select the whole encoder, e.g. ('encoder',)"
            ) from e

    restore_target = {
        path: jax.ShapeDtypeStruct(
            tuple(saved[path].shape),
            target[path].dtype,
            sharding=_sharding(shardings[path], saved[path].shape),
        )
        for path in wanted
    }
    nested = traverse_util.unflatten_dict(restore_target, sep="/")
    try:
        restored = ocp.PyTreeCheckpointer().restore(
            item,
            args=ocp.args.PyTreeRestore(
                item=nested,
                restore_args=ocp.checkpoint_utils.construct_restore_args(nested),
                partial_restore=True,
            ),
        )
    except Exception as e:
        raise CheckpointError(f"cannot restore parameters from {item}: {e}") from e
    return InitSource(root, step, _flat(restored), tuple(resampled), layouts)


def _sharding(target: NamedSharding, shape: tuple[int, ...]) -> NamedSharding:
    """The target's sharding, if it also divides the saved shape (a resampled grid)."""
    spec = list(target.spec) + [None] * (len(shape) - len(target.spec))
    mesh = target.mesh
    for i, axes in enumerate(spec):
        names = axes if isinstance(axes, tuple) else (() if axes is None else (axes,))
        size = 1
        for a in names:
            size *= mesh.shape[a]
        if shape[i] % size:
            spec[i] = None
    return NamedSharding(mesh, jax.sharding.PartitionSpec(*spec))


def merge_fn(source: InitSource) -> Callable[[Any, dict[str, jax.Array]], Any]:
    """`merge(fresh_params, loaded) -> params` (jit-able) for `source`."""

    def merge(params: Any, loaded: dict[str, jax.Array]) -> Any:
        flat = _flat(params)
        nested = traverse_util.unflatten_dict(loaded, sep="/")
        for path, value in _flat(relayout(nested, *source.layouts)).items():
            if path in source.resampled:
                h, w = flat[path].shape[:2]
                value = resample_grid(value, (h, w))
            flat[path] = value.astype(flat[path].dtype)
        return traverse_util.unflatten_dict(flat, sep="/")

    return merge
