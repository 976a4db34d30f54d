"""Batched inference at a fixed native resolution.

NBS runs at the resolution it was trained at, so every pair is brought to it
(resized, or padded) by `nbs_jax.data.sizing`, and the disparity is mapped
back to the input's size and pixel units. Pairs are stacked into batches of a
fixed size (the last one zero-padded), so one compiled executable serves every
call; executables are cached by input shape. The host prepares the next batch
while the device runs the current one.

    predictor = Predictor.from_checkpoint("runs/nbs", dtype="bf16")
    result = predictor("im0.png", "im1.png", calib="calib.txt")
    result.disparity, result.valid, result.depth, result.colored

A model with the confidence head (`model.decoder.confidence`) also gives
`result.confidence` (`nbs_jax.inference.learned_confidence`), and
`lr_check=True` the left-right one (`nbs_jax.inference.confidence`); with
both, `confidence` is their product.

`resolution="input"` runs every pair at its own size instead: padded (edge
replication) up to whole patches, 2872x1984 as 2884x1988 and 3840x2160 as
3850x2170, with the positional grid resampled to that token grid as at any
size, and cropped back. One executable is compiled per padded size. At such
token counts the quadratic "xla" attention cannot run (85k tokens: 465 GB of
scores), so `from_checkpoint` replaces a config's "xla" by a memory-linear
one there (`memory_linear_attention`).
"""

from __future__ import annotations

import dataclasses
import itertools
import logging
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from nbs_jax.config import ConfigDict, parse_resolution
from nbs_jax.data import io, sizing
from nbs_jax.errors import ConfigError, InputError
from nbs_jax.eval.metrics import disparity_to_depth
from nbs_jax.inference.confidence import LRCheck, lr_consistency, mirrored_pass
from nbs_jax.inference.learned_confidence import combine, learned_confidence
from nbs_jax.model import has_confidence, is_signed
from nbs_jax.ops.attention import REQUIRED_BACKEND

# (params, left, right) -> disparity, or (disparity, log-scale) for a model
# with the confidence head
ApplyFn = Callable[[Any, jax.Array, jax.Array], jax.Array | tuple[jax.Array, jax.Array]]
ImageLike = np.ndarray | str | Path
CalibLike = Mapping[str, float] | str | Path | None

RESIZE_MODES = sizing.MODES  # "resize", "pad" (centre pad/crop), "fit" (letterbox)
COLOR_PERCENTILES = (2.0, 98.0)
INPUT = "input"  # resolution: each pair at its own size, padded to whole patches
# Joint tokens above which a config's "xla" attention is replaced at inference
# (16k: (heads, N, N) fp32 scores of 16 GiB for ViT-L).
XLA_MAX_TOKENS = 16384
# Output pixels above which the DPT's full-resolution tail runs in row strips
# when inferring on CPU (see nbs_jax.model.dpt): at 966x546 the untiled tail's maps
# (257 MiB for the 128-channel one) raised NBS-L's fp32 forward peak RSS from
# 2.26 to 2.56 GB, and strips cost ~4 % of the decoder's time, 0.3 % of the
# forward's (benchmarks/model_cost.py --memory-only --set model.decoder.tile_pixels=...).
CPU_TILE_PIXELS = 262_144

log = logging.getLogger(__name__)


@dataclasses.dataclass
class Prediction:
    """One pair's result at the input's original size."""

    disparity: np.ndarray  # (H, W) float32, pixels of the left view
    # (H, W) bool: finite and positive (any sign for a signed model); pad-mode crops are not
    valid: np.ndarray
    colored: np.ndarray  # (H, W, 3) uint8 RGB, turbo over the robust disparity range
    depth: np.ndarray | None = None  # (H, W) float32 in the baseline's unit, inf where invalid
    calib: dict[str, float] | None = None
    # With lr_check (see nbs_jax.inference.confidence), at the same size:
    disparity_right: np.ndarray | None = None  # (H, W) float32, pixels of the right view
    # (H, W) float32 in [0, 1], higher = more trusted: the learned confidence, the
    # left-right one, or with both their product (nbs_jax.inference.learned_confidence);
    # None with neither.
    confidence: np.ndarray | None = None
    occlusion: np.ndarray | None = None  # (H, W) bool: left-right disagreement > threshold
    lr_confidence: np.ndarray | None = None  # (H, W) float32: exp(-diff / tau), with lr_check
    # With the model's confidence head (model.decoder.confidence), at the same size:
    error_scale: np.ndarray | None = None  # (H, W) float32 px: b, the expected |error|
    learned_confidence: np.ndarray | None = None  # (H, W) float32: exp(-b / 1 px)


