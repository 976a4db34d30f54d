"""Training checkpoints (save on one mesh, restore onto another) and init_from."""

import errno
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import TINY_MODEL, random_params
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from nbs_jax.checkpoint import (
    CorruptCheckpoint,
    RestoreFailure,
    library_versions,
    load_checkpoint,
    restore_failure_cause,
    save_checkpoint,
)
from nbs_jax.config import load_config
from nbs_jax.data.pipeline import build_train_iterator
from nbs_jax.errors import CheckpointError, ConfigError
from nbs_jax.model import abstract_params, build_model, param_logical_axes
from nbs_jax.model.pos_embed import upsample_grid
from nbs_jax.model.scan import layout_of, stack_layers, unstack_layers
from nbs_jax.optim import build_optimizer
from nbs_jax.train import init_from, partitioning
from nbs_jax.train import mesh as mesh_lib
from nbs_jax.train.checkpointer import TrainCheckpointer
from nbs_jax.train.state import TrainState, create_train_state, state_shardings

DATA = [
    "resolution=(28,56)",
    "data.train=(('synthetic:100@seed=1,max_disp=12', 1.0),)",
    "data.workers=0",
    "train.batch_size=4",
]


def _config(*overrides):
    return load_config("nbs_tiny", [*TINY_MODEL, *DATA, *overrides])


def _toy_state(mesh, specs, seed=0):
    """A TrainState of small arrays laid out by `specs` (no model needed)."""
    rng = np.random.default_rng(seed)
    values = {"w": rng.standard_normal((8, 4)), "b": rng.standard_normal((8,))}
    params = {
        k: jax.device_put(v.astype(np.float32), NamedSharding(mesh, specs[k]))
        for k, v in values.items()
    }
    opt_state = {"mu": jax.tree.map(lambda x: x * 2, params), "count": jnp.asarray(3, jnp.int32)}
    replicated = NamedSharding(mesh, P())
    return TrainState(
        step=jax.device_put(jnp.asarray(7, jnp.int32), replicated),
        params=params,
        opt_state=opt_state,
    )


def _shardings(state):
    return jax.tree.map(lambda x: x.sharding, state)


def test_restore_onto_another_mesh_reshards_and_restores_the_data_order(tmp_path):
    config = _config("checkpoint.async_save=True")
    devices = np.asarray(jax.devices())
    mesh_a = jax.sharding.Mesh(devices.reshape(8, 1), ("x", "y"))
    mesh_b = jax.sharding.Mesh(devices.reshape(2, 4), ("x", "y"))
    state = _toy_state(mesh_a, {"w": P("x", None), "b": P("x")})
    data = build_train_iterator(config)
    next(data)
    ckpt = TrainCheckpointer(tmp_path, config)
    ckpt.save(state, data, config, {"mesh": {"x": 8}})
    ckpt.close()
    expected_next = next(data)

    target = _toy_state(mesh_b, {"w": P("y", "x"), "b": P(None)}, seed=1)
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), target)
    fresh = build_train_iterator(config)
    ckpt = TrainCheckpointer(tmp_path, config)
    assert ckpt.latest_step() == 7
    restored, meta = ckpt.restore(7, abstract, _shardings(target), fresh)
    ckpt.close()
    assert meta["mesh"] == {"x": 8} and meta["step"] == 7
    assert restored.params["w"].sharding.spec == P("y", "x")  # the new layout
    assert restored.params["w"].sharding.mesh.shape == mesh_b.shape
    for got, want in zip(jax.tree.leaves(restored), jax.tree.leaves(state), strict=True):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    batch = next(fresh)  # the iterator continues where the saved one stood
    for key in expected_next:
        np.testing.assert_array_equal(batch[key], expected_next[key])


def test_a_params_only_checkpoint_is_not_resumed(tmp_path):
    config = _config()
    save_checkpoint(tmp_path, 3, {"encoder": {"x": np.zeros(2)}}, config)
    ckpt = TrainCheckpointer(tmp_path, config)
    mesh = jax.sharding.Mesh(np.asarray(jax.devices()[:1]), ("x",))
    state = _toy_state(mesh, {"w": P(), "b": P()})
    with pytest.raises(CheckpointError, match="not a training checkpoint .*init_from"):
        ckpt.restore(3, state, _shardings(state), build_train_iterator(config))
    ckpt.close()


