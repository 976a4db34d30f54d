"""InStereo2K (Bao et al., 2020): real indoor scenes with structured-light ground truth.

Layout: `<root>/{train/part<k>,test}/<id>/{left.png, right.png, left_disp.png}`;
the disparity is uint16 PNG / 100 with 0 = invalid.
"""

from __future__ import annotations

import numpy as np

from nbs_jax.data import io
from nbs_jax.data.readers.base import Entry, StereoReader


class InStereo2K(StereoReader):
    dataset = "instereo2k"
    layout = "<split>/.../<id>/{left.png, right.png, left_disp.png}"

    def _index(self):
        for disp in sorted(self.root.rglob("left_disp.png")):
            folder = disp.parent
            yield Entry(
                scene=self._relative(folder),
                left=str(folder / "left.png"),
                right=str(folder / "right.png"),
                disparity=str(disp),
            )

    def _load(self, entry: Entry):
        raw = io.read_png16(entry.disparity)
        return self._sample(
            entry,
            io.read_image(entry.left),
            io.read_image(entry.right),
            raw.astype(np.float32) / 100.0,
            raw > 0,
        )
