"""Procedural stereo scenes with exact ground truth, in numpy/OpenCV.

A scene is a stack of planar layers seen by a rectified camera pair: a
background plane, sometimes a ground plane, and a few foreground shapes
(ellipses, polygons, boxes, thin bars). Each layer has a procedural texture
parameterised by left-image coordinates (u, v) and an affine disparity
d(u, v) = a + b u + c v, which is exactly how a 3D plane's disparity varies over
a rectified pinhole pair.

A curved shape (`curved`) is a cylinder-like bulge in disparity along u or v,
built from K contiguous planar facets: the same polygon, texture and palette,
each facet restricted to one band of the shape's bounding box, with the plane
through the curve at the band's two edges (a secant). Disparity is continuous
across the facets and the ground truth is exact: it is the polyhedral surface
that is rendered.

Visibility is geometric in both views:

* left view: per pixel, the layer with the largest disparity (the nearest
  surface) among those covering it wins (a z-buffer);
* right view: surface point (u, v) appears at x_r = u - d(u, v), an affine map
  with inverse u = (x_r + a + c v) / (1 - b). Each layer's polygon is filled at
  its mapped vertices and its texture is warped through the inverse, then the
  layers are z-buffered by their disparity again. So nearer surfaces occlude
  farther ones in the right view too, and content beyond the left frame's right
  edge (u >= W) still appears in the right view.

Every per-view quantity (u, disparity, texture coordinates) is affine in the
view's pixels, so a layer costs one `cv2.fillPoly` and one `cv2.warpAffine`
per view.

A left pixel is non-occluded (`nocc`) when its surface also wins in the right
view at x - d. With `photometric=False`, right(x - d) equals left(x) on those
pixels up to bilinear resampling of the texture.

Textures come from a bank of procedural fields built once per process from a
fixed seed (fractal noise, soft two-tone blobs, repetitive gratings and
checkers, all with fine grain); each surface shows one through a random
scale/rotation/offset and a two-colour palette (a low-contrast one for weak
texture); smooth lighting over the scene, a function of the surface point, gives
even weak texture some gradient. The finest detail is about 2 px, so matching is
learnable and the resampling error stays small. `texture="novel"` swaps in a
second bank with other statistics, for held-out scenes a model never trained on:
flat grey Voronoi cells with sharp edges, line scribbles on a flat background,
plaids, shown through three-colour palettes. Photometric differences between
the views (per-channel gain/bias, gamma, sensor noise, sometimes blur) are on
by default.

Everything is drawn from `np.random.default_rng([seed, index])`, so a sample
depends only on (seed, index) and the scene parameters.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import cv2
import numpy as np

from nbs_jax.errors import ConfigError

# Probabilities of the texture families that are not set by the spec
# (`weak`, `repeat`); split the remaining mass between noise and blobs.
_NOISE_SHARE = 0.7

# Finest texture detail in pixels: keeps right-view resampling error small.
_MIN_CELL = 2

_LUMA = np.array([0.299, 0.587, 0.114])

TEXTURES = ("bank", "dots", "novel")
LAYOUTS = ("scene", "plane")

# Foreground shape kinds: ellipse, star polygon, box, thin bar.
_SHAPE_P = (0.3, 0.35, 0.2, 0.15)

# A curved shape is this many planar facets, fewer on small shapes: facets
# narrower than a few pixels add draws but no visible curvature.
_FACETS = 12
_MIN_FACET_PX = 3.0
# Steepest facet tilt of a curved shape, in px of disparity per px.
_MAX_BULGE_SLOPE = 0.6

# The harder held-out scenes, of statistics the default training scenes lack:
# the novel texture bank, random-dot scenes, curved and strongly slanted
# surfaces, more thin bars, textureless and repetitive surfaces, more shapes.
HARD_SPEC_KEYS = (
    "texture=novel,dots=0.25,curved=0.5,thin=0.3,slant=2,weak=0.25,repeat=0.25,shapes=14"
)


@dataclasses.dataclass(frozen=True)
class SyntheticStereo:
    """A random-access source of procedural stereo pairs.

    Attributes:
      length: number of samples (indices 0 .. length - 1).
      seed: scene seed; sample i is a function of (seed, i) only.
      height, width: image size in pixels (any size >= 8).
      min_disp, max_disp: disparity range in pixels (max_disp=None -> width / 4).
      photometric: apply photometric differences between the two views.
      max_shapes: foreground shapes per scene are drawn from [max_shapes // 3, max_shapes].
      weak: probability that a layer gets a weak (nearly uniform) texture.
      repeat: probability that a layer gets a repetitive texture.
      texture: "bank" (each surface its own procedural texture), "dots":
        every surface shows the same 2-px random-dot field through the same
        left-image mapping, a layered random-dot stereogram in which one view
        alone holds no depth cue (Julesz), or "novel": textures from a second
        bank with other statistics (cells, scribbles, plaids; three-colour
        palettes); weak and repeat still apply.
      dots: probability that a scene is a random-dot stereogram, as every
        scene is with texture="dots".
      slant: multiplier on the foreground shapes' largest disparity slope
        (still at most 0.3 along u, and inside [min_disp, max_disp]).
      thin: probability that a foreground shape is a thin bar; None keeps the
        default mix (0.15), other values rescale the other kinds' shares.
      curved: probability that a foreground shape is curved: a cylinder-like
        bulge in disparity along u or v, made of planar facets.
      layout: "scene" (background, ground, shapes) or "plane": one
        fronto-parallel plane, i.e. the right view is a constant shift of the
        left one.
      disp_step: > 0 draws a "plane"'s disparity from the multiples of this
        step in [min_disp, max_disp] (e.g. whole patches) instead of uniformly.
      disp_offset: shifts the right camera's principal point by this many
        whole pixels, so every disparity drops by it: disparities lie in
        [min_disp - disp_offset, max_disp - disp_offset] and can be negative
        (calib doffs = disp_offset keeps depth = f B / (d + doffs)). The scene
        is rendered disp_offset px wider and the views cropped apart.

    The matching ladder (`benchmarks/matching_ladder.py`) uses texture, layout
    and disp_step to grade how hard the matching is; the defaults are the
    demo's and the paper-stand-in's scenes.
    """

    length: int = 1000
    seed: int = 0
    height: int = 154
    width: int = 280
    min_disp: float = 1.0
    max_disp: float | None = None
    photometric: bool = True
    max_shapes: int = 10
    weak: float = 0.15
    repeat: float = 0.15
    texture: str = "bank"
    layout: str = "scene"
    disp_step: float = 0.0
    disp_offset: int = 0
    dots: float = 0.0
    slant: float = 1.0
    thin: float | None = None
    curved: float = 0.0

    def __post_init__(self):
        if self.length < 0:
            raise ConfigError(f"synthetic: length must be >= 0, got {self.length}")
        if self.height < 8 or self.width < 8:
            raise ConfigError(f"synthetic: image size {self.height}x{self.width} is too small")
        if not 0 <= self.min_disp < self.disparity_range[1]:
            raise ConfigError(
                f"synthetic: need 0 <= min_disp < max_disp, got {self.disparity_range}"
            )
        if self.max_shapes < 0:
            raise ConfigError(f"synthetic: max_shapes must be >= 0, got {self.max_shapes}")
        if self.max_shapes > 250:
            raise ConfigError(f"synthetic: max_shapes must be <= 250, got {self.max_shapes}")
        if self.texture not in TEXTURES:
            raise ConfigError(f"synthetic: texture must be one of {TEXTURES}, got {self.texture!r}")
        if self.layout not in LAYOUTS:
            raise ConfigError(f"synthetic: layout must be one of {LAYOUTS}, got {self.layout!r}")
        if self.disp_step < 0:
            raise ConfigError(f"synthetic: disp_step must be >= 0, got {self.disp_step}")
        if self.disp_offset < 0:
            raise ConfigError(f"synthetic: disp_offset must be >= 0, got {self.disp_offset}")
        if not (0 <= self.weak and 0 <= self.repeat and self.weak + self.repeat <= 1):
            raise ConfigError(
                f"synthetic: weak={self.weak} and repeat={self.repeat} must be "
                "probabilities summing to at most 1"
            )
        for name in ("dots", "curved", "thin"):
            p = getattr(self, name)
            if p is not None and not 0 <= p <= 1:
                raise ConfigError(f"synthetic: {name} must be a probability in [0, 1], got {p}")
        if not (0 <= self.slant and math.isfinite(self.slant)):
            raise ConfigError(f"synthetic: slant must be a finite number >= 0, got {self.slant}")

    # Keys of `from_spec` -> field names.
    _SPEC_KEYS = {
        "seed": "seed",
        "h": "height",
        "w": "width",
        "min_disp": "min_disp",
        "max_disp": "max_disp",
        "photometric": "photometric",
        "shapes": "max_shapes",
        "weak": "weak",
        "repeat": "repeat",
        "texture": "texture",
        "layout": "layout",
        "disp_step": "disp_step",
        "disp_offset": "disp_offset",
        "dots": "dots",
        "slant": "slant",
        "thin": "thin",
        "curved": "curved",
    }

    @classmethod
    def from_spec(cls, spec: str) -> SyntheticStereo:
        """Parses `LENGTH[@key=value,...]`, e.g. `64@seed=123,h=154,w=280,max_disp=64`.

        Keys: seed, h, w, min_disp, max_disp, photometric (0/1), shapes, weak, repeat,
        texture (bank/dots/novel), layout (scene/plane), disp_step, disp_offset,
        dots, slant, thin (a probability or none), curved.
        """
        head, _, tail = spec.strip().partition("@")
        try:
            kwargs: dict[str, Any] = {"length": int(head)} if head else {}
        except ValueError as e:
            raise ConfigError(f"synthetic spec '{spec}': length '{head}' is not an integer") from e
        types = {f.name: f.type for f in dataclasses.fields(cls)}
        for item in filter(None, (s.strip() for s in tail.split(","))):
            key, eq, value = item.partition("=")
            key = key.strip()
            if not eq or key not in cls._SPEC_KEYS:
                raise ConfigError(
                    f"synthetic spec '{spec}': bad item '{item}' "
                    f"(expected key=value with key in {', '.join(cls._SPEC_KEYS)})"
                )
            name = cls._SPEC_KEYS[key]
            try:
                kwargs[name] = _parse_field(types[name], value.strip())
            except ValueError as e:
                raise ConfigError(f"synthetic spec '{spec}': bad value for {key}: {e}") from e
        return cls(**kwargs)

    @property
    def disparity_range(self) -> tuple[float, float]:
        hi = self.width / 4 if self.max_disp is None else self.max_disp
        return float(self.min_disp), float(hi)

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict[str, Any]:
        index = int(index)
        if not 0 <= index < self.length:
            raise IndexError(f"synthetic index {index} out of range [0, {self.length})")
        lo, hi = self.disparity_range
        rng = np.random.default_rng([self.seed, index])
        offset = self.disp_offset
        sample = _render_scene(rng, self.height, self.width + offset, lo, hi, self)
        if offset:
            sample = _shift_principal_point(sample, offset)
        sample["meta"] = {
            "dataset": "synthetic",
            "scene": f"{self.seed}/{index}",
            "paths": {},
        }
        return sample


def _shift_principal_point(sample: dict[str, Any], offset: int) -> dict[str, Any]:
    """A pair rendered `offset` px wider -> the same scene seen with the right
    camera's principal point `offset` px further right.

    Keeping the left view's columns [offset, W) and the right view's [0, W -
    offset) moves every left pixel `offset` px left while the right pixels stay,
    so x_l - x_r, the disparity of both views, drops by `offset`.
    """
    w = sample["left"].shape[1] - offset
    disparity = sample["disparity"][:, offset:] - np.float32(offset)
    # The right pixel x - d must still lie inside the narrower right view.
    inside = np.arange(w, dtype=np.float32)[None] - disparity <= w - 1
    calib = dict(sample["calib"])
    calib["cx"] -= offset
    calib["doffs"] += offset
    return {
        "left": np.ascontiguousarray(sample["left"][:, offset:]),
        "right": np.ascontiguousarray(sample["right"][:, :w]),
        "disparity": np.ascontiguousarray(disparity),
        "valid": np.ascontiguousarray(sample["valid"][:, offset:]),
        "nocc": np.ascontiguousarray(sample["nocc"][:, offset:] & inside),
        "disparity_right": sample["disparity_right"][:, :w] - np.float32(offset),
        "calib": calib,
    }


def _parse_field(kind: Any, text: str) -> Any:
    kind = str(kind)
    if "bool" in kind:
        if text.lower() in ("1", "true", "yes"):
            return True
        if text.lower() in ("0", "false", "no"):
            return False
        raise ValueError(f"'{text}' is not a boolean")
    if "None" in kind and text.lower() == "none":
        return None
    if kind == "str":
        return text
    if kind.startswith("int"):
        return int(text)
    return float(text)


# ---------------------------------------------------------------------------
# Texture bank: procedural scalar fields t(X, Y) in about [0, 1], generated once
# per process from a fixed seed. A surface maps a field through a random
# similarity transform (scale, rotation, offset) and a two-colour palette, so
# textures vary per surface while a scene costs a few affine warps.

_BANK_SIZE = 512
_BANK_SEED = 0x5EED


def _noise(rng: np.random.Generator, size: int, cell: float) -> np.ndarray:
    """Smooth value noise with feature size `cell` px, roughly unit variance."""
    cell = max(float(cell), _MIN_CELL)
    n = int(size / cell) + 3
    grid = rng.standard_normal((n, n), dtype=np.float32)
    big = cv2.resize(grid, (round(n * cell),) * 2, interpolation=cv2.INTER_CUBIC)
    return big[:size, :size]


def _fractal(rng: np.random.Generator, size: int, cell: float, persistence: float) -> np.ndarray:
    out = np.zeros((size, size), np.float32)
    amp, total = 1.0, 0.0
    while True:
        out += amp * _noise(rng, size, cell)
        total += amp * amp
        if cell <= _MIN_CELL:
            break
        cell, amp = cell / 2, amp * persistence
    return out / math.sqrt(total)


def _grating(rng: np.random.Generator, size: int) -> np.ndarray:
    """Stripes or a checkerboard with a period of 7-32 px, softly saturated."""
    period = rng.uniform(7, 32)
    theta = rng.uniform(0, np.pi)
    v, u = np.mgrid[0:size, 0:size].astype(np.float32)
    k = 2 * np.pi / period
    wave = np.sin(k * (u * np.cos(theta) + v * np.sin(theta)) + rng.uniform(0, 2 * np.pi))
    if rng.random() < 0.5:
        wave *= np.sin(k * (-u * np.sin(theta) + v * np.cos(theta)))
    return 0.5 + 0.5 * np.tanh(rng.uniform(0.8, 2.0) * wave) / np.tanh(2.0)


@functools.cache
def _texture_bank() -> dict[str, np.ndarray]:
    """Fields by family: 'noise' (fractal), 'blobs' (soft two-tone patches),
    'repeat' (gratings and checkers). Weak texture is any field shown with a
    low-contrast palette."""
    rng = np.random.default_rng(_BANK_SEED)
    n = _BANK_SIZE
    bank: dict[str, list[np.ndarray]] = {"noise": [], "blobs": [], "repeat": []}
    for _ in range(12):
        lum = _fractal(rng, n, rng.uniform(8, 64), rng.uniform(0.6, 0.9))
        bank["noise"].append(0.5 + rng.uniform(0.2, 0.35) * lum)
    for _ in range(8):
        lum = _fractal(rng, n, rng.uniform(12, 64), rng.uniform(0.4, 0.7))
        bank["blobs"].append(1 / (1 + np.exp(-rng.uniform(2, 6) * lum)))
    for _ in range(10):
        bank["repeat"].append(_grating(rng, n))
    # Fine grain on every field, so that surfaces have some detail to match.
    # Stored as uint8: warps and colour lookups are fastest in 8 bits.
    out = {}
    for kind, fields in bank.items():
        grained = [f + rng.uniform(0.02, 0.08) * _noise(rng, n, _MIN_CELL) for f in fields]
        out[kind] = np.rint(np.clip(np.stack(grained), 0, 1) * 255).astype(np.uint8)
    return out


@functools.cache
def _dot_field() -> np.ndarray:
    """Random dots of _MIN_CELL px, (S, S) uint8, slightly blurred: hard binary
    edges would alias under the views' sub-pixel warps (twice the resampling
    error of the texture bank)."""
    rng = np.random.default_rng(_BANK_SEED + 1)
    cells = rng.random((_BANK_SIZE // _MIN_CELL,) * 2) < 0.5
    dots = np.repeat(np.repeat(cells, _MIN_CELL, 0), _MIN_CELL, 1)
    return cv2.GaussianBlur((dots * 255).astype(np.uint8), (0, 0), 0.8)


# ---------------------------------------------------------------------------
# Novel bank: fields whose statistics the training bank lacks (flat regions with
# sharp edges, sparse strokes, plaids), for held-out scenes. Its own seed, so the
# training bank does not change. Edges are blurred to about 2 px (_MIN_CELL), as
# the dot field's: hard edges would alias under the views' sub-pixel warps.

_NOVEL_SEED = _BANK_SEED + 2


def _cells(rng: np.random.Generator, size: int) -> np.ndarray:
    """Voronoi cells of flat random grey levels, 10-48 px across."""
    cell = rng.uniform(10, 48)
    n = max(int((size / cell) ** 2), 2)
    seeds = np.ones((size, size), np.uint8)
    seeds[rng.integers(0, size, n), rng.integers(0, size, n)] = 0
    # Labels of the nearest seed pixel (1 .. n): a Voronoi diagram in one pass.
    _, labels = cv2.distanceTransformWithLabels(
        seeds, cv2.DIST_L2, cv2.DIST_MASK_5, labelType=cv2.DIST_LABEL_PIXEL
    )
    levels = rng.random(n + 1).astype(np.float32)
    return cv2.GaussianBlur(levels[labels], (0, 0), 0.8)


def _scribbles(rng: np.random.Generator, size: int) -> np.ndarray:
    """Straight strokes and random-walk scribbles, 2-4 px thick, on a flat ground."""
    img = np.full((size, size), int(rng.integers(40, 216)), np.uint8)
    for _ in range(int(rng.integers(30, 120))):
        level = int(rng.integers(0, 256))
        thickness = int(rng.integers(2, 5))
        start = rng.uniform(0, size, 2)
        if rng.random() < 0.6:  # a segment
            angle = rng.uniform(0, 2 * np.pi)
            end = start + rng.uniform(10, 150) * np.array([np.cos(angle), np.sin(angle)])
            pts = np.stack([start, end])
        else:  # a scribble: a smooth random walk
            heading = rng.uniform(0, 2 * np.pi) + np.cumsum(rng.normal(0, 0.5, 24))
            pts = start + np.cumsum(6 * np.stack([np.cos(heading), np.sin(heading)], 1), 0)
        cv2.polylines(img, [np.round(pts).astype(np.int32)], False, level, thickness, cv2.LINE_AA)
    return cv2.GaussianBlur(img.astype(np.float32) / 255, (0, 0), 0.6)


def _plaid(rng: np.random.Generator, size: int) -> np.ndarray:
    """Product of two sine gratings of unrelated period (6-32 px) and direction."""
    v, u = np.mgrid[0:size, 0:size].astype(np.float32)
    out = np.ones((size, size), np.float32)
    for _ in range(2):
        k = 2 * np.pi / rng.uniform(6, 32)
        theta = rng.uniform(0, np.pi)
        phase = u * np.cos(theta) + v * np.sin(theta)
        out *= 0.5 + 0.5 * np.sin(k * phase + rng.uniform(0, 2 * np.pi))
    return out / max(float(out.max()), 1e-6)


@functools.cache
def _novel_bank() -> dict[str, np.ndarray]:
    """Fields by family: 'cells', 'scribbles', 'plaid', (k, S, S) uint8, with less
    fine grain than the training bank (flat regions stay nearly flat)."""
    rng = np.random.default_rng(_NOVEL_SEED)
    n = _BANK_SIZE
    makers = {"cells": _cells, "scribbles": _scribbles, "plaid": _plaid}
    out = {}
    for kind, make in makers.items():
        fields = [make(rng, n) + rng.uniform(0, 0.03) * _noise(rng, n, _MIN_CELL) for _ in range(6)]
        out[kind] = np.rint(np.clip(np.stack(fields), 0, 1) * 255).astype(np.uint8)
    return out


@dataclasses.dataclass(frozen=True)
class _Surface:
    """A planar textured layer. Coordinates (u, v) are left-image pixels."""

    polygon: np.ndarray  # (n, 2) vertices (u, v)
    plane: tuple[float, float, float]  # disparity d = a + b u + c v
    field: np.ndarray  # (S, S) uint8 texture field t
    tex_affine: np.ndarray  # (2, 3): field coords = tex_affine @ (u, v, 1)
    palette: np.ndarray  # (256, 1, 3) uint8 lookup table t -> rgb
    # A facet of a curved surface covers only lo <= u < hi (axis 0) or
    # lo <= v < hi (axis 1) of its polygon, in left-image coordinates.
    band: tuple[int, float, float] | None = None
    # The next facet of the previous surface: it shares its id, so the seams
    # between facets are not taken for occlusion boundaries.
    joined: bool = False


def _dot_picker(rng: np.random.Generator):
    """One dot mapping and palette for the whole scene: every surface looks the
    same, so only the views' offsets tell surfaces apart."""
    theta = rng.uniform(0, 2 * np.pi)
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    offset = rng.uniform(0, _BANK_SIZE, size=(2, 1))
    tex_affine = np.hstack([rot, offset]).astype(np.float64)
    c1 = rng.uniform(0, 96, size=3)
    c2 = rng.uniform(160, 255, size=3)
    t = np.arange(256)[:, None] / 255
    palette = np.clip(c1 + t * (c2 - c1) + 0.5, 0, 255).astype(np.uint8)[:, None, :]

    def pick(rng, polygon, plane, size, cfg) -> _Surface:
        return _Surface(polygon, plane, _dot_field(), tex_affine, palette)

    return pick


