"""TPU topologies to compile for from a CPU host, and the chips' peaks.

`devices("v5p:4x4x4")` returns compile-only devices of that slice from
libtpu (`jax.experimental.topologies.get_topology_desc`): `jax.jit(...)
.lower(...).compile()` over a mesh of them runs the real XLA:TPU compiler,
with no TPU attached. The keyword arguments follow MaxText's
`accelerator_to_spec_map.py`: megacore chips (v4, v5p) count one device per
chip, two TensorCores fused; TPU7x exposes two devices per chip.

The peaks (`CHIPS`) feed the roofline of `nbs compile`. Each figure is the
chip's datasheet value from the Cloud TPU documentation
(docs.cloud.google.com/tpu/docs/{v4,v5e,v5p,v6e,tpu7x}), except v4's ICI
bandwidth, which that page does not give: the JAX scaling book's 6 links of
90 GB/s bidirectional (jax-ml/scaling-book, "How to think about TPUs").
ICI figures are per chip, bidirectional, all links together.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import re

import jax

from nbs_jax.errors import ConfigError

GIB = 1024**3


@dataclasses.dataclass(frozen=True)
class Chip:
    name: str
    bf16_flops: float  # dense bf16 FLOP/s per chip
    hbm_bytes: float  # HBM per chip
    hbm_bandwidth: float  # bytes/s per chip
    ici_bandwidth: float  # bytes/s per chip, bidirectional, all links
    ndim: int  # topology dimensions: 3 (torus) or 2
    devices_per_chip: int = 1
    chip_config: str = "default"  # libtpu's chip_config_name
    libtpu_name: str = ""  # the generation as libtpu spells it, if not `name`

    @property
    def hbm_per_device(self) -> float:
        return self.hbm_bytes / self.devices_per_chip

    @property
    def flops_per_device(self) -> float:
        return self.bf16_flops / self.devices_per_chip


CHIPS: dict[str, Chip] = {
    "v4": Chip("v4", 275e12, 32 * GIB, 1200e9, 540e9, 3, chip_config="megacore"),
    "v5e": Chip("v5e", 197e12, 16 * GIB, 819e9, 400e9, 2),
    "v5p": Chip("v5p", 459e12, 95 * GIB, 2765e9, 1200e9, 3, chip_config="megacore"),
    "v6e": Chip("v6e", 918e12, 32 * GIB, 1638e9, 800e9, 2),
    "tpu7x": Chip("tpu7x", 2307e12, 192 * GIB, 7380e9, 1200e9, 3, devices_per_chip=2),
}

_NAME = re.compile(r"([a-z0-9]+):(\d+(?:x\d+)*)")


@dataclasses.dataclass(frozen=True)
class Topology:
    chip: Chip
    dims: tuple[int, ...]

    @property
    def name(self) -> str:
        return f"{self.chip.name}:{'x'.join(map(str, self.dims))}"

    @property
    def chips(self) -> int:
        n = 1
        for d in self.dims:
            n *= d
        return n

    @property
    def wrap(self) -> tuple[bool, bool, bool]:
        """Which dimensions close into a torus (MaxText's table): a 3D slice
        from 4x4x4 up in every dimension, a 2D slice in a dimension of 16."""
        if self.chip.ndim == 3:
            full = all(d >= 4 and d % 4 == 0 for d in self.dims)
            return (full, full, full)
        return (self.dims[0] == 16, self.dims[1] == 16, False)


def parse(name: str) -> Topology:
    """'v5p:4x4x4' -> Topology; a one-line ConfigError naming the valid forms."""
    valid = ", ".join(f"{c.name}:{'x'.join(['N'] * c.ndim)}" for c in CHIPS.values())
    m = _NAME.fullmatch(name.strip().lower())
    if m is None or m.group(1) not in CHIPS:
        raise ConfigError(f"unknown TPU topology {name!r}; valid: {valid} (e.g. v5p:4x4x4)")
    chip = CHIPS[m.group(1)]
    dims = tuple(int(d) for d in m.group(2).split("x"))
    if len(dims) != chip.ndim or min(dims) < 1:
        raise ConfigError(
            f"TPU topology {name!r}: {chip.name} takes {chip.ndim} positive dimensions "
            f"({chip.name}:{'x'.join(['N'] * chip.ndim)}); valid: {valid}"
        )
    return Topology(chip, dims)


def require_libtpu() -> None:
    if importlib.util.find_spec("libtpu") is None:
        raise ConfigError(
            "compiling for a TPU topology needs libtpu, which matches the installed jax: "
            "pip install -e '.[tpu]'"
        )


def devices(topology: Topology | str) -> list[jax.Device]:
    """Compile-only devices of a TPU slice (no TPU needed; libtpu is)."""
    topo = parse(topology) if isinstance(topology, str) else topology
    require_libtpu()
    from jax.experimental.topologies import get_topology_desc

    dims = topo.dims if topo.chip.ndim == 3 else (*topo.dims, 1)
    bounds = tuple(min(2, d) for d in dims[:2]) + (1,)
    try:
        desc = get_topology_desc(
            topology_name=f"{topo.chip.libtpu_name or topo.chip.name}:"
            + "x".join(map(str, topo.dims)),
            platform="tpu",
            chip_config_name=topo.chip.chip_config,
            chips_per_host_bounds=bounds,
            num_slices=1,
            wrap=topo.wrap,
        )
    except jax.errors.JaxRuntimeError as e:
        if "lockfile" in str(e):  # libtpu admits one process per host
            raise ConfigError(
                "libtpu is in use by another process on this host (one at a time: "
                "/tmp/libtpu_lockfile); wait for it to finish"
            ) from e
        raise ConfigError(f"libtpu could not make the topology {topo.name}: {e}") from e
    return list(desc.devices)