# --------------------------------------------------------------------------- model


def memory_linear_attention() -> str:
    """The attention whose memory is linear in tokens for this backend: "auto"
    on CPU (its CPU formulation, exact and the fastest there), "blocked"
    elsewhere."""
    return "auto" if jax.default_backend() == "cpu" else "blocked"


def inference_attention(
    config: ConfigDict, resolution: Sequence[int] | str | None, attention: str | None
) -> str | None:
    """`attention` if given; else the config's, unless that is "xla" and either
    jax runs on CPU or the resolution is "input" or gives more than
    XLA_MAX_TOKENS joint tokens: then it is `memory_linear_attention()` (logged).
    "auto" counts as "xla" off CPU (it is "xla" there) and stays on CPU (where
    it is memory-linear already).

    On CPU "xla" always gives way: at NBS-L's 966x546 its forward peaks at
    6.0 GB RSS against 2.3 GB, and runs no faster (benchmarks/model_cost.py
    --breakdown, --memory-only)."""
    if attention is not None or config.model.attention not in ("xla", "auto"):
        return attention
    if jax.default_backend() == "cpu":
        if config.model.attention == "auto":  # memory-linear on CPU already
            return None
        log.info("attention 'auto' instead of the config's 'xla' on CPU (same outputs)")
        return memory_linear_attention()
    if resolution == INPUT:
        tokens = None
    else:
        h, w = parse_resolution(resolution or tuple(config.resolution))
        tokens = 2 * (h // config.model.patch_size) * (w // config.model.patch_size)
        if tokens <= XLA_MAX_TOKENS:
            return None
    chosen = memory_linear_attention()
    log.info(
        "attention %r instead of the config's %r (%s), whose scores grow as tokens^2",
        chosen,
        config.model.attention,
        "per-input resolution" if tokens is None else f"{tokens} joint tokens",
    )
    return chosen


def check_resolution(resolution: Sequence[int] | str, patch_size: int) -> tuple[int, int]:
    h, w = parse_resolution(resolution)
    if h % patch_size or w % patch_size:
        raise ConfigError(f"resolution {h}x{w} is not a multiple of the patch size {patch_size}")
    return h, w


def model_forward(
    config: ConfigDict,
    dtype: str | None = None,
    attention: str | None = None,
    log_scale: bool = False,
) -> ApplyFn:
    """`(params, left, right) -> disparity` for float (B, H, W, 3) images in [0, 1],
    with the compute dtype and attention kernel overridden for inference.
    `log_scale` (a model with the confidence head only): `-> (disparity, log b)`,
    b in pixels (nbs_jax.model.dpt)."""
    from nbs_jax.model import build_model
    from nbs_jax.model.config import parse_dtype

    overrides: dict[str, Any] = {}
    if dtype is not None:
        overrides["dtype"] = parse_dtype(dtype)
    if attention is not None:
        overrides["attention"] = attention
    model = build_model(config, **overrides)
    c = model.config
    if c.attention == "cudnn" and c.dtype == jnp.float32:
        raise ConfigError("attention 'cudnn' (FlashAttention) needs --dtype bf16 or fp16")
    if jax.default_backend() == "cpu" and not 0 < c.decoder_tile_pixels <= CPU_TILE_PIXELS:
        # Same outputs (tests/test_model.py), less host memory.
        model = model.clone(config=c.replace(decoder_tile_pixels=CPU_TILE_PIXELS))

    def forward(params, left, right):
        out = model.apply({"params": params}, left, right, log_scale=log_scale)
        return jax.tree.map(lambda x: x.astype(jnp.float32), out)

    return forward


# --------------------------------------------------------------------------- inputs


def as_rgb_float(image: np.ndarray, name: str) -> np.ndarray:
    """Any (H, W), (H, W, 1|3|4) array -> (H, W, 3) float32 RGB in [0, 1].

    Integers are scaled by their dtype's maximum; floats are taken as [0, 1]
    unless they exceed 1, in which case they are read as [0, 255]. Gray is
    repeated to three channels and alpha is dropped.
    """
    x = np.asarray(image)
    if x.ndim == 3 and x.shape[-1] == 1:
        x = x[..., 0]
    if x.ndim == 2:
        x = np.repeat(x[..., None], 3, axis=-1)
    if x.ndim != 3 or x.shape[-1] not in (3, 4):
        raise InputError(f"{name}: expected an (H, W), (H, W, 3) or (H, W, 4) image, got {x.shape}")
    x = x[..., :3]
    if x.dtype == np.bool_:
        return x.astype(np.float32)
    if np.issubdtype(x.dtype, np.integer):
        return x.astype(np.float32) / np.float32(np.iinfo(x.dtype).max)
    if not np.issubdtype(x.dtype, np.floating):
        raise InputError(f"{name}: unsupported image dtype {x.dtype}")
    x = x.astype(np.float32)
    if not np.isfinite(x).all():
        raise InputError(f"{name}: image holds NaN or inf")
    return x / 255.0 if x.max() > 1.0 else x


def load_image(image: ImageLike, name: str) -> tuple[np.ndarray, str]:
    """A path or an array -> ((H, W, 3) float32 in [0, 1], a name for messages)."""
    if isinstance(image, (str, Path)):
        path = Path(image)
        if not path.is_file():
            raise InputError(f"image file not found: {path}")
        return io.read_image(path).astype(np.float32) / 255.0, str(path)
    return as_rgb_float(image, name), name


def load_calib(calib: CalibLike) -> dict[str, float] | None:
    """A calib dict (at least fx and baseline), a Middlebury/ETH3D calib.txt or an
    XYZ-IBD calib.json -> the sample calib dict."""
    if calib is None:
        return None
    if isinstance(calib, (str, Path)):
        path = Path(calib)
        if not path.is_file():
            raise InputError(f"calibration file not found: {path}")
        return io.read_calib_json(path) if path.suffix.lower() == ".json" else io.read_calib(path)
    missing = [k for k in ("fx", "baseline") if k not in calib]
    if missing:
        raise InputError(f"calibration needs {' and '.join(missing)}, got keys {sorted(calib)}")
    return {k: float(v) for k, v in calib.items()}


def _batched(items: Iterable[Any], n: int) -> Iterator[list[Any]]:
    """itertools.batched, which needs Python 3.12."""
    it = iter(items)
    while chunk := list(itertools.islice(it, n)):
        yield chunk


def _is_batch(x: Any) -> bool:
    if isinstance(x, (list, tuple)):
        return True
    return isinstance(x, np.ndarray) and x.ndim == 4


def colorize(
    disparity: np.ndarray, valid: np.ndarray, percentiles: tuple[float, float] = COLOR_PERCENTILES
) -> np.ndarray:
    """Turbo colour map over the [2, 98] percentile range of the valid disparities
    (near is red); invalid pixels are black. (H, W, 3) uint8 RGB."""
    values = disparity[valid]
    lo, hi = np.percentile(values, percentiles) if values.size else (0.0, 1.0)
    scaled = (disparity - lo) / max(hi - lo, 1e-6)
    gray = np.round(np.clip(np.nan_to_num(scaled), 0.0, 1.0) * 255.0).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(gray, cv2.COLORMAP_TURBO), cv2.COLOR_BGR2RGB)
    rgb[~valid] = 0
    return rgb


