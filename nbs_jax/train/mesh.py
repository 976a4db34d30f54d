"""The device mesh: axes (data, fsdp, sequence, tensor), sized by the `mesh` config.

Each axis size is the product of an ICI part (devices inside one slice or
granule, `mesh.data`, `mesh.fsdp`, `mesh.tensor`) and a DCN part (across
slices, `mesh.dcn_data` ...). One ICI size may be -1, meaning "the devices
that are left"; one DCN size may be -1 likewise. With all DCN sizes 1 (the
default) the mesh is `mesh_utils.create_device_mesh` over all devices, which
is right for one TPU slice and for GPU nodes (devices are ordered by process,
so a node's GPUs are contiguous along the last axes). For TPU multislice set
`mesh.dcn_data=-1`: `mesh_utils.create_hybrid_device_mesh` then keeps the
heavy collectives (fsdp all-gathers, tensor all-reduces) inside a slice and
puts only the once-per-step gradient all-reduce of `data` on the slower DCN.
Without slice indices (GPU), or with one slice for all (multi-process CPU, one
multi-host TPU slice), the granules of a hybrid mesh are processes.

`sequence` (default 1) splits the encoder's tokens (nbs_jax.model.sequence_parallel):
its all-gathers of keys and values run in every attention layer, so it sits
next to `tensor` on the fast inner axes. Configs written before it existed lack
`mesh.sequence` and `mesh.dcn_sequence`; they read as 1.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import jax
import numpy as np
from jax.experimental import mesh_utils
from jax.sharding import Mesh

from nbs_jax.config import ConfigDict
from nbs_jax.errors import ConfigError

MESH_AXES = ("data", "fsdp", "sequence", "tensor")


def _resolve(sizes: Sequence[int], total: int, keys: Sequence[str], what: str) -> tuple[int, ...]:
    """Fills in one -1 so that the sizes multiply to `total`."""
    sizes = [int(s) for s in sizes]
    for key, s in zip(keys, sizes, strict=True):
        if s == 0 or s < -1:
            raise ConfigError(f"{key} must be a positive size or -1 (the rest), got {s}")
    free = [i for i, s in enumerate(sizes) if s == -1]
    if len(free) > 1:
        raise ConfigError(
            f"at most one of {', '.join(keys)} may be -1 (the rest), got {sizes}; e.g. "
            f"--set {keys[0]}=1 --set {keys[1]}=-1 gives the rest to {keys[1]}"
        )
    fixed = math.prod(s for s in sizes if s != -1)
    if free:
        if total % fixed:
            raise ConfigError(
                f"{what}: {total} cannot be split as {dict(zip(keys, sizes, strict=True))}"
            )
        sizes[free[0]] = total // fixed
    if math.prod(sizes) != total:
        raise ConfigError(
            f"{what}: {dict(zip(keys, sizes, strict=True))} multiply to {math.prod(sizes)}, "
            f"but there are {total}"
        )
    return tuple(sizes)


def _granules(devices: Sequence[jax.Device]) -> tuple[int, bool]:
    """Number of slices (TPU multislice) or else of processes, and which it was."""
    slices = {getattr(d, "slice_index", None) for d in devices}
    # Multi-process CPU (and one multi-host slice) gives every device slice 0:
    # then the processes are the granules.
    if None not in slices and len(slices) > 1:
        return len(slices), False
    return len({d.process_index for d in devices}), True


def mesh_shape(
    mesh_config: ConfigDict, devices: Sequence[jax.Device] | None = None
) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(ICI shape, DCN shape) over MESH_AXES for `devices` (default: all)."""
    devices = list(jax.devices() if devices is None else devices)
    dcn_keys = [f"mesh.dcn_{a}" for a in MESH_AXES]
    dcn_config = [mesh_config[f"dcn_{a}"] for a in MESH_AXES]
    if all(s == 1 for s in dcn_config):
        dcn = (1,) * len(MESH_AXES)
    else:
        granules, _ = _granules(devices)
        dcn = _resolve(dcn_config, granules, dcn_keys, "slices/processes")
    per_granule = len(devices) // math.prod(dcn)
    ici_keys = [f"mesh.{a}" for a in MESH_AXES]
    ici_config = [mesh_config[a] for a in MESH_AXES]
    ici = _resolve(ici_config, per_granule, ici_keys, "devices per slice")
    return ici, dcn


def device_grid(mesh_config: ConfigDict, devices: Sequence[jax.Device]) -> np.ndarray:
    """The devices laid out as an array of shape data x fsdp x sequence x tensor."""
    devices = list(devices)
    ici, dcn = mesh_shape(mesh_config, devices)
    if math.prod(dcn) > 1:
        _, by_process = _granules(devices)
        return mesh_utils.create_hybrid_device_mesh(
            ici, dcn, devices, process_is_granule=by_process, allow_split_physical_axes=True
        )
    return mesh_utils.create_device_mesh(ici, devices, allow_split_physical_axes=True)


def make_mesh(mesh_config: ConfigDict, devices: Sequence[jax.Device] | None = None) -> Mesh:
    """The (data, fsdp, sequence, tensor) mesh of `mesh_config` over `devices` (default: all)."""
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(device_grid(mesh_config, devices)), MESH_AXES)


def describe(mesh: Mesh) -> str:
    sizes = ", ".join(f"{name}={size}" for name, size in mesh.shape.items())
    return f"mesh({sizes}) over {mesh.size} devices in {jax.process_count()} process(es)"
