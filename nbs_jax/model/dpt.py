"""DPT decoder (Ranftl et al. 2021), laid out as in Depth-Anything-V2.

Four encoder layers' patch tokens -> reassemble (1x1 projection, then
resize to strides 4, 8, 16, 32 of the patch grid's x4, x2, x1, x0.5) ->
3x3 projection to `features` -> fusion blocks from coarse to fine -> head.
The head ends in a sigmoid: the network predicts disparity normalised by the
image width, so the representation does not depend on the input resolution.
`output="positive"` returns sigmoid(x) in (0, 1), the paper's; `"signed"`
returns (1 + a) sigmoid(x) - a in (-a, 1), a = `negative_range`, for rigs
whose disparities can be negative. Both have the same parameters.

Bilinear resizes use half-pixel centres (as jax.image.resize) where the torch
reference uses align_corners=True; the decoder is trained from scratch, so
nothing has to match it numerically.

High resolutions (`tile_pixels`): the last fusion block's x2 upsampling and
the head run at 8x the patch grid and at full resolution, with 128-256
channels: at 3840x2160 one such map is 2.6-4 GiB in fp32, and they held most
of the forward's peak. Past `tile_pixels` output pixels that tail is computed
in strips of `tile_rows` rows (two loops: the 8x map, then the output),
each with the one-row halo its 3x3 convolution needs, so only the 8x map at
128 channels is ever whole. The arithmetic of every pixel is the one of the
untiled path (equal outputs in tests/test_model.py); below the threshold the
untiled graph runs, unchanged.

`remat` (`model.decoder.remat`, off by default) rematerialises each fusion
block and the untiled head, or each strip of the tiled tail, under
`jax.checkpoint`: the backward pass keeps their inputs only and recomputes
the full-resolution maps in between. The parameters, outputs and gradients
are those of the plain decoder. XLA:CPU drops remat's barriers outside
loops, so for the untiled decoder it saves nothing there (the ViT-L
1932x1330 train step's peak rises 21.8 -> 23.1 GiB; not measured on
backends that keep them); the strips are loop bodies, whose remat holds.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from nbs_jax.errors import ConfigError

OUTPUTS = ("positive", "signed")


def _conv(features: int, kernel: int, dtype, name: str, stride: int = 1, bias: bool = True):
    pad = (kernel - 1) // 2
    return nn.Conv(
        features,
        (kernel, kernel),
        strides=(stride, stride),
        padding=((pad, pad), (pad, pad)),
        use_bias=bias,
        dtype=dtype,
        kernel_init=nn.with_logical_partitioning(
            nn.initializers.lecun_normal(), (None, None, "conv_in", "conv_out")
        ),
        bias_init=nn.with_logical_partitioning(nn.initializers.zeros, ("conv_out",)),
        name=name,
    )


def _linear_weights(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    # Half-pixel centres, clamped at the borders: jax.image.resize's "bilinear".
    src = np.clip((np.arange(n_out) + 0.5) * n_in / n_out - 0.5, 0, n_in - 1)
    lo = np.floor(src).astype(np.int32)
    hi = np.minimum(lo + 1, n_in - 1)
    return lo, hi, (src - lo).astype(np.float32)


def _resize(x: jax.Array, size: tuple[int, int]) -> jax.Array:
    """Bilinear resize of (B, H, W, C) as two 2-tap gathers per axis.

    jax.image.resize contracts with dense (out, in) weight matrices, which at
    the head's full resolution costs ~100 GFLOP of mostly zeros for ViT-L.
    """
    for axis, n_out in ((1, size[0]), (2, size[1])):
        n_in = x.shape[axis]
        if n_in == n_out:
            continue
        lo, hi, frac = _linear_weights(n_in, n_out)
        shape = [1] * x.ndim
        shape[axis] = n_out
        frac = jnp.asarray(frac, x.dtype).reshape(shape)
        x = jnp.take(x, lo, axis=axis) * (1 - frac) + jnp.take(x, hi, axis=axis) * frac
    return x


def _resize_rows(x: jax.Array, rows: jax.Array, size: tuple[int, int]) -> jax.Array:
    """Rows `rows` of `_resize(x, size)`, the same arithmetic; rows outside
    [0, size[0]) come back as zeros (a convolution's zero padding)."""
    n_in, n_out = x.shape[1], size[0]
    clipped = jnp.clip(rows, 0, n_out - 1)
    if n_in == n_out:
        y = jnp.take(x, clipped, axis=1)
    else:
        lo, hi, frac = _linear_weights(n_in, n_out)
        f = jnp.take(jnp.asarray(frac, x.dtype), clipped).reshape(1, -1, 1, 1)
        lo, hi = jnp.take(jnp.asarray(lo), clipped), jnp.take(jnp.asarray(hi), clipped)
        y = jnp.take(x, lo, axis=1) * (1 - f) + jnp.take(x, hi, axis=1) * f
    y = _resize(y, (y.shape[1], size[1]))
    inside = (rows >= 0) & (rows < n_out)
    return jnp.where(inside[None, :, None, None], y, jnp.zeros((), y.dtype))


def _conv_with(params: dict, x: jax.Array, dtype, pad_rows: bool = True) -> jax.Array:
    """`nn.Conv`'s computation with given params (stride 1, odd square kernel,
    'same' padding; the row padding left out when `pad_rows` is False)."""
    kernel = params["kernel"]
    pad = (kernel.shape[0] - 1) // 2
    x, kernel, bias = x.astype(dtype), kernel.astype(dtype), params["bias"].astype(dtype)
    y = jax.lax.conv_general_dilated(
        x,
        kernel,
        (1, 1),
        ((pad, pad) if pad_rows else (0, 0), (pad, pad)),
        lhs_dilation=(1, 1),
        rhs_dilation=(1, 1),
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
    )
    return y + bias.reshape(1, 1, 1, -1)


def _head(params: dict, path: jax.Array, out_hw: tuple[int, int], dtype) -> jax.Array:
    """The untiled head of `DPT` as a function of its parameters (head_conv1-3),
    the same arithmetic: path (B, h4, w4, F) -> normalised (B, H, W) in (0, 1)."""
    x = _conv_with(params["head_conv1"], path, dtype)
    x = _resize(x, out_hw)
    x = nn.relu(_conv_with(params["head_conv2"], x, dtype))
    x = _conv_with(params["head_conv3"], x, dtype)
    return jax.nn.sigmoid(x[..., 0].astype(jnp.float32))


def _strips(fn, n_rows: int, strip: int, remat: bool = False) -> jax.Array:
    """fn(first_row) -> (B, strip, ...) over ceil(n_rows / strip) strips, one at
    a time, joined on axis 1 and cut to n_rows. With `remat`, each strip is
    rematerialised in the backward pass: the loop then stores no strip's
    intermediates (without it, it stores them for every strip, as much as the
    untiled tail).

    The loop writes into a buffer made of the first strip repeated, not a
    `lax.map`'s zero-initialised stack: XLA:CPU's scheduler hoists such a
    data-independent buffer to the start of the program, and it would be held
    through the whole encoder.
    """
    n = -(-n_rows // strip)
    if remat:
        fn = jax.checkpoint(fn)
    first = fn(jnp.int32(0))
    out = jnp.concatenate([first] * n, axis=1) if n > 1 else first

    def body(i, out):
        start = i * strip
        return jax.lax.dynamic_update_slice_in_dim(out, fn(start), start, axis=1)

    return jax.lax.fori_loop(1, n, body, out)[:, :n_rows]


class ResidualConvUnit(nn.Module):
    features: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        y = _conv(self.features, 3, self.dtype, "conv1")(nn.relu(x))
        y = _conv(self.features, 3, self.dtype, "conv2")(nn.relu(y))
        return x + y


class FusionBlock(nn.Module):
    features: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(
        self,
        x: jax.Array,
        skip: jax.Array | None,
        size: tuple[int, int],
        upsample: bool = True,
    ) -> jax.Array:
        """`upsample=False` stops before the resize and `out_conv` (the tiled
        tail does them strip by strip)."""
        if skip is not None:
            x = x + ResidualConvUnit(self.features, self.dtype, name="res1")(skip)
        x = ResidualConvUnit(self.features, self.dtype, name="res2")(x)
        if not upsample:
            return x
        x = _resize(x, size)
        return _conv(self.features, 1, self.dtype, "out_conv")(x)


class DPT(nn.Module):
    features: int = 256
    out_channels: Sequence[int] = (128, 256, 512, 1024)
    patch_size: int = 14
    init_disparity: float = 0.05
    output: str = "positive"  # one of OUTPUTS
    negative_range: float = 0.25  # a of "signed"
    # Output pixels above which the full-resolution tail runs in strips of
    # `tile_rows` rows (see the module docstring); 0: never.
    tile_pixels: int = 0
    tile_rows: int = 128
    remat: bool = False  # rematerialise the fusion blocks and the head (docstring)
    dtype: jnp.dtype = jnp.float32

    def _signed_range(self) -> float:
        """a: the normalised output lies in (-a, 1); 0 for "positive"."""
        return float(self.negative_range) if self.output == "signed" else 0.0

    @nn.compact
    def __call__(self, tokens: Sequence[jax.Array], grid: tuple[int, int]) -> jax.Array:
        """tokens: four (B, h*w, D) patch-token maps. Returns normalised disparity
        (B, h*p, w*p) in (0, 1) ("positive") or (-a, 1) ("signed"), in float32."""
        if self.output not in OUTPUTS:
            raise ConfigError(f"model.decoder.output must be one of {OUTPUTS}, got {self.output!r}")
        h, w = grid
        feats = []
        for i, (t, ch) in enumerate(zip(tokens, self.out_channels, strict=True)):
            x = t.reshape(t.shape[0], h, w, t.shape[-1])
            x = _conv(ch, 1, self.dtype, f"project_{i}")(x)
            if i < 2:  # x4 and x2 upsampling by transposed convolution
                s = 4 if i == 0 else 2
                x = nn.ConvTranspose(
                    ch,
                    (s, s),
                    strides=(s, s),
                    dtype=self.dtype,
                    kernel_init=nn.with_logical_partitioning(
                        nn.initializers.lecun_normal(), (None, None, "conv_in", "conv_out")
                    ),
                    bias_init=nn.with_logical_partitioning(nn.initializers.zeros, ("conv_out",)),
                    name=f"resize_{i}",
                )(x)
            elif i == 3:
                x = _conv(ch, 3, self.dtype, f"resize_{i}", stride=2)(x)
            feats.append(_conv(self.features, 3, self.dtype, f"layer_rn_{i}", bias=False)(x))

        sizes = [tuple(f.shape[1:3]) for f in feats]
        # nn.remat keeps each block's name, hence the parameter tree; size and
        # upsample (arguments 3 and 4, self counted) are static.
        fusion = nn.remat(FusionBlock, static_argnums=(3, 4)) if self.remat else FusionBlock
        path = fusion(self.features, self.dtype, name="fusion_3")(feats[3], None, sizes[2], True)
        path = fusion(self.features, self.dtype, name="fusion_2")(path, feats[2], sizes[1], True)
        path = fusion(self.features, self.dtype, name="fusion_1")(path, feats[1], sizes[0], True)
        size0 = (2 * sizes[0][0], 2 * sizes[0][1])
        out_hw = (h * self.patch_size, w * self.patch_size)
        a = self._signed_range()
        fusion_0 = fusion(self.features, self.dtype, name="fusion_0")
        if self._tiled(out_hw):
            x = fusion_0(path, feats[0], size0, False)
            normalised = self._tiled_tail(x, size0, out_hw)
        elif self.remat and not self.is_initializing():
            # Init builds the plain head below, which creates its parameters.
            path = fusion_0(path, feats[0], size0, True)
            params = nn.unbox(self.variables["params"])
            head = {f"head_conv{i}": params[f"head_conv{i}"] for i in (1, 2, 3)}
            tail = jax.checkpoint(functools.partial(_head, out_hw=out_hw, dtype=self.dtype))
            normalised = tail(head, path)
        else:
            path = fusion_0(path, feats[0], size0, True)
            x = _conv(self.features // 2, 3, self.dtype, "head_conv1")(path)
            x = _resize(x, out_hw)
            x = nn.relu(_conv(32, 3, self.dtype, "head_conv2")(x))
            # Start near `init_disparity` * W: sigmoid(0) * W = W/2 would be a poor start.
            # Signed: (1 + a) s - a = init at s = (init + a) / (1 + a); with a = 0
            # this is init itself, so "positive" keeps the paper's bias exactly.
            start = (self.init_disparity + a) / (1 + a)
            logit = float(np.log(start / (1 - start)))
            x = nn.Conv(
                1,
                (1, 1),
                dtype=self.dtype,
                kernel_init=nn.with_logical_partitioning(
                    nn.initializers.normal(1e-3), (None, None, "conv_in", "conv_out")
                ),
                bias_init=nn.with_logical_partitioning(
                    nn.initializers.constant(logit), ("conv_out",)
                ),
                name="head_conv3",
            )(x)
            normalised = jax.nn.sigmoid(x[..., 0].astype(jnp.float32))
        if self.output == "signed":
            normalised = (1 + a) * normalised - a
        return normalised

    def _tiled(self, out_hw: tuple[int, int]) -> bool:
        # Init always builds the untiled graph, which creates every parameter.
        big = 0 < self.tile_pixels < out_hw[0] * out_hw[1]
        return big and not self.is_initializing()

    def _tiled_tail(
        self, x: jax.Array, size0: tuple[int, int], out_hw: tuple[int, int]
    ) -> jax.Array:
        """fusion_0's resize and out_conv, head_conv1, the resize to `out_hw` and
        head_conv2/3, in row strips: x (B, h4, w4, F) -> (B, H, W) in (0, 1)."""
        params = nn.unbox(self.variables["params"])  # in case they come boxed
        out_conv = params["fusion_0"]["out_conv"]
        conv1, conv2, conv3 = (params[f"head_conv{i}"] for i in (1, 2, 3))
        s, dtype = self.tile_rows, self.dtype
        halo = jnp.arange(s + 2, dtype=jnp.int32) - 1  # rows a 3x3 conv reads for s rows

        def head_input(start):  # s rows of head_conv1's output on the 8x grid
            rows = start + halo
            y = _conv_with(out_conv, _resize_rows(x, rows, size0), dtype)
            inside = (rows >= 0) & (rows < size0[0])  # out_conv's bias is not padding
            y = jnp.where(inside[None, :, None, None], y, jnp.zeros((), y.dtype))
            return _conv_with(conv1, y, dtype, pad_rows=False)

        head = _strips(head_input, size0[0], s, self.remat)

        def output(start):  # s rows of the normalised disparity
            y = _resize_rows(head, start + halo, out_hw)
            y = nn.relu(_conv_with(conv2, y, dtype, pad_rows=False))
            return jax.nn.sigmoid(_conv_with(conv3, y, dtype)[..., 0].astype(jnp.float32))

        return _strips(output, out_hw[0], s, self.remat)
