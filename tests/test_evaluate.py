"""`nbs eval` on a tiny Middlebury-layout folder, and the runner's failure handling."""

import json
import math

import jax
import numpy as np
import pytest

from nbs_jax.cli import main
from nbs_jax.commands import eval as eval_command
from nbs_jax.data import io
from nbs_jax.data.sample import make_sample
from nbs_jax.errors import DataError, InputError
from nbs_jax.eval import metrics
from nbs_jax.eval import runner as evaluate

INF = np.inf

# Two 2x3 scenes. calib: fx = 100 px, baseline = 500 mm, doffs = 1.
SCENES = {
    "Alpha": {
        "gt": np.array([[1.0, 2.0, INF], [4.0, INF, 10.0]]),
        "pred": np.array([[1.5, 2.0, 7.0], [9.0, 3.0, 10.25]]),  # errors .5, 0, 5, .25
        "mask": np.array([[255, 128, 255], [255, 255, 128]]),  # noc: (0,0) and (1,0)
    },
    "Beta": {
        "gt": np.array([[3.0, 3.0, 3.0], [6.0, 6.0, INF]]),
        "pred": np.array([[3.0, 4.0, 3.0], [6.0, 6.0, 1.0]]),  # errors 0, 1, 0, 0, 0
        "mask": np.array([[255, 255, 255], [255, 255, 128]]),
    },
}
CALIB = """cam0=[100 0 1; 0 100 1; 0 0 1]
cam1=[100 0 2; 0 100 1; 0 0 1]
doffs=1
baseline=500
width=3
height=2
ndisp=16
"""

# Hand-computed, per scene then averaged over the two scenes (Middlebury's convention).
ALPHA_ALL = {"epe": 5.75 / 4, "rms": math.sqrt(25.3125 / 4), "bad0.5": 25.0, "bad1": 25.0,
             "bad2": 25.0, "bad4": 25.0, "d1": 25.0}  # fmt: skip
BETA_ALL = {"epe": 0.2, "rms": math.sqrt(0.2), "bad0.5": 20.0, "bad1": 0.0, "bad2": 0.0,
            "bad4": 0.0, "d1": 0.0}  # fmt: skip
ALPHA_NOC = {"epe": 2.75, "rms": math.sqrt(12.625), "bad0.5": 50.0, "bad1": 50.0,
             "bad2": 50.0, "bad4": 50.0, "d1": 50.0}  # fmt: skip
# Z = f B / (d + doffs), so Z_pred / Z_gt = (d_gt + 1) / (d_pred + 1):
# Alpha 2/2.5, 3/3, 5/10, 11/11.25; Beta 4/4, 4/5, 4/4, 7/7, 7/7.
ALPHA_ABSREL = (0.2 + 0 + 0.5 + 0.25 / 11.25) / 4
BETA_ABSREL = 0.2 / 5


def _mean(a, b):
    return {k: (a[k] + b[k]) / 2 for k in a}


def _write_dataset(root):
    rng = np.random.default_rng(0)
    for name, scene in SCENES.items():
        d = root / name
        d.mkdir(parents=True)
        for view in ("im0.png", "im1.png"):
            io.write_image(d / view, rng.integers(0, 255, (2, 3, 3), dtype=np.uint8))
        io.write_pfm(d / "disp0GT.pfm", scene["gt"].astype(np.float32))
        io.write_image(d / "mask0nocc.png", scene["mask"].astype(np.uint8))
        (d / "calib.txt").write_text(CALIB)
    return root


@pytest.fixture
def dataset(tmp_path):
    return _write_dataset(tmp_path / "middlebury")


@pytest.fixture
def predictions(tmp_path):
    out = tmp_path / "preds"
    out.mkdir()
    io.write_pfm(out / "Alpha.pfm", SCENES["Alpha"]["pred"].astype(np.float32))  # flat layout
    (out / "Beta").mkdir()  # Middlebury SDK layout
    io.write_pfm(out / "Beta" / "disp0Mine.pfm", SCENES["Beta"]["pred"].astype(np.float32))
    return out


def _run(*argv):
    return main(["eval", *map(str, argv), "--no-progress"])


def _assert_block(got, want):
    for key, value in want.items():
        assert got[key] == pytest.approx(value, rel=1e-6, abs=1e-9), key


