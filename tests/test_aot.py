"""Ahead-of-time compilation (nbs_jax.aot): topology names, the HLO reader's
FLOPs and collectives, the target-platform logic of the hardware kernels, and
a tiny config compiled for a real TPU topology (needs libtpu: `.[tpu]`)."""

import importlib.util
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import TINY_MODEL
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from nbs_jax.aot import hlo, topology
from nbs_jax.config import load_config
from nbs_jax.errors import ConfigError
from nbs_jax.ops import attention

needs_libtpu = pytest.mark.skipif(
    importlib.util.find_spec("libtpu") is None, reason="libtpu not installed (.[tpu])"
)


def test_topology_names():
    t = topology.parse("v5p:4x4x4")
    assert (t.chip.name, t.dims, t.chips, t.wrap) == ("v5p", (4, 4, 4), 64, (True,) * 3)
    assert topology.parse("v5e:16x16").wrap == (True, True, False)
    assert topology.parse("v5e:2x2").wrap == (False, False, False)
    assert topology.parse("tpu7x:2x2x1").chip.devices_per_chip == 2
    for bad in ("v5x:2x2", "v5p:4x4", "v5e:2x2x2", "v5e:0x2", "tpu"):
        with pytest.raises(ConfigError, match="valid: v4:NxNxN, v5e:NxN, v5p:NxNxN"):
            topology.parse(bad)


def _compiled_text(fn, *args, **jit):
    return hlo.compiled_text(jax.jit(fn, **jit).lower(*args).compile())


def test_flops_count_loop_bodies_by_their_trip_count():
    x, w = jnp.ones((4, 8)), jnp.ones((8, 8))

    def f(x, w):
        return jax.lax.scan(lambda c, _: (jnp.tanh(c @ w), None), x, None, length=7)[0]

    analysis = hlo.analyse(_compiled_text(f, x, w))
    assert analysis.flops == 7 * 2 * 4 * 8 * 8
    assert analysis.unknown_trip_counts == 0


def test_conditional_branches_count_half_each():
    x = jnp.ones((4, 16))

    def f(flag, x):
        return jax.lax.cond(flag, lambda x: x @ jnp.ones((16, 16)), lambda x: x * 2, x)

    analysis = hlo.analyse(_compiled_text(f, jnp.asarray(True), x))
    assert analysis.flops == pytest.approx(0.5 * 2 * 4 * 16 * 16)


def test_conditional_branches_of_a_static_schedule_count_by_it():
    """A scan over constant flags (the encoder's local/global schedule): each
    branch counts as often as the flags take it, here the matmul 3 steps of
    24 (a constant that `as_text()` would elide)."""
    x, w = jnp.ones((4, 16)), jnp.ones((16, 16))

    def f(x, w):
        def step(c, flag):
            return jax.lax.cond(flag, lambda c: jnp.tanh(c @ w), lambda c: c * 2, c), None

        return jax.lax.scan(step, x, jnp.asarray([True, False, False, False, False, False] * 4))[0]

    analysis = hlo.analyse(_compiled_text(f, x, w))
    assert analysis.flops == pytest.approx(4 * 2 * 4 * 16 * 16)


def test_collectives_are_named_by_mesh_axes():
    mesh = Mesh(np.asarray(jax.devices()[:8]).reshape(2, 4), ("data", "fsdp"))
    x = jax.ShapeDtypeStruct((8, 64), jnp.float32, sharding=NamedSharding(mesh, P("data", "fsdp")))
    text = _compiled_text(lambda x: x.sum(axis=1), x, out_shardings=NamedSharding(mesh, P("data")))
    analysis = hlo.analyse(text, dict(mesh.shape))
    assert analysis.collectives["all-reduce"]["count"] >= 1
    assert set(analysis.collectives_by_axes) == {"all-reduce over fsdp"}
    groups = [[0, 1, 2, 3], [4, 5, 6, 7]]
    assert hlo.mesh_axes_of(groups, dict(mesh.shape), permute=False) == "fsdp"
    assert hlo.mesh_axes_of([[0, 4], [1, 5], [2, 6], [3, 7]], dict(mesh.shape), False) == "data"
    assert hlo.mesh_axes_of([list(range(8))], dict(mesh.shape), False) == "data+fsdp"
    assert hlo.mesh_axes_of([[0, 1], [1, 0]], dict(mesh.shape), permute=True) == "fsdp"


