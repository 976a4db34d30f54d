"""Mesh construction and logical-axis rules (no model compilation)."""

from types import SimpleNamespace

import flax.linen as nn
import jax
import numpy as np
import pytest
from helpers import TINY_MODEL
from jax.sharding import PartitionSpec as P

from nbs_jax.config import config_from_dict, config_to_dict, load_config
from nbs_jax.errors import ConfigError
from nbs_jax.model import abstract_params, build_model, param_logical_axes
from nbs_jax.optim import build_optimizer
from nbs_jax.optim.labels import path_str
from nbs_jax.train import mesh as mesh_lib
from nbs_jax.train import partitioning
from nbs_jax.train.state import state_shardings


def _config(*overrides):
    return load_config("nbs_tiny", [*TINY_MODEL, *overrides])


def _fake_devices(n, per_process, **attrs):
    return [
        SimpleNamespace(
            id=i, process_index=i // per_process, platform="cpu", device_kind="cpu", **attrs
        )
        for i in range(n)
    ]


def test_mesh_sizes_fill_the_rest():
    shape = dict(mesh_lib.make_mesh(_config().mesh).shape)
    assert shape == {"data": 8, "fsdp": 1, "sequence": 1, "tensor": 1}
    mesh = mesh_lib.make_mesh(_config("mesh.fsdp=2", "mesh.tensor=2").mesh)
    assert dict(mesh.shape) == {"data": 2, "fsdp": 2, "sequence": 1, "tensor": 2}
    mesh = mesh_lib.make_mesh(_config("mesh.data=1", "mesh.fsdp=-1").mesh, jax.devices()[:4])
    assert dict(mesh.shape) == {"data": 1, "fsdp": 4, "sequence": 1, "tensor": 1}
    mesh = mesh_lib.make_mesh(_config("mesh.fsdp=2", "mesh.sequence=2").mesh)
    assert dict(mesh.shape) == {"data": 2, "fsdp": 2, "sequence": 2, "tensor": 1}


def test_configs_saved_before_the_sequence_axis_load():
    # A saved config is merged onto base_config(), which supplies the new keys.
    saved = config_to_dict(_config("mesh.fsdp=2"))
    del saved["mesh"]["sequence"], saved["mesh"]["dcn_sequence"]
    mesh = mesh_lib.make_mesh(config_from_dict(saved).mesh)
    assert dict(mesh.shape) == {"data": 4, "fsdp": 2, "sequence": 1, "tensor": 1}


@pytest.mark.parametrize(
    "overrides, match",
    [
        (("mesh.fsdp=3",), "cannot be split"),
        (("mesh.data=2",), "multiply to 2, but there are 8"),
        (("mesh.fsdp=-1",), "at most one of mesh.data, mesh.fsdp, mesh.sequence, mesh.tensor"),
        (("mesh.tensor=0",), "mesh.tensor must be a positive size"),
        (("mesh.sequence=3",), "cannot be split"),
    ],
)
def test_bad_mesh_sizes_name_the_key(overrides, match):
    with pytest.raises(ConfigError, match=match):
        mesh_lib.make_mesh(_config(*overrides).mesh)


