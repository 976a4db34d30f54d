"""Sequence parallelism (nbs_jax.model.sequence_parallel) on 8 simulated CPU devices.

The tiny model at 28x42 has 1 + 4 + 2*3 = 11 tokens per view, an odd count
that 2 and 4 shards pad to 12; its layers 1 and 3 are global (22 joint
tokens), 0 and 2 local. Sharded loss and gradients equal one device's, and
the compiled program never holds a (22 x 22) joint (or an 11 x 11 per-image)
score matrix on a device, as the unsharded one does.
"""

import re

import flax.linen as nn
import jax
import numpy as np
import pytest
from helpers import TINY_MODEL, random_batch, random_params

from nbs_jax.config import load_config
from nbs_jax.errors import ConfigError
from nbs_jax.model import abstract_params, build_model, param_logical_axes, sequence_parallel
from nbs_jax.model.scan import stack_layers, unstack_layers
from nbs_jax.train import mesh as mesh_lib
from nbs_jax.train import partitioning
from nbs_jax.train.step import check_sequence_layout, make_loss_fn

# "xla" attention: its score shapes show where the tokens are split.
OVERRIDES = [*TINY_MODEL, "resolution=(28,42)", "train.batch_size=4", "model.attention=xla"]
TOKENS = 11  # per view: cls + 4 registers + 2 x 3 patches


def _config(*overrides):
    return load_config("nbs_tiny", [*OVERRIDES, *overrides])


def _loss_and_grads(config, params, devices):
    """Compiled value_and_grad of the training loss on a mesh of `devices`, and
    its result; params are laid out by the mesh rules (FSDP included)."""
    model = build_model(config)
    mesh = mesh_lib.make_mesh(config.mesh, devices)
    rules = partitioning.logical_rules(config.mesh, mesh)
    loss_fn = make_loss_fn(model, config)
    shardings = partitioning.tree_shardings(
        param_logical_axes(config, model),
        nn.unbox(abstract_params(config)),
        mesh,
        rules,
        config.mesh.fsdp_min_size,
    )
    batch = jax.device_put(random_batch(config), partitioning.batch_sharding(mesh, rules))

    def fn(params, batch):
        with nn.logical_axis_rules(rules):
            (loss, _), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch, 0)
        return loss, grads

    with jax.set_mesh(mesh):
        params = jax.device_put(params, shardings)
        compiled = jax.jit(fn).lower(params, batch).compile()
        loss, grads = compiled(params, batch)
    return compiled, float(loss), jax.device_get(grads)


def _square_scores(hlo: str, n: int) -> list[tuple[int, ...]]:
    """Float arrays of the compiled program with two axes of length n."""
    shapes = (tuple(int(d) for d in dims.split(",")) for dims in
              re.findall(r"\b(?:f32|bf16|f16)\[([\d,]+)\]", hlo))  # fmt: skip
    return [s for s in shapes if s.count(n) >= 2]


@pytest.fixture(scope="module")
def reference():
    """Loss, gradients and the compiled program on one device (no sequence axis)."""
    config = _config()
    params = random_params(config)
    compiled, loss, grads = _loss_and_grads(config, params, jax.devices()[:1])
    return params, loss, grads, compiled.as_text()


def _assert_close(loss, grads, ref_loss, ref_grads):
    """Loss to 1e-5 and every gradient leaf to 1e-4, relative. The key biases'
    gradients are zero up to rounding (a softmax ignores a shift common to a
    row's logits), so a leaf's scale is at least 1e-4 of the whole gradient's."""
    assert loss == pytest.approx(ref_loss, rel=1e-5)
    flat, ref_flat = jax.tree_util.tree_leaves_with_path(grads), jax.tree.leaves(ref_grads)
    assert len(flat) == len(ref_flat)
    floor = 1e-4 * np.sqrt(sum(np.sum(np.square(r)) for r in ref_flat))
    for (path, g), r in zip(flat, ref_flat, strict=True):
        err = np.linalg.norm(g - r) / max(np.linalg.norm(r), floor)
        assert err < 1e-4, (jax.tree_util.keystr(path), err)