def test_predictions_on_middlebury_folder_give_hand_computed_numbers(
    dataset, predictions, tmp_path, capsys
):
    out = tmp_path / "result.json"
    assert _run("--predictions", predictions, "--data", f"middlebury:{dataset}", "--out", out) == 0
    result = json.loads(out.read_text())
    assert result["averaging"] == "per_image" and result["scenes"] == 2 and result["skipped"] == 0
    _assert_block(result["all"], _mean(ALPHA_ALL, BETA_ALL))
    _assert_block(result["noc"], _mean(ALPHA_NOC, BETA_ALL))  # Beta's noc = its all
    pooled = result["pooled"]["all"]
    assert pooled["epe"] == pytest.approx(6.75 / 9) and pooled["bad0.5"] == pytest.approx(200 / 9)
    assert [s["scene"] for s in result["per_scene"]] == ["Alpha", "Beta"]
    _assert_block(result["per_scene"][0]["all"], ALPHA_ALL)
    _assert_block(result["per_scene"][0]["noc"], ALPHA_NOC)
    depth = result["depth"]
    assert depth["absrel"] == pytest.approx((ALPHA_ABSREL + BETA_ABSREL) / 2)
    # delta1 is strict: the ratios 2.5/2 and 5/4 are exactly 1.25 and fail it.
    assert depth["delta1"] == pytest.approx((2 / 4 + 4 / 5) / 2)
    assert depth["delta2"] == pytest.approx((3 / 4 + 1) / 2)
    assert "mono" not in result
    printed = capsys.readouterr().out
    assert "Non-occluded pixels" in printed and "All pixels" in printed and "Alpha" in printed
    assert "*per-image" in printed
    records = out.with_suffix(".jsonl").read_text().splitlines()
    assert len(records) == 3 and "header" in json.loads(records[0])


def test_prediction_formats_png16_and_npy(dataset, tmp_path):
    out = tmp_path / "preds"
    out.mkdir()
    io.write_png16(out / "Alpha.png", np.round(SCENES["Alpha"]["pred"] * 256).astype(np.uint16))
    np.save(out / "Beta.npy", SCENES["Beta"]["pred"].astype(np.float64)[None])  # (1, H, W)
    json_out = tmp_path / "r.json"
    assert _run("--predictions", out, "--data", f"middlebury:{dataset}", "--out", json_out) == 0
    _assert_block(json.loads(json_out.read_text())["all"], _mean(ALPHA_ALL, BETA_ALL))
    argv = ["--predictions", out, "--data", f"middlebury:{dataset}", "--out", json_out]
    assert _run(*argv, "--averaging", "pooled") == 0  # overrides Middlebury's per-image
    result = json.loads(json_out.read_text())
    assert result["averaging"] == "pooled" and result["all"] == result["pooled"]["all"]
    assert result["all"]["epe"] == pytest.approx(6.75 / 9)


def test_png_zero_means_no_prediction(dataset, tmp_path):
    out = tmp_path / "preds"
    out.mkdir()
    values = np.round(SCENES["Alpha"]["pred"] * 256).astype(np.uint16)
    values[0, 1] = 0  # an exact pixel becomes "no prediction"
    io.write_png16(out / "Alpha.png", values)
    folder = evaluate.PredictionFolder(out)
    assert np.isnan(folder.read(out / "Alpha.png")[0, 1])
    json_out = tmp_path / "r.json"
    argv = ["--predictions", out, "--data", f"middlebury:{dataset}", "--out", json_out]
    assert _run(*argv, "--limit", 1) == 0
    alpha = json.loads(json_out.read_text())["all"]
    assert alpha["epe"] == math.inf and alpha["bad0.5"] == pytest.approx(50.0)
    assert _run(*argv, "--limit", 1, "--nonfinite", "drop") == 0
    alpha = json.loads(json_out.read_text())["all"]
    # Like the ETH3D evaluator, "drop" also rejects 9 and 10.25: more than the image's 3 px
    # width. Only (0, 0), error 0.5, is left of the 4 pixels.
    assert alpha["epe"] == pytest.approx(0.5) and alpha["coverage"] == pytest.approx(25.0)
    assert alpha["nonfinite"] == 1


def test_mono_mode_aligns_depth(dataset, tmp_path):
    out = tmp_path / "preds"
    out.mkdir()
    fb, doffs = 100 * 0.5, 1.0
    for name, scene in SCENES.items():
        gt_depth = fb / (scene["gt"] + doffs)
        pred = fb / ((gt_depth - 0.3) / 2.5) - doffs  # depth_gt = 2.5 depth_pred + 0.3
        io.write_pfm(out / f"{name}.pfm", np.where(np.isfinite(pred), pred, 1.0))
    json_out = tmp_path / "r.json"
    argv = ["--predictions", out, "--data", f"middlebury:{dataset}", "--out", json_out]
    assert _run(*argv, "--mode", "mono") == 0
    result = json.loads(json_out.read_text())
    assert result["mono"]["absrel"] == pytest.approx(0.0, abs=1e-6)
    assert result["mono"]["delta1"] == 1.0 and "depth" not in result
    alignment = result["per_scene"][0]["mono_alignment"]
    assert (alignment["scale"], alignment["shift"]) == pytest.approx((2.5, 0.3), rel=1e-4)


