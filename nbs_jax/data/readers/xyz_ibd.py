"""XYZ-IBD post-processed for stereo, as the NBS paper's supplement ships it.

55 folders, each `<root>/<folder>/{left_image.jpeg, right_image.jpeg, disp.png,
calib.json}`: rectified views resized to 1080p, the fused structured-light
ground truth as uint16 PNG holding twice the disparity (true disparity =
value / 2, 0 = no ground truth), and `calib.json` with the output of
`cv2.stereoRectify` (R1, R2, P1, P2, Q, ...) plus the baseline; see
`io.calib_from_stereo_rectify` for how it becomes fx, fy, cx, cy, baseline, doffs.
"""

from __future__ import annotations

import numpy as np

from nbs_jax.data import io
from nbs_jax.data.readers.base import Entry, StereoReader, extras


class XYZIBD(StereoReader):
    dataset = "xyz_ibd"
    layout = "<folder>/{left_image.jpeg, right_image.jpeg, disp.png, calib.json}"

    def _index(self):
        lefts = sorted(self.root.glob("*/left_image.jpeg"))
        if (self.root / "left_image.jpeg").is_file():  # the root is one folder
            lefts.insert(0, self.root / "left_image.jpeg")
        for left in lefts:
            folder = left.parent
            yield Entry(
                scene=folder.name,
                left=str(left),
                right=str(folder / "right_image.jpeg"),
                disparity=str(folder / "disp.png"),
                extra=extras(calib=folder / "calib.json"),
            )

    def _load(self, entry: Entry):
        raw = io.read_png16(entry.disparity)
        calib = io.read_calib_json(c) if (c := entry.get("calib")) is not None else None
        return self._sample(
            entry,
            io.read_image(entry.left),
            io.read_image(entry.right),
            raw.astype(np.float32) / 2.0,
            raw > 0,
            calib=calib,
        )
