"""Spring (Mehl et al., 2023), training split.

Layout: `<root>/train/<scene>/frame_{left,right}/frame_{left,right}_<n>.png` and
`disp1_left/disp1_left_<n>.dsp5`: HDF5 with a `disparity` dataset at twice the
image resolution, subsampled here with [::2, ::2]; NaN = invalid.
`cam_data/intrinsics.txt` (one `fx fy cx cy` line per frame) gives the
calibration with Spring's 0.065 m baseline.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nbs_jax.data import io
from nbs_jax.data.readers.base import Entry, StereoReader, extras
from nbs_jax.data.sample import make_calib
from nbs_jax.errors import DataError

BASELINE_M = 0.065


def read_spring_intrinsics(path: str, frame: int) -> dict[str, float]:
    lines = [ln.split() for ln in Path(path).read_text().splitlines() if ln.strip()]
    if not 1 <= frame <= len(lines):
        raise DataError(f"{path}: no intrinsics line for frame {frame} ({len(lines)} lines)")
    fx, fy, cx, cy = (float(v) for v in lines[frame - 1][:4])
    return make_calib(fx, fy, cx, cy, BASELINE_M)


class Spring(StereoReader):
    dataset = "spring"
    layout = "train/<scene>/{frame_left,frame_right,disp1_left}/ with .png and .dsp5 files"

    def _index(self):
        base = self.root / "train" if (self.root / "train").is_dir() else self.root
        for left in sorted(base.glob("*/frame_left/frame_left_*.png")):
            scene_dir = left.parent.parent
            n = left.stem[len("frame_left_") :]
            yield Entry(
                scene=f"{scene_dir.name}/{n}",
                left=str(left),
                right=str(scene_dir / "frame_right" / f"frame_right_{n}.png"),
                disparity=str(scene_dir / "disp1_left" / f"disp1_left_{n}.dsp5"),
                extra=extras(calib=scene_dir / "cam_data" / "intrinsics.txt"),
            )

    def _load(self, entry: Entry):
        disparity = io.read_hdf5_dataset(entry.disparity, "disparity")
        disparity = np.ascontiguousarray(disparity[::2, ::2], dtype=np.float32)
        calib = None
        if (c := entry.get("calib")) is not None:
            calib = read_spring_intrinsics(c, int(entry.scene.rsplit("/", 1)[1]))
        return self._sample(
            entry,
            io.read_image(entry.left),
            io.read_image(entry.right),
            disparity,
            ~np.isnan(disparity),
            calib=calib,
        )
