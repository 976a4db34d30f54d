"""FSD, the FoundationStereo synthetic dataset (Wen et al., 2025).

Layout: `<root>/<scene>/dataset/data/{left,right}/rgb/<id>.jpg` and
`<root>/<scene>/dataset/data/left/disparity/<id>.png`. The disparity PNG packs
an integer in base 255 over its RGB channels: disp = (R*255*255 + G*255 + B) / 1000.
Zero is invalid (no geometry, e.g. sky).
"""

from __future__ import annotations

import cv2
import numpy as np

from nbs_jax.data import io
from nbs_jax.data.readers.base import Entry, StereoReader
from nbs_jax.errors import DataError


def decode_fsd_disparity(path: str) -> np.ndarray:
    image = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if image is None or image.ndim != 3 or image.shape[2] < 3:
        raise DataError(f"cannot read FSD disparity {path} (expected an RGB PNG)")
    bgr = image[:, :, :3].astype(np.float64)  # the sum needs 24 bits: no uint8 arithmetic
    value = bgr[:, :, 2] * (255.0 * 255.0) + bgr[:, :, 1] * 255.0 + bgr[:, :, 0]
    return (value / 1000.0).astype(np.float32)


class FSD(StereoReader):
    dataset = "fsd"
    layout = "<scene>/dataset/data/{left,right}/rgb/*.jpg and left/disparity/*.png"

    def _index(self):
        # The root may be the folder of scenes or one scene.
        pattern = "dataset/data/left/rgb/*.jpg"
        lefts = sorted(self.root.glob(pattern)) or sorted(self.root.glob("*/" + pattern))
        for left in lefts:
            data = left.parent.parent.parent
            right = data / "right" / "rgb" / left.name
            disparity = data / "left" / "disparity" / (left.stem + ".png")
            scene = f"{data.parent.parent.name}/{left.stem}"
            yield Entry(scene, str(left), str(right), str(disparity))

    def _load(self, entry: Entry):
        disparity = decode_fsd_disparity(entry.disparity)
        return self._sample(
            entry,
            io.read_image(entry.left),
            io.read_image(entry.right),
            disparity,
            disparity > 0,
        )
