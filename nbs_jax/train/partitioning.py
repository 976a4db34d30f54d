"""Logical-axis rules: how the model's named axes map onto the mesh.

The model names every parameter axis ('embed', 'heads', 'head_dim', 'mlp',
'conv_in', 'conv_out', 'norm', 'layers' (the leading axis of scanned layers,
`model.scan_layers`) or None) and constrains its activations with
('batch', 'view', 'length', 'embed'), ('batch', 'length', 'heads',
'head_dim') and ('batch', 'view', 'length', 'mlp') (and, sequence-parallel,
('batch', 'view', 'length', 'heads', 'head_dim')). A rule set is an ordered tuple of
(logical axis, mesh axes) pairs; flax applies them in order and skips a rule
whose mesh axes are already taken in that array, so one 'embed' rule shards
parameters over fsdp while activations, whose 'batch' came first and took
fsdp, keep 'embed' whole. Presets (`mesh.rules`):

- "dp": data parallel. The batch is split over data and fsdp; everything
  else is replicated.
- "fsdp": ZeRO-3. As "dp", plus parameters and optimizer state split over
  fsdp along 'embed' (decoder convs along 'conv_out'); XLA all-gathers each
  weight where it is used and reduce-scatters its gradient.
- "tp": tensor (Megatron) parallel: attention heads and the MLP hidden axis
  over tensor; the batch over data and fsdp.
- "fsdp_tp": both.
- "auto" (default): the preset that uses every mesh axis larger than 1.

With `mesh.sequence > 1` every preset also maps the activations' token axis
'length' to the sequence axis (sequence parallelism, nbs_jax.model.sequence_parallel);
with `mesh.sequence == 1` the presets are unchanged. Explicit rules must then
name it themselves, e.g. `("length", "sequence")`.

Every preset keeps 'layers' replicated (and the fsdp fallback below never
picks it): a scan slices one layer per step, so stacked weights are sharded
along their own axes exactly like unrolled ones.

Explicit rules may be given instead, e.g. `mesh.rules=(("batch", ("data",
"fsdp")), ("mlp", "tensor"))`. A rule that does not divide an axis (3 heads
on tensor=2) leaves that axis replicated rather than failing, and under fsdp
a parameter that no rule shards over fsdp gets its largest divisible axis
sharded (big_vision's rule), if it has at least `mesh.fsdp_min_size` elements.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import flax.linen as nn
import jax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from nbs_jax.config import ConfigDict
from nbs_jax.errors import ConfigError
from nbs_jax.model.scan import LAYERS_AXIS
from nbs_jax.train.mesh import MESH_AXES

Rules = tuple[tuple[str, Any], ...]

_BATCH = ("batch", ("data", "fsdp"))
_FSDP = (("embed", "fsdp"), ("conv_out", "fsdp"))
_TENSOR = (("heads", "tensor"), ("mlp", "tensor"))
# The leading axis of scanned (stacked) layers: each scan step slices one
# layer out of it, which a sharded axis would turn into a gather per step.
_LAYERS = (LAYERS_AXIS, None)
# The encoder's tokens, only added when the mesh has a sequence axis > 1.
_SEQUENCE = ("length", "sequence")

PRESETS: dict[str, Rules] = {
    "dp": (_BATCH, _LAYERS),
    "fsdp": (_BATCH, *_FSDP, _LAYERS),
    "tp": (_BATCH, *_TENSOR, _LAYERS),
    "fsdp_tp": (_BATCH, *_TENSOR, *_FSDP, _LAYERS),
}


def _auto_preset(mesh: Mesh) -> str:
    fsdp, tensor = mesh.shape.get("fsdp", 1) > 1, mesh.shape.get("tensor", 1) > 1
    return {(False, False): "dp", (True, False): "fsdp", (False, True): "tp"}.get(
        (fsdp, tensor), "fsdp_tp"
    )


def _check_rules(rules: Any) -> Rules:
    out = []
    for rule in rules:
        if not (isinstance(rule, (tuple, list)) and len(rule) == 2 and isinstance(rule[0], str)):
            raise ConfigError(
                f"mesh.rules: each rule is (logical_axis, mesh_axes), got {rule!r}; "
                f"or name a preset: auto, {', '.join(PRESETS)}"
            )
        name, axes = rule
        axes = tuple(axes) if isinstance(axes, (tuple, list)) else axes
        for a in axes if isinstance(axes, tuple) else (axes,):
            if a is not None and a not in MESH_AXES:
                raise ConfigError(f"mesh.rules: '{name}' maps to unknown mesh axis {a!r}")
        out.append((name, axes))
    return tuple(out)


def logical_rules(mesh_config: ConfigDict, mesh: Mesh) -> Rules:
    """The rule set of `mesh.rules` (a preset name or explicit pairs)."""
    rules = mesh_config.rules
    sequence = mesh.shape.get("sequence", 1) > 1
    if isinstance(rules, str):
        name = _auto_preset(mesh) if rules == "auto" else rules
        if name not in PRESETS:
            raise ConfigError(
                f"mesh.rules must be 'auto', one of {sorted(PRESETS)} or rule pairs, got {rules!r}"
            )
        return (*PRESETS[name], _SEQUENCE) if sequence else PRESETS[name]
    rules = _check_rules(rules)
    if sequence and nn.logical_to_mesh_axes(("length",), rules)[0] is None:
        raise ConfigError(
            f"mesh.sequence={mesh.shape['sequence']} but mesh.rules map no activation axis to "
            "it: add ('length', 'sequence') (the encoder's tokens), or use a preset"
        )
    return rules


def _axis_size(mesh: Mesh, axes: Any) -> int:
    if axes is None:
        return 1
    names = axes if isinstance(axes, tuple) else (axes,)
    return math.prod(mesh.shape[a] for a in names)


def _used(spec: Sequence[Any]) -> set[str]:
    used = set()
    for axes in spec:
        used.update(axes if isinstance(axes, tuple) else (() if axes is None else (axes,)))
    return used


def mesh_spec(
    logical: PartitionSpec | Sequence[str | None] | None,
    shape: Sequence[int],
    mesh: Mesh,
    rules: Rules,
    fsdp_min_size: int = 0,
) -> PartitionSpec:
    """The mesh PartitionSpec of one array from its logical axes and shape."""
    names = tuple(logical or ())
    spec = list(nn.logical_to_mesh_axes(names, rules)) if logical else []
    spec += [None] * (len(shape) - len(spec))
    # Uneven shards would need padding; replicate such an axis instead.
    spec = [
        a if dim % _axis_size(mesh, a) == 0 else None for a, dim in zip(spec, shape, strict=True)
    ]
    fsdp = mesh.shape.get("fsdp", 1)
    if (
        fsdp > 1
        and "fsdp" not in _used(spec)
        and any(_uses_fsdp(axes) for _, axes in rules)
        and math.prod(shape) >= max(fsdp_min_size, 1)
    ):
        # Never the layers axis of a stack: its slices are taken one per scan step.
        free = [
            i
            for i, a in enumerate(spec)
            if a is None and shape[i] % fsdp == 0 and names[i : i + 1] != (LAYERS_AXIS,)
        ]
        if free:
            spec[max(free, key=lambda i: shape[i])] = "fsdp"
    return PartitionSpec(*spec)


def _uses_fsdp(axes: Any) -> bool:
    """Whether a rule shards parameters over fsdp (the batch rule does not count)."""
    return axes == "fsdp"


def tree_shardings(
    logical_tree: Any,
    abstract_tree: Any,
    mesh: Mesh,
    rules: Rules,
    fsdp_min_size: int = 0,
) -> Any:
    """NamedShardings for a tree of arrays (or ShapeDtypeStructs) given the
    PartitionSpecs of their logical axes, a tree of the same structure."""
    is_spec = lambda x: isinstance(x, PartitionSpec) or x is None
    return jax.tree.map(
        lambda logical, x: NamedSharding(
            mesh, mesh_spec(logical, x.shape, mesh, rules, fsdp_min_size)
        ),
        logical_tree,
        abstract_tree,
        is_leaf=is_spec,
    )


def batch_spec(rules: Rules, ndim: int = 1, leading: int = 0) -> PartitionSpec:
    """PartitionSpec of a batch array: axis `leading` is 'batch', the rest whole."""
    batch_axes = nn.logical_to_mesh_axes(("batch",), rules)[0]
    return PartitionSpec(*([None] * leading), batch_axes, *([None] * (ndim - leading - 1)))


def batch_sharding(mesh: Mesh, rules: Rules) -> NamedSharding:
    """Sharding of every batch array (B, ...): split along B, whole elsewhere."""
    return NamedSharding(mesh, batch_spec(rules))


def batch_shards(mesh: Mesh, rules: Rules) -> int:
    """Number of ways the batch axis is split."""
    return _axis_size(mesh, nn.logical_to_mesh_axes(("batch",), rules)[0])


def process_batch_slice(mesh: Mesh, rules: Rules, global_batch: int) -> tuple[int, int]:
    """(index, count): this process feeds slice `index` of the global batch cut
    into `count` equal slices, the rows its devices hold.

    `count` is the number of distinct row sets across processes, not the
    process count: with the batch split over a DCN axis (`mesh.dcn_data`,
    `mesh.dcn_fsdp`) every process holds its own rows, but when only
    `mesh.dcn_sequence` or `mesh.dcn_tensor` crosses processes they all hold
    the same rows, and must all read the same samples (count 1).
    """
    sharding = batch_sharding(mesh, rules)
    rows: dict[int, set[int]] = {}
    for device, index in sharding.devices_indices_map((global_batch,)).items():
        rows.setdefault(device.process_index, set()).update(range(global_batch)[index[0]])
    slices = sorted({frozenset(r) for r in rows.values()}, key=min)
    if sum(len(r) for r in slices) != global_batch:
        raise ConfigError(
            f"the mesh {dict(mesh.shape)} gives processes overlapping but unequal parts of "
            "the batch; put the DCN axes on data or fsdp"
        )
    return slices.index(frozenset(rows[jax.process_index()])), len(slices)
