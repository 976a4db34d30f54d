"""`nbs compile`: a config's programs compiled for a TPU slice, without one.

For each of the train step (loss, Muon-AdamW, clipping, donation), the eval
step and the inference forward, built by the same code a pod run uses over a
mesh of the topology's compile-only devices (`nbs_jax.aot.topology`), from
abstract inputs (no weights), it reports per device:

- HBM: arguments, outputs, temporaries and the peak, against the chip's HBM;
- FLOPs: compiled (from the HLO, loop bodies times their trip counts:
  `nbs_jax.aot.hlo`) against the ideal, the step's model FLOPs (forward and
  backward, plus remat's recomputation) divided by the devices, plus Newton-
  Schulz's share (all of it per device when it is replicated);
- HBM bytes and collectives by kind and mesh axes;
- a roofline lower bound on the step time, max(FLOPs / peak, HBM bytes /
  bandwidth, collective bytes / ICI bandwidth), and the MFU it allows;
- the compile time, and the attention kernel's custom call, if any.
"""

from __future__ import annotations

import dataclasses
import math
import pickle
import re
import time
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from nbs_jax.aot import hlo
from nbs_jax.aot.topology import GIB, Topology, devices, parse
from nbs_jax.config import ConfigDict, apply_overrides
from nbs_jax.cost import forward_cost
from nbs_jax.model import abstract_params, build_model
from nbs_jax.model.config import ModelConfig
from nbs_jax.optim import build_optimizer, matrix_specs
from nbs_jax.optim.muon import _is_spec
from nbs_jax.train import mesh as mesh_lib
from nbs_jax.train import partitioning
from nbs_jax.train.state import state_shardings
from nbs_jax.train.step import make_eval_step, make_train_step

FUNCTIONS = ("train_step", "eval_step", "forward")

# Custom-call targets of the attention kernels this project can lower to.
# (A Pallas Triton kernel compiles to "__gpu$xla.gpu.triton" for XLA:GPU.)
KERNEL_TARGETS = (
    "tpu_custom_call",
    "__cudnn$fmha",
    "triton_kernel_call",
    "__gpu$xla.gpu.triton",
    "nbs_jax_fused",
)


@dataclasses.dataclass(frozen=True)
class Ideal:
    """Model FLOPs of one call, whole (not per device)."""

    model: float  # forward (+ backward) of the network, no recomputation
    remat: float  # what remat recomputes
    newton_schulz: float  # the optimizer's orthogonalisation (train step only)


def newton_schulz_flops(config: ConfigDict) -> float:
    """steps x (4 m^2 n + 2 m^3) per Muon matrix (m <= n), over every matrix."""
    if config.optim.optimizer != "muon_adamw":
        return 0.0
    # Plain attention: the same parameters, traceable on this host.
    shapes = abstract_params(config, build_model(config, attention="xla"))
    specs = matrix_specs(shapes, config.optim.muon_on_convs)
    total = 0.0
    for spec, leaf in zip(
        jax.tree.leaves(specs, is_leaf=_is_spec),
        jax.tree.leaves(jax.tree.map(lambda s, x: x, specs, shapes, is_leaf=_is_spec)),
        strict=True,
    ):
        if spec is None:
            continue
        fan_in, fan_out = spec.fans(leaf.shape)
        m, n = sorted((fan_in, fan_out))
        count = math.prod(leaf.shape[a] for a in spec.batch)
        total += count * config.optim.muon.ns_steps * (4 * m * m * n + 2 * m**3)
    return total


def ideal_flops(config: ConfigDict, function: str) -> Ideal:
    cost = forward_cost(config)  # one pair, plain attention, unrolled
    m = ModelConfig.from_config(config.model)
    if function != "train_step":
        return Ideal(cost.flops_forward * config.eval.batch_size, 0.0, 0.0)
    pairs = config.train.batch_size
    encoder = cost.encoder_linear_flops + cost.attention_flops
    remat = 0.0
    if m.remat and m.remat_policy == "nothing_saveable":
        remat += encoder
    elif m.remat and m.remat_policy == "dots_with_no_batch_dims_saveable":
        remat += cost.attention_flops
    varying = 0 < len(m.global_layers) < m.depth
    if m.scan_layers and varying and not (m.remat and m.remat_policy != "dots_saveable"):
        remat += cost.attention_flops  # the traced scope's attention core
    if m.decoder_remat:
        remat += cost.decoder_flops
    return Ideal(3 * cost.flops_forward * pairs, remat * pairs, newton_schulz_flops(config))


