"""A generic folder layout for your own data.

    <root>/left/<name>.<png|jpg|...>
    <root>/right/<name>.<same or any image extension>
    <root>/disparity/<name>.<pfm|npy|exr|png>     (also accepted: disp/)
    <root>/valid/<name>.png    optional, nonzero = valid
    <root>/nocc/<name>.png     optional, nonzero = non-occluded
    <root>/calib.txt or calib/<name>.txt   optional, Middlebury-style calib.txt
    <root>/calib.json or calib/<name>.json optional, cv2.stereoRectify output + baseline

Views and ground truth are matched by file stem. Disparities are in pixels of
the left view; 0, inf and NaN are invalid. A 16-bit PNG disparity needs its
scale declared (`folder:PATH@scale=256`): PNG has no standard disparity unit.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from nbs_jax.data import io
from nbs_jax.data.readers.base import Entry, StereoReader, extras
from nbs_jax.errors import ConfigError

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")
DISPARITY_EXTS = (".pfm", ".npy", ".exr", ".png")


def _by_stem(folder: Path, exts: tuple[str, ...]) -> dict[str, Path]:
    if not folder.is_dir():
        return {}
    found: dict[str, Path] = {}
    for f in sorted(folder.iterdir()):
        if f.suffix.lower() in exts:
            found.setdefault(f.stem, f)  # sorted: a.pfm wins over a.png, deterministically
    return found


class Folder(StereoReader):
    dataset = "folder"
    layout = "left/<name>.png, right/<name>.png, disparity/<name>.{pfm,npy,exr,png}"

    def __init__(self, root: str | Path, scale: float | None = None, name: str = "folder"):
        self.scale = None if scale is None else float(scale)
        self.name = name
        super().__init__(root)

    def _index(self):
        lefts = _by_stem(self.root / "left", IMAGE_EXTS)
        rights = _by_stem(self.root / "right", IMAGE_EXTS)
        disp_dir = self.root / "disparity"
        disps = _by_stem(disp_dir if disp_dir.is_dir() else self.root / "disp", DISPARITY_EXTS)
        if self.scale is None and any(p.suffix.lower() == ".png" for p in disps.values()):
            raise ConfigError(
                f"folder: {self.root} has PNG disparities; declare their scale, e.g. "
                f"folder:{self.root}@scale=256"
            )
        valids = _by_stem(self.root / "valid", (".png",))
        noccs = _by_stem(self.root / "nocc", (".png",))
        calibs = _by_stem(self.root / "calib", (".txt", ".json"))
        shared = (self.root / "calib.txt", self.root / "calib.json")
        shared_calib = next((p for p in shared if p.is_file()), None)
        for stem, left in lefts.items():
            if stem not in disps:
                continue
            yield Entry(
                scene=stem,
                left=str(left),
                right=str(rights.get(stem, self.root / "right" / left.name)),
                disparity=str(disps[stem]),
                extra=extras(
                    valid=valids.get(stem),
                    nocc=noccs.get(stem),
                    calib=calibs.get(stem, shared_calib),
                ),
            )

    def _load(self, entry: Entry):
        disparity = io.read_disparity(entry.disparity, png_scale=self.scale)
        valid = np.isfinite(disparity) & (disparity > 0)
        if (v := entry.get("valid")) is not None:
            valid &= io.read_mask(v) > 0
        nocc = io.read_mask(n) > 0 if (n := entry.get("nocc")) is not None else None
        calib = None
        if (c := entry.get("calib")) is not None:
            calib = io.read_calib_json(c) if c.endswith(".json") else io.read_calib(c)
        return self._sample(
            entry,
            io.read_image(entry.left),
            io.read_image(entry.right),
            disparity,
            valid,
            nocc=nocc,
            calib=calib,
            dataset=self.name,
        )