def test_target_platform_follows_the_mesh_and_export_not_the_host():
    assert attention.target_platforms() == ("cpu",)
    with attention.lowering_for(("cpu", "cuda")):
        assert attention.target_platforms() == ("cpu", "gpu")
        with pytest.raises(ConfigError, match="lowered for cpu, gpu"):
            attention.get_attention("pallas_gpu")(*(jnp.ones((1, 16, 1, 8)),) * 3)
    mesh = Mesh(np.asarray(jax.devices()[:1]), ("data",))
    with jax.set_mesh(mesh):
        assert attention.target_platforms() == ("cpu",)
        with pytest.raises(ConfigError, match="pallas_tpu.*needs a TPU"):
            attention.get_attention("pallas_tpu")(*(jnp.ones((1, 128, 1, 8)),) * 3)


@needs_libtpu
def test_target_platform_of_a_tpu_topology_mesh():
    devices = topology.devices("v5e:1x1")
    with jax.set_mesh(Mesh(np.asarray(devices), ("data",))):
        assert attention.target_platforms() == ("tpu",)


@needs_libtpu
def test_tiny_config_compiles_for_a_tpu_with_the_pallas_kernel():
    from nbs_jax.aot import report

    def compiled(attention):
        config = load_config(
            "nbs_tiny",
            [*TINY_MODEL, "resolution=(112,224)", f"model.attention={attention}",
             "model.scan_layers=true", "eval.batch_size=2"],
        )  # fmt: skip
        (row,) = report.compile_config(config, "v5e:1x1", functions=("forward",))
        return row

    row = compiled("pallas_tpu")
    assert row["function"] == "forward" and row["devices"] == 1 and row["fits"]
    assert 0 < row["peak_gib"] < row["hbm_per_chip_gib"] == 16
    assert row["attention_kernel"] == "tpu_custom_call"
    tokens = 2 * (1 + 4 + (112 // 14) * (224 // 14))  # joint tokens of a pair
    assert row["largest_square_buffer"] < tokens  # no (tokens x tokens) scores
    assert row["compile_s"] > 0 and row["roofline_step_s"] > 0
    # Above 1: the kernel pads each view's 133 tokens and the pair's 266 to
    # whole 128-token blocks, and its cost estimate counts the padded work.
    assert 0.8 < row["flops_ratio"] < 1.6, row["flops_ratio"]
    assert math.isfinite(row["mfu_bound"]) and 0 < row["mfu_bound"] <= 1
    plain = compiled("xla")  # the same forward materialises its global scores
    assert plain["attention_kernel"] is None and plain["largest_square_buffer"] == tokens


def test_out_of_memory_messages_give_the_bytes_needed():
    from nbs_jax.aot.report import hbm_needed

    gib = 1024**3
    message = (
        "RESOURCE_EXHAUSTED: Ran out of memory on HBM, the total memory required for HLO "
        "temporaries (51.96G) exceeds available HBM (15.75G)."
    )
    assert hbm_needed(message) == pytest.approx(51.96 * gib)
    assert hbm_needed("Used 20.81G of 15.48G hbm. Exceeded hbm capacity") == pytest.approx(
        20.81 * gib
    )
    assert hbm_needed("RESOURCE_EXHAUSTED: something else") is None


def test_splash_kernels_are_counted_from_their_shapes():
    """Splash attention carries no cost estimate: forward 4 and the fused
    backward 10 FLOPs per (B, H, Lq, Lk, D), from q's and k's shapes, with or
    without a batch axis (XLA drops a batch of one)."""

    def kernel(name, shape, operands):
        return hlo.Instruction(name, shape, "custom-call", operands, "")

    qk = "s8[1,1,1] f32[3,2,256,64] f32[3,2,128,64] f32[3,2,128,64]"
    fwd = kernel("splash_mha_fwd_segmented_residuals.4", "(f32[3,2,256,64])", qk)
    assert hlo._custom_flops(fwd) == 4 * 3 * 2 * 256 * 128 * 64
    fused = kernel("splash_mha_dkv_no_residuals.2", "(f32[3,1,2,256,64], f32[3,2,128,64])", qk)
    assert hlo._custom_flops(fused) == 10 * 3 * 2 * 256 * 128 * 64
    unbatched = kernel("splash_mha_fwd_residuals.5", "(f32[2,256,64])",
                       "s8[1,1,1] f32[2,256,64] f32[2,256,64] f32[2,256,64]")  # fmt: skip
    assert hlo._custom_flops(unbatched) == 4 * 2 * 256 * 256 * 64
