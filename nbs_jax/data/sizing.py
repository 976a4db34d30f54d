"""Fit a stereo pair to the model's native resolution, and undo it on the output.

The model runs at one fixed (H, W) (the paper: "input images must be resized
or padded to match these exact dimensions"). A `SizePlan` records how an
original (h, w) maps onto the native canvas, so that the predicted disparity
can be brought back to the original pixels:

    plan = fit_to(left.shape[:2], native_hw, mode="resize")
    disp = model(apply(plan, left), apply(plan, right))     # (H, W), native px
    disp = undo_disparity(plan, disp)                       # (h, w), original px

Modes:

* "resize": stretch to (H, W); disparity is rescaled by w / W on the way back.
* "pad": no resampling; centre-pad with edge replication where the image is
  smaller than native and centre-crop where it is larger. Undo crops the
  padding away; original pixels that were cropped off come back as NaN (see
  `coverage`). Disparity values are unchanged.
* "fit": resize keeping the aspect ratio so the image fits inside (H, W), then
  pad the rest (letterbox).

Both views always get the same plan, so horizontal padding shifts them alike
and disparities stay valid.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from nbs_jax.data.augment import resample_disparity, scale_crop_matrix
from nbs_jax.errors import InputError

MODES = ("resize", "pad", "fit")


@dataclasses.dataclass(frozen=True)
class SizePlan:
    """original (h, w) -> scaled (sh, sw) -> placed at (top, left) on the native canvas.

    `top`/`left` are negative where the scaled image is cropped.
    """

    mode: str
    orig_hw: tuple[int, int]
    native_hw: tuple[int, int]
    scaled_hw: tuple[int, int]
    top: int
    left: int

    @property
    def scale_xy(self) -> tuple[float, float]:
        return self.scaled_hw[1] / self.orig_hw[1], self.scaled_hw[0] / self.orig_hw[0]


def _hw(shape: tuple[int, ...], what: str) -> tuple[int, int]:
    if len(shape) < 2 or shape[0] <= 0 or shape[1] <= 0:
        raise InputError(f"{what} must be a positive (height, width), got {tuple(shape)}")
    return int(shape[0]), int(shape[1])


def fit_to(shape_hw: tuple[int, ...], native_hw: tuple[int, int], mode: str = "resize") -> SizePlan:
    """Plans how an image of `shape_hw` (extra trailing dims ignored) fills `native_hw`."""
    h, w = _hw(shape_hw, "image size")
    nh, nw = _hw(native_hw, "native size")
    if mode == "resize":
        sh, sw = nh, nw
    elif mode == "pad":
        sh, sw = h, w
    elif mode == "fit":
        s = min(nh / h, nw / w)
        sh, sw = min(max(round(h * s), 1), nh), min(max(round(w * s), 1), nw)
    else:
        raise InputError(f"unknown sizing mode '{mode}' (expected one of {', '.join(MODES)})")
    return SizePlan(mode, (h, w), (nh, nw), (sh, sw), (nh - sh) // 2, (nw - sw) // 2)


def patch_multiple(shape_hw: tuple[int, ...], patch: int) -> tuple[int, int]:
    """The smallest (H, W) of whole patches holding `shape_hw`: a "pad" plan to it
    runs an image at its own scale on its own token grid (2872x1984 -> 2884x1988)."""
    h, w = _hw(shape_hw, "image size")
    return -(-h // patch) * patch, -(-w // patch) * patch


def _check(plan: SizePlan, array: np.ndarray, hw: tuple[int, int], what: str) -> None:
    if tuple(array.shape[:2]) != hw:
        raise InputError(f"{what} has size {tuple(array.shape[:2])}, the size plan expects {hw}")


def _place(plan: SizePlan, scaled: np.ndarray) -> np.ndarray:
    """Scaled image -> native canvas: crop and/or pad (edge replication)."""
    (nh, nw), (src, dst) = plan.native_hw, _overlap(plan)
    crop = scaled[src]
    top, left = dst[0].start, dst[1].start
    bottom, right = nh - dst[0].stop, nw - dst[1].stop
    if top or bottom or left or right:
        crop = cv2.copyMakeBorder(crop, top, bottom, left, right, cv2.BORDER_REPLICATE)
    return np.ascontiguousarray(crop)


def apply(plan: SizePlan, image: np.ndarray) -> np.ndarray:
    """(h, w[, c]) image -> (H, W[, c]) on the native canvas (same dtype)."""
    _check(plan, image, plan.orig_hw, "image")
    sh, sw = plan.scaled_hw
    if plan.scaled_hw != plan.orig_hw:
        shrink = sh < plan.orig_hw[0] and sw < plan.orig_hw[1]
        image = cv2.resize(
            image, (sw, sh), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR
        )
    return _place(plan, image)


def apply_pair(
    plan: SizePlan, left: np.ndarray, right: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    if left.shape != right.shape:
        raise InputError(f"left {left.shape} and right {right.shape} images differ in size")
    return apply(plan, left), apply(plan, right)


def apply_disparity(
    plan: SizePlan, disparity: np.ndarray, valid: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Ground truth to the native canvas (disparity in native px): for scoring at
    native resolution. Invalid pixels never leak into valid ones; padding is invalid."""
    _check(plan, disparity, plan.orig_hw, "disparity")
    sx, sy = plan.scale_xy
    disp, ok = resample_disparity(disparity, valid, scale_crop_matrix(sx, sy, 0, 0), plan.scaled_hw)
    nh, nw = plan.native_hw
    out = np.zeros((nh, nw), np.float32)
    out_valid = np.zeros((nh, nw), bool)
    src, dst = _overlap(plan)
    out[dst], out_valid[dst] = disp[src], ok[src]
    return out, out_valid


