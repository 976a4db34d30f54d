"""`resample_grid` is torch's `F.interpolate(mode="bicubic", antialias=True,
align_corners=False)`: the DINOv2 weights were trained with that resampling
(timm and transformers use it), and the converter relies on it.

With torch installed the comparison is also live; it always runs against
outputs that torch computed once, stored in tests/data/resample_grid_torch.npz
(regenerate with `python tests/test_pos_embed.py`).
"""

from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from nbs_jax.model.pos_embed import resample_grid, upsample_grid

REFERENCE = Path(__file__).parent / "data" / "resample_grid_torch.npz"

# name: (input grid (Gh, Gw, D), output size); downsampling, upsampling, both at once.
CASES = {
    "down": ((11, 11, 3), (5, 7)),
    "up": ((11, 11, 3), (23, 17)),
    "mixed": ((11, 11, 3), (6, 20)),
    "dinov2_37_to_25x46": ((37, 37, 1), (25, 46)),
    "dinov2_37_to_60x74": ((37, 37, 1), (60, 74)),
}


def case_input(name: str) -> np.ndarray:
    shape, _ = CASES[name]
    seed = sorted(CASES).index(name)
    return np.random.default_rng(seed).normal(size=shape).astype(np.float32)


def torch_resample(grid: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    import torch
    import torch.nn.functional as F

    x = torch.from_numpy(grid).permute(2, 0, 1)[None]
    y = F.interpolate(x, size=size, mode="bicubic", antialias=True, align_corners=False)
    return y[0].permute(1, 2, 0).numpy()


def stored_reference() -> dict[str, np.ndarray]:
    with np.load(REFERENCE) as data:
        return {k: data[k] for k in data.files}


@pytest.mark.parametrize("name", sorted(CASES))
def test_resample_grid_matches_torch(name):
    pytest.importorskip("torch")
    grid = case_input(name)
    _, size = CASES[name]
    got = np.asarray(resample_grid(jnp.asarray(grid), size))
    np.testing.assert_allclose(got, torch_resample(grid, size), atol=1e-5, rtol=0)


@pytest.mark.parametrize("name", sorted(CASES))
def test_resample_grid_matches_stored_torch_output(name):
    grid = case_input(name)
    _, size = CASES[name]
    got = np.asarray(resample_grid(jnp.asarray(grid), size))
    assert got.shape == (*size, grid.shape[-1])
    np.testing.assert_allclose(got, stored_reference()[name], atol=1e-5, rtol=0)


def test_stored_reference_is_current():
    """The stored arrays are what torch computes (guards the no-torch path)."""
    pytest.importorskip("torch")
    stored = stored_reference()
    assert sorted(stored) == sorted(CASES)
    for name, (_, size) in CASES.items():
        np.testing.assert_allclose(stored[name], torch_resample(case_input(name), size), atol=1e-6)


def test_same_size_is_identity_and_upsample_grid_accepts_flat_tables():
    grid = case_input("up")
    np.testing.assert_array_equal(np.asarray(resample_grid(jnp.asarray(grid), (11, 11))), grid)
    flat = grid.reshape(121, 3)
    np.testing.assert_allclose(upsample_grid(flat, 23), upsample_grid(grid, (23, 23)), atol=0)


def test_constant_grid_stays_constant():
    grid = np.full((37, 37, 2), 0.3, np.float32)
    for size in [(148, 148), (25, 46)]:
        np.testing.assert_allclose(
            np.asarray(resample_grid(jnp.asarray(grid), size)), 0.3, atol=1e-6
        )


if __name__ == "__main__":
    REFERENCE.parent.mkdir(exist_ok=True)
    arrays = {name: torch_resample(case_input(name), size) for name, (_, size) in CASES.items()}
    np.savez_compressed(REFERENCE, **arrays)
    print(f"wrote {REFERENCE}: {', '.join(f'{k} {v.shape}' for k, v in arrays.items())}")