class _Target:
    """The new run's parameter shapes and shardings (an FSDP mesh over 8 devices)."""

    def __init__(self, *overrides):
        self.overrides = ("mesh.fsdp=8", "mesh.data=1", *overrides)
        config = _config(*self.overrides)
        model = build_model(config)
        mesh = mesh_lib.make_mesh(config.mesh)
        rules = partitioning.logical_rules(config.mesh, mesh)
        self.abstract = abstract_params(config, model)
        self.shardings = partitioning.tree_shardings(
            param_logical_axes(config, model), self.abstract, mesh, rules
        )

    def load(self, **init):
        config = _config(*self.overrides, *(f"init_from.{k}={v!r}" for k, v in init.items()))
        return init_from.load(config, self.abstract, self.shardings)


def _fresh(target):
    return jax.tree.map(lambda s: np.full(s.shape, -1.0, s.dtype), target.abstract)


def test_init_from_encoder_with_a_resampled_grid(tmp_path):
    source_config = _config("model.pos_grid=8")
    saved = random_params(source_config, seed=3)
    save_checkpoint(
        tmp_path, 5, {"encoder": saved["encoder"]}, source_config
    )  # a converted encoder

    target = _Target("model.pos_grid=16")
    source = target.load(checkpoint=str(tmp_path), parts=("encoder",))
    assert source.step == 5 and source.resampled == ("encoder/pos_embed",)
    loaded = source.loaded["encoder/block_00/attn/query/kernel"]
    assert loaded.sharding == target.shardings["encoder"]["block_00"]["attn"]["query"]["kernel"]
    params = jax.jit(init_from.merge_fn(source))(_fresh(target), source.loaded)

    np.testing.assert_array_equal(
        params["encoder"]["block_01"]["mlp"]["fc1"]["kernel"],
        saved["encoder"]["block_01"]["mlp"]["fc1"]["kernel"],
    )
    np.testing.assert_allclose(
        params["encoder"]["pos_embed"],
        upsample_grid(saved["encoder"]["pos_embed"], 16),
        atol=1e-6,
    )
    assert params["encoder"]["pos_embed"].shape == (16, 16, 32)
    assert (np.asarray(params["decoder"]["head_conv1"]["kernel"]) == -1).all()  # stays fresh
    assert "resampled from 8x8" in source.describe()


def test_init_from_names_what_does_not_fit(tmp_path):
    source_config = _config("model.pos_grid=8")
    saved = random_params(source_config)
    save_checkpoint(tmp_path, 1, {"encoder": saved["encoder"]}, source_config)
    with pytest.raises(CheckpointError, match=r"missing from the checkpoint.*\n.*decoder/"):
        _Target("model.pos_grid=8").load(checkpoint=str(tmp_path))  # parts=() wants a decoder
    with pytest.raises(CheckpointError, match=r"encoder/pos_embed: checkpoint \(8, 8, 32\)"):
        _Target("model.pos_grid=16").load(
            checkpoint=str(tmp_path), parts=("encoder",), pos_embed="exact"
        )
    with pytest.raises(
        CheckpointError,
        match=r"(?s)shapes:.*encoder/block_00/mlp/fc1/kernel: checkpoint \(32, 64\)",
    ):
        _Target("model.mlp_dim=128").load(checkpoint=str(tmp_path), parts=("encoder",))
    with pytest.raises(ConfigError, match="'encoders' matches no parameter"):
        _Target().load(checkpoint=str(tmp_path), parts=("encoders",))
    with pytest.raises(CheckpointError, match="does not exist"):
        _Target().load(checkpoint=str(tmp_path / "nowhere"))
    assert _Target().load(checkpoint="") is None


def test_param_logical_axes_are_the_models_names():
    config = _config()
    axes = param_logical_axes(config)
    assert axes["encoder"]["block_00"]["attn"]["query"]["kernel"] == P("embed", "heads", "head_dim")
    assert axes["decoder"]["head_conv1"]["kernel"] == P(None, None, "conv_in", "conv_out")


# Depth 8, outputs (1, 2, 3, 7): scanned, segments of 2 x (L,) ... 2 x (L, G).
DEEP = ("model.depth=8", "model.decoder.layers=(1,2,3,7)")
SCANNED = (*DEEP, "model.scan_layers=true")


def _assert_trees_equal(got, want):
    assert jax.tree.structure(got) == jax.tree.structure(want)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


