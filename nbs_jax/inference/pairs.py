"""Stereo pairs from files, folders and globs, and the names of their outputs.

Pairs are matched by name with the side marker taken out: `im0`/`im1`
(Middlebury, ETH3D), `left`/`right`, `_L`/`_R` (and `-l`, `.r`, ...), KITTI's
`image_2`/`image_3` and `colored_0`/`colored_1` folders, or simply the same
file name in two folders. What remains of the path, cleaned up, names the
pair's outputs (`pair_name`). `find_calib` finds the calib.txt / calib.json
beside a left image.
"""

from __future__ import annotations

import glob
import re
import sys
from dataclasses import dataclass
from pathlib import Path, PurePath

from nbs_jax.errors import InputError

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".pgm", ".tif", ".tiff", ".webp"}
CALIB_NAMES = ("calib.txt", "calib.json")

# Markers of the view inside a file or folder name. Each pattern's group 1 is the
# marker, mapped to "left" / "right"; what remains of the path is the pair key.
_SIDE_MARKERS: tuple[tuple[re.Pattern, dict[str, str]], ...] = (
    (re.compile(r"(?<![a-z0-9])(im[01])(?![a-z0-9])", re.I), {"im0": "left", "im1": "right"}),
    (re.compile(r"(?<![a-z])(left|right)(?![a-z])", re.I), {"left": "left", "right": "right"}),
    (re.compile(r"(?:^|(?<=[_\-. ]))([lr])(?=$|[_\-. ])", re.I), {"l": "left", "r": "right"}),
    (
        re.compile(r"^(image_[23]|colored_[01])$", re.I),
        {"image_2": "left", "image_3": "right", "colored_0": "left", "colored_1": "right"},
    ),
)
_MARK = "{}"


@dataclass(frozen=True)
class PairFiles:
    name: str
    left: Path
    right: Path


def split_side(path: PurePath) -> tuple[str | None, str]:
    """A relative path -> (its view or None, its key with the marker replaced).

    The last marker found wins (`left/scene_R.png` is ambiguous and counts as
    right); a path with markers of both sides is not a view of a pair.
    """
    parts = [*path.parent.parts, path.stem]
    sides: list[str] = []
    for i, part in enumerate(parts):
        for pattern, meaning in _SIDE_MARKERS:
            found = [meaning[m.group(1).lower()] for m in pattern.finditer(part)]
            if found:
                sides += found
                parts[i] = pattern.sub(_MARK, part)
                break
    if len(set(sides)) != 1:
        return None, "/".join(parts)
    return sides[0], "/".join(parts)


def pair_name(key: str, fallback: str = "pair") -> str:
    """'scene1/{}' -> 'scene1', '{}/0001' -> '0001', '0007_{}' -> '0007'."""
    pieces = []
    for part in key.split("/"):
        part = part.replace(_MARK, "").strip("_-. ")
        part = re.sub(r"[_\-. ]{2,}", "_", part)
        if part:
            pieces.append(part)
    return "_".join(pieces) or fallback


def _has_magic(text: str) -> bool:
    return any(c in text for c in "*?[")


def _glob_root(pattern: str) -> Path:
    parts = Path(pattern).parts
    fixed = parts[: next(i for i, p in enumerate(parts) if _has_magic(p))]
    return Path(*fixed) if fixed else Path(".")


