"""The classical baselines the model is scored against, and hole filling.

- `sgbm_disparity`: OpenCV's StereoSGBM (semi-global block matching) with fixed
  settings (`SGBMParams`, its search sized to the data's disparity range by
  `SGBMParams.for_range`); pixels it leaves unmatched are NaN.
- `fill_background`: the KITTI devkit's background interpolation, which fills
  those holes (each with the farther of its neighbours) so that a sparse
  method is scored on every pixel, as KITTI scores submissions.

`nbs demo`'s other baseline, the mean training disparity everywhere, reads
the training data and lives in `nbs_jax.demo` (`mean_training_disparity`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import cv2
import numpy as np


@dataclasses.dataclass(frozen=True)
class SGBMParams:
    """OpenCV StereoSGBM settings (fixed; block size and the filters were picked
    on training scenes, never on the held-out ones).

    The disparity search covers the evaluation data's whole range:
    [min_disparity, min_disparity + num_disparities) with num_disparities a
    multiple of 16 (`for_range`). P1 and P2 are OpenCV's recommended
    8 * 3 * block^2 and 32 * 3 * block^2 for 3-channel images. MODE_HH is the
    full 8-path SGM (the better one; images are small).
    """

    min_disparity: int = 1
    num_disparities: int = 32
    block_size: int = 3
    disp12_max_diff: int = 1
    pre_filter_cap: int = 63
    uniqueness_ratio: int = 10
    speckle_window_size: int = 50
    speckle_range: int = 2
    mode: str = "HH"

    MODES = {
        "SGBM": cv2.STEREO_SGBM_MODE_SGBM,
        "HH": cv2.STEREO_SGBM_MODE_HH,
        "SGBM_3WAY": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
        "HH4": cv2.STEREO_SGBM_MODE_HH4,
    }

    @classmethod
    def for_range(cls, lo: float, hi: float, **kwargs: Any) -> SGBMParams:
        low = max(0, math.floor(lo))
        return cls(min_disparity=low, num_disparities=16 * math.ceil((hi - low + 1) / 16), **kwargs)

    @property
    def p1(self) -> int:
        return 8 * 3 * self.block_size**2

    @property
    def p2(self) -> int:
        return 32 * 3 * self.block_size**2

    def as_dict(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "P1": self.p1, "P2": self.p2}

    def matcher(self) -> cv2.StereoSGBM:
        return cv2.StereoSGBM_create(
            minDisparity=self.min_disparity,
            numDisparities=self.num_disparities,
            blockSize=self.block_size,
            P1=self.p1,
            P2=self.p2,
            disp12MaxDiff=self.disp12_max_diff,
            preFilterCap=self.pre_filter_cap,
            uniquenessRatio=self.uniqueness_ratio,
            speckleWindowSize=self.speckle_window_size,
            speckleRange=self.speckle_range,
            mode=self.MODES[self.mode],
        )


def sgbm_disparity(left: np.ndarray, right: np.ndarray, params: SGBMParams) -> np.ndarray:
    """StereoSGBM on uint8 RGB views; pixels it leaves without a match are NaN."""
    bgr = [cv2.cvtColor(np.ascontiguousarray(v), cv2.COLOR_RGB2BGR) for v in (left, right)]
    raw = params.matcher().compute(*bgr).astype(np.float32) / 16.0  # fixed point, 4 bits
    return np.where(raw >= params.min_disparity, raw, np.nan).astype(np.float32)


def _fill_along_last(d: np.ndarray) -> np.ndarray:
    """Each NaN takes min(nearest finite value before it, nearest after it) along
    the last axis, or the one that exists at a border."""
    n = d.shape[-1]
    known = np.isfinite(d)
    idx = np.broadcast_to(np.arange(n), d.shape)
    prev = np.maximum.accumulate(np.where(known, idx, -1), axis=-1)
    nxt = np.minimum.accumulate(np.where(known, idx, n)[..., ::-1], axis=-1)[..., ::-1]
    take = lambda i: np.where(  # noqa: E731
        (i >= 0) & (i < n), np.take_along_axis(d, np.clip(i, 0, n - 1), -1), np.nan
    )
    return np.where(known, d, np.fmin(take(prev), take(nxt)))


def fill_background(disparity: np.ndarray) -> np.ndarray:
    """The KITTI devkit's `interpolateBackground` for missing predictions: holes
    in a row take the smaller (farther) of the disparities on either side, row
    ends are extended, then rows without any value are filled the same way
    along columns. An image without a single value stays NaN."""
    filled = _fill_along_last(np.asarray(disparity, np.float32))
    if not np.isfinite(filled).all():
        filled = _fill_along_last(filled.T).T
    return filled
