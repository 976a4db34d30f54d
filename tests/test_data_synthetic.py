import cv2
import numpy as np
import pytest

from nbs_jax.data.synthetic import SyntheticStereo
from nbs_jax.errors import ConfigError


def warp_right_to_left(right: np.ndarray, disparity: np.ndarray) -> np.ndarray:
    """right(x - d(x)), bilinear: the left image as the right view sees it."""
    h, w = disparity.shape
    map_x = (np.arange(w, dtype=np.float32)[None] - disparity).astype(np.float32)
    map_y = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w)).astype(np.float32)
    return cv2.remap(right.astype(np.float32), map_x, map_y, cv2.INTER_LINEAR)


def reprojection_error(sample, disparity=None) -> np.ndarray:
    disparity = sample["disparity"] if disparity is None else disparity
    warped = warp_right_to_left(sample["right"], disparity)
    return np.abs(warped - sample["left"].astype(np.float32)).max(-1)[sample["nocc"]]


def test_sample_format():
    src = SyntheticStereo(length=3, seed=1, height=40, width=72, min_disp=2, max_disp=20)
    assert len(src) == 3
    s = src[2]
    assert s["left"].shape == s["right"].shape == (40, 72, 3)
    assert s["left"].dtype == s["right"].dtype == np.uint8
    assert s["disparity"].shape == (40, 72) and s["disparity"].dtype == np.float32
    assert s["valid"].dtype == bool and s["valid"].all()
    assert s["nocc"].dtype == bool and 0.3 < s["nocc"].mean() < 1.0
    assert 2 - 1e-3 <= s["disparity"].min() and s["disparity"].max() <= 20 + 1e-3
    assert set(s["calib"]) == {"fx", "fy", "cx", "cy", "baseline", "doffs"}
    assert s["meta"]["dataset"] == "synthetic" and s["meta"]["scene"] == "1/2"
    with pytest.raises(IndexError):
        src[3]


def test_right_view_reprojects_to_left_on_non_occluded_pixels():
    src = SyntheticStereo(length=12, seed=3, height=48, width=80, photometric=False)
    means = []
    for i in range(len(src)):
        s = src[i]
        err = reprojection_error(s)
        # Only bilinear resampling of the texture (twice) separates the views.
        assert err.mean() < 4, (i, err.mean())
        assert (err > 20).mean() < 0.02, (i, (err > 20).mean())
        # The check has teeth: half a pixel of disparity error is visible.
        assert reprojection_error(s, s["disparity"] + 0.5).mean() > 1.3 * err.mean()
        means.append(err.mean())
    assert np.mean(means) < 1.5


def test_occlusions_are_geometric():
    """nocc is False exactly where x - d leaves the right image or lands on a nearer
    surface: there the right view shows something with larger disparity."""
    src = SyntheticStereo(length=6, seed=5, height=48, width=80, photometric=False)
    for i in range(len(src)):
        s = src[i]
        d, dr = s["disparity"], s["disparity_right"]
        xr = np.arange(80)[None] - d
        inside = (xr >= 0) & (xr <= 79)
        assert not s["nocc"][~inside].any()
        rows = np.broadcast_to(np.arange(48)[:, None], d.shape)
        # Where the left pixel is visible, the right view sees the same disparity.
        cols = np.clip(np.round(xr), 0, 79).astype(int)
        seen = dr[rows, cols]
        nocc = s["nocc"]
        assert np.abs(seen[nocc] - d[nocc]).max() < 1.0
        # Occluded in-frame pixels are hidden behind something nearer.
        occluded = inside & ~nocc
        lo = dr[rows, np.clip(np.floor(xr), 0, 79).astype(int)]
        hi = dr[rows, np.clip(np.floor(xr) + 1, 0, 79).astype(int)]
        assert (np.maximum(lo, hi)[occluded] > d[occluded] - 0.5).mean() > 0.95


def test_deterministic_per_seed_and_index():
    a = SyntheticStereo(length=4, seed=11, height=32, width=48)
    b = SyntheticStereo(length=4, seed=11, height=32, width=48)
    c = SyntheticStereo(length=4, seed=12, height=32, width=48)
    for key in ("left", "right", "disparity", "nocc"):
        assert np.array_equal(a[1][key], b[1][key])
    assert not np.array_equal(a[1]["left"], c[1]["left"])
    assert not np.array_equal(a[1]["left"], a[2]["left"])
    # Order of access does not matter.
    assert np.array_equal(a[2]["disparity"], SyntheticStereo(4, 11, 32, 48)[2]["disparity"])


def test_photometric_differences_switch():
    on = SyntheticStereo(length=4, seed=2, height=48, width=80, photometric=True)
    off = SyntheticStereo(length=4, seed=2, height=48, width=80, photometric=False)
    err_on = np.mean([reprojection_error(on[i]).mean() for i in range(4)])
    err_off = np.mean([reprojection_error(off[i]).mean() for i in range(4)])
    assert err_on > err_off + 1.0
    # Geometry is the same scene either way.
    assert np.array_equal(on[0]["disparity"], off[0]["disparity"])