@pytest.mark.parametrize(
    "overrides",
    [
        ("mesh.data=2", "mesh.sequence=4"),
        ("mesh.data=2", "mesh.fsdp=2", "mesh.sequence=2", "model.attention=blocked"),
        ("mesh.data=2", "mesh.sequence=2", "mesh.tensor=2"),
        # The kernel, forward and backward (built on first use), else its
        # "rows" fallback where there is no compiler.
        ("mesh.data=2", "mesh.sequence=4", "model.attention=fused_cpu"),
    ],
    ids=["data2_seq4", "data2_fsdp2_seq2_blocked", "data2_seq2_tensor2", "data2_seq4_fused"],
)
def test_sharded_loss_and_gradients_match_one_device(reference, overrides):
    params, ref_loss, ref_grads, ref_hlo = reference
    config = _config(*overrides)
    compiled, loss, grads = _loss_and_grads(config, params, jax.devices())
    _assert_close(loss, grads, ref_loss, ref_grads)

    # Forward and backward: no device holds the joint (or per-image) scores.
    # The unsharded program does, so this check sees them when they are there.
    hlo = compiled.as_text()
    assert _square_scores(ref_hlo, 2 * TOKENS) and _square_scores(ref_hlo, TOKENS)
    assert _square_scores(hlo, 2 * TOKENS) == []
    assert _square_scores(hlo, TOKENS) == []
    if config.model.attention == "xla" and config.mesh.tensor == 1:
        # Per device (2 pairs of the batch of 4, 2 heads), a global layer's
        # scores are (2, 2, 2*12/4 queries, 22 keys), a local one's
        # (2 pairs x 2 views, 2, 12/4 queries, 11 keys).
        assert "f32[2,2,6,22]" in hlo and "f32[4,2,3,11]" in hlo
    elif config.mesh.tensor == 2:
        # Heads split over tensor too: one of the 2 heads per device, with
        # 2*12/2 joint and 12/2 per-image queries on sequence=2.
        assert "f32[2,1,12,22]" in hlo and "f32[4,1,6,11]" in hlo


@pytest.mark.slow  # two compiles: ~47 s on the shared 2-core host, ~10 s of CPU
def test_scanned_layers_with_rope_match_one_device(reference):
    # Scanned layers (depth 4, outputs 0-3: four single-layer segments) and
    # RoPE on q, k and values, whose tables are padded with identity rows.
    _, ref_loss, ref_grads, _ = reference
    config = _config("model.rope=true", "model.rope_values=true")
    params = random_params(config)
    _, loss, grads = _loss_and_grads(config, params, jax.devices()[:1])
    sharded = _config(
        "model.rope=true",
        "model.rope_values=true",
        "model.scan_layers=true",
        "mesh.data=2",
        "mesh.fsdp=2",
        "mesh.sequence=2",
    )
    segments = build_model(sharded).encoder.segments()
    _, s_loss, s_grads = _loss_and_grads(sharded, stack_layers(params, segments), jax.devices())
    _assert_close(s_loss, unstack_layers(s_grads), loss, grads)


def test_no_sequence_axis_changes_nothing():
    # mesh.sequence=1: the presets are today's, and the model sees one shard.
    config = _config("mesh.data=2", "mesh.fsdp=2", "mesh.tensor=2")
    mesh = mesh_lib.make_mesh(config.mesh)
    rules = partitioning.logical_rules(config.mesh, mesh)
    assert rules == partitioning.PRESETS["fsdp_tp"]
    assert sequence_parallel.token_shards(mesh, rules) == 1
    with jax.set_mesh(mesh), nn.logical_axis_rules(rules):
        assert sequence_parallel.token_shards() == 1
    assert sequence_parallel.token_shards() == 1  # no mesh at all


def test_sequence_rule_joins_every_preset():
    config = _config("mesh.data=2", "mesh.fsdp=2", "mesh.sequence=2")
    mesh = mesh_lib.make_mesh(config.mesh)
    assert dict(mesh.shape) == {"data": 2, "fsdp": 2, "sequence": 2, "tensor": 1}
    rules = partitioning.logical_rules(config.mesh, mesh)
    assert rules == (*partitioning.PRESETS["fsdp"], ("length", "sequence"))
    assert sequence_parallel.token_shards(mesh, rules) == 2
    assert partitioning.batch_shards(mesh, rules) == 4  # the batch is not split over sequence
    with jax.set_mesh(mesh), nn.logical_axis_rules(rules):
        assert sequence_parallel.token_shards() == 2


def test_bad_sequence_layouts_raise_config_errors():
    # More shards than tokens: 14x14 has 1 + 4 + 1 tokens per view.
    small = _config("resolution=(14,14)", "mesh.data=1", "mesh.sequence=8")
    with pytest.raises(ConfigError, match="only 6 tokens"):
        check_sequence_layout(small, 8)
    # ... and the same error when the model is traced under such a mesh.
    mesh = mesh_lib.make_mesh(small.mesh)
    rules = partitioning.logical_rules(small.mesh, mesh)
    model = build_model(small)
    image = jax.ShapeDtypeStruct((1, 14, 14, 3), np.float32)
    with jax.set_mesh(mesh), nn.logical_axis_rules(rules):
        with pytest.raises(ConfigError, match="mesh.sequence <= 6"):
            jax.eval_shape(
                lambda p, a, b: model.apply({"params": p}, a, b), random_params(small), image, image
            )
    # An attention implementation that does not run on query shards.
    with pytest.raises(ConfigError, match="'cudnn' cannot be used with mesh.sequence > 1"):
        check_sequence_layout(_config("model.attention=cudnn"), 2)
    check_sequence_layout(_config("model.attention=cudnn"), 1)  # fine without
    # Explicit rules that leave the tokens whole on a sequence mesh.
    config = _config("mesh.data=4", "mesh.sequence=2", "mesh.rules=(('batch', 'data'),)")
    with pytest.raises(ConfigError, match=r"add \('length', 'sequence'\)"):
        partitioning.logical_rules(config.mesh, mesh_lib.make_mesh(config.mesh))
