"""KITTI stereo 2012 and 2015 (Geiger et al., 2012; Menze and Geiger, 2015).

Disparities are uint16 PNG / 256 with 0 = no ground truth. `disp_occ` (all
pixels with a LiDAR label) gives the disparity and `valid`; `disp_noc` (only
pixels also visible in the right view) gives `nocc`. Only the `_10` frames
carry ground truth.

- 2012: `<root>/training/{colored_0,colored_1,disp_occ,disp_noc,calib}/000000_10.png`
- 2015: `<root>/training/{image_2,image_3,disp_occ_0,disp_noc_0,calib_cam_to_cam}/...`

`<root>` may also be the `training` folder itself. Calibration, where present,
comes from the rectified projections of the colour cameras (P2/P3 in 2012,
P_rect_02/P_rect_03 in 2015): baseline = (P2[0,3] - P3[0,3]) / fx.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nbs_jax.data import io
from nbs_jax.data.readers.base import Entry, StereoReader, extras
from nbs_jax.data.sample import make_calib
from nbs_jax.errors import DataError


def read_kitti_disparity(path: str) -> tuple[np.ndarray, np.ndarray]:
    raw = io.read_png16(path)
    return raw.astype(np.float32) / 256.0, raw > 0


class _Kitti(StereoReader):
    image_dirs: tuple[str, str]
    occ_dir: str
    noc_dir: str
    calib_dir: str
    projections: tuple[str, str]

    def _training_root(self) -> Path:
        return self.root / "training" if (self.root / "training").is_dir() else self.root

    def _index(self):
        base = self._training_root()
        left_dir, right_dir = (base / d for d in self.image_dirs)
        for disp in sorted((base / self.occ_dir).glob("*_10.png")):
            frame = disp.stem.split("_")[0]
            yield Entry(
                scene=disp.stem,
                left=str(left_dir / disp.name),
                right=str(right_dir / disp.name),
                disparity=str(disp),
                extra=extras(
                    nocc=base / self.noc_dir / disp.name,
                    calib=base / self.calib_dir / f"{frame}.txt",
                ),
            )

    def _calib(self, path: str) -> dict[str, float]:
        values = io.read_kitti_calib(path)
        try:
            p_left, p_right = (values[k].reshape(3, 4) for k in self.projections)
        except (KeyError, ValueError) as e:
            raise DataError(f"{path}: no {self.projections} projection matrices") from e
        fx = p_left[0, 0]
        baseline = (p_left[0, 3] - p_right[0, 3]) / fx
        doffs = p_right[0, 2] - p_left[0, 2]
        return make_calib(fx, p_left[1, 1], p_left[0, 2], p_left[1, 2], baseline, doffs)

    def _load(self, entry: Entry):
        disparity, valid = read_kitti_disparity(entry.disparity)
        nocc = None
        if (noc := entry.get("nocc")) is not None:
            nocc = read_kitti_disparity(noc)[1]
        calib = self._calib(c) if (c := entry.get("calib")) is not None else None
        return self._sample(
            entry,
            io.read_image(entry.left),
            io.read_image(entry.right),
            disparity,
            valid,
            nocc=nocc,
            calib=calib,
        )


class Kitti2012(_Kitti):
    dataset = "kitti2012"
    layout = "training/{colored_0,colored_1,disp_occ,disp_noc}/*_10.png"
    image_dirs = ("colored_0", "colored_1")
    occ_dir, noc_dir, calib_dir = "disp_occ", "disp_noc", "calib"
    projections = ("P2", "P3")


class Kitti2015(_Kitti):
    dataset = "kitti2015"
    layout = "training/{image_2,image_3,disp_occ_0,disp_noc_0}/*_10.png"
    image_dirs = ("image_2", "image_3")
    occ_dir, noc_dir, calib_dir = "disp_occ_0", "disp_noc_0", "calib_cam_to_cam"
    projections = ("P_rect_02", "P_rect_03")