def _pick_surface(
    rng: np.random.Generator,
    polygon: np.ndarray,
    plane: tuple[float, float, float],
    size: int,
    cfg: SyntheticStereo,
) -> _Surface:
    bank = _texture_bank()
    r = rng.random()
    weak = r < cfg.weak
    if weak or r >= cfg.weak + cfg.repeat:
        kind = "noise" if rng.random() < _NOISE_SHARE else "blobs"
    else:
        kind = "repeat"
    field = bank[kind][rng.integers(len(bank[kind]))]
    tex_affine = _tex_affine(rng, size)
    c1 = rng.uniform(0, 255, size=3)
    if weak:  # a few grey levels of contrast
        d = rng.standard_normal(3)
        c2 = c1 + rng.uniform(2, 8) * d / np.linalg.norm(d)
    else:
        c2 = rng.uniform(0, 255, size=3)
        if abs((c2 - c1) @ _LUMA) < 48:  # make the pattern visible in luma too
            c2 = 255 - c1
    t = np.arange(256)[:, None] / 255
    palette = np.clip(c1 + t * (c2 - c1) + 0.5, 0, 255).astype(np.uint8)[:, None, :]
    return _Surface(polygon, plane, field, tex_affine, palette)


def _tex_affine(rng: np.random.Generator, size: int) -> np.ndarray:
    """A random similarity map from left-image (u, v) to field coordinates, (2, 3)."""
    # Texture features scale with the image, but are never finer than ~2 px.
    s = min(2 ** rng.uniform(-1.3, 0.3) * 384 / size, 1.0)
    theta = rng.uniform(0, 2 * np.pi)
    rot = s * np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    offset = rng.uniform(0, _BANK_SIZE, size=(2, 1))
    return np.hstack([rot, offset]).astype(np.float64)