def _overlap(plan: SizePlan) -> tuple[tuple[slice, slice], tuple[slice, slice]]:
    """Slices of the scaled image and of the native canvas that coincide."""
    (nh, nw), (sh, sw) = plan.native_hw, plan.scaled_hw
    rows = (max(-plan.top, 0), max(plan.top, 0), min(sh, nh))
    cols = (max(-plan.left, 0), max(plan.left, 0), min(sw, nw))
    src = (slice(rows[0], rows[0] + rows[2]), slice(cols[0], cols[0] + cols[2]))
    dst = (slice(rows[1], rows[1] + rows[2]), slice(cols[1], cols[1] + cols[2]))
    return src, dst


def undo_disparity(plan: SizePlan, disparity: np.ndarray) -> np.ndarray:
    """Native-canvas disparity (H, W) or (B, H, W) -> original pixels (h, w) or
    (B, h, w), in original-pixel units. Pixels cropped off in "pad" mode are NaN."""
    disparity = np.asarray(disparity, np.float32)
    if disparity.ndim == 3:
        return np.stack([undo_disparity(plan, d) for d in disparity])
    if disparity.ndim != 2:
        raise InputError(f"disparity must be (H, W) or (B, H, W), got {disparity.shape}")
    _check(plan, disparity, plan.native_hw, "disparity")
    src, dst = _overlap(plan)
    scaled = np.full(plan.scaled_hw, np.nan, np.float32)
    scaled[src] = disparity[dst]
    if plan.scaled_hw == plan.orig_hw:
        return scaled
    h, w = plan.orig_hw
    out = cv2.resize(scaled, (w, h), interpolation=cv2.INTER_LINEAR)
    return out * np.float32(w / plan.scaled_hw[1])


def coverage(plan: SizePlan) -> np.ndarray:
    """(h, w) bool: original pixels the model saw (all but "pad"-mode crops)."""
    return np.isfinite(undo_disparity(plan, np.zeros(plan.native_hw, np.float32)))
