"""Booster (Zama Ramirez et al., 2022/2024): high-resolution scenes with
non-Lambertian surfaces.

Layout: `<root>/{train,test}/{balanced,...}/<scene>/camera_00/im<k>.png` (left,
one image per illumination) and `camera_02/im<k>.png` (right), with the left
ground truth `disp_00.npy` (float32 pixels), `mask_00.png` (nonzero = valid
ground truth) and `calib_00-02.xml` (OpenCV FileStorage: `mtxL`, `mtxR`,
`baselineLR`) in the scene folder. Every illumination is one sample.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from nbs_jax.data import io
from nbs_jax.data.readers.base import Entry, StereoReader, extras
from nbs_jax.data.sample import make_calib
from nbs_jax.errors import DataError


def read_booster_calib(path: str) -> dict[str, float]:
    nodes = io.read_opencv_storage(path, ("mtxL", "mtxR", "baselineLR", "proj_matR"))
    if "mtxL" not in nodes:
        raise DataError(f"{path}: no mtxL in Booster calibration")
    k = np.asarray(nodes["mtxL"], np.float64)
    if "baselineLR" in nodes:
        baseline = float(nodes["baselineLR"])
    elif "proj_matR" in nodes:
        p = np.asarray(nodes["proj_matR"], np.float64)
        baseline = -p[0, 3] / p[0, 0]
    else:
        raise DataError(f"{path}: no baselineLR or proj_matR in Booster calibration")
    doffs = float(np.asarray(nodes["mtxR"])[0, 2] - k[0, 2]) if "mtxR" in nodes else 0.0
    return make_calib(k[0, 0], k[1, 1], k[0, 2], k[1, 2], io.baseline_to_metres(baseline), doffs)


class Booster(StereoReader):
    dataset = "booster"
    layout = "<split>/<set>/<scene>/{camera_00,camera_02}/im*.png + disp_00.npy, mask_00.png"

    def _index(self):
        for dirpath, dirnames, _ in os.walk(self.root):
            dirnames.sort()
            scene = Path(dirpath)
            if not ((scene / "camera_00").is_dir() and (scene / "disp_00.npy").is_file()):
                continue
            dirnames[:] = []
            for left in sorted((scene / "camera_00").glob("*.png")):
                yield Entry(
                    scene=f"{self._relative(scene)}/{left.stem}",
                    left=str(left),
                    right=str(scene / "camera_02" / left.name),
                    disparity=str(scene / "disp_00.npy"),
                    extra=extras(mask=scene / "mask_00.png", calib=scene / "calib_00-02.xml"),
                )

    def _load(self, entry: Entry):
        disparity = io.read_disparity(entry.disparity)
        valid = np.isfinite(disparity) & (disparity > 0)
        if (mask := entry.get("mask")) is not None:
            valid &= io.read_mask(mask) > 0
        calib = read_booster_calib(c) if (c := entry.get("calib")) is not None else None
        return self._sample(
            entry,
            io.read_image(entry.left),
            io.read_image(entry.right),
            disparity,
            valid,
            calib=calib,
        )