class _Run:
    """A training setup on an FSDP mesh (fsdp=2 x data=4): model, optimizer, shardings."""

    def __init__(self, *overrides):
        self.config = _config("mesh.fsdp=2", "mesh.data=4", *overrides)
        c = self.config
        self.model = build_model(c)
        mesh = mesh_lib.make_mesh(c.mesh)
        rules = partitioning.logical_rules(c.mesh, mesh)
        self.tx, _ = build_optimizer(c, abstract_params(c, self.model))
        self.abstract, self.shardings = state_shardings(self.model, c, self.tx, mesh, rules)

    def random_state(self, seed=0):
        """A fresh state whose optimizer moments are random too, not zeros."""
        state = create_train_state(self.model, self.config, self.tx, self.shardings)
        rng = np.random.default_rng(seed)
        noise = lambda x: jax.device_put(
            rng.standard_normal(x.shape).astype(x.dtype), x.sharding
        ) if jnp.issubdtype(x.dtype, jnp.floating) else x  # fmt: skip
        return state.replace(opt_state=jax.tree.map(noise, state.opt_state))

    def save(self, workdir, state):
        ckpt = TrainCheckpointer(workdir, self.config)
        ckpt.save(state, build_train_iterator(self.config), self.config, {})
        ckpt.close()

    def restore(self, workdir):
        ckpt = TrainCheckpointer(workdir, self.config)
        restored, _ = ckpt.restore(
            ckpt.latest_step(), self.abstract, self.shardings, build_train_iterator(self.config)
        )
        ckpt.close()
        return restored


def test_a_scanned_checkpoint_restores_unrolled_and_back(tmp_path):
    scanned, unrolled = _Run(*SCANNED), _Run(*DEEP)
    state = scanned.random_state()
    scanned.save(tmp_path / "scanned", state)
    host = jax.device_get(state)

    as_unrolled = unrolled.restore(tmp_path / "scanned")
    assert layout_of(as_unrolled.params) is None
    _assert_trees_equal(jax.device_get(as_unrolled.params), unstack_layers(host.params))
    _assert_trees_equal(jax.device_get(as_unrolled.opt_state), unstack_layers(host.opt_state))
    # Laid out as the unrolled run wants, e.g. FSDP over 'embed'.
    query = as_unrolled.params["encoder"]["block_05"]["attn"]["query"]["kernel"]
    assert (
        query.sharding
        == unrolled.shardings.params["encoder"]["block_05"]["attn"]["query"]["kernel"]
    )
    assert query.sharding.spec == P("fsdp", None, None)

    unrolled.save(tmp_path / "unrolled", as_unrolled)
    back = scanned.restore(tmp_path / "unrolled")
    _assert_trees_equal(jax.device_get(back), host)
    stack = back.params["encoder"]["blocks_00_07"]["unit_0"]["attn"]["query"]["kernel"]
    assert stack.shape[0] == 8 and stack.sharding.spec == P(None, "fsdp", None, None)

    # The inference loader converts too.
    _, params = load_checkpoint(tmp_path / "scanned", unrolled.config)
    _assert_trees_equal(params, unstack_layers(host.params))


def test_init_from_moves_layers_between_layouts(tmp_path):
    unrolled_config, scanned_config = _config(*DEEP), _config(*SCANNED)
    saved = random_params(unrolled_config, seed=4)
    segments = build_model(scanned_config).encoder.segments()
    save_checkpoint(tmp_path / "u", 1, {"encoder": saved["encoder"]}, unrolled_config)
    save_checkpoint(tmp_path / "s", 2, stack_layers(saved, segments), scanned_config)

    # A converted (unrolled) encoder into a scanned model.
    target = _Target(*SCANNED)
    source = target.load(checkpoint=str(tmp_path / "u"), parts=("encoder",))
    assert "layers moved from the unrolled to the scanned layout" in source.describe()
    params = jax.jit(init_from.merge_fn(source))(_fresh(target), source.loaded)
    _assert_trees_equal(params["encoder"], stack_layers(saved, segments)["encoder"])
    assert (np.asarray(params["decoder"]["head_conv1"]["kernel"]) == -1).all()  # stays fresh

    # A whole scanned model into an unrolled one.
    target = _Target(*DEEP)
    source = target.load(checkpoint=str(tmp_path / "s"))
    _assert_trees_equal(jax.jit(init_from.merge_fn(source))(_fresh(target), source.loaded), saved)

    # Stacking needs every layer of a stack.
    with pytest.raises(CheckpointError, match="select only some of the encoder's layers"):
        _Target(*SCANNED).load(checkpoint=str(tmp_path / "u"), parts=("encoder/block_00",))


