"""Shared test helpers (importable from any test module as `helpers`)."""

import sys

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from nbs_jax.model import abstract_params

# A model small enough to compile in seconds: 4 layers of width 32.
TINY_MODEL = [
    "model.size=test",
    "model.pos_grid=8",
    "model.decoder.features=16",
    "model.decoder.out_channels=(8,16,16,32)",
]


# The exported-model tests' native size, and a tiny model at it.
EXPORT_NATIVE = (28, 42)
EXPORT_TINY = [*TINY_MODEL, f"resolution={EXPORT_NATIVE}"]


def train_command(workdir, overrides):
    """`nbs train` on the tiny CPU config in a subprocess, with `--set` overrides."""
    sets = [a for item in overrides for a in ("--set", item)]
    return [sys.executable, "-m", "nbs_jax", "train", "--config", "train_tiny_cpu",
            "--workdir", str(workdir), *sets]  # fmt: skip


def random_params(config, seed=0):
    """Fan-in scaled random weights from the parameter shapes, so the output depends
    on both views without saturating (and without compiling model.init)."""
    rng = np.random.default_rng(seed)

    def draw(path, leaf):
        names = [k.key for k in path]
        if names[-1] == "scale":  # norms at 1, LayerScale large enough to matter
            return np.full(leaf.shape, 1.0 if "norm" in names[-2] else 0.5, np.float32)
        if names[-1] == "kernel":
            qkv = names[-2] in ("query", "key", "value")
            std = (leaf.shape[0] if qkv else np.prod(leaf.shape[:-1])) ** -0.5
        else:
            std = 0.1
        return (std * rng.standard_normal(leaf.shape)).astype(np.float32)

    return jax.tree_util.tree_map_with_path(draw, nn.unbox(abstract_params(config)))


def random_batch(config, seed=0):
    """A uint8 training batch of `config.train.batch_size` pairs at
    `config.resolution`, disparities in [1, 12], 80 % of pixels valid."""
    rng = np.random.default_rng(seed)
    b, (h, w) = config.train.batch_size, config.resolution
    return {
        "left": rng.integers(0, 256, (b, h, w, 3), dtype=np.uint8),
        "right": rng.integers(0, 256, (b, h, w, 3), dtype=np.uint8),
        "disparity": rng.uniform(1, 12, (b, h, w)).astype(np.float32),
        "valid": rng.uniform(size=(b, h, w)) > 0.2,
    }


def qkv(b, nq, nk, h, d, seed=0, dtype=jnp.float32):
    """Random attention inputs: q (b, nq, h, d), k and v (b, nk, h, d)."""
    ks = jax.random.split(jax.random.key(seed), 3)
    return (
        jax.random.normal(ks[0], (b, nq, h, d), dtype),
        jax.random.normal(ks[1], (b, nk, h, d), dtype),
        jax.random.normal(ks[2], (b, nk, h, d), dtype),
    )
