"""The one sample format every source yields, and the checks that enforce it.

A sample is a plain dict (cheap to pickle between grain workers):

- `left`, `right`: (H, W, 3) uint8 RGB; grayscale is expanded, alpha dropped.
- `disparity`: (H, W) float32, left view, positive, in pixels. Invalid pixels
  may hold anything (0, inf, nan): `valid` is authoritative.
- `valid`: (H, W) bool.
- `nocc` (optional): (H, W) bool, True where the pixel is visible in the right
  view (non-occluded).
- `calib` (optional): `fx, fy, cx, cy` in pixels of the left image, `baseline`
  in metres and `doffs` (the x difference of the principal points, right minus
  left, so that depth = fx * baseline / (disparity + doffs)).
- `meta`: `dataset`, `scene` and `paths` (the source files, by role).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NotRequired, Protocol, TypedDict

import numpy as np

from nbs_jax.errors import DataError

CALIB_KEYS = ("fx", "fy", "cx", "cy", "baseline", "doffs")


class Meta(TypedDict):
    dataset: str
    scene: str
    paths: dict[str, str]


class Sample(TypedDict):
    left: np.ndarray
    right: np.ndarray
    disparity: np.ndarray
    valid: np.ndarray
    nocc: NotRequired[np.ndarray]
    calib: NotRequired[dict[str, float]]
    meta: Meta


class Source(Protocol):
    """A random-access source: what grain calls a RandomAccessDataSource."""

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Sample: ...


def make_calib(
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    baseline: float,
    doffs: float = 0.0,
) -> dict[str, float]:
    """The calib dict, with every value a plain float (JSON- and pickle-friendly)."""
    values = (fx, fy, cx, cy, baseline, doffs)
    return {k: float(v) for k, v in zip(CALIB_KEYS, values, strict=True)}


def make_sample(
    left: np.ndarray,
    right: np.ndarray,
    disparity: np.ndarray,
    valid: np.ndarray,
    *,
    dataset: str,
    scene: str,
    paths: Mapping[str, str],
    nocc: np.ndarray | None = None,
    calib: Mapping[str, float] | None = None,
) -> Sample:
    """Builds a sample and checks it, so that bad files fail here with their name.

    Invalid disparities are kept as they are; `valid` is also cleared where the
    disparity is not finite, so that no consumer ever sees a NaN marked valid.
    """
    sample: Sample = {
        "left": left,
        "right": right,
        "disparity": np.asarray(disparity, dtype=np.float32),
        "valid": np.asarray(valid, dtype=bool),
        "meta": {
            "dataset": dataset,
            "scene": scene,
            "paths": {k: str(v) for k, v in paths.items()},
        },
    }
    if nocc is not None:
        sample["nocc"] = np.asarray(nocc, dtype=bool)
    if calib is not None:
        sample["calib"] = {k: float(calib[k]) for k in CALIB_KEYS}
    _check_shapes(sample)
    sample["valid"] = sample["valid"] & np.isfinite(sample["disparity"])
    _check_valid(sample)
    return sample


def _describe(sample: Mapping[str, Any], role: str) -> str:
    paths = sample.get("meta", {}).get("paths", {})
    return paths.get(role) or paths.get("left") or sample.get("meta", {}).get("scene", "?")


def _check_shapes(sample: Mapping[str, Any]) -> None:
    left, right = sample["left"], sample["right"]
    for role, image in (("left", left), ("right", right)):
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise DataError(
                f"{_describe(sample, role)}: image must be (H, W, 3) uint8, "
                f"got {image.shape} {image.dtype}"
            )
    if left.shape != right.shape:
        raise DataError(
            f"left and right views differ in size: {_describe(sample, 'left')} is "
            f"{left.shape[1]}x{left.shape[0]}, {_describe(sample, 'right')} is "
            f"{right.shape[1]}x{right.shape[0]}"
        )
    h, w = left.shape[:2]
    for key in ("disparity", "valid", "nocc"):
        if key in sample and sample[key].shape != (h, w):
            shape = sample[key].shape
            raise DataError(
                f"{_describe(sample, 'nocc' if key == 'nocc' else 'disparity')}: {key} has shape "
                f"{shape} but the images are {h}x{w} (HxW)"
            )


def _check_valid(sample: Mapping[str, Any]) -> None:
    if not sample["valid"].any():
        raise DataError(f"{_describe(sample, 'disparity')}: ground truth has no valid pixel")


def check_sample(sample: Mapping[str, Any]) -> None:
    """Raises DataError, naming the file, if `sample` breaks the format."""
    _check_shapes(sample)
    _check_valid(sample)
