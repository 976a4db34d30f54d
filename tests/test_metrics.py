"""Stereo, depth and mono metrics against hand-computed values and a numpy reference."""

import math

import jax
import numpy as np
import pytest

from nbs_jax.errors import ConfigError, InputError
from nbs_jax.eval import metrics

INF, NAN = np.inf, np.nan


def _hand_case():
    # Valid gt: (0,0)=1, (0,1)=2, (1,0)=4, (1,2)=10; (0,2) is inf, (1,1) is 0.
    gt = np.array([[1.0, 2.0, INF], [4.0, 0.0, 10.0]])
    pred = np.array([[1.2, 3.5, 5.0], [8.5, 1.0, 10.4]])  # errors 0.2, 1.5, 4.5, 0.4
    nocc = np.array([[True, False, True], [True, True, False]])  # noc: (0,0), (1,0)
    return pred, gt, nocc


def test_disparity_metrics_hand_computed():
    pred, gt, nocc = _hand_case()
    sums = metrics.stereo_sums(pred, gt, np.ones_like(nocc), nocc)
    m = metrics.metrics_from_sums(sums["all"])
    assert m["pixels"] == 4 and m["coverage"] == 100.0 and m["nonfinite"] == 0
    assert m["epe"] == pytest.approx(6.6 / 4)
    assert m["rms"] == pytest.approx(math.sqrt((0.04 + 2.25 + 20.25 + 0.16) / 4))
    assert (m["bad0.5"], m["bad1"], m["bad2"], m["bad4"]) == pytest.approx((50, 50, 25, 25))
    assert m["d1"] == pytest.approx(25.0)  # 4.5 > 3 and > 5 % of 4
    noc = metrics.metrics_from_sums(sums["noc"])
    assert noc["pixels"] == 2
    assert noc["epe"] == pytest.approx(2.35)
    assert (noc["bad0.5"], noc["bad2"], noc["bad4"], noc["d1"]) == pytest.approx((50, 50, 50, 50))
    # The dataset's valid mask removes pixels too.
    valid = np.array([[True, True, True], [False, True, True]])
    m = metrics.metrics_from_sums(metrics.stereo_sums(pred, gt, valid)["all"])
    assert m["pixels"] == 3 and m["epe"] == pytest.approx(2.1 / 3)
    assert metrics.stereo_sums(pred, gt, valid)["noc"] is None  # no occlusion mask


def test_nan_gt_is_not_a_pixel():
    pred, gt, _ = _hand_case()
    gt = gt.copy()
    gt[1, 0] = NAN
    m = metrics.metrics_from_sums(metrics.stereo_sums(pred, gt)["all"])
    assert m["pixels"] == 3 and m["epe"] == pytest.approx(2.1 / 3)


def test_d1_is_absolute_and_relative():
    gt = np.array([[100.0, 100.0, 10.0, 10.0]])
    pred = np.array([[104.0, 106.0, 12.9, 13.1]])  # 4 < 5 %; 6 > 5 %; 2.9 < 3; 3.1 both
    m = metrics.metrics_from_sums(metrics.stereo_sums(pred, gt)["all"])
    assert m["d1"] == pytest.approx(50.0)


def test_bad_thresholds_are_strict():
    gt = np.full((1, 4), 10.0)
    pred = gt + np.array([[0.5, 1.0, 2.0, 4.0]])
    m = metrics.metrics_from_sums(metrics.stereo_sums(pred, gt)["all"])
    assert (m["bad0.5"], m["bad1"], m["bad2"], m["bad4"]) == pytest.approx((75, 50, 25, 0))


def test_nonfinite_predictions_count_as_errors():
    pred, gt, nocc = _hand_case()
    pred = pred.copy()
    pred[0, 0] = NAN  # was the 0.2 error
    m = metrics.metrics_from_sums(metrics.stereo_sums(pred, gt)["all"])
    assert m["epe"] == INF and m["rms"] == INF
    assert (m["bad0.5"], m["bad1"], m["bad2"], m["bad4"]) == pytest.approx((75, 75, 50, 50))
    assert m["d1"] == pytest.approx(50.0)
    assert m["coverage"] == 75.0 and m["nonfinite"] == 1
    pred[1, 1] = INF  # on an invalid-gt pixel: no effect
    assert metrics.metrics_from_sums(metrics.stereo_sums(pred, gt)["all"])["nonfinite"] == 1


