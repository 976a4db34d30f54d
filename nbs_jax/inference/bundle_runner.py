"""Runs an `nbs export` bundle with nothing but jax and numpy.

This file imports nothing from nbs_jax, so it can be copied next to a
`model.jax` and used where the training code is not installed:

    from bundle_runner import ExportedStereo
    model = ExportedStereo("model.jax")
    disparity = model(left, right)  # (N, H, W) float32 pixels

A bundle is a zip archive holding

    meta.json    what the function expects (batch, height, width, dtype, ...)
    module.bin   the serialized `jax.export.Exported` (StableHLO + calling convention)

and, for `weights: separate`, a `<name>.weights.npz` next to it whose keys are
'/'-joined parameter paths. The exported function is `f(left, right)` with the
weights baked in as constants, or `f(params, left, right)` with them as
arguments; `left`/`right` are float32 (batch, height, width, 3) in [0, 1] at
exactly the exported size (resizing to it is the caller's job) and the result
is disparity in pixels, (batch, height, width) float32.
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
from jax import export as jax_export

FORMAT = "nbs-export/1"
META_ENTRY = "meta.json"
MODULE_ENTRY = "module.bin"
WEIGHTS_SUFFIX = ".weights.npz"


def weights_path(bundle: str | Path) -> Path:
    """Where the separate weights of a bundle live: model.jax -> model.weights.npz."""
    bundle = Path(bundle)
    return bundle.with_name(bundle.stem + WEIGHTS_SUFFIX)


def flatten_params(params: Mapping[str, Any], prefix: str = "") -> dict[str, np.ndarray]:
    """Nested dicts -> {'encoder/block_00/attn/query/kernel': array, ...}."""
    flat: dict[str, np.ndarray] = {}
    for key, value in params.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(flatten_params(value, f"{name}/"))
        else:
            flat[name] = np.asarray(value)
    return flat


def unflatten_params(flat: Mapping[str, np.ndarray]) -> dict[str, Any]:
    nested: dict[str, Any] = {}
    for name, value in flat.items():
        *parents, leaf = name.split("/")
        node = nested
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return nested


def write_bundle(
    path: str | Path,
    exported: jax_export.Exported,
    meta: Mapping[str, Any],
    params: Mapping[str, Any] | None = None,
) -> list[Path]:
    """Writes a bundle (and its weights file when `params` is given); returns the paths."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"format": FORMAT, **meta, "weights": "separate" if params is not None else "embedded"}
    written = [path]
    if params is not None:
        meta["weights_file"] = weights_path(path).name
        np.savez(weights_path(path), **flatten_params(params))
        written.append(weights_path(path))
    # Stored, not deflated: embedded weights are incompressible floats.
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as zf:
        zf.writestr(META_ENTRY, json.dumps(meta, indent=2, sort_keys=True))
        zf.writestr(MODULE_ENTRY, bytes(exported.serialize()))
    return written


def read_bundle(path: str | Path) -> tuple[dict[str, Any], jax_export.Exported]:
    """(meta, Exported) of a bundle; ValueError naming the file if it is not one."""
    try:
        with zipfile.ZipFile(path) as zf:
            meta = json.loads(zf.read(META_ENTRY))
            blob = zf.read(MODULE_ENTRY)
    except (OSError, KeyError, zipfile.BadZipFile, json.JSONDecodeError) as e:
        raise ValueError(f"{path} is not an nbs export bundle: {e}") from e
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path}: unknown bundle format {meta.get('format')!r}, want {FORMAT!r}")
    return meta, jax_export.deserialize(bytearray(blob))


def _as_float_batch(images: Any, role: str, shape: tuple[int, int]) -> np.ndarray:
    x = np.asarray(images)
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4 or x.shape[-1] != 3 or x.shape[1:3] != shape:
        raise ValueError(
            f"{role}: expected (N, {shape[0]}, {shape[1]}, 3) or ({shape[0]}, {shape[1]}, 3) "
            f"images, got {x.shape}; resize them to the exported size first"
        )
    if x.dtype == np.uint8:
        return x.astype(np.float32) / 255.0
    return x.astype(np.float32)


class ExportedStereo:
    """An exported NBS forward pass. Call it with any number of pairs; they run
    in chunks of the exported batch size, the last one zero-padded."""

    def __init__(self, path: str | Path, weights: str | Path | None = None):
        self.path = Path(path)
        self.meta, self.exported = read_bundle(self.path)
        platform = jax.default_backend()  # "cpu", "gpu" or "tpu"
        platforms = tuple(p.lower() for p in self.exported.platforms)
        runnable = {"gpu": ("cuda", "rocm")}.get(platform, (platform,))
        if not set(runnable) & set(platforms):
            raise ValueError(
                f"{self.path} was exported for {', '.join(platforms)}, this jax runs on {platform}"
            )
        self.batch = int(self.meta["batch"])
        self.resolution = (int(self.meta["height"]), int(self.meta["width"]))
        self._params = None
        if self.meta["weights"] == "separate":
            file = Path(weights) if weights else self.path.with_name(self.meta["weights_file"])
            with np.load(file) as npz:
                self._params = jax.device_put(unflatten_params({k: npz[k] for k in npz.files}))
        elif weights is not None:
            raise ValueError(f"{self.path} has its weights embedded; do not pass weights=")
        self._call = jax.jit(self.exported.call)

    def forward(self, left: np.ndarray, right: np.ndarray) -> jax.Array:
        """One exported-size batch of float32 images -> (batch, H, W) disparity."""
        args = (left, right) if self._params is None else (self._params, left, right)
        return self._call(*args)

    def __call__(self, left: Any, right: Any) -> np.ndarray:
        """(N, H, W, 3) or (H, W, 3) uint8 / [0, 1] float images -> float32 disparity,
        (N, H, W) or (H, W)."""
        single = np.ndim(left) == 3
        left = _as_float_batch(left, "left", self.resolution)
        right = _as_float_batch(right, "right", self.resolution)
        if left.shape != right.shape:
            raise ValueError(f"left {left.shape} and right {right.shape} differ")
        outputs = []
        for start in range(0, len(left), self.batch):
            chunk = slice(start, start + self.batch)
            n = len(left[chunk])
            pad = [(0, self.batch - n)] + [(0, 0)] * 3
            out = self.forward(np.pad(left[chunk], pad), np.pad(right[chunk], pad))
            outputs.append(np.asarray(out)[:n])
        disparity = np.concatenate(outputs, axis=0)
        return disparity[0] if single else disparity