# --------------------------------------------------------------------------- bad disks, bad files


def _saved_steps(tmp_path, steps, config=None):
    """A workdir with toy training checkpoints at `steps`; (config, state, ckpt)."""
    config = config or _config("checkpoint.async_save=False")
    mesh = jax.sharding.Mesh(np.asarray(jax.devices()[:1]), ("x",))
    state = _toy_state(mesh, {"w": P(), "b": P()})
    data = build_train_iterator(config)
    ckpt = TrainCheckpointer(tmp_path, config)
    for step in steps:
        state = state.replace(
            step=jax.device_put(jnp.asarray(step, jnp.int32), state.step.sharding)
        )
        ckpt.save(state, data, config, {})
    ckpt.wait()
    return config, state, ckpt


def _abstract(state):
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state)


def test_a_failed_write_mid_save_is_one_line_and_keeps_the_last_checkpoint(tmp_path, monkeypatch):
    from nbs_jax.errors import WriteFailure

    config, state, ckpt = _saved_steps(tmp_path, [2])
    tmp = ckpt.root / "4.orbax-checkpoint-tmp-1797"

    def disk_full(step, *args):
        (tmp / "params").mkdir(parents=True)  # what orbax leaves while writing
        raise ValueError(
            f'RESOURCE_EXHAUSTED: Error writing local file "{tmp}/params/_sharding": '
            "Failed writing: No space left on device"
        )

    monkeypatch.setattr(ckpt, "_save", disk_full)
    later = state.replace(step=jax.device_put(jnp.asarray(4, jnp.int32), state.step.sharding))
    with pytest.raises(WriteFailure) as failure:
        ckpt.save(later, build_train_iterator(config), config, {})
    message = str(failure.value)
    assert f"no space left on device while saving checkpoint 4 to {ckpt.root}" in message
    assert "the last complete checkpoint is 2" in message and "rerun the same command" in message
    assert "\n" not in message and failure.value.exit_code == 75
    assert not tmp.exists()  # the half-written save is gone
    ckpt.close()  # closing after the failure raises nothing more
    fresh = TrainCheckpointer(tmp_path, config)
    step, restored, _ = fresh.restore_newest(
        _abstract(state), _shardings(state), build_train_iterator(config)
    )
    assert step == 2
    fresh.close()


def test_a_save_that_cannot_fit_is_refused_before_writing(tmp_path, monkeypatch):
    import shutil as shutil_module

    from nbs_jax.errors import WriteFailure

    config, state, ckpt = _saved_steps(tmp_path, [2])
    usage = shutil_module.disk_usage(tmp_path)
    monkeypatch.setattr(
        "nbs_jax.train.checkpointer.shutil.disk_usage",
        lambda path: usage._replace(free=1000),
    )
    later = state.replace(step=jax.device_put(jnp.asarray(4, jnp.int32), state.step.sharding))
    with pytest.raises(WriteFailure, match="no space left on device .*0.0 MiB free.*checkpoint 4"):
        ckpt.save(later, build_train_iterator(config), config, {})
    assert sorted(p.name for p in ckpt.root.iterdir()) == ["2"]
    ckpt.close()


def test_a_write_failure_exits_75(monkeypatch):
    from nbs_jax import cli
    from nbs_jax.commands import info
    from nbs_jax.errors import WriteFailure

    def fail(args):
        raise WriteFailure("no space left on device while saving checkpoint 4 to /x")

    monkeypatch.setattr(info, "run", fail)
    assert cli.main(["info", "--config", "nbs_tiny"]) == 75


def test_a_truncated_newest_checkpoint_is_moved_aside_and_the_previous_one_resumes(
    tmp_path, capsys
):
    config, state, ckpt = _saved_steps(tmp_path, [6, 8])
    ckpt.close()
    (tmp_path / "checkpoints" / "8" / "params" / "_sharding").write_text('{"trunc')
    ckpt = TrainCheckpointer(tmp_path, config)
    step, restored, meta = ckpt.restore_newest(
        _abstract(state), _shardings(state), build_train_iterator(config)
    )
    assert step == 6 and meta["step"] == 6
    names = sorted(p.name for p in ckpt.root.iterdir())
    assert names[0] == "6" and names[1].startswith("8.corrupt-")  # kept, not deleted
    assert "checkpoint 8 does not restore, moved aside" in capsys.readouterr().err
    assert ckpt.latest_step() == 6
    ckpt.close()