def test_bad_inputs_name_the_file(dataset, predictions, tmp_path, capsys):
    data = f"middlebury:{dataset}"
    (predictions / "Beta" / "disp0Mine.pfm").unlink()
    assert _run("--predictions", predictions, "--data", data, "--fail-fast") == 2
    assert "no prediction for scene 'Beta'" in capsys.readouterr().err
    out = tmp_path / "r.json"
    # By default the scene is reported as it happens and at the end, never
    # scored, and the exit code says that something failed.
    assert _run("--predictions", predictions, "--data", data, "--out", out) == 1
    err = capsys.readouterr().err
    assert "skipped scene Beta" in err and "1 scenes could not be scored" in err
    result = json.loads(out.read_text())
    assert result["scenes"] == 1 and result["skipped"] == 1
    assert result["skipped_scenes"][0]["scene"] == "Beta"
    _assert_block(result["all"], ALPHA_ALL)

    io.write_pfm(predictions / "Beta.pfm", np.zeros((3, 3), np.float32))  # wrong size
    assert _run("--predictions", predictions, "--data", data, "--fail-fast") == 2
    err = capsys.readouterr().err
    assert "Beta.pfm" in err and "3x3" in err and "3x2" in err

    (predictions / "Beta.pfm").write_bytes(b"Pf\n3 2\n-1.0\n\x00\x01")  # truncated
    assert _run("--predictions", predictions, "--data", data, "--fail-fast") == 2
    assert "Beta.pfm" in capsys.readouterr().err

    io.write_pfm(predictions / "Beta.pfm", SCENES["Beta"]["pred"].astype(np.float32))
    np.save(predictions / "Beta.npy", SCENES["Beta"]["pred"])
    assert _run("--predictions", predictions, "--data", data, "--fail-fast") == 2
    assert "several predictions for scene 'Beta'" in capsys.readouterr().err
    (predictions / "Beta.npy").unlink()

    (dataset / "Beta" / "disp0GT.pfm").write_bytes(b"garbage")  # unreadable ground truth
    assert _run("--predictions", predictions, "--data", data, "--fail-fast") == 2
    assert "disp0GT.pfm" in capsys.readouterr().err
    assert _run("--predictions", predictions, "--data", data, "--skip-bad", "--out", out) == 1
    assert json.loads(out.read_text())["skipped"] == 1

    assert _run("--predictions", tmp_path / "nowhere", "--data", data) == 2
    assert "does not exist" in capsys.readouterr().err


def _memory_source(n=4):
    rng = np.random.default_rng(1)
    samples = []
    for i in range(n):
        gt = rng.uniform(1, 9, (3, 4)).astype(np.float32)
        image = np.zeros((3, 4, 3), np.uint8)
        samples.append(
            make_sample(
                image,
                image,
                gt,
                np.ones_like(gt, bool),
                dataset="kitti2015",
                scene=f"s{i}",
                paths={"disparity": f"s{i}.png"},
            )  # fmt: skip
        )
    return samples


def test_records_are_written_as_it_goes_and_resume(tmp_path):
    source = _memory_source()
    calls = []

    def predict(sample):
        calls.append(sample["meta"]["scene"])
        if sample["meta"]["scene"] == "s2" and len(calls) < 4:
            raise RuntimeError("simulated crash")
        return sample["disparity"] + 0.75

    records = tmp_path / "r.jsonl"
    with pytest.raises(RuntimeError):
        evaluate.evaluate(source, predict, records_path=records, name="mem", progress=False)
    lines = [json.loads(line) for line in records.read_text().splitlines()]
    assert [r.get("scene") for r in lines[1:]] == ["s0", "s1"]  # scored before the crash
    result = evaluate.evaluate(
        source, predict, records_path=records, resume=True, name="mem", progress=False
    )
    assert calls == ["s0", "s1", "s2", "s2", "s3"]  # s0 and s1 were not predicted again
    assert result["scenes"] == 4 and result["averaging"] == "pooled"  # kitti2015's convention
    assert result["all"]["epe"] == pytest.approx(0.75, rel=1e-6)
    assert result["all"]["bad0.5"] == 100.0 and result["all"]["bad1"] == 0.0
    with pytest.raises(InputError, match="cannot resume"):
        evaluate.evaluate(source, predict, records_path=records, resume=True, name="other")


