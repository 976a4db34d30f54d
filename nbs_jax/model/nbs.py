"""NBS: one ViT over both rectified views, a DPT decoder on the left view.

    disparity = W * sigmoid(DPT(encoder(left, right)[left tokens]))

(with `model.decoder.output="signed"`, W * ((1 + a) sigmoid(.) - a), which
reaches down to -a W; see nbs_jax.model.dpt). With `model.decoder.confidence`
the DPT also predicts the log-scale s = log b (b in pixels, the Laplace
scale of the disparity's error), returned on request (`log_scale=True`).

There is no cost volume, no 3D convolution and no iterative refinement. A
monocular run passes a zero right image; nothing is special-cased for it.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from nbs_jax.config import ConfigDict
from nbs_jax.errors import ConfigError, InputError
from nbs_jax.model.config import ModelConfig
from nbs_jax.model.dpt import DPT, log_scale_in_pixels
from nbs_jax.model.vit import Encoder


def build_decoder(config: ModelConfig, **kwargs: Any) -> DPT:
    """The DPT of `config`."""
    return DPT(
        features=config.decoder_features,
        out_channels=config.decoder_out_channels,
        patch_size=config.patch_size,
        init_disparity=config.decoder_init_disparity,
        output=config.decoder_output,
        negative_range=config.decoder_negative_range,
        tile_pixels=config.decoder_tile_pixels,
        tile_rows=config.decoder_tile_rows,
        remat=config.decoder_remat,
        confidence=config.decoder_confidence,
        image_guide=config.decoder_image_guide,
        dtype=config.dtype,
        **kwargs,
    )


class NBS(nn.Module):
    """With `config.early_fusion`, a diagnostic baseline, not NBS: the two views
    are concatenated on channels into one 6-channel image, so one patch token
    sees both views and no attention has to route between them. It bounds what
    the decoder, the data and the budget reach once matching is trivial
    (`benchmarks/matching_ladder.py`)."""

    config: ModelConfig

    @property
    def encoder(self) -> Encoder:
        """The encoder, unbound: for its layout (`segments`) or to apply it alone."""
        return Encoder(self.config)

    @property
    def decoder(self) -> DPT:
        """The decoder, unbound."""
        return build_decoder(self.config)

    @nn.compact
    def __call__(
        self, left: jax.Array, right: jax.Array, log_scale: bool = False
    ) -> jax.Array | tuple[jax.Array, jax.Array]:
        """left, right: (B, H, W, 3) in [0, 1]. Returns disparity in pixels, (B, H, W) f32;
        with `log_scale` (a model with `decoder_confidence` only), the pair
        (disparity, log b in pixels). The head runs either way, so its
        parameters exist after any init; jitted, XLA drops it when it is not
        returned (not inside the tiled tail's loop, which computes both)."""
        c = self.config
        if log_scale and not c.decoder_confidence:
            raise ConfigError("log_scale needs the confidence head: model.decoder.confidence")
        if left.shape != right.shape:
            raise InputError(f"left and right shapes differ: {left.shape} vs {right.shape}")
        if left.ndim != 4 or left.shape[-1] != 3:
            raise InputError(f"expected images of shape (B, H, W, 3), got {left.shape}")
        if c.early_fusion:
            images = jnp.concatenate([left, right], axis=-1)[:, None]
        else:
            images = jnp.stack([left, right], axis=1)
        layers = Encoder(c, name="encoder")(images, c.decoder_layers)
        left_patches = [t[:, 0, c.prefix :] for t in layers]
        grid = (left.shape[1] // c.patch_size, left.shape[2] // c.patch_size)
        out = build_decoder(c, name="decoder")(left_patches, grid, left)
        width = left.shape[2]
        if not c.decoder_confidence:
            return out * width
        normalised, normalised_log_scale = out
        if not log_scale:
            return normalised * width
        return normalised * width, log_scale_in_pixels(normalised_log_scale, width)


def build_encoder(model_config: ConfigDict, **overrides: Any) -> Encoder:
    """The encoder of a config's `model` section; `overrides` replace
    `ModelConfig` fields."""
    return Encoder(ModelConfig.from_config(model_config, **overrides))


def has_confidence(config: ConfigDict) -> bool:
    """Whether the model of `config` has the learned-confidence head
    (`model.decoder.confidence`; configs saved before it existed read False)."""
    return ModelConfig.from_config(config.model).decoder_confidence


def is_signed(config: ConfigDict) -> bool:
    """Whether the model of `config` predicts signed disparity: then losses and
    metrics supervise and score negative ground truth too."""
    return ModelConfig.from_config(config.model).signed


def build_model(config: ConfigDict, **overrides: Any) -> NBS:
    """The model of `config`. `overrides` replace `ModelConfig` fields at build
    time (e.g. attention="blocked" or dtype=jnp.bfloat16 for inference)."""
    return NBS(ModelConfig.from_config(config.model, **overrides).check_decoder())


def dummy_inputs(
    config: ConfigDict, batch: int = 1, resolution=None
) -> tuple[jax.Array, jax.Array]:
    h, w = resolution or config.resolution
    x = jnp.zeros((batch, h, w, 3), jnp.float32)
    return x, x


def _boxed_params(config: ConfigDict, model: NBS | None, rng: jax.Array) -> Any:
    # Parameter shapes do not depend on the input size (the PE grid is fixed),
    # so the smallest legal input keeps tracing cheap.
    model = model or build_model(config)
    p = model.config.patch_size
    return model.init(rng, *dummy_inputs(config, resolution=(p, p)))["params"]


def init_params(config: ConfigDict, rng: jax.Array, model: NBS | None = None) -> dict:
    """Initial parameters (unboxed, fp32)."""
    # Jitted: eager init compiles one small program per initializer and shape.
    return jax.jit(lambda r: nn.unbox(_boxed_params(config, model, r)))(rng)


def abstract_params(config: ConfigDict, model: NBS | None = None) -> Any:
    """Parameter ShapeDtypeStructs (unboxed), without allocating them."""
    # The key is made inside: nothing runs eagerly (a mesh in force may be of
    # compile-only devices, nbs_jax.aot).
    return jax.eval_shape(lambda: nn.unbox(_boxed_params(config, model, jax.random.key(0))))


def param_logical_axes(config: ConfigDict, model: NBS | None = None) -> Any:
    """A pytree like the params holding each leaf's logical axes (a PartitionSpec)."""
    boxed = jax.eval_shape(lambda: _boxed_params(config, model, jax.random.key(0)))
    return nn.get_partition_spec(boxed)


def count_params(params: Any) -> int:
    return sum(int(x.size) for x in jax.tree.leaves(nn.unbox(params)))