def test_drop_mode_follows_eth3d_evaluator():
    gt = np.array([[1.0, 2.0, 3.0, 1.0], [2.0, 2.0, INF, 3.0]])
    pred = np.array([[1.5, NAN, 3.25, 9.0], [-INF, 2.0, 1.0, 1.0]])
    # Estimated: (0,0) err .5, (0,2) err .25, (1,1) err 0, (1,3) err 2. (0,3) = 9 > W = 4
    # is "not estimated" like the NaN and -inf; (1,2) has no gt.
    m = metrics.metrics_from_sums(metrics.stereo_sums(pred, gt, nonfinite="drop")["all"])
    assert m["pixels"] == 7 and m["coverage"] == pytest.approx(100 * 4 / 7)
    assert m["nonfinite"] == 2
    assert m["epe"] == pytest.approx(2.75 / 4)
    assert m["rms"] == pytest.approx(math.sqrt((0.25 + 0.0625 + 4) / 4))
    assert (m["bad0.5"], m["bad1"], m["bad2"]) == pytest.approx((25, 25, 0))
    # Nothing estimated: the worst result, as the ETH3D evaluator reports.
    empty = metrics.stereo_sums(np.full_like(gt, NAN), gt, nonfinite="drop")["all"]
    worst = metrics.metrics_from_sums(empty)
    assert worst["epe"] == INF and worst["bad1"] == 100.0 and worst["coverage"] == 0.0


def _reference(pred, gt, valid, nocc):
    """Plain boolean indexing; one list of errors per region."""
    out = {}
    base = valid & np.isfinite(gt) & (np.nan_to_num(gt) > 0)
    for name, region in (("all", base), ("noc", base & nocc)):
        p, g = pred[region], gt[region]
        e = np.abs(p - g)
        e[~np.isfinite(p)] = INF
        out[name] = {
            "epe": e.mean(),
            "rms": np.sqrt((e**2).mean()),
            **{f"bad{t:g}": 100 * (e > t).mean() for t in (0.5, 1, 2, 4)},
            "d1": 100 * ((e > 3) & (e > 0.05 * g)).mean(),
        }
    return out


def _random_images(n=4, seed=0):
    rng = np.random.default_rng(seed)
    images = []
    for i in range(n):
        h, w = 6 + i, 9
        gt = rng.uniform(0.5, 60.0, (h, w))
        gt[rng.uniform(size=gt.shape) < 0.15] = INF
        gt[rng.uniform(size=gt.shape) < 0.05] = NAN
        pred = gt + rng.normal(0, 3, gt.shape) * (rng.uniform(size=gt.shape) < 0.5)
        pred = np.where(np.isfinite(pred), pred, 7.0)
        valid = rng.uniform(size=gt.shape) > 0.1
        nocc = rng.uniform(size=gt.shape) > 0.3
        images.append((pred, gt, valid, nocc))
    return images


def test_matches_numpy_reference_per_image_and_pooled():
    images = _random_images()
    records = [metrics.stereo_sums(*im) for im in images]
    for name in ("all", "noc"):
        agg = metrics.aggregate([r[name] for r in records])
        refs = [_reference(*im)[name] for im in images]
        for key in metrics.STEREO_METRICS:
            want = np.mean([r[key] for r in refs])
            assert agg["per_image"][key] == pytest.approx(want, rel=1e-12), key
        # Pooled = the reference on all images' pixels concatenated.
        flat = [np.concatenate([im[k].ravel() for im in images]) for k in range(4)]
        pooled_ref = _reference(*[f.reshape(1, -1) for f in flat])[name]
        for key in metrics.STEREO_METRICS:
            assert agg["pooled"][key] == pytest.approx(pooled_ref[key], rel=1e-12), key
        assert agg["images"] == len(images)


def test_per_image_and_pooled_averaging_differ_as_expected():
    a = metrics.disparity_sums(np.array([[2.0]]), np.array([[1.0]]), np.array([[True]]))
    b = metrics.disparity_sums(np.ones((1, 3)), np.ones((1, 3)), np.ones((1, 3), bool))
    agg = metrics.aggregate([a, b, None])
    assert agg["per_image"]["epe"] == pytest.approx(0.5)  # (1 + 0) / 2 images
    assert agg["pooled"]["epe"] == pytest.approx(0.25)  # 1 / 4 pixels
    assert agg["images"] == 2
    assert metrics.aggregate([None]) is None
    assert metrics.headline_averaging("kitti2015") == "pooled"
    assert metrics.headline_averaging("KITTI2012") == "per_image"
    assert metrics.headline_averaging("eth3d") == "per_image"
    assert metrics.headline_averaging("xyz_ibd") == "per_image"


def test_disparity_to_depth():
    d = np.array([40.0, 90.0, -10.0, -20.0, NAN])
    z = metrics.disparity_to_depth(d, focal=100.0, baseline=0.5, doffs=10.0)
    np.testing.assert_allclose(z, [1.0, 0.5, INF, INF, INF])


