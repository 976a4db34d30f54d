"""The train state, and creating it born sharded.

`jax.eval_shape` gives the state's shapes without allocating anything, the
logical axes of the params (and, through `opt_state_logical_axes`, of the
optimizer state) give each leaf's sharding, and `jax.jit(init,
out_shardings=...)` then materialises every leaf directly in its shards: no
device or host ever holds a whole unsharded copy of the model.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import flax.linen as nn
import flax.struct
import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from nbs_jax.config import ConfigDict
from nbs_jax.model import NBS, dummy_inputs, param_logical_axes
from nbs_jax.optim import opt_state_logical_axes
from nbs_jax.train import distributed, partitioning


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # int32 scalar: optimizer steps taken
    params: Any
    opt_state: Any


def _init_key(seed: int) -> jax.Array:
    # The first half of the seed's split, as since the first checkpoints, so
    # that a seed gives the same initial parameters as before.
    return jax.random.split(jax.random.key(seed))[0]


def _init_params(model: NBS, config: ConfigDict, key: jax.Array) -> Any:
    # Parameter shapes do not depend on the input size (the PE grid is fixed),
    # so the smallest legal input keeps tracing cheap; jit drops the forward anyway.
    p = model.config.patch_size
    left, right = dummy_inputs(config, resolution=(p, p))
    return nn.unbox(model.init(key, left, right)["params"])


def state_shardings(
    model: NBS,
    config: ConfigDict,
    tx: optax.GradientTransformation,
    mesh: Mesh,
    rules: partitioning.Rules,
) -> tuple[TrainState, TrainState]:
    """(abstract state of ShapeDtypeStructs, state of NamedShardings)."""
    logical = param_logical_axes(config, model)

    def init(key):
        params = _init_params(model, config, key)
        return TrainState(jnp.zeros((), jnp.int32), params, tx.init(params))

    abstract = jax.eval_shape(lambda: init(_init_key(0)))
    min_size = config.mesh.fsdp_min_size
    replicated = NamedSharding(mesh, PartitionSpec())
    shardings = TrainState(
        step=replicated,
        params=partitioning.tree_shardings(logical, abstract.params, mesh, rules, min_size),
        opt_state=partitioning.tree_shardings(
            opt_state_logical_axes(abstract.opt_state, logical),
            abstract.opt_state,
            mesh,
            rules,
            min_size,
        ),
    )
    return abstract, shardings


def with_shardings(abstract: Any, shardings: Any) -> Any:
    """ShapeDtypeStructs carrying their target sharding (orbax restore targets)."""
    return jax.tree.map(
        lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), abstract, shardings
    )


def create_train_state(
    model: NBS,
    config: ConfigDict,
    tx: optax.GradientTransformation,
    shardings: TrainState,
    merge: Callable[[Any, Any], Any] | None = None,
    loaded: Any = None,
) -> TrainState:
    """A fresh state, born sharded. `merge(params, loaded)` (init_from) replaces
    parts of the fresh parameters with `loaded` ones before the optimizer state
    is initialised, inside the same jitted computation."""

    def init(key, loaded):
        params = _init_params(model, config, key)
        if merge is not None:
            params = merge(params, loaded)
        return TrainState(jnp.zeros((), jnp.int32), params, tx.init(params))

    init = jax.jit(init, out_shardings=shardings)
    return distributed.in_step(init)(_init_key(config.seed), loaded)
