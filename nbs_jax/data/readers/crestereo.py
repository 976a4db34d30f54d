"""CREStereo synthetic data (Li et al., 2022).

Layout: `<root>/<subset: tree|shapenet|reflective|hole>/<name>_left.jpg`,
`<name>_right.jpg` and `<name>_left.disp.png`; the disparity is uint16 PNG / 32
with 0 = invalid.
"""

from __future__ import annotations

import numpy as np

from nbs_jax.data import io
from nbs_jax.data.readers.base import Entry, StereoReader


class CREStereo(StereoReader):
    dataset = "crestereo"
    layout = "<subset>/<name>_left.jpg, <name>_right.jpg, <name>_left.disp.png"

    def _index(self):
        for left in sorted(self.root.rglob("*_left.jpg")):
            stem = left.name[: -len("_left.jpg")]
            yield Entry(
                scene=self._relative(left.parent / stem),
                left=str(left),
                right=str(left.parent / f"{stem}_right.jpg"),
                disparity=str(left.parent / f"{stem}_left.disp.png"),
            )

    def _load(self, entry: Entry):
        raw = io.read_png16(entry.disparity)
        return self._sample(
            entry,
            io.read_image(entry.left),
            io.read_image(entry.right),
            raw.astype(np.float32) / 32.0,
            raw > 0,
        )
