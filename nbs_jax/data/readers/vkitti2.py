"""Virtual KITTI 2 (Cabon et al., 2020).

Layout: `<root>/<Scene01>/<variation>/frames/rgb/Camera_{0,1}/rgb_<id>.jpg` and
depth `frames/depth/Camera_0/depth_<id>.png` (uint16 centimetres), where the
depth tree may live under a separate root (option `depth_root`, as the
`vkitti_2.0.3_depth` archive unpacks). The rig has fx = 725.0087 px and a
0.532725 m baseline: disp = 0.532725 * 725.0087 / (png / 100). Depth is valid
where 0 < depth < 655 m (65535 cm marks the sky).
"""

from __future__ import annotations

from pathlib import Path

from nbs_jax.data import io
from nbs_jax.data.readers.base import Entry, StereoReader, depth_to_disparity
from nbs_jax.data.sample import make_calib

FX, BASELINE_M = 725.0087, 0.532725
MAX_DEPTH_M = 655.0


class VirtualKitti2(StereoReader):
    dataset = "vkitti2"
    layout = "<Scene>/<variation>/frames/{rgb/Camera_0,rgb/Camera_1,depth/Camera_0}/"
    calib = make_calib(FX, FX, 620.5, 187.0, BASELINE_M)

    def __init__(self, root: str | Path, depth_root: str | None = None):
        self.depth_root = Path(depth_root).expanduser() if depth_root else None
        super().__init__(root)

    def _index(self):
        depth_root = self.depth_root or self.root
        for left in sorted(self.root.glob("*/*/frames/rgb/Camera_0/rgb_*.jpg")):
            variation = left.parents[3]
            rel = variation.relative_to(self.root)
            frame = left.stem[len("rgb_") :]
            yield Entry(
                scene=f"{rel.as_posix()}/{frame}",
                left=str(left),
                right=str(left.parent.parent / "Camera_1" / left.name),
                disparity=str(depth_root / rel / "frames/depth/Camera_0" / f"depth_{frame}.png"),
            )

    def _load(self, entry: Entry):
        depth_m = io.read_png16(entry.disparity).astype("float32") / 100.0
        valid = (depth_m > 0) & (depth_m < MAX_DEPTH_M)
        return self._sample(
            entry,
            io.read_image(entry.left),
            io.read_image(entry.right),
            depth_to_disparity(depth_m, FX * BASELINE_M),
            valid,
            calib=self.calib,
        )