def _palette3(rng: np.random.Generator, weak: bool) -> np.ndarray:
    """A (256, 1, 3) uint8 lookup table, piecewise linear through three colours."""
    knot = rng.uniform(0.3, 0.7)
    c1 = rng.uniform(0, 255, size=3)
    if weak:  # the other two colours a few grey levels away
        d = rng.standard_normal((2, 3))
        c2, c3 = c1 + rng.uniform(2, 8, size=(2, 1)) * d / np.linalg.norm(d, axis=1, keepdims=True)
    else:
        c2, c3 = rng.uniform(0, 255, size=(2, 3))
        if abs((c3 - c1) @ _LUMA) < 48:  # make the pattern visible in luma too
            c3 = 255 - c1
    t = np.arange(256) / 255
    colours = np.stack([c1, c2, c3])
    lut = np.stack([np.interp(t, (0.0, knot, 1.0), colours[:, ch]) for ch in range(3)], -1)
    return np.clip(lut + 0.5, 0, 255).astype(np.uint8)[:, None, :]


def _pick_novel(
    rng: np.random.Generator,
    polygon: np.ndarray,
    plane: tuple[float, float, float],
    size: int,
    cfg: SyntheticStereo,
) -> _Surface:
    """As `_pick_surface`, from the novel bank; repetitive texture is still the
    training bank's gratings (their statistics are what makes them hard)."""
    r = rng.random()
    weak = r < cfg.weak
    if weak or r >= cfg.weak + cfg.repeat:
        novel = _novel_bank()
        fields = novel[tuple(novel)[rng.integers(len(novel))]]
    else:
        fields = _texture_bank()["repeat"]
    field = fields[rng.integers(len(fields))]
    tex_affine = _tex_affine(rng, size)
    return _Surface(polygon, plane, field, tex_affine, _palette3(rng, weak))


