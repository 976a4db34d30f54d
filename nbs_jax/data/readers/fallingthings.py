"""Falling Things (Tremblay et al., 2018).

Layout: `<root>/{mixed,single}/.../<frame>.left.jpg`, `<frame>.right.jpg` and
`<frame>.left.depth.png` (uint16 depth in units of 0.1 mm), with the camera in
`_camera_settings.json` of the same folder
(`camera_settings[0].intrinsic_settings.{fx,fy,cx,cy}`). The baseline is 6 cm,
so disp = fx * 6.0 * 100 / depth_png; a zero depth is invalid.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from nbs_jax.data import io
from nbs_jax.data.readers.base import Entry, StereoReader, depth_to_disparity
from nbs_jax.data.sample import make_calib
from nbs_jax.errors import DataError

BASELINE_M = 0.06


def read_camera_settings(path: str) -> dict[str, float]:
    try:
        settings = json.loads(Path(path).read_text())
        intr = settings["camera_settings"][0]["intrinsic_settings"]
        return {k: float(intr[k]) for k in ("fx", "fy", "cx", "cy")}
    except (OSError, json.JSONDecodeError, KeyError, IndexError, TypeError) as e:
        raise DataError(f"cannot read Falling Things camera settings {path}: {e!r}") from e


class FallingThings(StereoReader):
    dataset = "fallingthings"
    layout = (
        "{mixed,single}/.../<frame>.left.jpg, .right.jpg, .left.depth.png, _camera_settings.json"
    )

    def _index(self):
        for dirpath, dirnames, filenames in os.walk(self.root):
            dirnames.sort()
            folder = Path(dirpath)
            for name in sorted(f for f in filenames if f.endswith(".left.jpg")):
                frame = name[: -len(".left.jpg")]
                yield Entry(
                    scene=f"{self._relative(folder)}/{frame}",
                    left=str(folder / name),
                    right=str(folder / f"{frame}.right.jpg"),
                    disparity=str(folder / f"{frame}.left.depth.png"),
                    extra=(("calib", str(folder / "_camera_settings.json")),),
                )

    def _load(self, entry: Entry):
        camera = read_camera_settings(entry.file("calib"))
        depth = io.read_png16(entry.disparity)
        disparity = depth_to_disparity(depth, camera["fx"] * 6.0 * 100.0)  # 6 cm in 0.1 mm
        return self._sample(
            entry,
            io.read_image(entry.left),
            io.read_image(entry.right),
            disparity,
            depth > 0,
            calib=make_calib(camera["fx"], camera["fy"], camera["cx"], camera["cy"], BASELINE_M),
        )
