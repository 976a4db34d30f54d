"""`nbs export`: the jitted forward pass as a serialized `jax.export` module.

The module is StableHLO for one fixed (batch, height, width), lowered for the
requested platforms (by default CPU and CUDA, so a bundle written on a laptop
runs on a GPU server). Weights are either folded in as constants (one
self-contained file) or passed as arguments and stored next to it as .npz
(small module; the same export serves any checkpoint of the architecture).
`nbs_jax.inference.bundle_runner` reads the bundle back with only jax and numpy.

The compiled CPU attention kernel (nbs_jax.kernels, "fused_cpu") is an XLA
custom call that only a process which registered it can run, and that
`jax.export` refuses to serialize; a bundle must run anywhere. So the forward
is traced under `nbs_jax.kernels.disabled()`: "auto" lowers to "rows" for CPU
(and "xla" elsewhere), pure JAX whether or not the kernel is built, and
"fused_cpu" is refused.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import export as jax_export

from nbs_jax import kernels
from nbs_jax.config import ConfigDict, config_to_dict, model_only_config, parse_resolution
from nbs_jax.errors import ConfigError
from nbs_jax.inference import bundle_runner as bundle
from nbs_jax.inference.predictor import check_resolution, model_forward
from nbs_jax.ops.attention import lowering_for
from nbs_jax.storage import run_path

WEIGHT_MODES = ("embedded", "separate")
PLATFORMS = ("cpu", "cuda", "rocm", "tpu")
DEFAULT_PLATFORMS = ("cpu", "cuda")


def export_forward(
    config: ConfigDict,
    params: Any,
    *,
    batch: int,
    resolution: tuple[int, int],
    dtype: str | None = None,
    attention: str | None = None,
    weights: str = "embedded",
    platforms: Sequence[str] = DEFAULT_PLATFORMS,
) -> jax_export.Exported:
    """Lowers `(left, right) -> disparity` (or `(params, left, right)` for
    separate weights) for float32 (batch, H, W, 3) inputs."""
    if weights not in WEIGHT_MODES:
        raise ConfigError(f"--weights must be one of {WEIGHT_MODES}, got {weights!r}")
    if batch < 1:
        raise ConfigError(f"--batch must be at least 1, got {batch}")
    attention = attention or config.model.attention
    platforms = tuple(p.lower() for p in platforms)
    if unknown := sorted(set(platforms) - set(PLATFORMS)):
        raise ConfigError(f"unknown platform(s) {unknown}; choose from {PLATFORMS}")
    kernel_platforms = {"cudnn": {"cuda"}, "pallas_gpu": {"cuda", "rocm"}, "pallas_tpu": {"tpu"}}
    if attention in kernel_platforms and set(platforms) - kernel_platforms[attention]:
        raise ConfigError(
            f"attention {attention!r} lowers only for {sorted(kernel_platforms[attention])}, "
            f"not for {platforms}"
        )
    if attention == "fused_cpu":
        raise ConfigError(
            "attention 'fused_cpu' is a custom call that an exported module cannot carry; "
            "'auto' exports 'rows' for CPU and 'xla' for the other platforms"
        )
    h, w = check_resolution(resolution, config.model.patch_size)
    forward = model_forward(config, dtype=dtype, attention=attention)
    image = jax.ShapeDtypeStruct((batch, h, w, 3), jnp.float32)
    if weights == "embedded":
        params = jax.tree.map(jnp.asarray, params)
        fn, args = jax.jit(functools.partial(forward, params)), (image, image)
    else:
        abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), params)
        fn, args = jax.jit(forward), (abstract, image, image)
    # Pure JAX (no CPU kernel's custom call in the module), and the hardware
    # kernels check the platforms exported for, not this host's.
    with kernels.disabled(), lowering_for(platforms):
        return jax_export.export(fn, platforms=platforms)(*args)


def export_checkpoint(checkpoint: str | Path, output: str | Path, **options: Any) -> list[Path]:
    """Exports a checkpoint's forward pass to `output` (`options`: those of
    `write_export`); returns the files written."""
    from nbs_jax.checkpoint import load_checkpoint

    config, params = load_checkpoint(checkpoint)
    return write_export(config, params, output, checkpoint=checkpoint, **options)


def write_export(
    config: ConfigDict,
    params: Any,
    output: str | Path,
    *,
    batch: int = 1,
    resolution: str | tuple[int, int] | None = None,
    dtype: str | None = None,
    attention: str | None = None,
    weights: str = "embedded",
    platforms: Sequence[str] = DEFAULT_PLATFORMS,
    checkpoint: str | Path | None = None,
) -> list[Path]:
    """`export_forward` written as a bundle at `output`; returns the files written."""
    h, w = parse_resolution(resolution) if resolution is not None else tuple(config.resolution)
    exported = export_forward(
        config,
        params,
        batch=batch,
        resolution=(h, w),
        dtype=dtype,
        attention=attention,
        weights=weights,
        platforms=platforms,
    )
    meta = {
        "batch": batch,
        "height": h,
        "width": w,
        "dtype": dtype or config.model.dtype,
        "attention": attention or config.model.attention,
        "platforms": list(exported.platforms),
        "checkpoint": None if checkpoint is None else str(run_path(checkpoint)),
        "config": config_to_dict(model_only_config(config)),
        "jax_version": jax.__version__,
        "inputs": "left, right: float32 (batch, height, width, 3) RGB in [0, 1]",
        "output": "disparity: float32 (batch, height, width), pixels of the left view",
    }
    return bundle.write_bundle(output, exported, meta, params if weights == "separate" else None)


def verify_bundle(
    path: str | Path, config: ConfigDict, params: Any, *, pairs: int = 2, seed: int = 0
) -> float:
    """Max abs difference (pixels) between the bundle at `path`, run on this
    machine, and the live forward pass (same dtype and attention), on random pairs."""
    model = bundle.ExportedStereo(path)
    h, w = model.resolution
    rng = np.random.default_rng(seed)
    left, right = rng.uniform(0, 1, (2, pairs, h, w, 3)).astype(np.float32)
    forward = model_forward(config, dtype=model.meta["dtype"], attention=model.meta["attention"])
    expected = np.asarray(jax.jit(forward)(params, left, right))
    return float(np.abs(model(left, right).astype(np.float64) - expected).max())