def test_when_no_checkpoint_restores_the_error_says_so_and_deletes_nothing(tmp_path):
    config, state, ckpt = _saved_steps(tmp_path, [6, 8])
    ckpt.close()
    for step in (6, 8):
        (tmp_path / "checkpoints" / str(step) / "params" / "_sharding").write_text("{")
    ckpt = TrainCheckpointer(tmp_path, config)
    with pytest.raises(CheckpointError, match="no checkpoint under .* restores"):
        ckpt.restore_newest(_abstract(state), _shardings(state), build_train_iterator(config))
    assert len(list(ckpt.root.iterdir())) == 2  # both moved aside, both still there
    ckpt.close()


def test_a_checkpoint_of_another_model_is_an_error_not_a_corruption(tmp_path):
    config, state, ckpt = _saved_steps(tmp_path, [6])
    ckpt.close()
    other = state.replace(params={"w": jnp.zeros((8, 5)), "b": state.params["b"]})
    ckpt = TrainCheckpointer(tmp_path, config)
    with pytest.raises(CheckpointError, match="does not fit this run's model"):
        ckpt.restore_newest(_abstract(other), _shardings(state), build_train_iterator(config))
    assert [p.name for p in ckpt.root.iterdir()] == ["6"]  # left in place
    ckpt.close()


def test_reading_a_workdir_uses_the_newest_good_checkpoint_read_only(tmp_path, capsys):
    config = load_config("nbs_tiny", [*TINY_MODEL, "resolution=(28,56)"])
    params = random_params(config)
    for step in (1, 2):
        save_checkpoint(tmp_path, step, params, config)
    (tmp_path / "checkpoints" / "2" / "params" / "_METADATA").write_text("{")
    _, loaded = load_checkpoint(tmp_path)
    for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(params), strict=True):
        np.testing.assert_array_equal(a, b)
    err = capsys.readouterr().err
    assert "checkpoint" in err and "2 does not restore" in err and "using checkpoint" in err
    assert (tmp_path / "checkpoints" / "2").is_dir()  # reading moves nothing
    with pytest.raises(CheckpointError):  # a step named explicitly is not replaced
        load_checkpoint(tmp_path / "checkpoints" / "2")


# --------------------------------------------------------------- why a restore failed decides


def _restore_raising(monkeypatch, ckpt, error_of):
    """Makes orbax's restore of `ckpt` raise `error_of(call)` (call 1, 2, ...)
    while that is not None, then restore for real; returns the steps asked for."""
    calls = []
    original = ckpt.manager.restore

    def restore(step, *args, **kwargs):
        calls.append(step)
        error = error_of(len(calls))
        if error is not None:
            raise error
        return original(step, *args, **kwargs)

    monkeypatch.setattr(ckpt.manager, "restore", restore)
    return calls


def _stops_moving_nothing(tmp_path, monkeypatch, error_of, cause):
    """restore_newest over steps 6 and 8 while orbax's restore raises
    `error_of(call)`: a one-line RestoreFailure of `cause` naming checkpoint
    8, with nothing moved. Returns (message, steps orbax was asked for)."""
    config, state, ckpt = _saved_steps(tmp_path, [6, 8])
    before = sorted(os.listdir(ckpt.root))
    calls = _restore_raising(monkeypatch, ckpt, error_of)
    with pytest.raises(RestoreFailure) as failure:
        ckpt.restore_newest(_abstract(state), _shardings(state), build_train_iterator(config))
    message = str(failure.value)
    assert failure.value.cause == cause, message
    assert "\n" not in message
    assert f"checkpoint {ckpt.root / '8'} was not restored, and nothing was moved" in message
    assert sorted(os.listdir(ckpt.root)) == before == ["6", "8"]
    assert ckpt.moved_aside() == []
    ckpt.close()
    return message, calls


