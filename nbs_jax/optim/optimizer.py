"""The training optimizer: Muon for block matrices, AdamW for the rest.

    clip by global norm
    -> partition by path: Muon direction | Adam direction
    -> + wd * W on kernels (decoupled weight decay)
    -> * lr(step)  (linear warmup, then cosine to a floor)
    -> * per-parameter LR multiplier (per-group LRs, e.g. encoder x0.1)

Muon's Moonshot scaling gives its updates AdamW's RMS, so both groups share
the learning rate and weight decay (the paper's "Muon-AdamW"). Decay and LR
are applied after the partition, once for the whole tree, so the multipliers
scale decay with the LR, as PyTorch parameter groups do, and the optimizer
state has the same structure whatever the multipliers are: a stage that
changes them can restore the previous stage's state.

Every state leaf is either a scalar step count or shaped like its parameter,
so the state can be sharded like the params (`opt_state_logical_axes`).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from nbs_jax.config import ConfigDict
from nbs_jax.errors import ConfigError
from nbs_jax.optim import labels as labels_lib
from nbs_jax.optim.muon import SCALE_RULES, scale_by_muon

OPTIMIZERS = ("muon_adamw", "adamw")
NS_DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


def warmup_cosine(
    peak_lr: float, warmup_steps: int, total_steps: int, end_lr_ratio: float = 0.0
) -> optax.Schedule:
    """0 -> peak linearly over `warmup_steps`, then cosine to peak * end_lr_ratio
    at `total_steps` (counted from step 0, warmup included), constant after."""
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=peak_lr,
        warmup_steps=warmup_steps,
        decay_steps=total_steps,
        end_value=peak_lr * end_lr_ratio,
    )


def scale_by_tree(factors: Any) -> optax.GradientTransformation:
    """Multiplies each update by a static per-leaf factor."""

    def update_fn(updates, state, params=None):
        del params
        return jax.tree.map(lambda u, f: u * jnp.asarray(f, u.dtype), updates, factors), state

    return optax.GradientTransformation(optax.init_empty_state, update_fn)


def resolve_ns_dtype(name: str) -> jnp.dtype:
    """'auto' is bf16 on accelerators (the usual Muon setting: NS is matmuls
    and tolerates bf16) and float32 on CPU, where bf16 matmuls are slow."""
    if name == "auto":
        return jnp.float32 if jax.default_backend() == "cpu" else jnp.bfloat16
    if name not in NS_DTYPES:
        raise ConfigError(
            f"optim.muon.ns_dtype must be 'auto' or one of {sorted(NS_DTYPES)}, got {name!r}"
        )
    return NS_DTYPES[name]


def _check(o: ConfigDict) -> None:
    if o.optimizer not in OPTIMIZERS:
        raise ConfigError(f"optim.optimizer must be one of {OPTIMIZERS}, got {o.optimizer!r}")
    if o.muon.scale_rule not in SCALE_RULES:
        raise ConfigError(
            f"optim.muon.scale_rule must be one of {SCALE_RULES}, got {o.muon.scale_rule!r}"
        )
    checks = (
        ("peak_lr", o.peak_lr > 0, "> 0"),
        ("total_steps", o.total_steps > 0, "> 0"),
        ("warmup_steps", 0 <= o.warmup_steps < o.total_steps, "in [0, optim.total_steps)"),
        ("end_lr_ratio", 0 <= o.end_lr_ratio <= 1, "in [0, 1]"),
        ("weight_decay", o.weight_decay >= 0, ">= 0"),
        ("muon.beta", 0 <= o.muon.beta < 1, "in [0, 1)"),
        ("muon.ns_steps", o.muon.ns_steps >= 1, ">= 1"),
        ("muon.lr_scale", o.muon.lr_scale >= 0, ">= 0"),
        ("adamw.b1", 0 <= o.adamw.b1 < 1, "in [0, 1)"),
        ("adamw.b2", 0 <= o.adamw.b2 < 1, "in [0, 1)"),
        ("adamw.eps", o.adamw.eps > 0, "> 0"),
    )
    for key, ok, want in checks:
        if not ok:
            value = o
            for part in key.split("."):
                value = value[part]
            raise ConfigError(f"optim.{key} must be {want}, got {value!r}")


def _multiplier_rules(o: ConfigDict) -> tuple[tuple[str, float], ...]:
    rules = []
    for item in o.lr_multipliers:
        if not (isinstance(item, (tuple, list)) and len(item) == 2 and isinstance(item[0], str)):
            raise ConfigError(
                "optim.lr_multipliers must be ((path_prefix, multiplier), ...), e.g. "
                f"(('encoder', 0.1),); got entry {item!r}"
            )
        prefix, mult = item[0].strip("/"), item[1]
        if not isinstance(mult, (int, float)) or isinstance(mult, bool) or mult < 0:
            raise ConfigError(
                f"optim.lr_multipliers: multiplier of '{prefix}' must be >= 0, got {mult!r}"
            )
        rules.append((prefix, float(mult)))
    return tuple(rules)


def _lr_groups(params: Any, param_labels: Any, o: ConfigDict) -> tuple[Any, Any]:
    """Per-leaf (group name, LR factor). A leaf's factor is its label's scale
    (optim.muon.lr_scale for Muon) times the multiplier of the longest matching
    prefix; its group is 'label' or 'label/prefix'."""
    rules = _multiplier_rules(o)
    paths = jax.tree.leaves(labels_lib.map_with_path_str(lambda p, _: p, params))
    for prefix, _ in rules:
        if not any(labels_lib.has_prefix(p, prefix) for p in paths):
            tops = sorted({p.split("/")[0] for p in paths})
            raise ConfigError(
                f"optim.lr_multipliers: prefix '{prefix}' matches no parameter "
                f"(top-level names: {', '.join(tops)})"
            )
    label_scale = {labels_lib.MUON: o.muon.lr_scale, labels_lib.ADAMW: 1.0}

    def group(path: str, label: str) -> tuple[str, float]:
        matches = [r for r in rules if labels_lib.has_prefix(path, r[0])]
        if not matches:
            return label, label_scale[label]
        prefix, mult = max(matches, key=lambda r: len(r[0]))
        return f"{label}/{prefix}", label_scale[label] * mult

    pairs = jax.tree_util.tree_map_with_path(
        lambda p, label: group(labels_lib.path_str(p), label), param_labels
    )
    is_pair = lambda x: isinstance(x, tuple)
    return (
        jax.tree.map(lambda g: g[0], pairs, is_leaf=is_pair),
        jax.tree.map(lambda g: g[1], pairs, is_leaf=is_pair),
    )


def _scaled(schedule: optax.Schedule, factor: float) -> optax.Schedule:
    return lambda step: factor * schedule(step)


def build_optimizer(
    config: ConfigDict, params: Any
) -> tuple[optax.GradientTransformation, dict[str, optax.Schedule]]:
    """The optimizer of `config.optim` for `params` (arrays, ShapeDtypeStructs or
    flax-boxed), and the LR schedule of each parameter group by name ('muon',
    'adamw', 'muon/encoder', ...), for logging."""
    o = config.optim
    _check(o)
    params = nn.unbox(params)
    schedule = warmup_cosine(o.peak_lr, o.warmup_steps, o.total_steps, o.end_lr_ratio)

    if o.optimizer == "muon_adamw":
        specs = labels_lib.matrix_specs(params, o.muon_on_convs)
        param_labels = labels_lib.param_labels(params, o.muon_on_convs)
        direction = optax.partition(
            {
                labels_lib.MUON: scale_by_muon(
                    specs,
                    beta=o.muon.beta,
                    nesterov=o.muon.nesterov,
                    ns_steps=o.muon.ns_steps,
                    ns_dtype=resolve_ns_dtype(o.muon.ns_dtype),
                    scale_rule=o.muon.scale_rule,
                    rms_coeff=o.muon.rms_coeff,
                    bias_correction=o.muon.bias_correction,
                    distributed=o.muon.distributed,
                ),
                labels_lib.ADAMW: optax.scale_by_adam(o.adamw.b1, o.adamw.b2, o.adamw.eps),
            },
            param_labels,
        )
    else:
        param_labels = jax.tree.map(lambda _: labels_lib.ADAMW, params)
        direction = optax.scale_by_adam(o.adamw.b1, o.adamw.b2, o.adamw.eps)

    group_names, factors = _lr_groups(params, param_labels, o)
    # Disabled parts stay in the chain as stateless identities, so that the state
    # layout does not depend on clipping or multipliers (stages can swap them).
    clip = optax.clip_by_global_norm(o.clip_norm) if o.clip_norm > 0 else optax.identity()
    tx = optax.chain(
        clip,
        direction,
        optax.add_decayed_weights(o.weight_decay, labels_lib.decay_mask(params)),
        optax.scale_by_learning_rate(schedule),
        scale_by_tree(factors),
    )

    name_factor = dict(zip(jax.tree.leaves(group_names), jax.tree.leaves(factors), strict=True))
    schedules = {name: _scaled(schedule, f) for name, f in sorted(name_factor.items())}
    return tx, schedules


def opt_state_logical_axes(opt_state_shapes: Any, param_logical_axes: Any) -> Any:
    """Logical axes for every optimizer-state leaf, from those of the params.

    A state leaf whose key path ends with a parameter's path and which has
    that parameter's rank (momenta, Adam moments) gets the parameter's axes;
    anything else (step counts) is replicated, `PartitionSpec()`. Use it as

        shapes = jax.eval_shape(opt.init, params)
        axes = opt_state_logical_axes(shapes, nn.get_partition_spec(boxed_params))
        shardings = nn.logical_to_mesh_sharding(axes, mesh, rules)
    """
    is_axes = lambda x: isinstance(x, jax.sharding.PartitionSpec)
    by_path = {
        tuple(path): axes
        for path, axes in jax.tree_util.tree_flatten_with_path(param_logical_axes, is_leaf=is_axes)[
            0
        ]
    }
    longest = max((len(p) for p in by_path), default=0)

    def axes_of(path, leaf):
        path = tuple(path)
        for n in range(min(longest, len(path)), 0, -1):
            axes = by_path.get(path[-n:])
            if axes is not None and len(axes) == len(leaf.shape):
                return axes
        return jax.sharding.PartitionSpec()

    return jax.tree_util.tree_map_with_path(axes_of, opt_state_shapes)
