"""Training augmentation for stereo samples, per sample, in numpy/OpenCV.

`augment(sample, rng, crop_hw, params)` follows RAFT-Stereo's augmentor with
the paper's ranges (issue 4):

1. optional flip *with a view swap* (the new left is the mirrored right, and
   the target becomes the mirrored right-view disparity), only for samples
   that carry `disparity_right` (our synthetic source); a plain horizontal
   flip would turn positive disparities negative, so there is none;
2. spatial: scale 2^U(-0.2, 0.4), with probability `stretch_prob` (0.8) an
   extra x/y stretch 2^U(-0.2, 0.2), clipped so that the scaled image covers
   the crop; disparity is multiplied by the x scale; a random crop to the
   training resolution, with a small vertical jitter (+-2 px) of the right
   crop (imperfect rectification);
3. photometric: colour jitter (brightness 0.4, contrast 0.4, saturation
   [0, 1.4], hue 0.5/pi, in random order as torchvision does; see
   `colour_matrix` for how it is computed) and gamma;
   the same parameters for both views, or, with probability 0.2, drawn for
   each view independently;
4. eraser: with probability 0.5, 1-2 boxes of 50-100 px in the right image
   filled with its mean colour (the left pixels behind them lose their match).

Scaling and cropping are one `cv2.warpAffine` per array, straight to the crop,
with the same pixel-centre convention as `cv2.resize`. The photometric steps
run after the crop (RAFT runs them before): the result differs only through
the image mean used by contrast, and it is several times cheaper for large
sources.

Ground truth keeps its meaning under resampling (`resample_disparity`):
dense maps are bilinear, except across depth edges, where they take the
nearest sample instead of inventing a disparity between the two surfaces;
maps with invalid holes keep only pixels whose whole bilinear support is valid; sparse maps
(under half valid, e.g. KITTI LiDAR) scatter each valid point to its rounded
new position (the nearest point wins a collision), so no value is ever
interpolated from an invalid pixel.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

import cv2
import numpy as np

from nbs_jax.errors import ConfigError

# Below this fraction of valid pixels, ground truth is resampled as points.
SPARSE_FRACTION = 0.5
# A bilinear disparity this far (px) from the nearest sample straddles a depth edge.
EDGE_JUMP = 1.0


@dataclasses.dataclass(frozen=True)
class AugmentParams:
    """Augmentation settings; field names match the `data.augment` config keys."""

    enabled: bool = True
    # Photometric.
    photometric_prob: float = 1.0
    brightness: float = 0.4
    contrast: float = 0.4
    saturation: tuple[float, float] = (0.0, 1.4)
    hue: float = 0.5 / math.pi
    gamma: tuple[float, float] = (0.8, 1.2)  # our choice: the paper gives no range
    asymmetric_prob: float = 0.2
    # Eraser on the right image.
    eraser_prob: float = 0.5
    eraser_boxes: tuple[int, int] = (1, 2)
    eraser_size: tuple[int, int] = (50, 100)
    # Spatial.
    spatial_prob: float = 1.0
    scale: tuple[float, float] = (-0.2, 0.4)  # log2 range
    stretch: tuple[float, float] = (-0.2, 0.2)  # log2 range, independent for x and y
    stretch_prob: float = 0.8
    yjitter: int = 2
    flip_prob: float = 0.0  # view-swapping flip; needs `disparity_right`

    @classmethod
    def from_config(cls, cfg: Mapping[str, Any]) -> AugmentParams:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(cfg.keys()) - names)
        if unknown:
            raise ConfigError(f"unknown data.augment keys: {', '.join(unknown)}")
        kwargs = {k: tuple(v) if isinstance(v, list | tuple) else v for k, v in cfg.items()}
        return cls(**kwargs)


# ---------------------------------------------------------------------------
# Photometric.


def sample_photometric(rng: np.random.Generator, p: AugmentParams) -> dict[str, Any]:
    """Draws one set of colour-jitter parameters (torchvision ColorJitter semantics)."""
    return {
        "order": rng.permutation(4),
        "brightness": rng.uniform(max(0.0, 1 - p.brightness), 1 + p.brightness),
        "contrast": rng.uniform(max(0.0, 1 - p.contrast), 1 + p.contrast),
        "saturation": rng.uniform(*p.saturation),
        "hue": rng.uniform(-p.hue, p.hue),
        "gamma": rng.uniform(*p.gamma),
    }


# Rec. 601 luma (what torchvision's rgb_to_grayscale uses) and RGB <-> YIQ.
_LUMA = np.array([0.299, 0.587, 0.114])
_RGB_TO_YIQ = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])


def colour_matrix(params: Mapping[str, Any], mean_rgb: np.ndarray) -> np.ndarray:
    """The jitter as one affine colour map (3x4) for an image with mean colour
    `mean_rgb`. Brightness, contrast (towards the mean luma of the image as it is
    at that step) and saturation (towards per-pixel luma) are affine, so they
    compose exactly; the hue shift is a rotation of the chroma plane in YIQ
    (luma kept), the usual linear stand-in for a shift in HSV. Values are
    clamped once at the end instead of after every step."""
    acc = np.eye(4)
    for op in params["order"]:
        step = np.eye(4)
        if op == 0:
            step[:3, :3] *= params["brightness"]
        elif op == 1:
            f = params["contrast"]
            mean_luma = _LUMA @ (acc[:3, :3] @ mean_rgb + acc[:3, 3])
            step[:3, :3] *= f
            step[:3, 3] = (1 - f) * mean_luma
        elif op == 2:
            f = params["saturation"]
            step[:3, :3] = f * np.eye(3) + (1 - f) * np.outer(np.ones(3), _LUMA)
        else:
            theta = 2 * np.pi * params["hue"]
            rot = np.array(
                [[1, 0, 0], [0, np.cos(theta), -np.sin(theta)], [0, np.sin(theta), np.cos(theta)]]
            )
            step[:3, :3] = np.linalg.inv(_RGB_TO_YIQ) @ rot @ _RGB_TO_YIQ
        acc = step @ acc
    return acc[:3]


def apply_photometric(image: np.ndarray, params: Mapping[str, Any]) -> np.ndarray:
    """uint8 RGB -> uint8 RGB: colour jitter (one cv2.transform), then gamma (a LUT)."""
    mean_rgb = np.array(cv2.mean(image)[:3])
    out = cv2.transform(image, colour_matrix(params, mean_rgb).astype(np.float32))
    lut = np.clip(255 * (np.arange(256) / 255) ** params["gamma"] + 0.5, 0, 255).astype(np.uint8)
    return cv2.LUT(out, lut)


def photometric(
    rng: np.random.Generator, left: np.ndarray, right: np.ndarray, p: AugmentParams
) -> tuple[np.ndarray, np.ndarray]:
    if rng.random() < p.asymmetric_prob:
        return (
            apply_photometric(left, sample_photometric(rng, p)),
            apply_photometric(right, sample_photometric(rng, p)),
        )
    # Symmetric: one draw on both views stacked, so that contrast uses their joint mean.
    both = apply_photometric(np.concatenate([left, right], 0), sample_photometric(rng, p))
    return both[: left.shape[0]], both[left.shape[0] :]


def erase(rng: np.random.Generator, image: np.ndarray, p: AugmentParams) -> np.ndarray:
    """Fills 1-2 random boxes with the image's mean colour (RAFT-Stereo's eraser)."""
    image = image.copy()
    h, w = image.shape[:2]
    mean = image.reshape(-1, 3).mean(0)
    for _ in range(int(rng.integers(p.eraser_boxes[0], p.eraser_boxes[1] + 1))):
        x0, y0 = int(rng.integers(0, w)), int(rng.integers(0, h))
        dx, dy = rng.integers(p.eraser_size[0], p.eraser_size[1] + 1, size=2)
        image[y0 : y0 + dy, x0 : x0 + dx] = mean
    return image


# ---------------------------------------------------------------------------
# Spatial.


def scale_crop_matrix(sx: float, sy: float, x0: float, y0: float) -> np.ndarray:
    """2x3 forward map of `cv2.resize` by (sx, sy) followed by a crop at (x0, y0)."""
    return np.array([[sx, 0, 0.5 * sx - 0.5 - x0], [0, sy, 0.5 * sy - 0.5 - y0]], np.float64)


def warp_image(image: np.ndarray, matrix: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    h, w = out_hw
    return cv2.warpAffine(
        image, matrix, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )


def resample_disparity(
    disparity: np.ndarray,
    valid: np.ndarray,
    matrix: np.ndarray,
    out_hw: tuple[int, int],
    sparse: bool | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Resamples ground truth with an axis-aligned scale+shift `matrix` (src ->
    dst pixels) and multiplies values by the x scale. Invalid pixels never leak
    into valid ones. `sparse=None` picks by the valid fraction."""
    h, w = out_hw
    sx = float(matrix[0, 0])
    valid = valid & np.isfinite(disparity)
    if sparse is None:
        sparse = valid.mean() < SPARSE_FRACTION
    if sparse:
        ys, xs = np.nonzero(valid)
        values = disparity[ys, xs]
        order = np.argsort(values, kind="stable")  # nearest point written last wins
        ys, xs, values = ys[order], xs[order], values[order]
        xt = np.rint(matrix[0, 0] * xs + matrix[0, 2]).astype(np.int64)
        yt = np.rint(matrix[1, 1] * ys + matrix[1, 2]).astype(np.int64)
        keep = (xt >= 0) & (xt < w) & (yt >= 0) & (yt < h)
        out = np.zeros((h, w), np.float32)
        out_valid = np.zeros((h, w), bool)
        out[yt[keep], xt[keep]] = values[keep] * sx
        out_valid[yt[keep], xt[keep]] = True
        return out, out_valid
    size = (w, h)
    if valid.all():
        src = disparity.astype(np.float32)
        out_valid = np.ones((h, w), bool)
    else:
        src = np.where(valid, disparity, 0).astype(np.float32)
        weight = cv2.warpAffine(
            valid.astype(np.float32),
            matrix,
            size,
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_REPLICATE,
        )
        # Keep only pixels whose whole bilinear support is valid.
        out_valid = weight > 1 - 1e-3
    linear = cv2.warpAffine(
        src, matrix, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    nearest = cv2.warpAffine(
        src, matrix, size, flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE
    )
    # Bilinear on smooth surfaces; across a depth edge it would invent a
    # disparity between foreground and background, so take the nearest sample.
    out = np.where(np.abs(linear - nearest) > EDGE_JUMP, nearest, linear)
    out = np.where(out_valid, out * np.float32(sx), np.float32(0))
    return out, out_valid


def _flip_views(sample: dict[str, Any]) -> dict[str, Any]:
    """Mirror and swap the views: left' = flip(right), right' = flip(left), and
    the target is the mirrored right-view disparity (still positive)."""
    out = dict(sample)
    out["left"] = np.ascontiguousarray(sample["right"][:, ::-1])
    out["right"] = np.ascontiguousarray(sample["left"][:, ::-1])
    out["disparity"] = np.ascontiguousarray(sample["disparity_right"][:, ::-1])
    valid_right = sample.get("valid_right", np.isfinite(sample["disparity_right"]))
    out["valid"] = np.ascontiguousarray(valid_right[:, ::-1])
    out["disparity_right"] = np.ascontiguousarray(sample["disparity"][:, ::-1])
    out.pop("nocc", None)  # the right view's occlusion mask is not known
    out.pop("valid_right", None)
    return out


def crop_margin(p: AugmentParams) -> int:
    """Pixels a source needs beyond the crop, per axis, for `spatial` to crop it
    at scale 1 (room for the right view's vertical jitter); a smaller source
    is upscaled."""
    return 2 * p.yjitter + 4


def spatial(
    rng: np.random.Generator,
    sample: Mapping[str, Any],
    crop_hw: tuple[int, int],
    p: AugmentParams,
) -> dict[str, Any]:
    """Random scale/stretch and crop to `crop_hw`; always crops, and upscales
    just enough when the source is smaller than the crop."""
    ch, cw = crop_hw
    h, w = sample["left"].shape[:2]
    margin = crop_margin(p)
    min_scale = max((ch + margin) / h, (cw + margin) / w)
    if rng.random() < p.spatial_prob:
        scale = 2 ** rng.uniform(*p.scale)
        sx = sy = scale
        if rng.random() < p.stretch_prob:
            sx *= 2 ** rng.uniform(*p.stretch)
            sy *= 2 ** rng.uniform(*p.stretch)
    else:
        sx = sy = 1.0
    sx, sy = max(sx, min_scale), max(sy, min_scale)
    sh, sw = round(h * sy), round(w * sx)
    x0 = int(rng.integers(0, sw - cw + 1))
    y0 = int(rng.integers(p.yjitter, sh - ch - p.yjitter + 1))
    dy = int(rng.integers(-p.yjitter, p.yjitter + 1)) if p.yjitter else 0

    m_left = scale_crop_matrix(sx, sy, x0, y0)
    m_right = scale_crop_matrix(sx, sy, x0, y0 + dy)
    out = {k: v for k, v in sample.items() if k not in ("calib", "disparity_right", "valid_right")}
    out["left"] = warp_image(sample["left"], m_left, crop_hw)
    out["right"] = warp_image(sample["right"], m_right, crop_hw)
    out["disparity"], out["valid"] = resample_disparity(
        sample["disparity"], sample["valid"], m_left, crop_hw
    )
    if "nocc" in sample:
        nocc = cv2.warpAffine(
            sample["nocc"].astype(np.uint8),
            m_left,
            (cw, ch),
            flags=cv2.INTER_NEAREST,
            borderValue=0,
        )
        # The crop adds out-of-frame pixels: matches that left the right crop.
        xr = np.arange(cw, dtype=np.float32)[None] - out["disparity"]
        out["nocc"] = nocc.astype(bool) & out["valid"] & (xr >= 0) & (xr <= cw - 1)
    return out


def augment(
    sample: Mapping[str, Any],
    rng: np.random.Generator,
    crop_hw: tuple[int, int],
    p: AugmentParams = AugmentParams(),
) -> dict[str, Any]:
    """Full training augmentation; returns a new sample at `crop_hw`."""
    sample = dict(sample)
    if p.flip_prob > 0 and "disparity_right" in sample and rng.random() < p.flip_prob:
        sample = _flip_views(sample)
    out = spatial(rng, sample, crop_hw, p)
    if rng.random() < p.photometric_prob:
        out["left"], out["right"] = photometric(rng, out["left"], out["right"], p)
    if rng.random() < p.eraser_prob:
        out["right"] = erase(rng, out["right"], p)
    return out