def test_hybrid_mesh_keeps_granules_contiguous():
    # Two processes of four devices: DCN data parallel, fsdp and tensor inside a process.
    config = _config("mesh.dcn_data=-1", "mesh.fsdp=2", "mesh.tensor=2")
    grid = mesh_lib.device_grid(config.mesh, _fake_devices(8, per_process=4))
    ids = np.vectorize(lambda d: d.id)(grid)
    assert ids.shape == (2, 2, 1, 2)
    for data_index in range(2):  # each data slice lives in one process
        assert {d // 4 for d in ids[data_index].ravel()} == {data_index}
    with pytest.raises(ConfigError, match="slices/processes"):
        mesh_lib.device_grid(_config("mesh.dcn_fsdp=3").mesh, _fake_devices(8, per_process=4))


def test_processes_of_one_slice_are_the_granules():
    # Multi-process CPU gives every device slice_index 0: the DCN axis must
    # still cross the processes (here the sequence axis, one half each).
    config = _config("mesh.fsdp=2", "mesh.dcn_sequence=2")
    grid = mesh_lib.device_grid(config.mesh, _fake_devices(8, per_process=4, slice_index=0))
    ids = np.vectorize(lambda d: d.id)(grid)
    assert ids.shape == (2, 2, 2, 1)
    for half in range(2):
        assert {d // 4 for d in ids[:, :, half].ravel()} == {half}


def test_auto_rules_follow_the_mesh():
    cases = {
        (): "dp",
        ("mesh.fsdp=8",): "fsdp",
        ("mesh.tensor=2",): "tp",
        ("mesh.fsdp=2", "mesh.tensor=2"): "fsdp_tp",
    }
    for overrides, preset in cases.items():
        config = _config(*overrides)
        rules = partitioning.logical_rules(config.mesh, mesh_lib.make_mesh(config.mesh))
        assert rules == partitioning.PRESETS[preset], overrides


def test_explicit_rules_are_checked():
    config = _config("mesh.rules=(('batch', 'data'), ('mlp', 'tensor'))")
    mesh = mesh_lib.make_mesh(config.mesh)
    assert partitioning.logical_rules(config.mesh, mesh) == (("batch", "data"), ("mlp", "tensor"))
    for bad in ("mesh.rules=(('mlp', 'model'),)", "mesh.rules=zero3"):
        config = _config(bad)
        with pytest.raises(ConfigError, match="mesh.rules"):
            partitioning.logical_rules(config.mesh, mesh)


def test_mesh_spec_replicates_what_does_not_divide_and_falls_back_to_largest_axis():
    mesh = mesh_lib.make_mesh(_config("mesh.fsdp=2", "mesh.tensor=2").mesh)
    rules = partitioning.PRESETS["fsdp_tp"]
    spec = partitioning.mesh_spec(P("embed", "heads", "head_dim"), (32, 2, 16), mesh, rules)
    assert spec == P("fsdp", "tensor", None)
    # 3 heads do not split over tensor=2: that axis stays whole.
    assert partitioning.mesh_spec(P("embed", "heads", None), (32, 3, 16), mesh, rules) == P(
        "fsdp", None, None
    )
    # No rule shards a norm over fsdp; above the size threshold its largest axis is.
    assert partitioning.mesh_spec(P("norm"), (64,), mesh, rules, fsdp_min_size=1) == P("fsdp")
    assert partitioning.mesh_spec(P("norm"), (64,), mesh, rules, fsdp_min_size=1000) == P(None)
    # Activations: 'batch' takes fsdp first, so 'embed' stays whole there.
    assert nn.logical_to_mesh_axes(("batch", "view", "length", "embed"), rules) == P(
        ("data", "fsdp"), None, None, None
    )


def test_model_params_shard_as_the_presets_say():
    config = _config("mesh.fsdp=2", "mesh.tensor=2")
    model = build_model(config)
    mesh = mesh_lib.make_mesh(config.mesh)
    rules = partitioning.logical_rules(config.mesh, mesh)
    shardings = partitioning.tree_shardings(
        param_logical_axes(config, model), abstract_params(config, model), mesh, rules
    )
    block = shardings["encoder"]["block_00"]
    assert block["attn"]["query"]["kernel"].spec == P("fsdp", "tensor", None)
    assert block["attn"]["out"]["kernel"].spec == P("tensor", None, "fsdp")
    assert block["mlp"]["fc1"]["kernel"].spec == P("fsdp", "tensor")
    assert block["mlp"]["fc2"]["kernel"].spec == P("tensor", "fsdp")
    assert shardings["encoder"]["pos_embed"].spec == P(None, None, "fsdp")
    assert shardings["decoder"]["head_conv2"]["kernel"].spec == P(None, None, None, "fsdp")
    assert partitioning.batch_shards(mesh, rules) == 4


def test_scanned_layers_shard_like_unrolled_ones_with_the_layers_axis_whole():
    config = _config(
        "model.depth=8",
        "model.decoder.layers=(1,2,3,7)",
        "model.scan_layers=true",
        "mesh.fsdp=2",
        "mesh.tensor=2",
        "mesh.fsdp_min_size=1",
    )
    model = build_model(config)
    mesh = mesh_lib.make_mesh(config.mesh)
    rules = partitioning.logical_rules(config.mesh, mesh)
    assert ("layers", None) in rules
    tx, _ = build_optimizer(config, abstract_params(config, model))
    abstract, shardings = state_shardings(model, config, tx, mesh, rules)
    stack = shardings.params["encoder"]["blocks_00_07"]["unit_0"]
    query = abstract.params["encoder"]["blocks_00_07"]["unit_0"]["attn"]["query"]["kernel"]
    assert query.shape == (8, 32, 2, 16)  # all 8 layers
    assert stack["attn"]["query"]["kernel"].spec == P(None, "fsdp", "tensor", None)
    assert stack["attn"]["out"]["kernel"].spec == P(None, "tensor", None, "fsdp")
    assert stack["mlp"]["fc1"]["kernel"].spec == P(None, "fsdp", "tensor")
    assert stack["norm1"]["scale"].spec == P(None, "fsdp")  # the fsdp fallback
    # The optimizer state of a stacked leaf (Muon's momentum here) is laid out like it.
    flat = jax.tree_util.tree_flatten_with_path(shardings.opt_state)[0]
    momenta = [s for p, s in flat if path_str(p).endswith("blocks_00_07/unit_0/mlp/fc1/kernel")]
    assert momenta and all(s.spec == P(None, "fsdp", "tensor") for s in momenta)
    # The fsdp fallback never splits the layers axis, even where it is the largest.
    spec = partitioning.mesh_spec(P("layers", "norm"), (8, 4), mesh, rules, fsdp_min_size=1)
    assert spec == P(None, "fsdp")