def test_textures_are_varied_and_learnable():
    src = SyntheticStereo(length=16, seed=0, height=64, width=96, photometric=False)
    stds = []
    for i in range(len(src)):
        gray = cv2.cvtColor(src[i]["left"], cv2.COLOR_RGB2GRAY).astype(np.float32)
        # Local contrast in 5x5 windows: weak surfaces are near 0, textured ones not.
        mean = cv2.blur(gray, (5, 5))
        local = np.sqrt(np.maximum(cv2.blur(gray * gray, (5, 5)) - mean * mean, 0))
        stds.append(np.median(local))
    stds = np.array(stds)
    assert (stds > 2).mean() > 0.5  # most scenes are textured enough to match
    assert stds.max() > 3 * stds.min()  # and they differ in how much


def test_from_spec():
    src = SyntheticStereo.from_spec("64@seed=123,h=28,w=54,max_disp=12,photometric=0")
    assert (len(src), src.seed, src.height, src.width) == (64, 123, 28, 54)
    assert src.disparity_range == (1.0, 12.0) and src.photometric is False
    assert SyntheticStereo.from_spec("5").length == 5
    for bad in ("x", "4@bogus=1", "4@h", "4@photometric=maybe", "4@min_disp=5,max_disp=3"):
        with pytest.raises(ConfigError):
            SyntheticStereo.from_spec(bad)


def test_open_source_synthetic():
    from nbs_jax.data import check_sample, open_source

    src = open_source("synthetic:3@seed=9,h=30,w=40")
    assert isinstance(src, SyntheticStereo) and len(src) == 3
    check_sample(src[0])


# ---------------------------------------------------------------- the ladder's variants


def test_plane_layout_is_a_constant_shift_by_whole_steps():
    src = SyntheticStereo.from_spec(
        "12@seed=2,h=32,w=64,layout=plane,texture=dots,min_disp=8,max_disp=24,"
        "disp_step=8,photometric=0"
    )
    seen = set()
    for i in range(len(src)):
        s = src[i]
        d = float(s["disparity"][0, 0])
        assert np.all(s["disparity"] == d) and d in (8.0, 16.0, 24.0)
        seen.add(d)
        # The right view is the left one shifted by d pixels.
        np.testing.assert_allclose(
            s["right"][:, : 64 - int(d)].astype(float), s["left"][:, int(d) :].astype(float), atol=2
        )
    assert len(seen) > 1


def test_dots_give_every_surface_the_same_texture():
    from nbs_jax.data import synthetic

    cfg = SyntheticStereo(height=48, width=80, texture="dots", max_shapes=8)
    rng = np.random.default_rng(0)
    surfaces = synthetic._make_surfaces(rng, 48, 80, 1.0, 16.0, cfg)
    assert len(surfaces) > 2
    for s in surfaces[1:]:
        assert s.field is surfaces[0].field
        np.testing.assert_array_equal(s.tex_affine, surfaces[0].tex_affine)
        np.testing.assert_array_equal(s.palette, surfaces[0].palette)
    # ... and the default bank gives them different ones.
    bank = synthetic._make_surfaces(np.random.default_rng(0), 48, 80, 1.0, 16.0,
                                    SyntheticStereo(height=48, width=80, max_shapes=8))  # fmt: skip
    assert any(not np.array_equal(s.tex_affine, bank[0].tex_affine) for s in bank[1:])
    # Depth still comes through the views: the reprojection holds as for any scene.
    s = SyntheticStereo(length=1, seed=4, height=48, width=80, texture="dots", photometric=False)[0]
    err = reprojection_error(s).mean()
    assert err < 5 and reprojection_error(s, s["disparity"] + 0.5).mean() > 1.3 * err


def test_bad_variant_is_refused():
    with pytest.raises(ConfigError, match="texture"):
        SyntheticStereo(texture="stripes")
    with pytest.raises(ConfigError, match="layout"):
        SyntheticStereo.from_spec("4@layout=room")


def test_shifted_principal_point_gives_negative_disparities():
    plain = SyntheticStereo(length=4, seed=7, height=48, width=80, min_disp=1, max_disp=12,
                            photometric=False)  # fmt: skip
    shifted = SyntheticStereo.from_spec("4@seed=7,h=48,w=80,min_disp=1,max_disp=12,"
                                        "photometric=0,disp_offset=6")  # fmt: skip
    assert shifted.disp_offset == 6
    fractions = []
    for i in range(len(shifted)):
        s = shifted[i]
        assert s["left"].shape == (48, 80, 3) and s["disparity"].shape == (48, 80)
        d = s["disparity"]
        assert 1 - 6 - 1e-3 <= d.min() and d.max() <= 12 - 6 + 1e-3
        fractions.append((d < 0).mean())
        # Still a consistent pair: right(x - d) = left(x) where visible.
        err = reprojection_error(s)
        assert err.mean() < 4 and reprojection_error(s, d + 0.5).mean() > 1.3 * err.mean()
        # Depth does not change: doffs carries the offset.
        c = s["calib"]
        assert c["doffs"] == 6 and (d + c["doffs"] > 0).all()
        # The right view's disparity drops by the same offset.
        x = np.arange(80)[None] - d
        inside = s["nocc"] & (x >= 0)
        dr = np.take_along_axis(s["disparity_right"], np.clip(np.round(x), 0, 79).astype(int), 1)
        assert np.median(np.abs(dr - d)[inside]) < 0.1
    assert np.mean(fractions) > 0.3
    # The unshifted scene of the same seed stays positive.
    assert min(plain[i]["disparity"].min() for i in range(len(plain))) >= 1 - 1e-3
    with pytest.raises(ConfigError, match="disp_offset must be >= 0"):
        SyntheticStereo(disp_offset=-1)