def _batch_spec(config: ConfigDict, batch: int, images: jnp.dtype) -> dict[str, Any]:
    h, w = config.resolution
    return {
        "left": jax.ShapeDtypeStruct((batch, h, w, 3), images),
        "right": jax.ShapeDtypeStruct((batch, h, w, 3), images),
        "disparity": jax.ShapeDtypeStruct((batch, h, w), jnp.float32),
        "valid": jax.ShapeDtypeStruct((batch, h, w), jnp.bool_),
    }


def _for_target(config: ConfigDict) -> ConfigDict:
    """The config as the accelerator run would resolve it: Muon's "auto"
    Newton-Schulz dtype is bf16 there (the host here is a CPU)."""
    config = ConfigDict(config.to_dict(), type_safe=False)
    if config.optim.muon.ns_dtype == "auto":
        config = apply_overrides(config, ["optim.muon.ns_dtype=bfloat16"])
    return config


def lower_all(config: ConfigDict, mesh: jax.sharding.Mesh, functions=FUNCTIONS) -> dict:
    """function name -> its `jax.stages.Lowered` over `mesh`. Everything is
    abstract (the mesh's devices may be compile-only ones), and traced under
    the mesh, so the attention kernels see the platform compiled for."""
    with jax.set_mesh(mesh):
        return _lower_all(config, mesh, functions)


def _lower_all(config: ConfigDict, mesh: jax.sharding.Mesh, functions) -> dict:
    rules = partitioning.logical_rules(config.mesh, mesh)
    model = build_model(config)
    params = abstract_params(config, model)
    tx, schedules = build_optimizer(config, params)
    abstract, shardings = state_shardings(model, config, tx, mesh, rules)
    lowered = {}
    if "train_step" in functions:
        step = make_train_step(model, config, tx, schedules, mesh, rules, shardings)
        spec = _batch_spec(config, config.train.batch_size, jnp.uint8)
        lowered["train_step"] = step.jitted.lower(abstract, spec)
    if "eval_step" in functions:
        step = make_eval_step(model, mesh, rules, shardings.params)
        spec = _batch_spec(config, config.eval.batch_size, jnp.uint8)
        lowered["eval_step"] = step.jitted.lower(abstract.params, spec)
    if "forward" in functions:
        batch_sh = partitioning.batch_sharding(mesh, rules)

        def forward(p, left, right):
            with nn.logical_axis_rules(rules):
                return model.apply({"params": p}, left, right)

        jitted = jax.jit(
            forward, in_shardings=(shardings.params, batch_sh, batch_sh), out_shardings=batch_sh
        )
        image = _batch_spec(config, config.eval.batch_size, jnp.float32)["left"]
        lowered["forward"] = jitted.lower(params, image, image)
    return lowered


def _memory(compiled: Any) -> dict[str, float]:
    m = compiled.memory_analysis()
    args = float(m.argument_size_in_bytes)
    out = float(m.output_size_in_bytes)
    alias = float(m.alias_size_in_bytes)
    temp = float(m.temp_size_in_bytes)
    peak = float(getattr(m, "peak_memory_in_bytes", 0) or 0) or args + out - alias + temp
    return {"arguments": args, "outputs": out, "aliased": alias, "temporaries": temp, "peak": peak}


def _xla_cost(compiled: Any) -> dict[str, float]:
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    if not cost:  # XLA:GPU's deviceless executables have none
        return {"flops": 0.0, "bytes": 0.0}
    return {"flops": float(cost.get("flops", 0.0)), "bytes": float(cost.get("bytes accessed", 0.0))}


# XLA:TPU's wordings: "... memory required for HLO temporaries (51.96G)
# exceeds available HBM (15.75G)" and "Used 20.81G of 15.48G hbm".
_USED = re.compile(r"(?:required for [^(]*\(|Used )([\d.]+)([KMGT]?)")
_UNITS = {"": 1, "K": 1024, "M": 1024**2, "G": GIB, "T": 1024 * GIB}


