import dataclasses

import cv2
import numpy as np
import pytest

from nbs_jax.config import base_config
from nbs_jax.data import augment as A
from nbs_jax.data.synthetic import SyntheticStereo
from nbs_jax.errors import ConfigError

GEOMETRY_ONLY = A.AugmentParams(photometric_prob=0.0, eraser_prob=0.0, yjitter=0)


def reprojection_error(sample, disparity=None) -> np.ndarray:
    """|left(x) - right(x - d)| on non-occluded pixels at least 1 px from a mask
    edge (resampled images blend the two surfaces within a pixel of an edge)."""
    d = sample["disparity"] if disparity is None else disparity
    h, w = d.shape
    map_x = (np.arange(w, dtype=np.float32)[None] - d).astype(np.float32)
    map_y = np.broadcast_to(np.arange(h, dtype=np.float32)[:, None], (h, w)).astype(np.float32)
    warped = cv2.remap(sample["right"].astype(np.float32), map_x, map_y, cv2.INTER_LINEAR)
    inner = cv2.erode(sample["nocc"].astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    return np.abs(warped - sample["left"].astype(np.float32)).max(-1)[inner]


def test_scaled_pairs_stay_consistent_with_their_disparity():
    src = SyntheticStereo(length=8, seed=0, height=60, width=100, photometric=False)
    for i in range(len(src)):
        s = src[i]
        p = dataclasses.replace(GEOMETRY_ONLY, stretch_prob=1.0)
        out = A.augment(s, np.random.default_rng(i), (40, 64), p)
        assert out["left"].shape == out["right"].shape == (40, 64, 3)
        assert out["disparity"].shape == out["valid"].shape == out["nocc"].shape == (40, 64)
        err = reprojection_error(out)
        assert err.mean() < 4, (i, err.mean())
        # Disparity must follow the x scale: an unscaled copy is clearly wrong.
        sx = out["disparity"][out["valid"]].mean() / s["disparity"].mean()
        if abs(sx - 1) > 0.15:
            wrong = out["disparity"] / sx
            assert reprojection_error(out, wrong).mean() > 1.5 * err.mean() + 1


def test_nocc_excludes_matches_that_leave_the_crop():
    s = SyntheticStereo(length=1, seed=2, height=60, width=100, photometric=False)[0]
    out = A.spatial(np.random.default_rng(0), s, (40, 64), GEOMETRY_ONLY)
    xr = np.arange(64)[None] - out["disparity"]
    assert not out["nocc"][(xr < 0) | (xr > 63)].any()


def test_disparity_scales_with_x_only():
    d = np.tile(np.linspace(5, 20, 50, dtype=np.float32), (30, 1))
    valid = np.ones_like(d, bool)
    m = A.scale_crop_matrix(2.0, 1.0, 0, 0)
    out, ok = A.resample_disparity(d, valid, m, (30, 100))
    assert ok.all()
    # Pixel centres as in cv2.resize: src x = (dst x + 0.5) / 2 - 0.5.
    src_x = (np.arange(100) + 0.5) / 2 - 0.5
    expected = 2 * np.interp(src_x, np.arange(50), d[0])
    assert np.allclose(out[0], expected, atol=1e-3)
    m = A.scale_crop_matrix(1.0, 3.0, 0, 0)
    out, _ = A.resample_disparity(d, valid, m, (90, 50))
    assert np.allclose(out[0], d[0], atol=1e-4)


def test_depth_edges_are_not_smeared():
    d = np.full((20, 40), 5.0, np.float32)
    d[:, 20:] = 30.0
    out, ok = A.resample_disparity(
        d, np.ones_like(d, bool), A.scale_crop_matrix(1.7, 1.3, 3, 2), (20, 50)
    )
    values = np.unique(np.round(out[ok], 4))
    assert set(values) <= {round(5.0 * 1.7, 4), round(30.0 * 1.7, 4)}


def test_sparse_ground_truth_keeps_values_and_does_not_smear():
    rng = np.random.default_rng(0)
    h, w = 40, 60
    d = np.full((h, w), np.inf, np.float32)
    valid = rng.random((h, w)) < 0.1  # LiDAR-like
    d[valid] = rng.uniform(2, 50, valid.sum())
    for sx, sy in ((1.6, 1.3), (0.7, 0.8), (1.0, 1.0)):
        m = A.scale_crop_matrix(sx, sy, 2, 1)
        out_hw = (int(h * sy) - 2, int(w * sx) - 3)
        out, ok = A.resample_disparity(d, valid, m, out_hw)
        assert ok.sum() > 0
        # Every output value is an input value times sx, at the point's new place.
        assert np.isin(np.round(out[ok] / sx, 3), np.round(d[valid], 3)).all()
        ys, xs = np.nonzero(ok)
        src_x = np.rint((xs + 2 + 0.5) / sx - 0.5).astype(int)
        src_y = np.rint((ys + 1 + 0.5) / sy - 0.5).astype(int)
        near = np.abs(d[np.clip(src_y, 0, h - 1), np.clip(src_x, 0, w - 1)] * sx - out[ok]) < 1e-3
        assert near.mean() > 0.5
        assert (out[~ok] == 0).all()
        if sx > 1:  # upscaling does not invent points
            assert ok.sum() <= valid.sum()
    # A bilinear resize would have mixed in the inf/0 holes.
    smeared = cv2.resize(np.where(valid, d, 0), None, fx=1.6, fy=1.3)
    assert not np.isin(np.round(smeared[smeared > 0] / 1.6, 3), np.round(d[valid], 3)).all()


def test_holes_in_dense_ground_truth_stay_invalid():
    d = np.full((30, 40), 10.0, np.float32)
    valid = np.ones_like(d, bool)
    valid[10:20, 10:20] = False
    d[~valid] = np.nan
    out, ok = A.resample_disparity(d, valid, A.scale_crop_matrix(1.5, 1.5, 0, 0), (45, 60))
    assert np.allclose(out[ok], 15.0) and not ok[16:29, 16:29].any() and ok.mean() > 0.8
    assert np.isfinite(out).all()


def test_photometric_parameters_in_range():
    p = A.AugmentParams()
    rng = np.random.default_rng(0)
    draws = [A.sample_photometric(rng, p) for _ in range(2000)]
    for key, lo, hi in (
        ("brightness", 0.6, 1.4),
        ("contrast", 0.6, 1.4),
        ("saturation", 0.0, 1.4),
        ("hue", -0.5 / np.pi, 0.5 / np.pi),
        ("gamma", 0.8, 1.2),
    ):
        values = np.array([d[key] for d in draws])
        assert lo <= values.min() and values.max() <= hi, key
        assert values.max() - values.min() > 0.9 * (hi - lo), key  # the whole range is used
    assert all(sorted(d["order"]) == [0, 1, 2, 3] for d in draws)


def test_photometric_symmetric_or_asymmetric():
    img = np.random.default_rng(1).integers(0, 256, (16, 24, 3), dtype=np.uint8)
    p = A.AugmentParams()
    same = [A.photometric(np.random.default_rng(s), img, img, p) for s in range(200)]
    identical = np.mean([np.array_equal(a, b) for a, b in same])
    assert 0.7 < identical < 0.9  # asymmetric with p = 0.2
    never = dataclasses.replace(p, asymmetric_prob=0.0)
    assert all(
        np.array_equal(*A.photometric(np.random.default_rng(s), img, img, never)) for s in range(20)
    )


def test_colour_matrix_matches_the_jitter_definitions():
    rgb = np.array([200.0, 100.0, 50.0])
    mean = np.array([120.0, 90.0, 60.0])
    luma = A._LUMA @ mean

    def one(op, **kw):
        params = {"order": [op], "brightness": 1, "contrast": 1, "saturation": 1, "hue": 0}
        params.update(kw)
        m = A.colour_matrix(params, mean)
        return m[:, :3] @ rgb + m[:, 3]

    assert np.allclose(one(0, brightness=1.3), 1.3 * rgb)
    assert np.allclose(one(1, contrast=0.5), 0.5 * rgb + 0.5 * luma)
    assert np.allclose(one(2, saturation=0.0), np.full(3, A._LUMA @ rgb))
    hued = one(3, hue=0.25)
    assert np.isclose(A._LUMA @ hued, A._LUMA @ rgb, atol=1.0)  # luma kept
    assert not np.allclose(hued, rgb)
    assert np.allclose(one(3, hue=0.5), one(3, hue=-0.5))  # a full half-turn either way


def test_eraser_boxes_in_right_image():
    img = np.random.default_rng(0).integers(0, 256, (200, 300, 3), dtype=np.uint8)
    p = A.AugmentParams()
    out = A.erase(np.random.default_rng(3), img, p)
    changed = (out != img).any(-1)
    assert 0 < changed.sum() <= 2 * 101 * 101
    fill = out[changed]
    assert np.all(np.abs(fill.astype(int) - img.reshape(-1, 3).mean(0).astype(int)) <= 1)


def test_flip_swaps_views_and_uses_right_disparity():
    s = SyntheticStereo(length=1, seed=6, height=48, width=80, photometric=False)[0]
    flipped = A._flip_views(s)
    assert np.array_equal(flipped["left"], s["right"][:, ::-1])
    assert (flipped["disparity"] >= 0).all()
    # Consistent pair again: new_left(x) == new_right(x - d'(x)) where visible.
    d = flipped["disparity"]
    warped = cv2.remap(
        flipped["right"].astype(np.float32),
        (np.arange(80, dtype=np.float32)[None] - d).astype(np.float32),
        np.broadcast_to(np.arange(48, dtype=np.float32)[:, None], d.shape).copy(),
        cv2.INTER_LINEAR,
    )
    err = np.abs(warped - flipped["left"].astype(np.float32)).max(-1)
    assert np.median(err) < 2.0
    # Without right-view disparity the flip is never applied.
    plain = {k: v for k, v in s.items() if k != "disparity_right"}
    p = dataclasses.replace(GEOMETRY_ONLY, flip_prob=1.0, spatial_prob=0.0)
    out = A.augment(plain, np.random.default_rng(0), (40, 64), p)
    assert np.median(reprojection_error(out)) < 2.0


def test_vertical_jitter_and_deterministic_per_rng():
    s = SyntheticStereo(length=1, seed=1, height=60, width=100)[0]
    a = A.augment(s, np.random.default_rng(7), (48, 80))
    b = A.augment(s, np.random.default_rng(7), (48, 80))
    c = A.augment(s, np.random.default_rng(8), (48, 80))
    assert all(np.array_equal(a[k], b[k]) for k in ("left", "right", "disparity", "valid"))
    assert not np.array_equal(a["left"], c["left"])


def test_small_sources_are_upscaled_to_cover_the_crop():
    s = SyntheticStereo(length=1, seed=1, height=30, width=40)[0]
    out = A.augment(s, np.random.default_rng(0), (48, 80))
    assert out["left"].shape == (48, 80, 3) and out["disparity"].max() > s["disparity"].max()


def test_config_section_matches_defaults():
    assert A.AugmentParams.from_config(base_config().data.augment) == A.AugmentParams()
    with pytest.raises(ConfigError, match="bogus"):
        A.AugmentParams.from_config({"bogus": 1})
