"""IRS (Wang et al., 2021): indoor robotics stereo rendered in Unreal Engine.

Format, as the IRS repository's dataloaders and file lists use it (there is no
format document): `<root>/{Home,Office,Restaurant,Store}/<scene>/l_<n>.png`,
`r_<n>.png`, the left disparity `d_<n>.exr` (single-channel float32 OpenEXR,
pixels), and normals `n_<n>.exr` (unused). Some redistributions convert the
disparity to `d_<n>.pfm`; that is read too. Non-finite or non-positive
disparities are invalid. EXR needs the `OpenEXR` package (OpenCV's wheels
cannot read EXR).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from nbs_jax.data import io
from nbs_jax.data.readers.base import Entry, StereoReader

_LEFT = re.compile(r"^l_(\d+)\.png$")


class IRS(StereoReader):
    dataset = "irs"
    layout = "<category>/<scene>/{l_<n>.png, r_<n>.png, d_<n>.exr}"

    def _index(self):
        for dirpath, dirnames, filenames in os.walk(self.root):
            dirnames.sort()
            folder = Path(dirpath)
            files = set(filenames)
            frames = sorted((int(m.group(1)), f) for f in files if (m := _LEFT.match(f)))
            for n, name in frames:
                disp = f"d_{n}.exr" if f"d_{n}.exr" in files else f"d_{n}.pfm"
                yield Entry(
                    scene=f"{self._relative(folder)}/{n}",
                    left=str(folder / name),
                    right=str(folder / f"r_{n}.png"),
                    disparity=str(folder / disp),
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
