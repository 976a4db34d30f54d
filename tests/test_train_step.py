"""The sharded train step equals the single-device one (8 simulated CPU devices).

Adam's first update is lr * g / (|g| + eps), i.e. about lr * sign(g) where |g|
is far above eps: a gradient entry that is zero up to rounding may flip sign
between two reduction orders and move its parameter by 2 lr. `adamw.eps=1e-3`
keeps the update a smooth function of the gradient, so parameters can be
compared tightly; everything else is the training default (Muon-AdamW,
clipping, weight decay, the loss).
"""

import jax
import numpy as np
import pytest
from helpers import TINY_MODEL, random_batch
from jax.sharding import PartitionSpec as P

from nbs_jax.config import load_config
from nbs_jax.errors import ConfigError
from nbs_jax.model import abstract_params, build_model, sequence_parallel
from nbs_jax.model.scan import stack_layers, unstack_layers
from nbs_jax.optim import build_optimizer
from nbs_jax.train import mesh as mesh_lib
from nbs_jax.train import partitioning
from nbs_jax.train.state import create_train_state, state_shardings
from nbs_jax.train.step import check_batch_layout, make_train_step

OVERRIDES = [
    *TINY_MODEL,
    "resolution=(28,42)",
    "train.batch_size=16",
    "optim.warmup_steps=0",
    "optim.total_steps=10",
    "optim.adamw.eps=1e-3",
]


class Setup:
    def __init__(self, overrides, devices):
        self.config = load_config("nbs_tiny", [*OVERRIDES, *overrides])
        self.mesh = mesh_lib.make_mesh(self.config.mesh, devices)
        self.rules = partitioning.logical_rules(self.config.mesh, self.mesh)
        self.model = build_model(self.config)
        self.tx, self.schedules = build_optimizer(
            self.config, abstract_params(self.config, self.model)
        )
        _, self.shardings = state_shardings(self.model, self.config, self.tx, self.mesh, self.rules)

    def step_fn(self):
        return make_train_step(
            self.model, self.config, self.tx, self.schedules, self.mesh, self.rules, self.shardings
        )


@pytest.fixture(scope="module")
def reference():
    """Initial state and one step on a single device."""
    setup = Setup([], jax.devices()[:1])
    state = create_train_state(setup.model, setup.config, setup.tx, setup.shardings)
    initial = jax.device_get(state)
    new_state, metrics = setup.step_fn()(state, random_batch(setup.config))
    return initial, jax.device_get(new_state.params), jax.device_get(metrics)


def _max_abs_diff(a, b):
    return max(jax.tree.leaves(jax.tree.map(lambda x, y: float(np.max(np.abs(x - y))), a, b)))


def _assert_same_step(reference, new_params, metrics):
    _, ref_params, ref_metrics = reference
    np.testing.assert_allclose(metrics["loss"], ref_metrics["loss"], rtol=1e-6)
    for key in ("l1", "gm", "grad_norm", "update_norm", "param_norm", "lr/muon", "lr/adamw"):
        np.testing.assert_allclose(metrics[key], ref_metrics[key], rtol=2e-5, err_msg=key)
    assert _max_abs_diff(new_params, ref_params) < 1e-6


@pytest.mark.slow
def test_fsdp_tensor_mesh_matches_one_device(reference):
    setup = Setup(["mesh.data=2", "mesh.fsdp=2", "mesh.tensor=2"], jax.devices())
    state = create_train_state(setup.model, setup.config, setup.tx, setup.shardings)
    # Born sharded: each leaf already has its mesh layout, and the same values.
    query = state.params["encoder"]["block_00"]["attn"]["query"]["kernel"]
    assert query.sharding.spec == P("fsdp", "tensor", None)
    assert query.addressable_shards[0].data.shape == (
        query.shape[0] // 2,
        query.shape[1] // 2,
        query.shape[2],
    )
    assert _max_abs_diff(jax.device_get(state.params), reference[0].params) == 0.0
    new_state, metrics = setup.step_fn()(state, random_batch(setup.config))
    assert new_state.params["encoder"]["block_00"]["attn"]["query"]["kernel"].sharding.spec == P(
        "fsdp", "tensor", None
    )
    assert int(new_state.step) == 1
    _assert_same_step(reference, jax.device_get(new_state.params), jax.device_get(metrics))


@pytest.mark.slow
def test_data_parallel_with_gradient_accumulation_matches_one_device(reference):
    # 8-way data parallel, and the batch of 16 taken as 2 microbatches of 8.
    setup = Setup(["train.microbatches=2"], jax.devices())
    assert dict(setup.mesh.shape) == {"data": 8, "fsdp": 1, "sequence": 1, "tensor": 1}
    state = jax.device_put(reference[0], setup.shardings)
    new_state, metrics = setup.step_fn()(state, random_batch(setup.config))
    _assert_same_step(reference, jax.device_get(new_state.params), jax.device_get(metrics))


@pytest.mark.slow
def test_sequence_parallel_step_matches_one_device(reference):
    # Tokens split 4 ways (11 per view, padded to 12), the batch 2 ways;
    # tests/test_sequence_parallel.py checks more meshes, scan and RoPE.
    setup = Setup(["mesh.data=2", "mesh.sequence=4"], jax.devices())
    assert sequence_parallel.token_shards(setup.mesh, setup.rules) == 4
    state = jax.device_put(reference[0], setup.shardings)
    new_state, metrics = setup.step_fn()(state, random_batch(setup.config))
    _assert_same_step(reference, jax.device_get(new_state.params), jax.device_get(metrics))


def test_scanned_layers_step_matches_unrolled():
    # Depth 8, outputs (1, 2, 3, 7): scans of period 1 and 2. The scanned step
    # runs on a data x fsdp x tensor mesh, the unrolled one on one device.
    deep = ["model.depth=8", "model.decoder.layers=(1,2,3,7)"]
    unrolled = Setup(deep, jax.devices()[:1])
    scanned = Setup(
        [*deep, "model.scan_layers=true", "mesh.data=2", "mesh.fsdp=2", "mesh.tensor=2"],
        jax.devices(),
    )
    state = create_train_state(unrolled.model, unrolled.config, unrolled.tx, unrolled.shardings)
    host = jax.device_get(state)
    segments = scanned.model.encoder.segments()
    stacked = host.replace(
        params=stack_layers(host.params, segments),
        opt_state=stack_layers(host.opt_state, segments),
    )
    stacked = jax.device_put(stacked, scanned.shardings)

    batch = random_batch(unrolled.config)
    new_u, metrics_u = unrolled.step_fn()(state, batch)
    new_s, metrics_s = scanned.step_fn()(stacked, batch)
    reference = (None, jax.device_get(new_u.params), jax.device_get(metrics_u))
    _assert_same_step(
        reference, unstack_layers(jax.device_get(new_s.params)), jax.device_get(metrics_s)
    )
    opt_u, opt_s = jax.device_get(new_u.opt_state), unstack_layers(jax.device_get(new_s.opt_state))
    assert _max_abs_diff(opt_s, opt_u) < 1e-6


def test_batch_layout_is_checked():
    config = load_config("nbs_tiny", ["train.batch_size=12", "train.microbatches=2"])
    assert check_batch_layout(config, batch_shards=2) == 6
    with pytest.raises(ConfigError, match="divisible by the 4 batch shards"):
        check_batch_layout(config, batch_shards=4)
    config = load_config("nbs_tiny", ["train.batch_size=12", "train.microbatches=5"])
    with pytest.raises(ConfigError, match="not divisible by train.microbatches"):
        check_batch_layout(config, batch_shards=1)
