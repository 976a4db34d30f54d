"""MPI Sintel stereo (Butler et al., 2012).

Layout: `<root>/training/{clean,final}_{left,right}/<scene>/frame_<n>.png`,
`disparities/<scene>/frame_<n>.png`, and the masks `occlusions/` and
`outofframe/` (255 = occluded / matched outside the right image).
The disparity PNG encodes disp = R*4 + G/2^6 + B/2^14, computed here in float:
R*4 in uint8 arithmetic wraps for disparities >= 64 px, a known bug of a peer
reader. The ground truth is dense (`valid` = disparity > 0); `nocc` excludes
both occluded and out-of-frame pixels.

Option `passes`: clean, final or both (default both).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from nbs_jax.data import io
from nbs_jax.data.readers.base import Entry, StereoReader, choose, extras
from nbs_jax.errors import DataError


def decode_sintel_disparity(path: str) -> np.ndarray:
    bgr = cv2.imread(path, cv2.IMREAD_COLOR)
    if bgr is None:
        raise DataError(f"cannot read Sintel disparity {path}")
    b, g, r = (bgr[:, :, i].astype(np.float64) for i in range(3))
    return (r * 4.0 + g / 2.0**6 + b / 2.0**14).astype(np.float32)


class SintelStereo(StereoReader):
    dataset = "sintel"
    layout = (
        "training/{clean,final}_{left,right}/<scene>/*.png + disparities/ occlusions/ outofframe/"
    )

    def __init__(self, root: str | Path, passes: str = "both"):
        self.passes = choose("passes", passes, ("clean", "final"))
        super().__init__(root)

    def _index(self):
        base = self.root / "training" if (self.root / "training").is_dir() else self.root
        for pass_ in self.passes:
            for left in sorted((base / f"{pass_}_left").glob("*/*.png")):
                scene, name = left.parent.name, left.name
                yield Entry(
                    scene=f"{pass_}/{scene}/{left.stem}",
                    left=str(left),
                    right=str(base / f"{pass_}_right" / scene / name),
                    disparity=str(base / "disparities" / scene / name),
                    extra=extras(
                        occlusions=base / "occlusions" / scene / name,
                        outofframe=base / "outofframe" / scene / name,
                    ),
                )

    def _load(self, entry: Entry):
        disparity = decode_sintel_disparity(entry.disparity)
        nocc = None
        masks = [entry.get("occlusions"), entry.get("outofframe")]
        if any(m is not None for m in masks):
            nocc = np.ones(disparity.shape, bool)
            for mask in filter(None, masks):
                nocc &= io.read_mask(mask) == 0
        return self._sample(
            entry,
            io.read_image(entry.left),
            io.read_image(entry.right),
            disparity,
            disparity > 0,
            nocc=nocc,
        )
