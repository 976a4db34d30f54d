"""TartanAir (Wang et al., 2020) and TartanGround (Patel et al., 2025).

Both render pinhole cameras with fx = 320 px and a 0.25 m stereo baseline, so
disp = 320 * 0.25 / depth = 80 / depth.

- TartanAir: `<env>/<Easy|Hard>/<P000>/image_left/<frame>_left.png`,
  `image_right/<frame>_right.png`, depth `depth_left/<frame>_left_depth.npy`
  (float32 metres), 640x480, cx = 320, cy = 240.
- TartanGround (TartanAir-v2 layout, per the tartanairpy docs):
  `<env>/Data_<robot>/<P0000>/image_lcam_<cam>/<frame>_lcam_<cam>.png`, the
  right view in `image_rcam_<cam>/<frame>_rcam_<cam>.png` and depth in
  `depth_lcam_<cam>/<frame>_lcam_<cam>_depth.png`: float32 metres stored as the
  four bytes of an RGBA PNG (decoded as OpenCV reads it, `.view('<f4')`).
  A `.npy` depth next to it is used as well. 640x640, cx = cy = 320.
  Option `cams` picks camera directions (default all: front, back, left, ...).
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from nbs_jax.data import io
from nbs_jax.data.readers.base import Entry, StereoReader, choose, depth_to_disparity
from nbs_jax.data.sample import make_calib
from nbs_jax.errors import DataError

FX_BASELINE = 320.0 * 0.25
TARTANGROUND_CAMS = ("front", "back", "left", "right", "top", "bottom")


def read_tartan_depth(path: str) -> np.ndarray:
    if path.endswith(".npy"):
        return io.read_npy(path).astype(np.float32)
    rgba = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if rgba is None or rgba.dtype != np.uint8 or rgba.ndim != 3 or rgba.shape[2] != 4:
        raise DataError(f"cannot read TartanAir depth {path} (expected float32 packed as RGBA PNG)")
    return np.ascontiguousarray(rgba).view("<f4")[:, :, 0]


class TartanAir(StereoReader):
    dataset = "tartanair"
    layout = "<env>/<Easy|Hard>/<P000>/{image_left,image_right,depth_left}/"
    calib = make_calib(320.0, 320.0, 320.0, 240.0, 0.25)

    def _index(self):
        for dirpath, dirnames, filenames in os.walk(self.root):
            dirnames.sort()
            if Path(dirpath).name != "image_left":
                continue
            traj = Path(dirpath).parent
            for name in sorted(f for f in filenames if f.endswith("_left.png")):
                frame = name[: -len("_left.png")]
                yield Entry(
                    scene=f"{self._relative(traj)}/{frame}",
                    left=os.path.join(dirpath, name),
                    right=str(traj / "image_right" / f"{frame}_right.png"),
                    disparity=str(traj / "depth_left" / f"{frame}_left_depth.npy"),
                )

    def _load(self, entry: Entry):
        disparity = depth_to_disparity(read_tartan_depth(entry.disparity), FX_BASELINE)
        return self._sample(
            entry,
            io.read_image(entry.left),
            io.read_image(entry.right),
            disparity,
            disparity > 0,
            calib=self.calib,
        )


class TartanGround(TartanAir):
    dataset = "tartanground"
    layout = "<env>/Data_<robot>/<P0000>/{image_lcam_<cam>,image_rcam_<cam>,depth_lcam_<cam>}/"
    calib = make_calib(320.0, 320.0, 320.0, 320.0, 0.25)

    def __init__(self, root: str | Path, cams: str = "all"):
        self.cams = choose("cams", cams, TARTANGROUND_CAMS)
        super().__init__(root)

    def _index(self):
        wanted = {f"image_lcam_{c}" for c in self.cams}
        for dirpath, dirnames, filenames in os.walk(self.root):
            dirnames.sort()
            folder = Path(dirpath)
            if folder.name not in wanted:
                continue
            cam = folder.name[len("image_lcam_") :]
            traj = folder.parent
            suffix = f"_lcam_{cam}.png"
            for name in sorted(f for f in filenames if f.endswith(suffix)):
                frame = name[: -len(suffix)]
                depth = traj / f"depth_lcam_{cam}" / f"{frame}_lcam_{cam}_depth.png"
                if not depth.exists() and depth.with_suffix(".npy").exists():
                    depth = depth.with_suffix(".npy")
                yield Entry(
                    scene=f"{self._relative(traj)}/{cam}/{frame}",
                    left=os.path.join(dirpath, name),
                    right=str(traj / f"image_rcam_{cam}" / f"{frame}_rcam_{cam}.png"),
                    disparity=str(depth),
                )
