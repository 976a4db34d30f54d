"""The jitted train step (and the eval step that shares its layout).

One step: the batch is split into
`train.microbatches` microbatches whose gradients a `lax.scan` sums in fp32
(gradient accumulation), the optimizer updates the fp32 master parameters,
and the old state's buffers are donated to the new one. Mixed precision is
the model's: `model.dtype=bfloat16` computes in bf16 from fp32 parameters, so
gradients and updates stay fp32. `model.remat` rematerialises each block.

A batch is a dict of arrays with a leading batch axis: `left`, `right`
(B, H, W, 3) uint8 (or float in [0, 1]), `disparity` (B, H, W) float32 and
`valid` (B, H, W) bool; more keys (e.g. `nocc`) are allowed and ignored.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from nbs_jax import routing
from nbs_jax.config import ConfigDict
from nbs_jax.errors import ConfigError
from nbs_jax.eval.metrics import batch_metrics_jax
from nbs_jax.losses import total_loss, valid_mask
from nbs_jax.model import NBS, sequence_parallel
from nbs_jax.train import distributed, partitioning
from nbs_jax.train.state import TrainState

Batch = Mapping[str, jax.Array]
Metrics = dict[str, jax.Array]

TRAIN_KEYS = ("left", "right", "disparity", "valid")


def as_images(x: jax.Array) -> jax.Array:
    """uint8 images (cheaper to transfer) -> float32 in [0, 1]; floats pass."""
    if jnp.issubdtype(x.dtype, jnp.integer):
        return x.astype(jnp.float32) / 255.0
    return x.astype(jnp.float32)


def check_batch_layout(config: ConfigDict, batch_shards: int) -> int:
    """The microbatch size; raises ConfigError if the batch does not split."""
    batch, k = config.train.batch_size, config.train.microbatches
    if batch < 1 or k < 1:
        raise ConfigError(f"train.batch_size and train.microbatches must be >= 1, got {batch}, {k}")
    if batch % k:
        raise ConfigError(f"train.batch_size {batch} is not divisible by train.microbatches {k}")
    if (batch // k) % batch_shards:
        raise ConfigError(
            f"the microbatch of {batch // k} pairs (train.batch_size / train.microbatches) "
            f"must be divisible by the {batch_shards} batch shards of the mesh"
        )
    return batch // k


def check_sequence_layout(config: ConfigDict, token_shards: int) -> None:
    """Raises ConfigError, before anything compiles, if the tokens of a view at
    `config.resolution` cannot be split `token_shards` ways (mesh.sequence)."""
    if token_shards == 1:
        return
    m = config.model
    (h, w), p = config.resolution, m.patch_size
    tokens = 1 + m.num_registers + (h // p) * (w // p)
    sequence_parallel.check(tokens, token_shards, m.attention)


def _gt_mean(batch: Batch, signed: bool = False) -> jax.Array:
    """Mean valid ground-truth disparity: a data monitor (and a data-order fingerprint)."""
    mask = valid_mask(batch["disparity"], batch["valid"], signed)
    total = jnp.sum(jnp.where(mask, batch["disparity"], 0.0))
    return total / jnp.maximum(jnp.sum(mask), 1)


def make_loss_fn(model: NBS, config: ConfigDict) -> Callable[..., tuple[jax.Array, Metrics]]:
    """`loss_fn(params, batch, step) -> (loss, terms)`: the paper's loss, plus
    the attention auxiliary loss (`loss.attention_aux`, a from-scratch training
    aid, nbs_jax.routing) when its weight is > 0, and the confidence head's
    NLL when the model has one (`model.decoder.confidence`, nbs_jax.losses)."""
    aux = config.loss.attention_aux
    use_aux = float(aux.weight) > 0
    signed = model.config.signed  # supervise negative gt too
    with_scale = model.config.decoder_confidence
    if use_aux:
        model = routing.capturing(model)

    def loss_fn(params: Any, batch: Batch, step: jax.Array) -> tuple[jax.Array, Metrics]:
        left, right = as_images(batch["left"]), as_images(batch["right"])
        out = model.apply(
            {"params": params},
            left,
            right,
            log_scale=with_scale,
            mutable=["intermediates"] if use_aux else False,
        )
        out, state = out if use_aux else (out, None)
        pred, log_scale = out if with_scale else (out, None)
        loss, terms = total_loss(
            pred,
            batch["disparity"],
            batch["valid"],
            config.loss,
            signed=signed,
            log_scale=log_scale,
        )
        terms["gt_disparity_mean"] = _gt_mean(batch, signed)
        if use_aux:
            c = model.config
            ce = jnp.mean(jnp.stack([
                routing.attention_aux_loss(qk, batch["disparity"], batch["valid"],
                                           c.patch_size, c.prefix, aux.head)
                for qk in routing.captured_qk(state["intermediates"], c.global_layers).values()
            ]))  # fmt: skip
            weight = routing.aux_weight(aux, step)
            loss = loss + weight * ce
            terms.update(loss=loss, attention_aux=ce, attention_aux_weight=weight)
        return loss, terms

    return loss_fn


def _microbatches(batch: Batch, k: int, mesh: Mesh, rules: partitioning.Rules) -> Batch:
    """(B, ...) -> (k, B/k, ...) with microbatch j = rows j, j+k, j+2k, ...

    Taking every k-th row keeps each device's rows on that device: a
    contiguous shard of B/n rows holds B/(n k) rows of every microbatch.
    """

    def split(x):
        x = x.reshape(x.shape[0] // k, k, *x.shape[1:]).swapaxes(0, 1)
        spec = partitioning.batch_spec(rules, x.ndim, leading=1)
        return jax.lax.with_sharding_constraint(x, NamedSharding(mesh, spec))

    return {key: split(batch[key]) for key in TRAIN_KEYS}


def _grads(loss_fn, params, batch, step, k, mesh, rules, param_shardings):
    """Mean loss terms and mean gradients over k microbatches."""
    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
    if k == 1:
        (_, terms), grads = grad_fn(params, batch, step)
        return terms, grads

    def body(carry, micro):
        grad_sum, term_sum = carry
        (_, terms), grads = grad_fn(params, micro, step)
        grads = jax.tree.map(lambda g: g.astype(jnp.float32), grads)
        return (
            jax.tree.map(jnp.add, grad_sum, grads),
            jax.tree.map(jnp.add, term_sum, terms),
        ), None

    micro = _microbatches(batch, k, mesh, rules)
    # The running sum is laid out like the parameters (sharded under FSDP).
    zeros = jax.lax.with_sharding_constraint(
        jax.tree.map(lambda p: jnp.zeros(p.shape, jnp.float32), params), param_shardings
    )
    _, term_shapes = jax.eval_shape(loss_fn, params, jax.tree.map(lambda x: x[0], micro), step)
    term_zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), term_shapes)
    (grad_sum, term_sum), _ = jax.lax.scan(body, (zeros, term_zeros), micro)
    scale = 1.0 / k
    return jax.tree.map(lambda t: t * scale, term_sum), jax.tree.map(lambda g: g * scale, grad_sum)


def make_train_step(
    model: NBS,
    config: ConfigDict,
    tx: optax.GradientTransformation,
    schedules: Mapping[str, optax.Schedule],
    mesh: Mesh,
    rules: partitioning.Rules,
    shardings: TrainState,
) -> Callable[[TrainState, Batch], tuple[TrainState, Metrics]]:
    """`step(state, batch) -> (state, metrics)`, jitted, with `state` donated.

    Metrics (replicated scalars): the loss terms, `grad_norm` (before
    clipping), `update_norm`, `param_norm` (after the update), `lr/<group>`
    for every optimizer group, and `gt_disparity_mean`.
    """
    k = config.train.microbatches
    check_batch_layout(config, partitioning.batch_shards(mesh, rules))
    check_sequence_layout(config, sequence_parallel.token_shards(mesh, rules))
    loss_fn = make_loss_fn(model, config)

    def step(state: TrainState, batch: Batch) -> tuple[TrainState, Metrics]:
        with nn.logical_axis_rules(rules):
            terms, grads = _grads(
                loss_fn, state.params, batch, state.step, k, mesh, rules, shardings.params
            )
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {
            **terms,
            "grad_norm": optax.tree.norm(grads),
            "update_norm": optax.tree.norm(updates),
            "param_norm": optax.tree.norm(params),
            **{f"lr/{name}": sched(state.step) for name, sched in schedules.items()},
        }
        new_state = state.replace(step=state.step + 1, params=params, opt_state=opt_state)
        return new_state, metrics

    replicated = NamedSharding(mesh, PartitionSpec())
    jitted = jax.jit(
        step,
        in_shardings=(shardings, partitioning.batch_sharding(mesh, rules)),
        out_shardings=(shardings, replicated),
        donate_argnums=0,
    )

    started = distributed.in_step(jitted)

    def run(state: TrainState, batch: Batch) -> tuple[TrainState, Metrics]:
        with jax.set_mesh(mesh):
            return started(state, {key: batch[key] for key in TRAIN_KEYS})

    run.jitted = jitted  # for cost analysis (benchmarks) and lowering in tests
    return run


def make_eval_step(
    model: NBS,
    mesh: Mesh,
    rules: partitioning.Rules,
    param_shardings: Any,
) -> Callable[[Any, Batch], dict[str, dict[str, jax.Array]]]:
    """`eval_step(params, batch)` -> per-image metric sums of `batch_metrics_jax`,
    replicated, so every process can read them."""

    def evaluate(params, batch):
        with nn.logical_axis_rules(rules):
            pred = model.apply(
                {"params": params}, as_images(batch["left"]), as_images(batch["right"])
            )
        return batch_metrics_jax(
            pred,
            batch["disparity"],
            batch["valid"],
            batch.get("nocc"),
            signed=model.config.signed,
        )

    batch_sh = partitioning.batch_sharding(mesh, rules)
    jitted = jax.jit(
        evaluate,
        in_shardings=(param_shardings, batch_sh),
        out_shardings=NamedSharding(mesh, PartitionSpec()),
    )

    started = distributed.in_step(jitted)

    def run(params, batch):
        with jax.set_mesh(mesh):
            return started(params, batch)

    run.jitted = jitted  # for ahead-of-time compilation (nbs compile)
    return run