def test_depth_metrics_hand_computed():
    gt = np.array([[1.0, 2.0, 4.0, 5.0, INF]])
    pred = np.array([[1.1, 1.0, 4.0, 7.0, 3.0]])  # ratios 1.1, 2, 1, 1.4
    region = np.array([[True, True, True, True, True]])
    m = metrics.metrics_from_sums(metrics.depth_sums(pred, gt, region))
    assert m["pixels"] == 4
    assert m["absrel"] == pytest.approx((0.1 + 0.5 + 0 + 0.4) / 4)
    assert (m["delta1"], m["delta2"], m["delta3"]) == pytest.approx((0.5, 0.75, 0.75))
    bad = pred.copy()
    bad[0, 0], bad[0, 2] = INF, -1.0  # no depth; behind the camera
    m = metrics.metrics_from_sums(metrics.depth_sums(bad, gt, region))
    assert m["absrel"] == INF and m["delta1"] == pytest.approx(0.0) and m["coverage"] == 75.0
    m = metrics.metrics_from_sums(metrics.depth_sums(bad, gt, region, nonfinite="drop"))
    assert m["absrel"] == pytest.approx((0.5 + 1.25 + 0.4) / 3)
    assert m["delta3"] == pytest.approx(1 / 3)


def test_stereo_depth_converts_both_sides():
    calib = {"fx": 100.0, "baseline": 0.5, "doffs": 10.0}
    gt = np.array([[40.0, 15.0]])  # depths 1.0 and 2.0
    pred = np.array([[40.0, 10.0]])  # depths 1.0 and 2.5
    m = metrics.metrics_from_sums(metrics.stereo_depth_sums(pred, gt, gt > 0, calib))
    assert m["absrel"] == pytest.approx(0.125)
    assert m["delta1"] == pytest.approx(0.5)  # 2.5 / 2 = 1.25 is not < 1.25
    assert m["delta2"] == pytest.approx(1.0)


def test_fit_scale_shift_is_least_squares():
    rng = np.random.default_rng(3)
    x, y = rng.uniform(1, 5, 50), rng.uniform(1, 5, 50)
    mask = rng.uniform(size=50) > 0.3
    x[~mask] = NAN  # non-finite predictions outside the mask are irrelevant
    s, t = metrics.fit_scale_shift(x, y, mask)
    a = np.stack([x[mask], np.ones(mask.sum())], 1)
    want = np.linalg.lstsq(a, y[mask], rcond=None)[0]
    np.testing.assert_allclose([s, t], want, rtol=1e-10)
    assert metrics.fit_scale_shift(np.full(5, 2.0), np.arange(5.0), np.ones(5, bool)) == (0.0, 2.0)


def test_mono_alignment_recovers_exact_scale_and_shift():
    rng = np.random.default_rng(4)
    calib = {"fx": 500.0, "baseline": 0.2, "doffs": 3.0}
    fb = 100.0
    pred_depth = rng.uniform(1.0, 10.0, (8, 10))
    gt_depth = 2.5 * pred_depth + 0.3
    pred = fb / pred_depth - 3.0
    gt = fb / gt_depth - 3.0
    gt[0, :4] = INF  # holes in gt
    region = metrics.valid_gt(gt)
    sums, (s, t) = metrics.mono_depth_sums(pred, gt, region, calib)
    assert (s, t) == pytest.approx((2.5, 0.3), rel=1e-10)
    m = metrics.metrics_from_sums(sums)
    assert m["absrel"] == pytest.approx(0.0, abs=1e-12) and m["delta1"] == 1.0
    assert m["pixels"] == region.sum()
    # A non-finite prediction stays out of the fit and counts as an error.
    pred[3, 3] = NAN
    sums, (s, t) = metrics.mono_depth_sums(pred, gt, region, calib)
    assert (s, t) == pytest.approx((2.5, 0.3), rel=1e-10)
    m = metrics.metrics_from_sums(sums)
    assert m["absrel"] == INF and m["delta1"] == pytest.approx(1 - 1 / region.sum())
    sums, _ = metrics.mono_depth_sums(pred, gt, region, calib, nonfinite="drop")
    m = metrics.metrics_from_sums(sums)
    assert m["absrel"] == pytest.approx(0.0, abs=1e-12)
    assert m["coverage"] == pytest.approx(100 * (1 - 1 / region.sum()))


