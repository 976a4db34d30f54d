"""Learned positional grids and their resampling.

NBS keeps a square learned grid (148x148 at 966x546, 296x296 at 1932x1330)
and resamples it to the token grid in every forward pass, as DINOv2 does.
`jax.image.resize(..., "bicubic", antialias=True)` is Keys' cubic (a = -0.5)
with a widened kernel when downsampling, which is what PyTorch's
`F.interpolate(mode="bicubic", antialias=True, align_corners=False)` computes
(tests/test_pos_embed.py checks this against torch).

An export runs at one resolution, so there the resampled grid is a constant:
`fixed_grids` hands `resample_grid` the grid already resampled, and the
exported graph holds the result instead of the resize (which jax2onnx cannot
lower: it has no antialiased bicubic).
"""

from __future__ import annotations

import contextlib
import contextvars
from collections.abc import Iterator, Mapping

import jax
import jax.numpy as jnp
import numpy as np

# (h, w) -> the grid resampled to h x w, while a `fixed_grids` block is active.
_FIXED: contextvars.ContextVar[Mapping[tuple[int, int], np.ndarray] | None] = (
    contextvars.ContextVar("nbs_fixed_pos_grids", default=None)
)


@contextlib.contextmanager
def fixed_grids(grids: Mapping[tuple[int, int], np.ndarray]) -> Iterator[None]:
    """Within the block, `resample_grid(grid, (h, w))` returns `grids[(h, w)]`
    (cast to the grid's dtype) for the sizes it holds, instead of resampling."""
    token = _FIXED.set({tuple(k): np.asarray(v) for k, v in grids.items()})
    try:
        yield
    finally:
        _FIXED.reset(token)


def resample_grid(grid: jax.Array, size: tuple[int, int]) -> jax.Array:
    """(Gh, Gw, D) -> (h, w, D) with antialiased bicubic interpolation, in fp32."""
    h, w = size
    if grid.shape[:2] == (h, w):
        return grid
    fixed = (_FIXED.get() or {}).get((h, w))
    if fixed is not None:
        if fixed.shape != (h, w, grid.shape[-1]):
            raise ValueError(f"fixed grid for {h}x{w} has shape {fixed.shape}")
        return jnp.asarray(fixed, grid.dtype)
    out = jax.image.resize(
        grid.astype(jnp.float32), (h, w, grid.shape[-1]), method="bicubic", antialias=True
    )
    return out.astype(grid.dtype)


def upsample_grid(grid: np.ndarray | jax.Array, size: int | tuple[int, int]) -> np.ndarray:
    """Resamples a grid once, e.g. DINOv2's 37x37 to 148x148, or 148 to 296
    between training stages. Accepts (G, G, D) or DINOv2's flat (G*G, D)."""
    grid = np.asarray(grid, np.float32)
    if grid.ndim == 2:
        side = int(round(np.sqrt(grid.shape[0])))
        if side * side != grid.shape[0]:
            raise ValueError(f"flat positional grid of {grid.shape[0]} rows is not square")
        grid = grid.reshape(side, side, -1)
    hw = (size, size) if isinstance(size, int) else tuple(size)
    return np.asarray(resample_grid(jnp.asarray(grid), hw))