def _fit_plane(
    rng: np.random.Generator,
    box: tuple[float, float, float, float],
    d_centre: float,
    lo: float,
    hi: float,
    max_slope: float,
    b_max: float = 0.3,
) -> tuple[float, float, float]:
    """A random plane with disparity `d_centre` at the centre of `box`
    (u0, v0, u1, v1) that stays inside [lo, hi] over the box, with b <= b_max."""
    b, c = rng.uniform(-max_slope, max_slope, size=2)
    b = min(b, b_max)  # 0.3 keeps 1 - b > 0: the right-view mapping stays one-to-one
    u0, v0, u1, v1 = box
    spread = abs(b) * (u1 - u0) / 2 + abs(c) * (v1 - v0) / 2
    room = min(d_centre - lo, hi - d_centre)
    if spread > room:
        shrink = room / max(spread, 1e-6)
        b, c = b * shrink, c * shrink
    cu, cv = (u0 + u1) / 2, (v0 + v1) / 2
    return float(d_centre - b * cu - c * cv), float(b), float(c)


def _shape_probabilities(thin: float | None) -> list[float]:
    """Shares of the shape kinds; `thin` sets the thin bars', the others keep
    their proportions."""
    if thin is None:
        return list(_SHAPE_P)
    rest = 1 - _SHAPE_P[3]
    return [p * (1 - thin) / rest for p in _SHAPE_P[:3]] + [thin]