def test_batch_metrics_jax_matches_numpy():
    images = _random_images(n=3, seed=5)
    h = min(im[0].shape[0] for im in images)
    images = [tuple(a[:h] for a in im) for im in images]
    pred, gt, valid, nocc = (np.stack([im[k] for im in images]) for k in range(4))
    pred[0, 0, 0] = NAN
    gt[0, 0, 0] = 5.0
    valid[0, 0, 0] = True
    batch = jax.jit(metrics.batch_metrics_jax)(
        pred.astype(np.float32), gt.astype(np.float32), valid, nocc
    )
    records = metrics.split_batch_sums(batch)
    assert len(records) == 3
    got = {}
    for name in ("all", "noc"):
        want = [metrics.stereo_sums(pred[i], gt[i], valid[i], nocc[i])[name] for i in range(3)]
        got[name] = metrics.aggregate([r[name] for r in records])
        want_agg = metrics.aggregate(want)
        for kind in ("per_image", "pooled"):
            for key in (*metrics.STEREO_METRICS, "coverage"):
                assert got[name][kind][key] == pytest.approx(want_agg[kind][key], rel=1e-5), key
    assert got["all"]["pooled"]["epe"] == INF  # the NaN prediction was counted
    assert got["all"]["pooled"]["nonfinite"] == 1
    no_mask = metrics.batch_metrics_jax(pred[:1], gt[:1])
    np.testing.assert_array_equal(no_mask["all"]["count"], no_mask["noc"]["count"])


# --------------------------------------------------------------------------- sparsification


def test_sparsification_hand_computed():
    error = np.array([4.0, 3.0, 2.0, 1.0])
    perfect = metrics.sparsification(error, np.array([0.1, 0.2, 0.3, 0.4]), steps=4)
    # Remove 0, 1, 2, 3 of the least confident: means of [4 3 2 1], [3 2 1], [2 1], [1].
    assert perfect["curve"] == pytest.approx([2.5, 2.0, 1.5, 1.0])
    assert perfect["auc"] == pytest.approx(1.75) == perfect["oracle_auc"]
    worst = metrics.sparsification(error, np.array([0.4, 0.3, 0.2, 0.1]), steps=4)
    assert worst["curve"] == pytest.approx([2.5, 3.0, 3.5, 4.0])  # [4 3 2 1], [4 3 2], [4 3], [4]
    assert worst["auc"] == pytest.approx(3.25) and worst["oracle_auc"] == pytest.approx(1.75)
    # Five pixels in 2 steps: remove floor(0 * 5 / 2) = 0, then floor(5 / 2) = 2.
    curve = metrics.sparsification_curve(np.arange(5.0), np.arange(5), steps=2)
    assert curve == pytest.approx([2.0, 3.0])


def test_the_oracle_bounds_every_ranking_and_random_is_flat():
    rng = np.random.default_rng(0)
    error = rng.gamma(1.0, 2.0, 20_000)
    epe = error.mean()
    for trial in range(20):
        noisy = -error + rng.normal(0, trial * 0.5, error.shape)  # from perfect to noise
        s = metrics.sparsification(error, noisy, seed=trial)
        assert s["oracle_auc"] <= s["auc"] + 1e-12
        assert s["oracle_auc"] <= s["random_auc"]
        assert np.all(np.asarray(s["oracle_curve"]) <= np.asarray(s["curve"]) + 1e-12)
        assert s["random_auc"] == pytest.approx(epe, rel=0.03)  # flat at the EPE
        assert np.ptp(s["random_curve"]) < 0.1 * epe
        assert s["curve"][0] == pytest.approx(epe) == s["oracle_curve"][0]  # nothing removed
    assert metrics.sparsification(error, -error)["auc"] == pytest.approx(s["oracle_auc"])
    # A saturated confidence (all ties) ranks at random, not in memory order.
    sorted_error = np.sort(error)[::-1]  # memory order would be the oracle's
    tied = metrics.sparsification(sorted_error, np.ones_like(sorted_error))
    assert tied["auc"] == pytest.approx(epe, rel=0.03)
    nan_first = metrics.sparsification(np.array([5.0, 1.0]), np.array([np.nan, 0.0]), steps=2)
    assert nan_first["curve"] == pytest.approx([3.0, 1.0])  # NaN confidence goes first


def test_sparsification_errors():
    with pytest.raises(InputError, match="3 confidences for 2 errors"):
        metrics.sparsification(np.zeros(2), np.zeros(3))
    with pytest.raises(InputError, match="at least one pixel"):
        metrics.sparsification(np.zeros(0), np.zeros(0))
    with pytest.raises(ConfigError, match="at least one step"):
        metrics.sparsification(np.zeros(2), np.zeros(2), steps=0)