def list_images(spec: str) -> tuple[Path, list[Path]]:
    """A folder (searched recursively) or a glob -> (its root, the images in it, sorted)."""
    if _has_magic(spec):
        root = _glob_root(spec)
        files = [Path(p) for p in glob.glob(spec, recursive=True)]
    else:
        root = Path(spec)
        if not root.is_dir():
            raise InputError(f"not a folder, file or glob: {spec}")
        files = list(root.rglob("*"))
    images = sorted(p for p in files if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not images:
        raise InputError(f"no images ({', '.join(sorted(IMAGE_SUFFIXES))}) found in {spec}")
    return root, images


def _keyed(root: Path, files: list[Path]) -> dict[str, Path]:
    out: dict[str, Path] = {}
    for f in files:
        _, key = split_side(f.relative_to(root))
        if key in out:
            raise InputError(f"{out[key]} and {f} map to the same pair name")
        out[key] = f
    return out


def _check_exists(*specs: str) -> None:
    for spec in specs:
        if not _has_magic(spec) and not Path(spec).exists():
            raise InputError(f"no such file or folder: {spec}")


def find_pairs(left: str, right: str | None = None) -> list[PairFiles]:
    """Pairs from two files, two folders/globs, or one folder/glob holding both views."""
    _check_exists(*(s for s in (left, right) if s is not None))
    if right is not None and Path(left).is_file() and Path(right).is_file():
        # Two files: outputs are named after the left image (scene_L.png -> scene),
        # never after its folder; a bare marker (l.png, im0.png) is the name itself.
        path = Path(left)
        name = pair_name(split_side(PurePath(path.name))[1], fallback=path.stem)
        return [PairFiles(name, path, Path(right))]
    if right is not None:
        if Path(left).is_file() or Path(right).is_file():
            raise InputError(f"give two files or two folders/globs, not a mix: {left}, {right}")
        root, images = list_images(left)
        lefts, rights = _keyed(root, images), _keyed(*list_images(right))
        keys = sorted(set(lefts) & set(rights))
        if not keys:
            raise InputError(f"no image in {left} has a partner of the same name in {right}")
        _warn_unmatched(set(lefts) - set(keys), lefts, right)
        _warn_unmatched(set(rights) - set(keys), rights, left)
        return _named({k: (lefts[k], rights[k]) for k in keys}, root)
    root, images = list_images(left)
    sides: dict[str, dict[str, Path]] = {"left": {}, "right": {}}
    for f in images:
        side, key = split_side(f.relative_to(root))
        if side is not None:
            sides[side][key] = f
    keys = sorted(set(sides["left"]) & set(sides["right"]))
    if not keys:
        raise InputError(
            f"found no left/right pairs in {left} (names need a side marker such as "
            "im0/im1, left/right or _L/_R; or pass LEFT and RIGHT folders)"
        )
    return _named({k: (sides["left"][k], sides["right"][k]) for k in keys}, root)


def find_singles(spec: str) -> list[PairFiles]:
    """Monocular inputs: one image, or every image of a folder/glob (right = left)."""
    _check_exists(spec)
    if Path(spec).is_file():
        return find_pairs(spec, spec)
    root, images = list_images(spec)
    return _named({split_side(f.relative_to(root))[1]: (f, f) for f in images}, root)


def _named(pairs: dict[str, tuple[Path, Path]], root: Path) -> list[PairFiles]:
    """Pair names from keys; a pair whose key is only a side marker takes the
    name of its folder (Middlebury's `Adirondack/im0.png`)."""
    fallback = pair_name(split_side(PurePath(root.resolve().name))[1], fallback="pair")
    out = [PairFiles(pair_name(key, fallback), *files) for key, files in sorted(pairs.items())]
    names = [p.name for p in out]
    if len(set(names)) != len(names):  # distinct keys can clean up to one name
        out = [PairFiles(f"{p.name}_{i:04d}", p.left, p.right) for i, p in enumerate(out)]
    return out


def _warn_unmatched(keys: set[str], files: dict[str, Path], other: str) -> None:
    if keys:
        example = files[sorted(keys)[0]]
        print(
            f"nbs predict: {len(keys)} images without a partner in {other}, e.g. {example}",
            file=sys.stderr,
        )


def find_calib(left: Path) -> Path | None:
    """calib.txt / calib.json next to the left image or one folder up."""
    for folder in (left.parent, left.parent.parent):
        for name in CALIB_NAMES:
            if (folder / name).is_file():
                return folder / name
    return None