def _shape(rng: np.random.Generator, radius: float, thin: float | None = None) -> np.ndarray:
    """Vertices (n, 2) of a random shape centred at the origin."""
    kind = rng.choice(4, p=_shape_probabilities(thin))
    if kind == 0:  # ellipse
        t = np.linspace(0, 2 * np.pi, 48, endpoint=False)
        rx, ry = radius * rng.uniform(0.4, 1.0, size=2)
        pts = np.stack([rx * np.cos(t), ry * np.sin(t)], -1)
    elif kind == 1:  # star-shaped polygon (always simple)
        n = int(rng.integers(3, 10))
        t = np.sort(rng.uniform(0, 2 * np.pi, n))
        r = radius * rng.uniform(0.4, 1.0, n)
        pts = np.stack([r * np.cos(t), r * np.sin(t)], -1)
    elif kind == 2:  # box
        hx, hy = radius * rng.uniform(0.3, 1.0, size=2)
        pts = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    else:  # thin bar (poles, wires)
        hx, hy = radius * rng.uniform(1.0, 2.5), rng.uniform(1.5, 8)
        pts = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    angle = rng.uniform(0, np.pi)
    rot = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    return pts @ rot.T


def _curved_surface(
    rng: np.random.Generator,
    polygon: np.ndarray,
    box: tuple[float, float, float, float],
    d_centre: float,
    lo: float,
    hi: float,
    max_slope: float,
    size: int,
    cfg: SyntheticStereo,
    pick,
) -> list[_Surface]:
    """A shape with a cylinder-like bulge in disparity along u or v: its facets."""
    axis = int(rng.integers(2))
    amp = rng.uniform(0.15, 0.5) * (hi - lo) * rng.choice((-1.0, 1.0))
    # The bulge adds between 0 (at the box's edges) and amp (at its centre): the
    # plane keeps to the rest of [lo, hi].
    plo, phi = (lo, hi - amp) if amp > 0 else (lo - amp, hi)
    # The steepest facet tilts by at most 2 |amp| / half-width (the curve's
    # slope at the box's edges). Along u, every facet keeps b <= 0.3 as any plane
    # does, so that the right-view map stays one-to-one (1 - b > 0); a base
    # plane with b <= 0 leaves the bulge a tilt of 0.3 or more.
    b_max = 0.0 if axis == 0 else 0.3
    plane = _fit_plane(rng, box, min(max(d_centre, plo), phi), plo, phi, max_slope, b_max)
    half = (box[axis + 2] - box[axis]) / 2
    limit = min(0.3 - plane[1], _MAX_BULGE_SLOPE) if axis == 0 else _MAX_BULGE_SLOPE
    amp = math.copysign(min(abs(amp), max(limit, 0.0) * half / 2), amp)
    return _facets(pick(rng, polygon, plane, size, cfg), axis, amp, box)


