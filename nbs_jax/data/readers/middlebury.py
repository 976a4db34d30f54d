"""Middlebury stereo: 2014, 2021 and MiddEval3 (Scharstein et al.).

Any folder under `<root>` with `im0.png`, `im1.png` and a left ground truth is a
sample: `disp0GT.pfm` (MiddEval3, `<root>/training{F,H,Q}/<scene>/`) or
`disp0.pfm` (2014 `<scene>-perfect/`, 2021 `data/<scene>/`). The PFM holds inf
where there is no ground truth. Where `mask0nocc.png` exists (MiddEval3),
255 = non-occluded and 128 = occluded. `calib.txt` gives cam0/cam1, doffs and
the baseline (mm).

Option `res` picks the MiddEval3 resolution (F, H or Q; default F).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from nbs_jax.data import io
from nbs_jax.data.readers.base import Entry, StereoReader, extras
from nbs_jax.errors import ConfigError

_EVAL3_DIR = re.compile(r"^training([FHQ])$")


class Middlebury(StereoReader):
    dataset = "middlebury"
    layout = "<scene>/{im0.png, im1.png, disp0.pfm or disp0GT.pfm, calib.txt}"

    def __init__(self, root: str | Path, res: str = "F"):
        if res not in ("F", "H", "Q"):
            raise ConfigError(f"middlebury: res must be F, H or Q, got {res!r}")
        self.res = res
        super().__init__(root)

    def _index(self):
        for dirpath, dirnames, filenames in os.walk(self.root):
            dirnames.sort()
            # MiddEval3 ships three resolutions of the same scenes: keep one.
            dirnames[:] = [
                d for d in dirnames if not (m := _EVAL3_DIR.match(d)) or m.group(1) == self.res
            ]
            files = set(filenames)
            if not {"im0.png", "im1.png"} <= files:
                continue
            gt = "disp0GT.pfm" if "disp0GT.pfm" in files else "disp0.pfm"
            if gt not in files:
                continue  # test scenes have no ground truth
            scene = Path(dirpath)
            yield Entry(
                scene=self._relative(scene),
                left=str(scene / "im0.png"),
                right=str(scene / "im1.png"),
                disparity=str(scene / gt),
                extra=extras(nocc=scene / "mask0nocc.png", calib=scene / "calib.txt"),
            )

    def _load(self, entry: Entry):
        disparity = io.read_pfm(entry.disparity)
        nocc = None
        if (mask := entry.get("nocc")) is not None:
            nocc = io.read_mask(mask) == 255
        calib = io.read_calib(c) if (c := entry.get("calib")) is not None else None
        return self._sample(
            entry,
            io.read_image(entry.left),
            io.read_image(entry.right),
            disparity,
            np.isfinite(disparity),
            nocc=nocc,
            calib=calib,
        )
