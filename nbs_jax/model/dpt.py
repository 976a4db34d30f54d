"""DPT decoder (Ranftl et al. 2021), laid out as in Depth-Anything-V2.

Four encoder layers' patch tokens -> reassemble (1x1 projection, then
resize to strides 4, 8, 16, 32 of the patch grid's x4, x2, x1, x0.5) ->
3x3 projection to `features` -> fusion blocks from coarse to fine -> head.
The head ends in a sigmoid: the network predicts disparity normalised by the
image width, so the representation does not depend on the input resolution.
`output="positive"` returns sigmoid(x) in (0, 1), the paper's; `"signed"`
returns (1 + a) sigmoid(x) - a in (-a, 1), a = `negative_range`, for rigs
whose disparities can be negative. Both have the same parameters.

`confidence` (`model.decoder.confidence`, off in the paper's configs) adds a
second output beside the disparity: a per-pixel log-scale, the log of the
Laplace scale b of the disparity's error (b is the expected |error|), trained
by the NLL term of `nbs_jax.losses.laplace_nll_loss`. It is a branch of the
head from head_conv1's output (`scale_conv2`, 3x3 to 32 channels, ReLU, then
`scale_conv3`, 1x1 to one channel, no activation), the same layout as the
disparity's own head_conv2/head_conv3, so both run in the same strips when
tiled. Like the disparity it is predicted in units of the image width:
log(b / W), which `log_scale_in_pixels` turns into log(b) in pixels (plus
MIN_ERROR_SCALE on b). Old checkpoints have no `scale_conv*` parameters and
load with it off. Use it for models trained from scratch (e.g. the CPU
demo, `--set model.decoder.confidence=true`), whose errors vary enough
across an image for a per-pixel confidence to pay; the paper's
DINOv2-started configs keep its head as published.

`image_guide` (`model.decoder.image_guide`, channels; 0 in the paper's
configs) gives the head the left image itself: a 3x3 convolution of the image
at full resolution to that many channels, ReLU, concatenated with head_conv1's
resized output before head_conv2 (and scale_conv2). Every other input of the
head comes from patch tokens upsampled 8 x (patch 8) or 14 x, so without it a
disparity edge can only be as sharp as the tokens encode it: on the demo's
held-out pairs the pixels within 3 px of a disparity edge (23 %) hold 64 % of
the pixels off by more than 2 px. Use it for models trained from scratch
whose edges bleed; the paper's DINOv2-started configs keep their head. The
guide is computed whole (k channels at full resolution) also when the tail
is tiled, and its rows are cut into the strips.

Bilinear resizes use half-pixel centres (as jax.image.resize) where the torch
reference uses align_corners=True; the decoder is trained from scratch, so
nothing has to match it numerically.

High resolutions (`tile_pixels`): the last fusion block's x2 upsampling and
the head run at 8x the patch grid and at full resolution, with 128-256
channels: at 3840x2160 one such map is 2.6-4 GiB in fp32, and they held most
of the forward's peak. Past `tile_pixels` output pixels that tail is computed
in strips of `tile_rows` rows (two loops: the 8x map, then the output),
each with the one-row halo its 3x3 convolution needs, so only the 8x map at
128 channels is ever whole. The strips call the untiled path's modules: a
3x3 convolution runs on the strip and its halo (`tile_rows` + 2 rows) and the
strip's rows are kept. The arithmetic of every pixel is the one of the
untiled path (equal outputs in tests/test_model.py); below the threshold the
untiled graph runs, unchanged.

`remat` (`model.decoder.remat`, off by default) rematerialises each fusion
block and the untiled head, or each strip of the tiled tail, under
`nn.checkpoint` (jax.checkpoint lifted over the modules): the backward pass
keeps their inputs only and recomputes the full-resolution maps in between.
The parameters, outputs and gradients are those of the plain decoder.
XLA:CPU drops remat's barriers outside loops, so for the untiled decoder it
saves nothing there (the ViT-L 1932x1330 train step's peak rises 21.8 -> 23.1
GiB; not measured on backends that keep them); the strips are loop bodies,
whose remat holds.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from nbs_jax.errors import ConfigError

OUTPUTS = ("positive", "signed")

# The log-scale head's start: b = 5 % of the width, the scale of an untrained
# model's errors (its disparity starts at init_disparity = 5 % of W).
INIT_ERROR_SCALE = 0.05
# Added to b (pixels): exp(-s) weighs the residual in the NLL, and an
# unbounded s could drive it to overflow on near-exact pixels; no ground
# truth is accurate to 0.01 px.
MIN_ERROR_SCALE = 0.01

_KERNEL_AXES = (None, None, "conv_in", "conv_out")


def _conv(
    features: int,
    kernel: int,
    dtype,
    name: str | None = None,
    stride: int = 1,
    bias: bool = True,
    kernel_init=None,  # lecun_normal
    bias_init=nn.initializers.zeros,
):
    """A square convolution with 'same' padding (unnamed inside `setup`, which
    names it after its attribute)."""
    kernel_init = kernel_init or nn.initializers.lecun_normal()
    pad = (kernel - 1) // 2
    return nn.Conv(
        features,
        (kernel, kernel),
        strides=(stride, stride),
        padding=((pad, pad), (pad, pad)),
        use_bias=bias,
        dtype=dtype,
        kernel_init=nn.with_logical_partitioning(kernel_init, _KERNEL_AXES),
        bias_init=nn.with_logical_partitioning(bias_init, ("conv_out",)),
        name=name,
    )


def _conv_transpose(features: int, stride: int, dtype):
    """x`stride` upsampling by a transposed convolution."""
    return nn.ConvTranspose(
        features,
        (stride, stride),
        strides=(stride, stride),
        dtype=dtype,
        kernel_init=nn.with_logical_partitioning(nn.initializers.lecun_normal(), _KERNEL_AXES),
        bias_init=nn.with_logical_partitioning(nn.initializers.zeros, ("conv_out",)),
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


def _strips(
    fn: Callable[[nn.Module, jax.Array], jax.Array],
    mdl: nn.Module,
    n_rows: int,
    strip: int,
    remat: bool = False,
) -> jax.Array:
    """fn(mdl, first_row) -> (B, strip, ...) over ceil(n_rows / strip) strips,
    one at a time, joined on axis 1 and cut to n_rows. With `remat`, each strip
    is rematerialised in the backward pass: the loop then stores no strip's
    intermediates (without it, it stores them for every strip, as much as the
    untiled tail).

    `fn` calls `mdl`'s submodules, so the loop and the remat are Flax's lifted
    transforms, the parameters broadcast into the loop: a `nn.scan` over the
    strips' indices, as `jax.lax.fori_loop` with static bounds is a scan (which
    keeps it reverse-differentiable). The first strip runs before the loop,
    and creates the parameters at init, which a lifted loop cannot.

    The loop writes into a buffer made of the first strip repeated, not a
    `lax.map`'s zero-initialised stack: XLA:CPU's scheduler hoists such a
    data-independent buffer to the start of the program, and it would be held
    through the whole encoder.
    """
    n = -(-n_rows // strip)
    if remat:
        fn = nn.checkpoint(fn)
    first = fn(mdl, jnp.int32(0))
    if n == 1:
        return first[:, :n_rows]

    def body(mdl, carry, _):
        i, out = carry
        start = i * strip
        out = jax.lax.dynamic_update_slice_in_dim(out, fn(mdl, start), start, axis=1)
        return (i + 1, out), None

    loop = nn.scan(body, variable_broadcast="params", split_rngs={"params": False}, length=n - 1)
    (_, out), _ = loop(mdl, (jnp.int32(1), jnp.concatenate([first] * n, axis=1)), None)
    return out[:, :n_rows]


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

    def setup(self):
        # fusion_3 has no skip: its res1 is never called and has no parameters.
        self.res1 = ResidualConvUnit(self.features, self.dtype)
        self.res2 = ResidualConvUnit(self.features, self.dtype)
        self.out_conv = _conv(self.features, 1, self.dtype)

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
            x = x + self.res1(skip)
        x = self.res2(x)
        if not upsample:
            return x
        return self.out_conv(_resize(x, size))


class DPT(nn.Module):
    features: int = 256
    out_channels: Sequence[int] = (128, 256, 512, 1024)
    patch_size: int = 14
    init_disparity: float = 0.05
    output: str = "positive"  # one of OUTPUTS
    negative_range: float = 0.25  # a of "signed"
    # Output pixels (H * W) above which the full-resolution tail runs in strips
    # of `tile_rows` rows (see the module docstring); 0: never. 2048^2, as
    # model.decoder.tile_pixels.
    tile_pixels: int = 4_194_304
    tile_rows: int = 128
    remat: bool = False  # rematerialise the fusion blocks and the head (docstring)
    confidence: bool = False  # the log-scale head (module docstring)
    image_guide: int = 0  # channels of the image features in the head (module docstring)
    dtype: jnp.dtype = jnp.float32

    def setup(self):
        if self.output not in OUTPUTS:
            raise ConfigError(f"model.decoder.output must be one of {OUTPUTS}, got {self.output!r}")
        dtype = self.dtype
        # Lists and dicts of submodules are named `project_0`, ..., `resize_3`.
        self.project = [_conv(ch, 1, dtype) for ch in self.out_channels]
        # x4 and x2 upsampling by transposed convolution, x0.5 by a strided one.
        ch = self.out_channels
        self.resize = {
            0: _conv_transpose(ch[0], 4, dtype),
            1: _conv_transpose(ch[1], 2, dtype),
            3: _conv(ch[3], 3, dtype, stride=2),
        }
        self.layer_rn = [_conv(self.features, 3, dtype, bias=False) for _ in self.out_channels]
        # nn.remat keeps each block's name, hence the parameter tree; size and
        # upsample (arguments 3 and 4, self counted) are static.
        fusion = nn.remat(FusionBlock, static_argnums=(3, 4)) if self.remat else FusionBlock
        self.fusion = [fusion(self.features, dtype) for _ in range(4)]
        # The head, after fusion_0: head_conv1, the resize to the output's size,
        # then `_outputs`.
        self.head_conv1 = _conv(self.features // 2, 3, dtype)
        self.head_conv2 = _conv(32, 3, dtype)
        # Start near `init_disparity` * W: sigmoid(0) * W = W/2 would be a poor start.
        # Signed: (1 + a) s - a = init at s = (init + a) / (1 + a); with a = 0
        # this is init itself, so "positive" keeps the paper's bias exactly.
        a = self._signed_range()
        start = (self.init_disparity + a) / (1 + a)
        logit = float(np.log(start / (1 - start)))
        self.head_conv3 = _conv(
            1,
            1,
            dtype,
            kernel_init=nn.initializers.normal(1e-3),
            bias_init=nn.initializers.constant(logit),
        )
        if self.image_guide:
            self.guide_conv = _conv(self.image_guide, 3, dtype)
        if self.confidence:
            self.scale_conv2 = _conv(32, 3, dtype)
            self.scale_conv3 = _conv(
                1,
                1,
                dtype,
                kernel_init=nn.initializers.normal(1e-3),
                bias_init=nn.initializers.constant(float(np.log(INIT_ERROR_SCALE))),
            )

    def _signed_range(self) -> float:
        """a: the normalised output lies in (-a, 1); 0 for "positive"."""
        return float(self.negative_range) if self.output == "signed" else 0.0

    def __call__(
        self, tokens: Sequence[jax.Array], grid: tuple[int, int], image: jax.Array | None = None
    ) -> jax.Array | tuple[jax.Array, jax.Array]:
        """tokens: four (B, h*w, D) patch-token maps; image: the left view
        (B, h*p, w*p, 3) in [0, 1], read with `image_guide` only. Returns
        normalised disparity (B, h*p, w*p) in (0, 1) ("positive") or (-a, 1)
        ("signed"), in float32; with `confidence`, the pair (normalised
        disparity, log(b / W))."""
        h, w = grid
        guide = None
        if self.image_guide:
            if image is None:
                raise ConfigError("model.decoder.image_guide needs the image: DPT(..., image=left)")
            guide = nn.relu(self.guide_conv((image * 2 - 1).astype(self.dtype)))
        feats = []
        for i, (t, project) in enumerate(zip(tokens, self.project, strict=True)):
            x = project(t.reshape(t.shape[0], h, w, t.shape[-1]))
            if i in self.resize:
                x = self.resize[i](x)
            feats.append(self.layer_rn[i](x))

        sizes = [tuple(f.shape[1:3]) for f in feats]
        path = self.fusion[3](feats[3], None, sizes[2], True)
        path = self.fusion[2](path, feats[2], sizes[1], True)
        path = self.fusion[1](path, feats[1], sizes[0], True)
        size0 = (2 * sizes[0][0], 2 * sizes[0][1])
        out_hw = (h * self.patch_size, w * self.patch_size)
        if 0 < self.tile_pixels < out_hw[0] * out_hw[1]:
            x = self.fusion[0](path, feats[0], size0, False)
            out = self._tiled_tail(x, size0, out_hw, guide)
        else:
            path = self.fusion[0](path, feats[0], size0, True)

            def head(mdl: DPT, path: jax.Array, guide: jax.Array | None) -> jax.Array:
                return mdl._outputs(_resize(mdl.head_conv1(path), out_hw), guide)

            out = (nn.checkpoint(head) if self.remat else head)(self, path, guide)
        normalised = out[..., 0]
        if self.output == "signed":
            a = self._signed_range()
            normalised = (1 + a) * normalised - a
        if self.confidence:
            return normalised, out[..., 1]
        return normalised

    def _outputs(self, x: jax.Array, guide: jax.Array | None = None) -> jax.Array:
        """The head after the resize: head_conv1's output at the output's size
        (B, rows, W, F/2) -> (B, rows, W, K) float32: normalised disparity in
        (0, 1), then with `confidence` log(b / W). One array, so that the tiled
        tail's strips carry both outputs."""
        if guide is not None:  # the image features of the same rows
            x = jnp.concatenate([x, guide.astype(x.dtype)], axis=-1)
        disparity = self.head_conv3(nn.relu(self.head_conv2(x))).astype(jnp.float32)
        outputs = [jax.nn.sigmoid(disparity)]
        if self.confidence:
            outputs.append(self.scale_conv3(nn.relu(self.scale_conv2(x))).astype(jnp.float32))
        return jnp.concatenate(outputs, axis=-1)

    def _tiled_tail(
        self,
        x: jax.Array,
        size0: tuple[int, int],
        out_hw: tuple[int, int],
        guide: jax.Array | None = None,
    ) -> jax.Array:
        """fusion_0's resize and out_conv, head_conv1, the resize to `out_hw` and
        `_outputs`, in row strips: x (B, h4, w4, F) -> (B, H, W, K); `guide`
        (B, H, W, k), whole, is cut into the same strips."""
        s = self.tile_rows
        halo = jnp.arange(s + 2, dtype=jnp.int32) - 1  # rows a 3x3 conv reads for s rows

        def head_input(mdl: DPT, start: jax.Array) -> jax.Array:
            # s rows of head_conv1's output on the 8x grid
            rows = start + halo
            y = mdl.fusion[0].out_conv(_resize_rows(x, rows, size0))
            inside = (rows >= 0) & (rows < size0[0])  # out_conv's bias is not padding
            y = jnp.where(inside[None, :, None, None], y, jnp.zeros((), y.dtype))
            return mdl.head_conv1(y)[:, 1:-1]  # the halo rows saw the 'same' padding

        head = _strips(head_input, self, size0[0], s, self.remat)

        def output(mdl: DPT, start: jax.Array) -> jax.Array:
            # s rows of the normalised disparity (and log-scale)
            rows = start + halo
            strip = None if guide is None else _resize_rows(guide, rows, out_hw)
            return mdl._outputs(_resize_rows(head, rows, out_hw), strip)[:, 1:-1]

        return _strips(output, self, out_hw[0], s, self.remat)


def log_scale_in_pixels(log_scale: jax.Array, width: int) -> jax.Array:
    """The head's r = log(b / W) -> log(W e^r + MIN_ERROR_SCALE), log b in pixels
    of an image `width` wide with b bounded below smoothly (the gradient never
    stops, unlike a clip)."""
    return jnp.logaddexp(log_scale + np.log(width), np.log(MIN_ERROR_SCALE))
