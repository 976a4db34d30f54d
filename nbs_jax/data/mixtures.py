"""Training mixtures of the paper's stages, as `data.train` values.

    c.data.train = mixtures.stage2("/data/stereo")

Each preset is a tuple of (spec, weight) pairs; specs are `KIND:PATH` strings
for `nbs_jax.data.open_source`, with each dataset in its own folder under
`root` (override single entries freely). Weights are relative sampling rates
per training sample. **They are our choice**: the paper gives no weights.

Stages (paper, Sec. 3.3):

* stage 1: FSD only (`fsd_only`), 170k steps at 966x546.
* stage 2: the resolution-scaling mixture of 16 datasets (`stage2`). The paper
  names its internal 2.4M-scene synthetic set and 13 public sets (FSD, Falling
  Things, InStereo2K, the Jing et al. 2024 stereo-video set, Spring,
  SMD/UnrealStereo4K, CREStereo, SceneFlow, Virtual KITTI 2, TartanAir,
  TartanGround, IRS, the Yan et al. 2025 procedural set); as issue 4 counts
  them, ETH3D and Middlebury make up the 16. The internal set is not public,
  so **our procedural generator (`synthetic`) stands in for it**, rendered at
  1280x720, one of the internal set's three resolutions; it is a much simpler
  renderer (planar layers, no 3D assets or lighting), so it fills the slot and
  its weight, not its content.
* stage 3: the ETH3D fine-tuning mixture, FSD + ETH3D + Middlebury (`stage3`).
"""

from __future__ import annotations

from collections.abc import Callable

Mixture = tuple[tuple[str, float], ...]

# The internal set's stand-in (see the module docstring).
INTERNAL_STANDIN = "synthetic:2400000@seed=24,h=720,w=1280,max_disp=320"


def _join(root: str, folder: str) -> str:
    return f"{root.rstrip('/')}/{folder}" if root else folder


def fsd_only(root: str = "data") -> Mixture:
    """Stage 1: FoundationStereo's FSD."""
    return ((f"fsd:{_join(root, 'FSD')}", 1.0),)


def stage2(root: str = "data") -> Mixture:
    """Stage 2: 13 public sets + the internal stand-in + ETH3D + Middlebury.

    Weights (our choice) favour the two largest sets (FSD ~1M pairs and the
    2.4M-scene internal slot), give the mid-sized synthetic sets a few percent
    each, and keep the small real sets rare so they are not memorised.
    """
    return (
        (f"fsd:{_join(root, 'FSD')}", 0.20),
        (INTERNAL_STANDIN, 0.20),
        (f"sceneflow:{_join(root, 'SceneFlow')}", 0.08),
        (f"crestereo:{_join(root, 'CREStereo')}", 0.08),
        (f"yan2025:{_join(root, 'InfinigenStereo')}", 0.08),
        (f"tartanair:{_join(root, 'TartanAir')}", 0.06),
        (f"irs:{_join(root, 'IRS')}", 0.05),
        (f"tartanground:{_join(root, 'TartanGround')}", 0.04),
        (f"jing2024:{_join(root, 'InfinigenSV')}", 0.04),
        (f"vkitti2:{_join(root, 'VKITTI2')}", 0.03),
        (f"fallingthings:{_join(root, 'FallingThings')}", 0.03),
        (f"spring:{_join(root, 'Spring')}", 0.03),
        (f"unrealstereo4k:{_join(root, 'UnrealStereo4K')}", 0.03),
        (f"instereo2k:{_join(root, 'InStereo2K')}", 0.02),
        (f"eth3d:{_join(root, 'ETH3D')}", 0.015),
        (f"middlebury:{_join(root, 'Middlebury')}", 0.015),
    )


def stage3(root: str = "data") -> Mixture:
    """Stage 3 (ETH3D submission): FSD with the ETH3D and Middlebury training sets."""
    return (
        (f"fsd:{_join(root, 'FSD')}", 0.8),
        (f"eth3d:{_join(root, 'ETH3D')}", 0.1),
        (f"middlebury:{_join(root, 'Middlebury')}", 0.1),
    )


def synthetic(length: int = 1_000_000, seed: int = 0, **options: float | int) -> Mixture:
    """Procedural data only (the CPU default); `options` as in `SyntheticStereo.from_spec`."""
    extra = "".join(f",{k}={v}" for k, v in options.items())
    return ((f"synthetic:{length}@seed={seed}{extra}", 1.0),)


PRESETS: dict[str, Callable[..., Mixture]] = {
    "fsd_only": fsd_only,
    "stage1": fsd_only,
    "stage2": stage2,
    "stage3": stage3,
    "synthetic": synthetic,
}
