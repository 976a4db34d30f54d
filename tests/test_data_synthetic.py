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


# ---------------------------------------------------------------- the hard held-out options


def _digest(sample) -> str:
    import hashlib

    h = hashlib.sha256()
    for key in ("left", "right", "disparity", "nocc", "disparity_right"):
        h.update(np.ascontiguousarray(sample[key]).tobytes())
    return h.hexdigest()


def test_default_scenes_are_unchanged():
    """The training data and the held-out sets must not move when options are
    added: the digest was taken from the renderer before dots/slant/thin/curved/
    novel existed (OpenCV 5.1.0, numpy 2.4.6; a library upgrade that changes
    resampling would change it too)."""
    s = SyntheticStereo(length=2, seed=0, height=64, width=128, max_disp=16)[1]
    assert _digest(s) == "07e66c3651e4c1cfa05d54f8355f49dab9c63f6949d781091453a9255aa23408"
    # Spelling the new options' defaults out changes nothing either.
    same = SyntheticStereo.from_spec("2@seed=0,h=64,w=128,max_disp=16,dots=0,slant=1,"
                                     "thin=none,curved=0")[1]  # fmt: skip
    assert _digest(same) == _digest(s)


def test_hard_spec_keys_parse_and_bad_values_are_refused():
    from nbs_jax.data.synthetic import HARD_SPEC_KEYS

    src = SyntheticStereo.from_spec(f"4@seed=2000003,h=64,w=128,max_disp=16,{HARD_SPEC_KEYS}")
    assert src.texture == "novel" and src.max_shapes == 14
    assert (src.dots, src.curved, src.thin, src.slant) == (0.25, 0.5, 0.3, 2.0)
    assert (src.weak, src.repeat) == (0.25, 0.25)
    assert SyntheticStereo.from_spec("1@thin=none").thin is None
    assert SyntheticStereo.from_spec("1@slant=0").slant == 0
    for bad, field in [("dots=1.5", "dots"), ("dots=-0.1", "dots"), ("curved=2", "curved"),
                       ("thin=-0.5", "thin"), ("thin=1.1", "thin"), ("slant=-1", "slant"),
                       ("slant=inf", "slant"), ("slant=nan", "slant"), ("dots=x", "dots"),
                       ("texture=weird", "texture")]:  # fmt: skip
        with pytest.raises(ConfigError, match=field):
            SyntheticStereo.from_spec(f"4@{bad}")


def _bulge(axis: int, amp: float):
    """A box surface (left-image u in [20.3, 90.7], v in [8.2, 55.6]) with a
    bulge of `amp` px along `axis`, as facets; plus the base surface and box."""
    from nbs_jax.data import synthetic

    polygon = np.array([[20.3, 8.2], [90.7, 8.2], [90.7, 55.6], [20.3, 55.6]])
    box = (20.3, 8.2, 90.7, 55.6)
    grey = np.repeat(np.arange(256, dtype=np.uint8), 3).reshape(256, 1, 3)
    tex_affine = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    base = synthetic._Surface(polygon, (6.0, -0.02, 0.01), synthetic._dot_field(), tex_affine, grey)
    return base, box, synthetic._facets(base, axis, amp, box)


def _render(surfaces, view, h=64, w=128):
    """Disparity (NaN where nothing is drawn) and coverage of one view."""
    from nbs_jax.data import synthetic

    image = np.zeros((h, w, 3), np.uint8)
    zbuf = np.full((h, w), -np.inf, np.float32)
    ids = np.full((h, w), 255, np.uint8)
    for surface in surfaces:
        synthetic._draw(surface, view, image, zbuf, ids, 0)
    return np.where(ids == 0, zbuf, np.nan), ids == 0