def test_skip_bad_counts_source_errors():
    class Broken(list):
        def __getitem__(self, i):
            if i == 1:
                raise DataError("/data/s1/disp.png: cannot read 16-bit PNG")
            return super().__getitem__(i)

    source = Broken(_memory_source(3))
    with pytest.raises(DataError, match="s1/disp.png"):
        evaluate.evaluate(source, lambda s: s["disparity"], progress=False)
    result = evaluate.evaluate(source, lambda s: s["disparity"], skip_bad=True, progress=False)
    assert result["scenes"] == 2 and result["skipped"] == 1
    assert "s1/disp.png" in result["skipped_scenes"][0]["reason"]
    assert result["all"]["epe"] == 0.0
    with pytest.raises(DataError, match="calibration"):
        evaluate.evaluate(source[:1], lambda s: s["disparity"], mode="mono", progress=False)


def test_confidence_gives_sparsification_beside_oracle_and_random():
    """A predict_fn that returns a confidence: per-scene and mean AUCs; a confidence
    that ranks the errors exactly is the oracle, one that ranks them backwards is worse
    than random."""
    source = _memory_source(3)
    noise = [np.random.default_rng(i).normal(0, 1, (3, 4)).astype(np.float32) for i in range(3)]

    def predictor(sign):
        def predict(sample):
            i = int(sample["meta"]["scene"][1:])
            confidence = -sign * np.abs(noise[i])
            return {"disparity": sample["disparity"] + noise[i], "confidence": confidence}

        return predict

    best = evaluate.evaluate(source, predictor(+1), name="mem", progress=False)
    block = best["sparsification"]
    assert block["images"] == 3 and block["region"] == "all" and len(block["curve"]) == 20
    assert block["auc"] == pytest.approx(block["oracle_auc"])
    assert block["curve"][0] == pytest.approx(best["per_image"]["all"]["epe"], rel=1e-6)
    per_scene = [s["sparsification"]["auc"] for s in best["per_scene"]]
    assert np.mean(per_scene) == pytest.approx(block["auc"])
    worst = evaluate.evaluate(source, predictor(-1), name="mem", progress=False)["sparsification"]
    assert worst["auc"] > worst["random_auc"] > worst["oracle_auc"]
    report = evaluate.format_report(best)
    assert f"AUC {block['auc']:.3f} | oracle {block['oracle_auc']:.3f}" in report
    plain = evaluate.evaluate(source, lambda s: s["disparity"], progress=False)
    assert "sparsification" not in plain and "Sparsification" not in evaluate.format_report(plain)
    with pytest.raises(InputError, match=r"confidence for s0.png has shape \(3,\)"):
        evaluate.evaluate(source, lambda s: {"disparity": s["disparity"], "confidence": np.ones(3)},
                          progress=False)  # fmt: skip


def test_command_choices_match_the_library():
    assert eval_command.MODES == evaluate.MODES
    assert eval_command.NONFINITE_MODES == metrics.NONFINITE_MODES
    assert eval_command.AVERAGINGS == metrics.AVERAGINGS
    assert eval_command.PNG_SCALE == evaluate.KITTI_PNG_SCALE


def test_checkpoint_mode_wires_the_predictor(dataset, tmp_path, monkeypatch):
    """--checkpoint through a stand-in with the `nbs_jax.inference.Predictor` interface.

    The real model path is covered once the inference module's Predictor lands; this
    checks what the command hands it and what it does with the result.
    """
    import nbs_jax.inference

    calls = {}

    class Result:
        def __init__(self, disparity):
            self.disparity = disparity
            self.confidence = np.ones_like(disparity)

    class FakePredictor:
        signed = False

        @classmethod
        def from_checkpoint(cls, path, resolution=None, resize_mode="resize", lr_check=False):
            calls["init"] = (path, resolution, resize_mode)
            calls["lr_check"] = lr_check
            return cls()

        def __call__(self, left, right, mono=False):
            calls.setdefault("mono", set()).add(mono)
            assert left.dtype == np.uint8 and left.shape == (2, 3, 3)
            index = calls.get("n", 0)  # scenes come in order: Alpha, Beta
            calls["n"] = index + 1
            return Result(SCENES[list(SCENES)[index]]["pred"].astype(np.float32))

    monkeypatch.setattr(nbs_jax.inference, "Predictor", FakePredictor, raising=False)
    out = tmp_path / "r.json"
    argv = ["--checkpoint", tmp_path / "ckpt", "--data", f"middlebury:{dataset}", "--out", out]
    assert _run(*argv, "--resolution", "28x42", "--resize-mode", "pad") == 0
    assert calls["init"] == (str(tmp_path / "ckpt"), (28, 42), "pad") and calls["mono"] == {False}
    result = json.loads(out.read_text())
    _assert_block(result["all"], _mean(ALPHA_ALL, BETA_ALL))
    assert result["predictor"] == f"checkpoint:{tmp_path / 'ckpt'}"
    calls.clear()
    assert _run(*argv, "--mode", "mono") == 0
    assert calls["init"][1] is None and calls["mono"] == {True}
    assert "mono" in json.loads(out.read_text())
    assert _run(*argv, "--resolution", "big") == 2  # a clean error, not a traceback
    calls.clear()
    assert _run(*argv, "--lr-check") == 0
    assert calls["lr_check"] is True
    result = json.loads(out.read_text())
    assert result["predictor"].endswith("+lr-check") and result["sparsification"]["images"] == 2
    assert _run(*argv, "--lr-check", "--mode", "mono") == 2
    predictions = ["--predictions", tmp_path, "--data", f"middlebury:{dataset}", "--lr-check"]
    assert _run(*predictions) == 2