def hbm_needed(message: str) -> float | None:
    """Bytes per device that XLA:TPU's out-of-memory error says the program
    needs (at least: temporaries alone, in one wording), None if it does not
    say."""
    m = _USED.search(message)
    return float(m.group(1)) * _UNITS[m.group(2)] if m else None


def _header(
    function: str, config: ConfigDict, topo: Topology, mesh: jax.sharding.Mesh
) -> dict[str, Any]:
    """What every row says of itself: the function, config, slice and mesh."""
    return {
        "function": function,
        "config": config.name,
        "topology": topo.name,
        "chips": topo.chips,
        "devices": mesh.size,
        "mesh": dict(mesh.shape),
        "attention": config.model.attention,
        "hbm_per_chip_gib": topo.chip.hbm_per_device / GIB,
    }


def _does_not_fit(
    function: str,
    config: ConfigDict,
    topo: Topology,
    mesh: jax.sharding.Mesh,
    message: str,
    compile_s: float,
) -> dict[str, Any]:
    """The row of a program that the compiler refused for want of HBM."""
    needed = hbm_needed(message)
    return {
        **_header(function, config, topo, mesh),
        "peak_gib": None if needed is None else needed / GIB,
        "fits": False,
        "error": next((x for x in message.splitlines() if "hbm" in x), message.splitlines()[0]),
        "compile_s": compile_s,
    }


def report_one(
    function: str,
    lowered: Any,
    config: ConfigDict,
    topo: Topology,
    mesh: jax.sharding.Mesh,
    hlo_dir: str | Path | None = None,
) -> tuple[dict[str, Any], Any]:
    t0 = time.perf_counter()
    try:
        with jax.set_mesh(mesh):
            compiled = lowered.compile()
    except jax.errors.JaxRuntimeError as e:
        if "RESOURCE_EXHAUSTED" not in str(e):
            raise
        return _does_not_fit(function, config, topo, mesh, str(e), time.perf_counter() - t0), None
    compile_s = time.perf_counter() - t0
    text = hlo.compiled_text(compiled)
    if hlo_dir is not None:
        Path(hlo_dir).mkdir(parents=True, exist_ok=True)
        (Path(hlo_dir) / f"{function}.hlo.txt").write_text(text)
    ndev = mesh.size
    chip = topo.chip
    memory = _memory(compiled)
    analysis = hlo.analyse(text, dict(mesh.shape))
    ideal = ideal_flops(config, function)
    distributed = config.optim.muon.distributed and ndev > 1
    ns = ideal.newton_schulz / ndev if distributed else ideal.newton_schulz
    ideal_per_device = (ideal.model + ideal.remat) / ndev + ns
    collective_bytes = sum(c["bytes"] for c in analysis.collectives.values())
    times = {
        "compute": analysis.flops / chip.flops_per_device,
        "hbm": analysis.hbm_bytes / (chip.hbm_bandwidth / chip.devices_per_chip),
        "ici": collective_bytes / (chip.ici_bandwidth / chip.devices_per_chip),
    }
    roofline = max(times.values())
    kernel = next((t for t in analysis.custom_calls if t.startswith(KERNEL_TARGETS)), None)
    row = {
        **_header(function, config, topo, mesh),
        "memory_gib": {k: v / GIB for k, v in memory.items()},
        "peak_gib": memory["peak"] / GIB,
        "fits": memory["peak"] <= chip.hbm_per_device,
        "flops_per_chip": analysis.flops,
        "ideal_flops_per_chip": ideal_per_device,
        "model_flops_per_chip": ideal.model / ndev,
        "newton_schulz_flops_per_chip": ns,
        "flops_ratio": analysis.flops / ideal_per_device if ideal_per_device else None,
        "xla_cost_analysis": _xla_cost(compiled),
        "hbm_bytes_per_chip": analysis.hbm_bytes,
        "collectives": analysis.collectives,
        "collectives_by_axes": analysis.collectives_by_axes,
        "roofline_s": times,
        "roofline_step_s": roofline,
        "mfu_bound": (ideal.model / ndev) / (roofline * chip.flops_per_device)
        if roofline
        else None,
        "attention_kernel": kernel,
        "custom_calls": analysis.custom_calls,
        "largest_square_buffer": analysis.largest_square(),
        "unknown_trip_counts": analysis.unknown_trip_counts,
        "compile_s": compile_s,
    }
    return row, compiled