def _facets(
    surface: _Surface,
    axis: int,
    amp: float,
    box: tuple[float, float, float, float],
    k: int = _FACETS,
) -> list[_Surface]:
    """`surface` plus the bulge amp (1 - ((t - centre) / half)^2), t = u (axis 0)
    or v (axis 1) over `box`, as k planar facets on equal bands of the box (fewer
    where bands would be under _MIN_FACET_PX wide, at least 2).

    Each facet's plane is the secant of the curve over its band, so neighbouring
    facets agree on their shared edge (disparity is continuous) and deviate
    from the curve by at most |amp| / k^2.
    """
    t0, t1 = box[axis], box[axis + 2]
    half = (t1 - t0) / 2
    if half <= 0:
        return [surface]
    k = max(min(k, math.floor(2 * half / _MIN_FACET_PX)), 2)
    edges = np.linspace(t0, t1, k + 1)
    bump = amp * (1 - ((edges - (t0 + half)) / half) ** 2)
    a, b, c = surface.plane
    facets = []
    for i in range(k):
        slope = (bump[i + 1] - bump[i]) / (edges[i + 1] - edges[i])
        a_i = float(a + bump[i] - slope * edges[i])
        plane = (a_i, float(b + slope), c) if axis == 0 else (a_i, b, float(c + slope))
        band = (axis, float(edges[i]), float(edges[i + 1]))
        facets.append(dataclasses.replace(surface, plane=plane, band=band, joined=i > 0))
    return facets