@pytest.mark.parametrize(
    "error",
    [
        MemoryError,
        lambda: RuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 1.2GiB"),
    ],
    ids=["MemoryError", "xla-resource-exhausted"],
)
def test_out_of_memory_stops_and_moves_nothing(tmp_path, monkeypatch, error):
    message, calls = _stops_moving_nothing(tmp_path, monkeypatch, lambda n: error(), "memory")
    assert "out of memory while restoring" in message
    assert calls == [8]  # neither retried nor replaced by the older step


@pytest.mark.parametrize(
    "error",
    [
        lambda: PermissionError(13, "Permission denied", "/w/checkpoints/8/params/_sharding"),
        lambda: OSError(
            "403 Forbidden: GET https://storage.googleapis.com/b/o/ckpt%2F8: "
            "x@p.iam.gserviceaccount.com does not have storage.objects.get access"
        ),
    ],
    ids=["PermissionError", "gcs-403"],
)
def test_no_permission_stops_and_moves_nothing(tmp_path, monkeypatch, error):
    message, calls = _stops_moving_nothing(tmp_path, monkeypatch, lambda n: error(), "permission")
    assert "permission denied; check the credentials" in message
    assert calls == [8]


def test_a_transient_error_is_retried_then_restores(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("nbs_jax.train.checkpointer.RESTORE_RETRY_DELAYS_S", (0.01, 0.01, 0.01))
    config, state, ckpt = _saved_steps(tmp_path, [6, 8])
    unavailable = ValueError("UNAVAILABLE: HTTP response code: 503 with body: Service Unavailable")
    calls = _restore_raising(monkeypatch, ckpt, lambda n: unavailable if n <= 2 else None)
    step, restored, meta = ckpt.restore_newest(
        _abstract(state), _shardings(state), build_train_iterator(config)
    )
    assert step == 8 and meta["step"] == 8 and int(restored.step) == 8
    assert calls == [8, 8, 8]
    err = capsys.readouterr().err
    assert "retrying in 0.01 s (try 2 of 4)" in err and "(try 3 of 4)" in err
    assert "(try 4 of 4)" not in err
    assert sorted(os.listdir(ckpt.root)) == ["6", "8"]
    ckpt.close()


@pytest.mark.parametrize(
    "error",
    [
        lambda: ConnectionError("Connection reset by peer"),
        lambda: OSError(errno.EIO, "Input/output error"),
    ],
    ids=["ConnectionError", "EIO"],
)
def test_a_transient_error_that_retries_do_not_clear_stops(tmp_path, monkeypatch, capsys, error):
    delays = (0.01, 0.01, 0.01)
    monkeypatch.setattr("nbs_jax.train.checkpointer.RESTORE_RETRY_DELAYS_S", delays)
    message, calls = _stops_moving_nothing(tmp_path, monkeypatch, lambda n: error(), "transient")
    assert calls == [8] * (len(delays) + 1)
    assert "the storage did not answer after retries" in message
    assert capsys.readouterr().err.count("retrying in") == len(delays)


def _other_versions(ckpt, step, **versions):
    """Rewrites the library versions recorded in `step`'s meta item."""
    path = ckpt.root / str(step) / "meta" / "metadata"
    meta = json.loads(path.read_text())
    meta["versions"] = {**meta["versions"], **versions}
    path.write_text(json.dumps(meta))


@pytest.mark.parametrize("damage", ["injected", "truncated"])
def test_damage_under_other_library_versions_stops_and_moves_nothing(tmp_path, monkeypatch, damage):
    config, state, ckpt = _saved_steps(tmp_path, [6, 8])
    _other_versions(ckpt, 8, **{"orbax-checkpoint": "0.0.1"})
    if damage == "injected":  # what would otherwise be moved aside as damage
        _restore_raising(
            monkeypatch, ckpt, lambda n: ValueError("DATA_LOSS: Error reading params/manifest")
        )
    else:  # files that this orbax cannot parse
        (ckpt.root / "8" / "params" / "_sharding").write_text('{"trunc')
    with pytest.raises(RestoreFailure) as failure:
        ckpt.restore_newest(_abstract(state), _shardings(state), build_train_iterator(config))
    message = str(failure.value)
    here = library_versions()["orbax-checkpoint"]
    assert failure.value.cause == "version" and "\n" not in message
    assert f"checkpoint {ckpt.root / '8'} was not restored, and nothing was moved" in message
    assert f"orbax-checkpoint 0.0.1 (saved) vs {here} (here)" in message
    assert sorted(os.listdir(ckpt.root)) == ["6", "8"]
    ckpt.close()


def test_an_unknown_error_stops_and_moves_nothing(tmp_path, monkeypatch):
    message, calls = _stops_moving_nothing(
        tmp_path, monkeypatch, lambda n: RuntimeError("something odd"), "unknown"
    )
    assert "RuntimeError: something odd" in message and calls == [8]


def _raised_from(error, cause):
    error.__cause__ = cause
    return error


class _HttpError(Exception):
    """gcsfs.retry.HttpError's text: the message, then ", <code>"."""


@pytest.mark.parametrize(
    ("error", "cause"),
    [
        # Damage: the files are missing, truncated or do not parse.
        (FileNotFoundError(2, "No such file or directory", "/w/checkpoints/8/meta"), "corrupt"),
        (json.JSONDecodeError("Expecting value", '{"trunc', 7), "corrupt"),
        (ValueError('DATA_LOSS: Error reading "params/d/4f2a": Unexpected end of data'), "corrupt"),
        (ValueError("Found incomplete checkpoint at /w/checkpoints/8"), "corrupt"),
        (EOFError("Ran out of input"), "corrupt"),
        (CorruptCheckpoint("the meta item of /w/checkpoints/8 does not read"), "corrupt"),
        # Step numbers and paths are not HTTP statuses or causes.
        (CorruptCheckpoint("the meta item of /w/checkpoints/500 does not read"), "corrupt"),
        (CorruptCheckpoint("the meta item of /w/checkpoints/403 does not read"), "corrupt"),
        (FileNotFoundError(2, "No such file or directory", "/runs/timeout-sweep/8/x"), "corrupt"),
        (ValueError("DATA_LOSS: expected 500 bytes, got 12"), "corrupt"),
        # Memory.
        (MemoryError(), "memory"),
        (RuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 1.2G"), "memory"),
        (_raised_from(ValueError("restore failed"), MemoryError()), "memory"),
        # Permission.
        (PermissionError(13, "Permission denied", "/w/checkpoints/8"), "permission"),
        (OSError("403 Forbidden: x does not have storage.objects.get access"), "permission"),
        (OSError("Forbidden: https://storage.googleapis.com/b/o/x\nno access"), "permission"),
        (ValueError('PERMISSION_DENIED: Error reading "x": HTTP response code: 403'), "permission"),
        (_HttpError("Invalid Credentials, 401"), "permission"),
        (_raised_from(CorruptCheckpoint("cannot read x"), PermissionError(13, "no")), "permission"),
        # Transient (retried).
        (ConnectionError("Connection reset by peer"), "transient"),
        (TimeoutError("timed out"), "transient"),
        (OSError(errno.EIO, "Input/output error"), "transient"),
        (ValueError("UNAVAILABLE: HTTP response code: 503 with body: unavailable"), "transient"),
        (ValueError("DEADLINE_EXCEEDED: reading x"), "transient"),
        (_HttpError("We encountered an internal error, 500"), "transient"),
        (OSError("An error occurred (503) when calling the GetObject operation"), "transient"),
        # Anything else is not called damage: nothing is moved for it.
        (RuntimeError("something odd"), "unknown"),
        (KeyError("params"), "unknown"),
    ],  # fmt: skip
)
def test_restore_failure_cause(error, cause):
    assert restore_failure_cause(error) == cause


def test_start_over_starts_again_once_every_checkpoint_is_moved_aside(tmp_path, capsys):
    config, state, ckpt = _saved_steps(tmp_path, [6, 8])
    for step in (6, 8):
        (ckpt.root / str(step) / "params" / "_sharding").write_text('{"trunc')
    data = build_train_iterator(config)
    assert ckpt.restore_newest(_abstract(state), _shardings(state), data, start_over=True) is None
    aside = ckpt.moved_aside()
    assert [n.split(".")[0] for n in aside] == ["6", "8"] and len(os.listdir(ckpt.root)) == 2
    assert "starting again from step 0" in capsys.readouterr().err
    # Without the flag, a later run stops and names them.
    with pytest.raises(CheckpointError, match="only ones moved aside as corrupt") as failure:
        ckpt.restore_newest(_abstract(state), _shardings(state), data)
    assert all(name in str(failure.value) for name in aside) and "--start-over" in str(
        failure.value
    )
    ckpt.close()