# --------------------------------------------------------------------------- predictor


@dataclasses.dataclass
class _Pair:
    left: np.ndarray  # native size, float32
    right: np.ndarray
    plan: sizing.SizePlan  # how the original maps onto the native canvas
    calib: dict[str, float] | None


class Predictor:
    """Runs a disparity function over pairs at a fixed native resolution.

    `apply_fn(params, left, right)` maps float32 (B, H, W, 3) images in [0, 1]
    at `resolution` to (B, H, W) disparity in pixels, or to the pair
    (disparity, log-scale) of a model with the confidence head, which adds
    the learned confidence; `from_checkpoint` builds it from a trained model,
    tests pass an oracle. `resolution="input"` runs each pair at its own size
    padded up to whole patches ("pad" mode, whatever `resize_mode` says), one
    executable per padded size.
    """

    def __init__(
        self,
        apply_fn: ApplyFn,
        params: Any,
        *,
        resolution: Sequence[int],
        patch_size: int,
        batch_size: int = 1,
        resize_mode: str = "resize",
        config: ConfigDict | None = None,
        lr_check: bool | LRCheck = False,
    ):
        if resize_mode not in RESIZE_MODES:
            raise ConfigError(f"resize_mode must be one of {RESIZE_MODES}, got {resize_mode!r}")
        if batch_size < 1:
            raise ConfigError(f"batch_size must be at least 1, got {batch_size}")
        # None: per input (resolution "input").
        self.resolution = None if resolution == INPUT else check_resolution(resolution, patch_size)
        self.patch_size = patch_size
        self.batch_size = batch_size
        self.resize_mode = resize_mode
        self.config = config
        # A signed model's negative disparities are predictions, not holes.
        self.signed = config is not None and is_signed(config)
        self.params = jax.device_put(params)
        # With the left-right check every call also runs the mirrored, swapped
        # pair, in the same batch (see confidence.mirrored_pass).
        self.lr_check = LRCheck() if lr_check is True else (lr_check or None)
        self._jitted = jax.jit(mirrored_pass(apply_fn) if self.lr_check else apply_fn)
        self._compiled: dict[tuple[int, ...], Any] = {}
        self.attention: str | None = None  # the implementation, where from_checkpoint knows it

    @classmethod
    def from_checkpoint(
        cls,
        path: str | Path,
        resolution: Sequence[int] | str | None = None,
        dtype: str | None = None,
        attention: str | None = None,
        batch_size: int = 1,
        resize_mode: str = "resize",
        config: ConfigDict | None = None,
        lr_check: bool | LRCheck = False,
    ) -> Predictor:
        """A predictor for a checkpoint (workdir, checkpoint root or step directory).

        `resolution` defaults to the config's native one ("input": each pair's
        own, padded to whole patches); `dtype` ("fp32", "bf16", "fp16") and
        `attention` (`nbs_jax.ops.attention.IMPLEMENTATIONS`) to the config's,
        except that a config's "xla" becomes a memory-linear attention past
        XLA_MAX_TOKENS joint tokens (`inference_attention`).
        A given `config` must match the checkpoint's parameters. `lr_check`
        (True or an `LRCheck`) adds the right view's disparity, a confidence
        and an occlusion mask to every prediction. A checkpoint whose model
        has the confidence head adds the learned confidence; one without it
        (older checkpoints included) predicts as before.
        """
        from nbs_jax.checkpoint import load_checkpoint

        config, params = load_checkpoint(path, config)
        attention = inference_attention(config, resolution, attention)
        name = attention or config.model.attention
        if (needs := REQUIRED_BACKEND.get(name)) and jax.default_backend() != needs:
            raise ConfigError(
                f"attention {name!r} needs a {needs.upper()}; jax runs on {jax.default_backend()}"
            )
        predictor = cls(
            model_forward(
                config, dtype=dtype, attention=attention, log_scale=has_confidence(config)
            ),
            params,
            resolution=resolution or tuple(config.resolution),
            patch_size=config.model.patch_size,
            batch_size=batch_size,
            resize_mode=resize_mode,
            config=config,
            lr_check=lr_check,
        )
        predictor.attention = attention or config.model.attention
        return predictor

    # ------------------------------------------------------------------ compiled forward

    def compiled(self, shape: tuple[int, int, int, int]) -> Any:
        """The executable for float32 inputs of `shape`, compiled once per shape."""
        if shape not in self._compiled:
            spec = jax.ShapeDtypeStruct(shape, jnp.float32)
            self._compiled[shape] = self._jitted.lower(self.params, spec, spec).compile()
        return self._compiled[shape]

    def forward(self, left: np.ndarray, right: np.ndarray) -> Any:
        """(N <= batch_size, h, w, 3) native-size pairs -> (batch_size, h, w) disparity
        on device, dispatched asynchronously; rows past N are padding. (A
        (disparity, log-scale) pair of such arrays with the confidence head.)
        With the left-right check, a (left view, right view) pair of those."""
        pad = self.batch_size - len(left)
        widths = [(0, pad)] + [(0, 0)] * 3
        left, right = np.pad(left, widths), np.pad(right, widths)
        return self.compiled(left.shape)(self.params, left, right)

    # ------------------------------------------------------------------ sizing

    def _prepare(self, left, right, calib, index: int, mono: bool) -> _Pair:
        left, left_name = load_image(left, f"left image #{index}")
        if mono:
            right, right_name = np.zeros_like(left), left_name
        else:
            if right is None:
                raise InputError(f"{left_name}: no right image given (pass mono=True for none)")
            right, right_name = load_image(right, f"right image #{index}")
        if left.shape != right.shape:
            raise InputError(
                f"left and right images differ in size: {left_name} is {left.shape[1]}x"
                f"{left.shape[0]}, {right_name} is {right.shape[1]}x{right.shape[0]}"
            )
        h, w = left.shape[:2]
        p = self.patch_size
        if h < p or w < p:
            raise InputError(f"{left_name}: image {w}x{h} is smaller than one {p}x{p} patch")
        if self.resolution is None:
            plan = sizing.fit_to(left.shape, sizing.patch_multiple(left.shape, p), "pad")
        else:
            plan = sizing.fit_to(left.shape, self.resolution, self.resize_mode)
        return _Pair(sizing.apply(plan, left), sizing.apply(plan, right), plan, calib)

    def _finish(
        self,
        native_disparity: np.ndarray,
        pair: _Pair,
        native_right: np.ndarray | None = None,
        native_log_scale: np.ndarray | None = None,
    ) -> Prediction:
        disparity = sizing.undo_disparity(pair.plan, native_disparity)
        valid = np.isfinite(disparity) & ((disparity > 0) | self.signed)
        depth = None
        if pair.calib is not None:
            c = pair.calib
            depth = disparity_to_depth(disparity, c["fx"], c["baseline"], c.get("doffs", 0.0))
            depth = np.where(valid, depth, np.inf).astype(np.float32)
        prediction = Prediction(disparity, valid, colorize(disparity, valid), depth, pair.calib)
        if native_right is not None:
            # At the original size, so that tau and the threshold are in its pixels.
            prediction.disparity_right = sizing.undo_disparity(pair.plan, native_right)
            prediction.lr_confidence, prediction.occlusion = lr_consistency(
                disparity, prediction.disparity_right, self.lr_check
            )
        if native_log_scale is not None:
            # b is a disparity error, so it maps back as a disparity does (resized,
            # times the width ratio), and the confidence's tau is in original pixels.
            b = sizing.undo_disparity(pair.plan, np.exp(native_log_scale))
            prediction.error_scale = b
            prediction.learned_confidence = learned_confidence(b)
        prediction.confidence = combine(prediction.learned_confidence, prediction.lr_confidence)
        return prediction

    # ------------------------------------------------------------------ public

    def __call__(
        self,
        left: ImageLike | Sequence[ImageLike],
        right: ImageLike | Sequence[ImageLike] | None = None,
        *,
        mono: bool = False,
        calib: CalibLike | Sequence[CalibLike] = None,
    ) -> Prediction | list[Prediction]:
        """Disparity for one pair (arrays or paths) or a batch (lists, or (N, H, W, C)
        arrays). Returns one `Prediction` or a list. `mono=True` ignores `right`
        and feeds a zero right image. `calib` (a dict with fx and baseline, or a
        calib file; one for all pairs or one per pair) adds depth."""
        batched = _is_batch(left)
        lefts = list(left) if batched else [left]
        if mono or right is None:
            rights = [None] * len(lefts)
        else:
            rights = list(right) if batched else [right]
        if len(rights) != len(lefts):
            raise InputError(f"{len(lefts)} left images but {len(rights)} right images")
        if isinstance(calib, (list, tuple)):
            if len(calib) != len(lefts):
                raise InputError(f"{len(lefts)} pairs but {len(calib)} calibrations")
            calibs = list(calib)
        else:
            calibs = [load_calib(calib)] * len(lefts)  # read a shared file once
        results = list(self.iter_predictions(zip(lefts, rights, calibs, strict=True), mono=mono))
        return results if batched else results[0]

    def iter_predictions(
        self,
        pairs: Iterable[tuple[ImageLike, ImageLike | None, CalibLike]],
        mono: bool = False,
    ) -> Iterator[Prediction]:
        """(left, right, calib) triples -> predictions in order, batch by batch.

        Batch k + 1 is read and resized while batch k runs (jax dispatches
        asynchronously), and batch k is yielded only after k + 1 is dispatched,
        so whatever the caller does with a result overlaps the device's work.
        """
        if mono and self.lr_check:
            raise InputError("the left-right check compares two views; mono=True has one")
        pending: list[tuple[list[_Pair], Any]] = []
        for index, chunk in enumerate(_batched(pairs, self.batch_size)):
            prepared = [
                self._prepare(left, right, load_calib(calib), index * self.batch_size + i, mono)
                for i, (left, right, calib) in enumerate(chunk)
            ]
            # One call per run of equal native sizes (all of them at a fixed resolution).
            dispatched = []
            for _, run in itertools.groupby(prepared, key=lambda p: p.left.shape):
                run = list(run)
                lefts, rights = np.stack([p.left for p in run]), np.stack([p.right for p in run])
                dispatched.append((run, self.forward(lefts, rights)))
            for done in pending:
                yield from self._collect(*done)
            pending = dispatched
        for done in pending:
            yield from self._collect(*done)

    def _collect(self, chunk: list[_Pair], out: Any) -> list[Prediction]:
        out = jax.device_get(out)  # waits for the device
        left, right = out if self.lr_check else (out, None)
        # The right view's log-scale (of the mirrored pass) is not used.
        disparity, log_scale = left if isinstance(left, tuple) else (left, None)
        right = right[0] if isinstance(right, tuple) else right
        return [
            self._finish(
                disparity[i],
                pair,
                None if right is None else right[i],
                None if log_scale is None else log_scale[i],
            )
            for i, pair in enumerate(chunk)
        ]