@pytest.mark.parametrize("axis,amp", [(0, 6.0), (0, -6.0), (1, 5.0), (1, -5.0)])
def test_curved_facets_are_continuous_and_exact(axis, amp):
    base, box, facets = _bulge(axis, amp)
    assert len(facets) == 12 and all(f.plane[1] <= 0.3 for f in facets)
    assert [f.joined for f in facets] == [False] + [True] * 11
    (t0, t1), half = (box[axis], box[axis + 2]), (box[axis + 2] - box[axis]) / 2

    # Left view: the facets tile the polygon's raster within the box, once each.
    d, covered = _render(facets, "left")
    _, plain = _render([base], "left")
    v, u = np.mgrid[0:64, 0:128]
    t = (u, v)[axis]
    np.testing.assert_array_equal(covered, plain & (t >= t0) & (t < t1))
    # ... on the curve up to the secants' error |amp| / k^2.
    a, b, c = base.plane
    curve = a + b * u + c * v + amp * (1 - ((t - (t0 + half)) / half) ** 2)
    assert np.abs(d - curve)[covered].max() <= abs(amp) / 144 + 1e-3
    # ... and continuous: a step between neighbours lies between the two facets'
    # slopes (a jump at a seam would leave that range).
    for ax in (0, 1):
        slopes = [f.plane[1 + ax] for f in facets]
        step = np.diff(d, axis=1 - ax)
        both = covered[:, 1:] & covered[:, :-1] if ax == 0 else covered[1:] & covered[:-1]
        assert min(slopes) - 1e-4 <= step[both].min() and step[both].max() <= max(slopes) + 1e-4

    # Right view: no holes (each row of the convex box is one run of pixels) ...
    dr, covered_r = _render(facets, "right")
    for row in covered_r:
        cols = np.flatnonzero(row)
        assert cols.size == 0 or cols.size == cols[-1] - cols[0] + 1
    assert covered_r.sum() > 0.9 * covered.sum() * min(1 - f.plane[1] for f in facets)
    # ... and each right pixel x shows the point u = x + d_r whose disparity is d_r.
    ur = np.arange(128)[None] + dr
    tr = (ur, np.broadcast_to(v, ur.shape))[axis]
    edges = np.array([f.band[1] for f in facets] + [facets[-1].band[2]])
    k = np.clip(np.searchsorted(edges, tr, side="right") - 1, 0, len(facets) - 1)
    planes = np.array([f.plane for f in facets])[k]
    expected = planes[..., 0] + planes[..., 1] * ur + planes[..., 2] * v
    assert np.abs(expected - dr)[covered_r].max() < 1e-3


def test_curved_scenes_are_consistent_pairs():
    from nbs_jax.data import synthetic

    cfg = SyntheticStereo(length=6, seed=3, height=48, width=80, photometric=False, curved=1.0,
                          slant=2.0)  # fmt: skip
    lo, hi = cfg.disparity_range
    surfaces = synthetic._make_surfaces(np.random.default_rng(0), 48, 80, lo, hi, cfg)
    assert sum(s.band is not None for s in surfaces) > 10  # curved shapes made of facets
    assert all(s.plane[1] <= 0.3 for s in surfaces)  # right-view maps stay one-to-one
    seams = []
    for i in range(len(cfg)):
        s = cfg[i]
        d = s["disparity"]
        # Within range, up to fillPoly rasterising a fraction of a pixel past a shape.
        assert lo - 0.25 <= d.min() and d.max() <= hi + 0.25
        err = reprojection_error(s)
        assert err.mean() < 4, (i, err.mean())
        assert (err > 20).mean() < 0.02, (i, (err > 20).mean())
        assert reprojection_error(s, d + 0.5).mean() > 1.3 * err.mean()
        # Seams between facets are not occlusions: hardly any occluded pixel has
        # its own disparity at both right-view pixels around x - d.
        xr = np.arange(80)[None] - d
        x0 = np.clip(np.floor(xr), 0, 79).astype(int)
        left_of = np.take_along_axis(s["disparity_right"], x0, 1)
        right_of = np.take_along_axis(s["disparity_right"], np.clip(x0 + 1, 0, 79), 1)
        same = (np.abs(left_of - d) < 0.05) & (np.abs(right_of - d) < 0.05)
        seams.append((same & ~s["nocc"] & (xr >= 0) & (xr <= 79)).mean())
    # About 1e-4 (surfaces meeting at equal depth); 4e-3 if facets had their own ids.
    assert np.mean(seams) < 1e-3, seams


def test_slant_scales_the_shapes_slopes():
    from nbs_jax.data import synthetic

    def slopes(slant):
        cfg = SyntheticStereo(height=48, width=80, max_disp=16, max_shapes=12, slant=slant)
        out = []
        for seed in range(4):
            surfaces = synthetic._make_surfaces(np.random.default_rng(seed), 48, 80, 1.0, 16.0, cfg)
            out.append(np.array([s.plane[1:] for s in surfaces]))
        return out

    # slant=0: every shape is fronto-parallel (only background and ground tilt).
    for planes in slopes(0.0):
        assert (np.abs(planes).max(1) == 0).sum() >= len(planes) - 2
    steep = np.concatenate(slopes(3.0))
    assert steep[:, 0].max() <= 0.3
    # Medians: the shapes' slopes (the ground plane's steep c is an outlier),
    # less than 3x since the [min_disp, max_disp] room flattens some.
    tilt = np.median(np.abs(steep).max(1))
    assert tilt > 1.6 * np.median(np.abs(np.concatenate(slopes(1.0))).max(1))


