"""UnrealStereo4K, the dataset of SMD-Nets (Tosi et al., 2021).

Format, as the SMD-Nets README and its public loaders describe it:
`<root>/<scene 00000..00008>/Image0/<id>.png` (left), `Image1/<id>.png` (right),
and float32 disparity in pixels `Disp0/<id>.npy` (left) at the image resolution
(3840x2160; the quarter-resolution release keeps the layout). Non-finite or
non-positive disparities are invalid.
"""

from __future__ import annotations

import numpy as np

from nbs_jax.data import io
from nbs_jax.data.readers.base import Entry, StereoReader


class UnrealStereo4K(StereoReader):
    dataset = "unrealstereo4k"
    layout = "<scene>/{Image0,Image1}/<id>.png and Disp0/<id>.npy"

    def _index(self):
        lefts = sorted(self.root.glob("Image0/*.png")) or sorted(self.root.glob("*/Image0/*.png"))
        for left in lefts:
            scene_dir = left.parent.parent
            yield Entry(
                scene=f"{scene_dir.name}/{left.stem}",
                left=str(left),
                right=str(scene_dir / "Image1" / left.name),
                disparity=str(scene_dir / "Disp0" / f"{left.stem}.npy"),
            )

    def _load(self, entry: Entry):
        disparity = io.read_disparity(entry.disparity)
        return self._sample(
            entry,
            io.read_image(entry.left),
            io.read_image(entry.right),
            disparity,
            np.isfinite(disparity) & (disparity > 0),
        )