@pytest.mark.slow
def test_checkpoint_mode_end_to_end(tmp_path, monkeypatch):
    """A real (tiny, random) checkpoint through `nbs eval --checkpoint`.

    The runner must score exactly the disparity the Predictor returned, at the
    scene's original size, for stereo and for mono (right image zeroed).
    """
    import flax.linen as nn

    from nbs_jax.checkpoint import save_checkpoint
    from nbs_jax.config import load_config
    from nbs_jax.inference import predictor as predictor_module
    from nbs_jax.model import abstract_params

    config = load_config("nbs_tiny", ["model.size=test", "resolution=(28, 42)"])
    rng = np.random.default_rng(0)  # random weights from the shapes: no slow model init
    params = jax.tree.map(
        lambda s: (0.05 * rng.standard_normal(s.shape)).astype(s.dtype),
        nn.unbox(abstract_params(config)),
    )
    save_checkpoint(tmp_path / "run", 1, params, config)

    scene = tmp_path / "mb" / "Gamma"  # 24x16: a model input needs at least one 14x14 patch
    scene.mkdir(parents=True)
    for view in ("im0.png", "im1.png"):
        io.write_image(scene / view, rng.integers(0, 255, (16, 24, 3), dtype=np.uint8))
    gt = rng.uniform(1.0, 20.0, (16, 24)).astype(np.float32)
    gt[:3] = INF
    io.write_pfm(scene / "disp0GT.pfm", gt)
    io.write_image(scene / "mask0nocc.png", np.where(rng.uniform(size=gt.shape) > 0.2, 255, 128))
    (scene / "calib.txt").write_text(CALIB)

    seen = []
    original = predictor_module.Predictor.__call__

    def spy(self, *args, **kwargs):
        result = original(self, *args, **kwargs)
        seen.append((kwargs.get("mono"), result.disparity))
        return result

    monkeypatch.setattr(predictor_module.Predictor, "__call__", spy)
    out = tmp_path / "r.json"
    argv = ["--checkpoint", tmp_path / "run", "--data", f"middlebury:{tmp_path / 'mb'}"]
    for mode in ("stereo", "mono"):
        assert _run(*argv, "--out", out, "--mode", mode) == 0
        result = json.loads(out.read_text())
        mono, disparity = seen[-1]
        assert mono == (mode == "mono") and disparity.shape == gt.shape
        want = metrics.stereo_sums(
            disparity, gt, None, io.read_mask(scene / "mask0nocc.png") == 255
        )
        for block in ("all", "noc"):
            _assert_block(result[block], metrics.metrics_from_sums(want[block]))
        assert result["all"]["pixels"] == 13 * 24
        assert ("mono" if mode == "mono" else "depth") in result


def test_signed_scoring_counts_negative_ground_truth():
    from nbs_jax.eval.runner import score_sample

    gt = np.array([[-2.0, 3.0], [-1.0, 4.0]], np.float32)
    sample = {"disparity": gt, "valid": np.ones_like(gt, bool), "meta": {"scene": "s"}}
    pred = gt + 1.0
    positive = score_sample(pred, sample)
    signed = score_sample(pred, sample, signed=True)
    assert positive["sums"]["all"]["count"] == 2  # gt > 0 only: the paper's mask
    assert signed["sums"]["all"]["count"] == 4
    assert signed["metrics"]["all"]["epe"] == pytest.approx(1.0)