def test_novel_texture_has_other_statistics():
    from nbs_jax.data import synthetic

    bank, novel = synthetic._texture_bank(), synthetic._novel_bank()

    def flat(fields):  # share of pixels without a grey-level step to the right neighbour
        return float((np.abs(np.diff(fields.astype(np.int16), axis=-1)) <= 1).mean())

    assert flat(novel["cells"]) > 2 * max(flat(bank["noise"]), flat(bank["blobs"]))
    assert flat(novel["scribbles"]) > 2 * max(flat(bank["noise"]), flat(bank["blobs"]))
    # Three-colour palettes: the middle knot leaves the line between the ends.
    cfg = SyntheticStereo(height=48, width=80, texture="novel", max_shapes=12)
    surfaces = synthetic._make_surfaces(np.random.default_rng(1), 48, 80, 1.0, 16.0, cfg)
    bent = [np.abs(s.palette[:, 0].astype(float) - np.linspace(s.palette[0, 0], s.palette[-1, 0],
                   256)).max() for s in surfaces]  # fmt: skip
    assert max(bent) > 20
    # Only repetitive texture (repeat=0.15 here) still comes from the training bank.
    assert not any(np.shares_memory(s.field, bank[k]) for s in surfaces for k in ("noise", "blobs"))
    assert any(np.shares_memory(s.field, novel["cells"]) for s in surfaces)
    # repeat=1: the training bank's gratings; weak=1: low-contrast palettes.
    rep = SyntheticStereo(height=48, width=80, texture="novel", weak=0, repeat=1)
    surfaces = synthetic._make_surfaces(np.random.default_rng(1), 48, 80, 1.0, 16.0, rep)
    assert all(np.shares_memory(s.field, bank["repeat"]) for s in surfaces)
    weak = SyntheticStereo(height=48, width=80, texture="novel", weak=1, repeat=0)
    surfaces = synthetic._make_surfaces(np.random.default_rng(1), 48, 80, 1.0, 16.0, weak)
    assert all(np.ptp(s.palette.astype(int), 0).max() <= 17 for s in surfaces)
    # Scenes render, are textured and are learnable pairs (no aliasing).
    src = SyntheticStereo(length=4, seed=6, height=48, width=80, texture="novel", photometric=False)
    for i in range(len(src)):
        s = src[i]
        assert s["left"].std() > 5
        err = reprojection_error(s)
        assert (
            err.mean() < 4 and reprojection_error(s, s["disparity"] + 0.5).mean() > 1.3 * err.mean()
        )


def test_dots_probability():
    from nbs_jax.data import synthetic

    # dots=1 is exactly the texture="dots" scenes ...
    a = SyntheticStereo(length=3, seed=4, height=32, width=64, dots=1.0)
    b = SyntheticStereo(length=3, seed=4, height=32, width=64, texture="dots")
    for i in range(3):
        assert _digest(a[i]) == _digest(b[i])
    # ... and dots=0.5 makes some scenes random-dot stereograms, not all.
    cfg = SyntheticStereo(height=32, width=64, dots=0.5, texture="novel")
    kinds = []
    for seed in range(16):
        surfaces = synthetic._make_surfaces(np.random.default_rng(seed), 32, 64, 1.0, 16.0, cfg)
        kinds.append(all(s.field is synthetic._dot_field() for s in surfaces))
    assert 0 < sum(kinds) < len(kinds)


def test_thin_sets_the_share_of_thin_bars():
    from nbs_jax.data import synthetic

    def bars(thin, n=200):
        rng = np.random.default_rng(0)
        count = 0
        for _ in range(n):
            pts = synthetic._shape(rng, 20.0, thin)
            sides = np.linalg.norm(pts[[1, 2]] - pts[[0, 1]], axis=1) if len(pts) == 4 else None
            count += sides is not None and sides.min() <= 16 and sides.max() >= 40
        return count / n

    assert bars(1.0) == 1.0 and bars(0.0) == 0.0
    assert 0.08 < bars(None) < 0.25  # the default mix: 15% bars
    src = SyntheticStereo(length=2, seed=1, height=64, width=128, max_disp=16, thin=1.0)
    assert src[0]["left"].shape == (64, 128, 3)


@pytest.mark.parametrize("size", [(64, 128), (128, 256)])
def test_hard_scenes_render(size):
    from nbs_jax.data import check_sample
    from nbs_jax.data.synthetic import HARD_SPEC_KEYS

    h, w = size
    src = SyntheticStereo.from_spec(
        f"3@seed=2000003,h={h},w={w},max_disp={w // 8},{HARD_SPEC_KEYS}"
    )
    for i in range(len(src)):
        s = src[i]
        check_sample(s)
        assert s["left"].shape == s["right"].shape == (h, w, 3)
        assert s["left"].std() > 5 and 0.3 < s["nocc"].mean() < 1.0
