"""SceneFlow (Mayer et al., 2016): FlyingThings3D, Monkaa and Driving.

Layout under `<root>/{FlyingThings3D,Monkaa,Driving}/` (or `<root>` being one of
them): `frames_{clean,final}pass/<...>/{left,right}/<frame>.png` with the left
disparity at `disparity/<...>/left/<frame>.pfm`. FlyingThings3D's `<...>` starts
with `TRAIN` or `TEST`. Disparities are PFM (rows bottom-up, a negative scale
means little-endian), dense and positive; non-finite values are invalid.

Options: `subsets` (things+monkaa+driving, default all), `passes` (clean,
final or both, default both), `split` (FlyingThings3D only: TRAIN, TEST or all).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from nbs_jax.data import io
from nbs_jax.data.readers.base import Entry, StereoReader, choose
from nbs_jax.errors import ConfigError

SUBSET_DIRS = {"things": "FlyingThings3D", "monkaa": "Monkaa", "driving": "Driving"}
PASSES = ("clean", "final")


def _guess_subset(path: Path, default: str) -> str:
    name = path.name.lower()
    for key, dirname in SUBSET_DIRS.items():
        if dirname.lower() in name or key in name:
            return key
    return default


class SceneFlow(StereoReader):
    dataset = "sceneflow"
    layout = "{FlyingThings3D,Monkaa,Driving}/frames_{clean,final}pass/.../left/*.png + disparity/"
    default_subsets = "all"

    def __init__(
        self,
        root: str | Path,
        subsets: str = "",
        passes: str = "both",
        split: str = "TRAIN",
    ):
        self.subsets = choose("subsets", subsets or self.default_subsets, SUBSET_DIRS)
        self.passes = choose("passes", passes, PASSES)
        if split not in ("TRAIN", "TEST", "all"):
            raise ConfigError(f"sceneflow: split must be TRAIN, TEST or all, got {split!r}")
        self.split = split
        super().__init__(root)

    def _subset_roots(self):
        if any((self.root / f"frames_{p}pass").is_dir() for p in PASSES):
            yield _guess_subset(self.root, self.subsets[0]), self.root
            return
        for key in self.subsets:
            if (self.root / SUBSET_DIRS[key]).is_dir():
                yield key, self.root / SUBSET_DIRS[key]

    def _index(self):
        for subset, subset_root in self._subset_roots():
            for pass_ in self.passes:
                frames = subset_root / f"frames_{pass_}pass"
                for dirpath, dirnames, filenames in os.walk(frames):
                    dirnames.sort()
                    if Path(dirpath).name != "left":
                        continue
                    rel = Path(dirpath).parent.relative_to(frames)
                    if (
                        subset == "things"
                        and self.split != "all"
                        and rel.parts[:1] != (self.split,)
                    ):
                        continue
                    for name in sorted(f for f in filenames if f.endswith(".png")):
                        yield Entry(
                            scene=f"{SUBSET_DIRS[subset]}/{pass_}/{rel.as_posix()}/{name[:-4]}",
                            left=os.path.join(dirpath, name),
                            right=str(frames / rel / "right" / name),
                            disparity=str(
                                subset_root / "disparity" / rel / "left" / (name[:-4] + ".pfm")
                            ),
                        )

    def _load(self, entry: Entry):
        disparity = io.read_pfm(entry.disparity)
        return self._sample(
            entry,
            io.read_image(entry.left),
            io.read_image(entry.right),
            disparity,
            np.isfinite(disparity) & (disparity > 0),
            dataset=entry.scene.split("/", 1)[0].lower(),
        )


class FlyingThings3D(SceneFlow):
    dataset = "flyingthings3d"
    default_subsets = "things"


class Monkaa(SceneFlow):
    dataset = "monkaa"
    default_subsets = "monkaa"


class Driving(SceneFlow):
    dataset = "driving"
    default_subsets = "driving"