def _make_surfaces(
    rng: np.random.Generator, h: int, w: int, lo: float, hi: float, cfg: SyntheticStereo
) -> list[_Surface]:
    # Surfaces span left-image columns up to w + max disparity, so that every
    # right-view pixel sees some surface.
    cw = w + math.ceil(hi) + 2
    span = hi - lo
    size = min(h, w)

    def norm(t: float) -> float:
        return lo + t * span

    def rect(u0, v0, u1, v1):
        return np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1]], np.float64)

    # A random draw only where `dots` asks for one (the default scenes' draws stay
    # as they were); dots=1 gives exactly the texture="dots" scenes.
    dots = cfg.texture == "dots" or cfg.dots == 1 or (0 < cfg.dots and rng.random() < cfg.dots)
    if dots:
        pick = _dot_picker(rng)
    else:
        pick = _pick_novel if cfg.texture == "novel" else _pick_surface
    box = (-1.0, -1.0, cw + 1.0, h + 1.0)
    if cfg.layout == "plane":
        if cfg.disp_step > 0:
            d = rng.choice(np.arange(lo, hi + 1e-6, cfg.disp_step))
        else:
            d = rng.uniform(lo, hi)
        return [pick(rng, rect(*box), (float(d), 0.0, 0.0), size, cfg)]

    # Background: far, nearly fronto-parallel, covers everything.
    plane = _fit_plane(rng, box, norm(rng.uniform(0.0, 0.25)), lo, norm(0.4), 0.1 * span / size)
    surfaces = [pick(rng, rect(*box), plane, size, cfg)]

    # Ground plane: disparity grows towards the bottom of the image.
    if rng.random() < 0.4:
        v_h = h * rng.uniform(0.35, 0.75)
        d_top = surfaces[0].plane[0] + norm(rng.uniform(0.0, 0.1)) - lo + surfaces[0].plane[2] * v_h
        d_bottom = norm(rng.uniform(0.4, 0.95))
        c = (d_bottom - d_top) / max(h - v_h, 1)
        b = rng.uniform(-0.05, 0.05) * span / w
        plane = (float(d_top - c * v_h - b * cw / 2), float(b), float(c))
        surfaces.append(pick(rng, rect(-1.0, v_h, cw + 1.0, h + 1.0), plane, size, cfg))

    # Foreground shapes at random depths, biased towards the camera.
    n_shapes = int(rng.integers(cfg.max_shapes // 3, cfg.max_shapes + 1))
    max_slope = 0.6 * span / size * cfg.slant
    for _ in range(n_shapes):
        radius = size * rng.uniform(0.06, 0.4)
        pts = _shape(rng, radius, cfg.thin)
        pts = pts + (rng.uniform(-0.05, 1.05) * cw, rng.uniform(-0.05, 1.05) * h)
        box = (*pts.min(0), *pts.max(0))
        d_centre = norm(rng.uniform(0.05, 1.0) ** 0.7)
        if cfg.curved > 0 and rng.random() < cfg.curved:
            args = (lo, hi, max_slope, size, cfg, pick)
            surfaces += _curved_surface(rng, pts, box, d_centre, *args)
        else:
            plane = _fit_plane(rng, box, d_centre, lo, hi, max_slope)
            surfaces.append(pick(rng, pts, plane, size, cfg))
    return surfaces


# ---------------------------------------------------------------------------
# Rendering. Everything a view needs from a surface is affine in the view's
# pixel coordinates (x, y): the left-image coordinate u, the disparity, the
# texture coordinates. So each surface costs one polygon fill
# and one affine warp per view.

_SUBPIXEL = 4  # fractional bits of polygon vertices for cv2.fillPoly


def _view_plane(plane: tuple[float, float, float], view: str) -> np.ndarray:
    """Disparity as an affine function (alpha, beta, gamma) of view pixels (x, y).

    Right view: u - d(u, v) = x  =>  u = (x + a + c y) / (1 - b), and
    d = u - x = (a + b x + c y) / (1 - b).
    """
    a, b, c = plane
    p = np.array([a, b, c], np.float64)
    return p if view == "left" else p / (1 - b)


def _draw(
    surface: _Surface,
    view: str,
    image: np.ndarray,
    zbuf: np.ndarray,
    ids: np.ndarray,
    index: int,
) -> None:
    h, w = zbuf.shape
    alpha, beta, gamma = _view_plane(surface.plane, view)
    pts = surface.polygon
    if view == "right":  # x = u - d(u, v)
        a, b, c = surface.plane
        pts = np.stack([pts[:, 0] * (1 - b) - a - c * pts[:, 1], pts[:, 1]], 1)
    lower = pts.min(0)
    upper = pts.max(0)
    if surface.band is not None:  # draw only around the band: a facet costs little more
        lower, upper = _band_window(surface, view, lower, upper)
    x0, y0 = np.maximum(np.floor(lower).astype(int), 0)
    x1, y1 = np.minimum(np.ceil(upper).astype(int) + 1, (w, h))
    if x1 <= x0 or y1 <= y0:
        return
    rh, rw = y1 - y0, x1 - x0
    mask = np.zeros((rh, rw), np.uint8)
    shifted = np.round((pts - (x0, y0)) * (1 << _SUBPIXEL)).astype(np.int32)
    cv2.fillPoly(mask, [shifted], 1, lineType=cv2.LINE_8, shift=_SUBPIXEL)

    # Region pixel (j, i) -> view pixel (x0 + j, y0 + i) -> left coords (u, v).
    if view == "left":
        to_left = np.array([[1, 0, x0], [0, 1, y0]], np.float64)
    else:
        to_left = np.array([[1 + beta, gamma, alpha + x0 * (1 + beta) + y0 * gamma], [0, 1, y0]])
    if surface.band is not None:
        mask = cv2.bitwise_and(mask, _band_mask(surface.band, to_left, rh, rw))

    xs = np.arange(x0, x1, dtype=np.float32)
    ys = np.arange(y0, y1, dtype=np.float32)
    disp = np.float32(alpha) + np.float32(gamma) * ys[:, None] + np.float32(beta) * xs[None]
    region = (slice(y0, y1), slice(x0, x1))
    # OpenCV's masked compare/copy are many times faster than numpy's `where=`.
    win = cv2.bitwise_and(cv2.compare(disp, zbuf[region], cv2.CMP_GT), mask)

    tex_map = surface.tex_affine[:, :2] @ to_left
    tex_map[:, 2] += surface.tex_affine[:, 2]
    t = cv2.warpAffine(
        surface.field,
        tex_map,
        (rw, rh),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REFLECT_101,
    )
    colour = cv2.LUT(cv2.merge([t, t, t]), surface.palette)

    cv2.copyTo(disp, win, zbuf[region])
    cv2.copyTo(colour, win, image[region])
    cv2.copyTo(np.full((rh, rw), index, np.uint8), win, ids[region])


def _band_window(
    surface: _Surface, view: str, lower: np.ndarray, upper: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The view-pixel box (lower, upper) of a facet's polygon narrowed to its band
    (with a pixel to spare: `_band_mask` makes the exact cut)."""
    axis, lo, hi = surface.band
    lower, upper = lower.astype(np.float64), upper.astype(np.float64)
    if axis == 1:  # rows are v in both views
        lower[1], upper[1] = max(lower[1], lo - 1), min(upper[1], hi + 1)
        return lower, upper
    if view == "left":
        lower[0], upper[0] = max(lower[0], lo - 1), min(upper[0], hi + 1)
        return lower, upper
    # Right view: x = u (1 - b) - a - c v, over the band's u and the polygon's v.
    a, b, c = surface.plane
    v0, v1 = surface.polygon[:, 1].min(), surface.polygon[:, 1].max()
    xs = [u * (1 - b) - a - c * v for u in (lo, hi) for v in (v0, v1)]
    lower[0], upper[0] = max(lower[0], min(xs) - 1), min(upper[0], max(xs) + 1)
    return lower, upper


def _band_mask(band: tuple[int, float, float], to_left: np.ndarray, rh: int, rw: int) -> np.ndarray:
    """(rh, rw) uint8: 1 where the region pixel's left-image coordinate along the
    band's axis lies in [lo, hi). In float64, so that the two facets beside a seam
    agree on every pixel in both views (no holes, no double cover)."""
    axis, lo, hi = band
    (dj, di, c0) = to_left[axis]
    coord = (
        c0
        + dj * np.arange(rw, dtype=np.float64)[None]
        + di * np.arange(rh, dtype=np.float64)[:, None]
    )
    return ((coord >= lo) & (coord < hi)).astype(np.uint8)


def _illuminate(
    image: np.ndarray, u: np.ndarray, v: np.ndarray, light: tuple[float, float, float]
) -> np.ndarray:
    """Smooth lighting as a function of the surface point (u, v), the same in both
    views: brightness = 1 + gu (u / W - 1/2) + gv (v / H - 1/2)."""
    h, w = image.shape[:2]
    gu, gv, g0 = light
    gain = (np.float32(g0 + gu * (-0.5)) + np.float32(gu / w) * u) + np.float32(gv) * (
        v / np.float32(h) - np.float32(0.5)
    )
    return cv2.multiply(image, cv2.merge([gain, gain, gain]), dtype=cv2.CV_8U)


def _photometric(rng: np.random.Generator, image: np.ndarray, strength: float) -> np.ndarray:
    """Per-channel gain, bias and gamma (one lookup table), sometimes blur, sensor noise."""
    gain = rng.uniform(1 - 0.12 * strength, 1 + 0.12 * strength, size=3)
    bias = rng.uniform(-8 * strength, 8 * strength, size=3)
    gamma = rng.uniform(1 - 0.12 * strength, 1 + 0.12 * strength)
    x = np.arange(256, dtype=np.float64)[:, None] / 255
    lut = np.clip(255 * x**gamma * gain + bias + 0.5, 0, 255).astype(np.uint8)
    out = cv2.LUT(image, lut[:, None, :])
    if rng.random() < 0.2 * strength:
        out = cv2.GaussianBlur(out, (0, 0), rng.uniform(0.4, 0.9))
    sigma = rng.uniform(0, 2.5 * strength)
    if sigma > 0.1:
        # Uniform noise from raw bytes (much cheaper than normal draws):
        # (byte - 127.5) * k has standard deviation 73.6 k.
        noise = np.frombuffer(rng.bytes(out.size), np.uint8).reshape(out.shape)
        k = sigma / 73.6
        out = cv2.addWeighted(out, 1.0, noise, k, -127.5 * k)
    return out


def _render_scene(
    rng: np.random.Generator, h: int, w: int, lo: float, hi: float, cfg: SyntheticStereo
) -> dict[str, Any]:
    surfaces = _make_surfaces(rng, h, w, lo, hi, cfg)
    views = {}
    for view in ("left", "right"):
        image = np.zeros((h, w, 3), np.uint8)
        zbuf = np.full((h, w), -np.inf, np.float32)
        ids = np.full((h, w), 255, np.uint8)
        layer = -1
        for surface in surfaces:
            layer += not surface.joined  # a curved surface's facets share an id
            _draw(surface, view, image, zbuf, ids, layer)
        views[view] = (image, zbuf, ids)
    left, disp, idl = views["left"]
    right, disp_right, idr = views["right"]
    light = (*rng.uniform(-0.4, 0.4, size=2), 1.0)
    x = np.arange(w, dtype=np.float32)[None]
    y = np.arange(h, dtype=np.float32)[:, None]
    left = _illuminate(left, x, y, light)
    right = _illuminate(right, x + disp_right, y, light)  # right pixel x shows u = x + d_r

    # Non-occluded: the same surface wins at x - d in the right view; both
    # right pixels around x - d must agree (what a bilinear lookup touches).
    xr = np.arange(w, dtype=np.float32)[None] - disp
    x0 = np.floor(xr).astype(np.int64)
    inside = (x0 >= 0) & (xr <= w - 1)
    x0c = np.clip(x0, 0, w - 1)
    x1c = np.clip(x0 + 1, 0, w - 1)
    nocc = (
        inside & (np.take_along_axis(idr, x0c, 1) == idl) & (np.take_along_axis(idr, x1c, 1) == idl)
    )

    if cfg.photometric:
        strength = rng.uniform(0.3, 1.0)
        left = _photometric(rng, left, strength)
        right = _photometric(rng, right, strength)

    f = float(w)  # nominal focal length (about 53 degrees horizontal field of view)
    return {
        "left": left,
        "right": right,
        "disparity": disp,
        "valid": np.ones((h, w), bool),
        "nocc": nocc,
        # Right-view disparity (for view-swapping flips); other sources lack it.
        "disparity_right": disp_right,
        "calib": {
            "fx": f,
            "fy": f,
            "cx": (w - 1) / 2,
            "cy": (h - 1) / 2,
            "baseline": 0.1,
            "doffs": 0.0,
        },
    }