def compile_config(
    config: ConfigDict,
    topology: str,
    functions=FUNCTIONS,
    save: str | Path | None = None,
    hlo_dir: str | Path | None = None,
) -> list[dict[str, Any]]:
    """Every function of `functions` compiled for `topology`: one report row each.
    `save` writes the serialized train-step executable (pickle of
    `jax.experimental.serialize_executable.serialize`); `hlo_dir` receives each
    function's optimized HLO text."""
    topo = parse(topology)
    config = _for_target(config)
    devs = devices(topo)
    mesh = mesh_lib.make_mesh(config.mesh, devs)
    rows = []
    for name, lowered in lower_all(config, mesh, functions).items():
        row, compiled = report_one(name, lowered, config, topo, mesh, hlo_dir)
        rows.append(row)
        if save and name == "train_step" and compiled is not None:
            from jax.experimental.serialize_executable import serialize

            Path(save).write_bytes(pickle.dumps(serialize(compiled)))
    return rows


def _gib(x: float) -> str:
    return f"{x:.2f}"


def _size(n: float) -> str:
    for unit, scale in (("GiB", GIB), ("MiB", 1024**2), ("KiB", 1024)):
        if n >= 0.1 * scale:
            return f"{n / scale:.2f} {unit}"
    return f"{n:.0f} B"


def format_row(row: dict[str, Any]) -> str:
    if "error" in row:
        needed = "" if row["peak_gib"] is None else f"needs >= {_gib(row['peak_gib'])} of "
        return (
            f"== {row['function']}: {row['config']} on {row['topology']} ({row['devices']} "
            f"devices, mesh {row['mesh']}, attention {row['attention']}): DOES NOT FIT, "
            f"{needed}{_gib(row['hbm_per_chip_gib'])} GiB per chip (after "
            f"{row['compile_s']:.0f} s)\n  {row['error']}"
        )
    lines = [
        f"== {row['function']}: {row['config']} on {row['topology']} ({row['devices']} devices, "
        f"mesh {row['mesh']}, attention {row['attention']}), compiled in {row['compile_s']:.1f} s",
        f"  HBM per chip  peak {_gib(row['peak_gib'])} of {_gib(row['hbm_per_chip_gib'])} GiB "
        f"({'fits' if row['fits'] else 'DOES NOT FIT'}): "
        + ", ".join(f"{k} {_gib(v)}" for k, v in row["memory_gib"].items() if k != "peak"),
        f"  FLOPs per chip  compiled {row['flops_per_chip']:.4g}, ideal "
        f"{row['ideal_flops_per_chip']:.4g} (ratio {row['flops_ratio']:.3f}; model "
        f"{row['model_flops_per_chip']:.4g}, "
        f"Newton-Schulz {row['newton_schulz_flops_per_chip']:.4g})",
        f"  HBM traffic per chip  {_size(row['hbm_bytes_per_chip'])}",
    ]
    for kind, c in row["collectives"].items():
        if c["count"]:
            lines.append(f"  {kind:>15}: {c['count']:.0f} x, {_size(c['bytes'])}")
    for key, c in sorted(row["collectives_by_axes"].items()):
        lines.append(f"  {key:>30}: {c['count']:.0f} x, {_size(c['bytes'])}")
    t = row["roofline_s"]
    lines.append(
        f"  roofline  {row['roofline_step_s'] * 1e3:.1f} ms (compute {t['compute'] * 1e3:.1f}, "
        f"HBM {t['hbm'] * 1e3:.1f}, ICI {t['ici'] * 1e3:.1f}); MFU bound "
        f"{(row['mfu_bound'] or 0):.2f}"
    )
    lines.append(
        f"  attention kernel {row['attention_kernel']}; largest square buffer "
        f"{row['largest_square_buffer']}"
    )
    return "\n".join(lines)
