"""ETH3D two-view stereo (Schöps et al., 2017), training split.

Layout: `<root>/two_view_training/<scene>/{im0.png, im1.png, calib.txt}` and
`<root>/two_view_training_gt/<scene>/{disp0GT.pfm, mask0nocc.png}` (the ground
truth may also sit in the scene folder itself). The PFM holds inf where there is
no ground truth; `mask0nocc.png == 255` marks non-occluded pixels. calib.txt is
Middlebury-style (`cam0=[fx 0 cx; 0 fy cy; 0 0 1]`, baseline in mm, doffs).
"""

from __future__ import annotations

import numpy as np

from nbs_jax.data import io
from nbs_jax.data.readers.base import Entry, StereoReader, extras


class ETH3D(StereoReader):
    dataset = "eth3d"
    layout = "two_view_training/<scene>/im{0,1}.png + two_view_training_gt/<scene>/disp0GT.pfm"

    def _index(self):
        images = self.root / "two_view_training"
        if not images.is_dir():
            images = self.root
        gt_root = images.parent / (images.name + "_gt")
        for scene in sorted(p for p in images.iterdir() if (p / "im0.png").is_file()):
            gt = gt_root / scene.name if (gt_root / scene.name).is_dir() else scene
            yield Entry(
                scene=scene.name,
                left=str(scene / "im0.png"),
                right=str(scene / "im1.png"),
                disparity=str(gt / "disp0GT.pfm"),
                extra=extras(nocc=gt / "mask0nocc.png", calib=scene / "calib.txt"),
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
