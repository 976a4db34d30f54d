"""`nbs predict` through the CLI: files written, pair matching, calibration, errors."""

import re
from pathlib import Path, PurePath

import numpy as np
import pytest
from helpers import TINY_MODEL, random_params

from nbs_jax.checkpoint import save_checkpoint
from nbs_jax.cli import main
from nbs_jax.config import load_config
from nbs_jax.data import io
from nbs_jax.errors import InputError
from nbs_jax.inference import geometry
from nbs_jax.inference.pairs import find_pairs, find_singles, pair_name, split_side

TINY = [*TINY_MODEL, "resolution=(28,42)"]
MIDDLEBURY_CALIB = (
    "cam0=[50 0 15; 0 50 11; 0 0 1]\ncam1=[50 0 17; 0 50 11; 0 0 1]\n"
    "doffs=2\nbaseline=100\nwidth=31\nheight=23\n"
)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    config = load_config("nbs_tiny", TINY)
    root = tmp_path_factory.mktemp("run")
    save_checkpoint(root, 2, random_params(config), config)
    return str(root)


def write_pair(left: Path, right: Path, h=23, w=31, seed=0):
    rng = np.random.default_rng(seed)
    for path in (left, right):
        path.parent.mkdir(parents=True, exist_ok=True)
        io.write_image(path, rng.integers(0, 256, (h, w, 3), np.uint8))


def touch(root: Path, *names: str) -> None:
    for name in names:
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_bytes(b"")


# --------------------------------------------------------------------------- pair matching


def test_side_markers():
    cases = {
        "Adirondack/im0.png": ("left", "Adirondack"),
        "Adirondack/im1.png": ("right", "Adirondack"),
        "left/0001.png": ("left", "0001"),
        "0001_R.jpg": ("right", "0001"),
        "scene/frame-r.png": ("right", "scene_frame"),
        "image_3/000000_10.png": ("right", "000000_10"),
        "colored_0/000007_10.png": ("left", "000007_10"),
        "rail_0001.png": (None, "rail_0001"),  # no marker: "r" inside a word is not one
        "left_right.png": (None, "pair"),  # both sides: not a view
    }
    for path, (side, name) in cases.items():
        got_side, key = split_side(PurePath(path))
        assert (got_side, pair_name(key)) == (side, name), path


def test_find_pairs_in_folders_and_globs(tmp_path):
    touch(tmp_path / "mb", "A/im0.png", "A/im1.png", "B/im0.png", "B/im1.png", "C/im0.png")
    pairs = find_pairs(str(tmp_path / "mb"))
    assert [(p.name, p.left.parent.name, p.right.name) for p in pairs] == [
        ("A", "A", "im1.png"),
        ("B", "B", "im1.png"),
    ]
    globbed = find_pairs(str(tmp_path / "mb/*/im0.png"), str(tmp_path / "mb/*/im1.png"))
    assert [p.name for p in globbed] == ["A", "B"]

    touch(tmp_path / "kitti", "image_2/000000_10.png", "image_3/000000_10.png", "image_2/x.png")
    pairs = find_pairs(str(tmp_path / "kitti/image_2"), str(tmp_path / "kitti/image_3"))
    assert [p.name for p in pairs] == ["000000_10"]  # x.png has no partner
    assert [p.name for p in find_pairs(str(tmp_path / "kitti"))] == ["000000_10"]

    touch(tmp_path / "lr", "left/s_0001_L.png", "right/s_0001_R.png", "left/s_0002_L.png",
          "right/s_0002_R.png")  # fmt: skip
    pairs = find_pairs(str(tmp_path / "lr/left"), str(tmp_path / "lr/right"))
    assert [(p.name, p.right.name) for p in pairs] == [
        ("s_0001", "s_0001_R.png"),
        ("s_0002", "s_0002_R.png"),
    ]
    assert [p.name for p in find_singles(str(tmp_path / "lr/left"))] == ["s_0001", "s_0002"]

    with pytest.raises(InputError, match="no left/right pairs"):
        find_pairs(str(tmp_path / "lr/left"))
    with pytest.raises(InputError, match="no such file or folder"):
        find_pairs(str(tmp_path / "nowhere"), str(tmp_path / "lr/right"))
    with pytest.raises(InputError, match="no image in"):
        find_pairs(str(tmp_path / "kitti/image_3"), str(tmp_path / "lr/right"))


def test_two_files_are_named_after_the_left_image(tmp_path):
    """Not after their folder (`probe/l.png` once gave `probe.pfm`)."""
    cases = {("probe/l.png", "probe/r.png"): "l", ("Adirondack/im0.png", "Adirondack/im1.png"):
             "im0", ("x/scene_L.png", "x/scene_R.png"): "scene", ("y/a.png", "y/b.png"): "a",
             ("z/left.jpg", "z/right.jpg"): "left"}  # fmt: skip
    for (left, right), name in cases.items():
        touch(tmp_path, left, right)
        pairs = find_pairs(str(tmp_path / left), str(tmp_path / right))
        assert [(p.name, p.left.name, p.right.name) for p in pairs] == [
            (name, Path(left).name, Path(right).name)
        ], left


# --------------------------------------------------------------------------- the command


def test_one_pair_writes_every_output(checkpoint, tmp_path):
    write_pair(tmp_path / "in/scene_L.png", tmp_path / "in/scene_R.png")
    out = tmp_path / "out"
    argv = ["predict", "--checkpoint", checkpoint, str(tmp_path / "in/scene_L.png"),
            str(tmp_path / "in/scene_R.png"), "-o", str(out), "--fx", "50", "--baseline", "0.1",
            "--resize-mode", "pad", "--ascii-ply"]  # fmt: skip
    assert main(argv) == 0
    disparity = io.read_pfm(out / "scene.pfm")
    assert disparity.shape == (23, 31) and np.isfinite(disparity).all() and disparity.min() > 0
    disp16 = io.read_png16(out / "scene_disp16.png")
    np.testing.assert_array_equal(disp16, np.round(disparity * 256).astype(np.uint16))
    assert io.read_image(out / "scene_color.png").shape == (23, 31, 3)
    depth = np.load(out / "scene_depth.npy")
    np.testing.assert_allclose(depth, 50 * 0.1 / disparity, rtol=1e-5)
    points, colors = geometry.read_ply(out / "scene.ply")
    assert len(points) == 23 * 31
    np.testing.assert_allclose(points[:, 2], depth.reshape(-1), rtol=1e-5)
    np.testing.assert_array_equal(colors, io.read_image(tmp_path / "in/scene_L.png").reshape(-1, 3))


@pytest.mark.slow
def test_folder_with_auto_calibration_batched_and_mono(checkpoint, tmp_path):
    for i, scene in enumerate(["Alpha", "Beta", "Gamma"]):
        write_pair(tmp_path / f"mb/{scene}/im0.png", tmp_path / f"mb/{scene}/im1.png", seed=i)
        (tmp_path / f"mb/{scene}/calib.txt").write_text(MIDDLEBURY_CALIB)
    out = tmp_path / "out"
    argv = ["predict", "--checkpoint", checkpoint, str(tmp_path / "mb"), "-o", str(out),
            "--calib", "auto", "--batch", "2"]  # fmt: skip
    assert main(argv) == 0
    for scene in ["Alpha", "Beta", "Gamma"]:
        disparity = io.read_pfm(out / f"{scene}.pfm")
        depth = np.load(out / f"{scene}_depth.npy")
        np.testing.assert_allclose(depth, 50 * 0.1 / (disparity + 2), rtol=1e-5)  # mm -> m
        assert (out / f"{scene}.ply").is_file()
    assert main([*argv[:4], "-o", str(tmp_path / "mono"), "--mono"]) == 0
    mono = io.read_pfm(tmp_path / "mono/Alpha.pfm")
    assert mono.shape == (23, 31) and np.abs(mono - io.read_pfm(out / "Alpha.pfm")).max() > 1e-3
    assert not (tmp_path / "mono/Alpha.ply").exists()


def test_errors_name_the_file(checkpoint, tmp_path, capsys):
    write_pair(tmp_path / "a/im0.png", tmp_path / "a/im1.png")
    write_pair(tmp_path / "b/im0.png", tmp_path / "b/im1.png", w=30)
    write_pair(tmp_path / "c/im0.png", tmp_path / "c/im1.png", h=10, w=12)
    (tmp_path / "d").mkdir()
    (tmp_path / "d/im0.png").write_bytes(b"corrupt")
    base = ["predict", "--checkpoint", checkpoint, "-o", str(tmp_path / "out")]
    cases = [
        ([str(tmp_path / "a/im0.png"), str(tmp_path / "a/missing.png")], "missing.png"),
        ([str(tmp_path / "a/im0.png"), str(tmp_path / "b/im1.png")], r"b/im1\.png is 30x23"),
        ([str(tmp_path / "c/im0.png"), str(tmp_path / "c/im1.png")], r"c/im0\.png: image 12x10"),
        ([str(tmp_path / "d/im0.png"), str(tmp_path / "a/im1.png")], r"d/im0\.png"),
        ([str(tmp_path / "a"), "--calib", str(tmp_path / "a/calib.txt")], r"a/calib\.txt"),
        ([str(tmp_path / "a"), "--fx", "50"], "--fx and --baseline go together"),
        ([str(tmp_path / "a"), "--calib", "auto", "--fx", "5"], "--calib or --fx/--baseline"),
        ([str(tmp_path / "a"), "--calib", "auto"], r"no calib.txt/calib.json next to .*a/im0"),
    ]
    for args, pattern in cases:
        assert main([*base, *args]) == 2, args
        err = capsys.readouterr().err
        assert "nbs predict: error:" in err and re.search(pattern, err), err
    config = Path(tmp_path / "wider.py")
    config.write_text(
        "from nbs_jax.config import load_config\n"
        f"def get_config():\n    return load_config('nbs_tiny', {[*TINY, 'model.width=48']!r})\n"
    )
    assert main([*base, str(tmp_path / "a"), "--config", str(config)]) == 2
    assert "does not match the model of its config" in capsys.readouterr().err
    assert main([*base[:2], str(tmp_path / "nowhere"), *base[3:], str(tmp_path / "a")]) == 2
    assert "checkpoint path does not exist" in capsys.readouterr().err


def test_resolution_argument():
    from nbs_jax.commands.predict import _resolution
    from nbs_jax.errors import ConfigError

    assert _resolution(None) is None
    assert _resolution("input") == _resolution("INPUT") == "input"
    assert _resolution("1988x2884") == (1988, 2884)
    with pytest.raises(ConfigError, match="not of the form HxW"):
        _resolution("native")


def test_a_folder_with_one_bad_file_writes_every_good_pair(checkpoint, tmp_path, capsys):
    for i, scene in enumerate(["s0", "s1", "s2"]):
        write_pair(tmp_path / f"in/{scene}/im0.png", tmp_path / f"in/{scene}/im1.png", seed=i)
    bad = tmp_path / "in/s1/im0.png"
    bad.write_bytes(bad.read_bytes()[:40])  # a truncated PNG
    out = tmp_path / "out"
    argv = ["predict", "--checkpoint", checkpoint, str(tmp_path / "in"), "-o", str(out),
            "--batch", "2"]  # fmt: skip
    assert main(argv) == 1  # something failed
    assert sorted(p.name for p in out.glob("*.pfm")) == ["s0.pfm", "s2.pfm"]
    captured = capsys.readouterr()
    assert "skipped s1" in captured.err and "1 of 3 pairs failed" in captured.err
    assert re.search(r"s1: cannot read image .*s1/im0\.png", captured.err)
    assert "wrote 2 pairs" in captured.out
    # --fail-fast stops at the bad pair, as a plain error.
    assert main([*argv, "--fail-fast", "-o", str(tmp_path / "fast")]) == 2


def count_reads(monkeypatch) -> list[Path]:
    """The paths nbs_jax.data.io.read_image decodes from now on."""
    reads, read = [], io.read_image

    def counted(path):
        reads.append(Path(path))
        return read(path)

    monkeypatch.setattr(io, "read_image", counted)
    return reads


def test_a_pair_failing_in_the_predictor_or_its_writing_is_skipped(
    checkpoint, tmp_path, capsys, monkeypatch
):
    """A failure inside the predictor ends its iterator and the batch in flight:
    the batch mate is run again alone and written, the bad pair reported in one
    line, and the run goes on; each image is still decoded once."""
    from nbs_jax.commands import predict
    from nbs_jax.inference.predictor import Predictor

    scenes = ["s0", "s1", "s2", "s3"]
    for i, scene in enumerate(scenes):
        write_pair(tmp_path / f"in/{scene}/im0.png", tmp_path / f"in/{scene}/im1.png", seed=i)
    io.write_image(tmp_path / "in/s1/im0.png", np.zeros((23, 31, 3), np.uint8))
    forward, write = Predictor.forward, predict._write

    def failing_forward(self, left, right):  # fails for any batch holding the black left image
        if np.any(np.all(left == 0, axis=(1, 2, 3))):
            raise ValueError("boom\n" + "XLA detail\n" * 20)
        return forward(self, left, right)

    def failing_write(out, pair, *args):
        if pair.name == "s3":
            raise OSError("[Errno 28] No space left on device")
        write(out, pair, *args)

    monkeypatch.setattr(Predictor, "forward", failing_forward)
    monkeypatch.setattr(predict, "_write", failing_write)
    reads = count_reads(monkeypatch)
    out = tmp_path / "out"
    argv = ["predict", "--checkpoint", checkpoint, str(tmp_path / "in"), "-o", str(out),
            "--batch", "2", "--fx", "50", "--baseline", "0.1"]  # fmt: skip
    assert main(argv) == 1
    assert sorted(p.name for p in out.glob("*.pfm")) == ["s0.pfm", "s2.pfm"]
    assert sorted(p.name for p in out.glob("*.ply")) == ["s0.ply", "s2.ply"]
    captured = capsys.readouterr()
    assert "nbs predict: skipped s1: ValueError: boom\n" in captured.err
    assert "2 of 4 pairs failed:\n  s1: ValueError: boom\n" in captured.err
    assert "  s3: OSError: [Errno 28] No space left on device\n" in captured.err
    assert "XLA detail" not in captured.err and "Traceback" not in captured.err
    assert "wrote 2 pairs" in captured.out
    # Each image once, left and right, for the model and the point cloud alike,
    # the retried batch mate s0 included.
    assert sorted(reads) == sorted(tmp_path / f"in/{s}/im{i}.png" for s in scenes for i in (0, 1))
    # One pair, or --fail-fast: raised as before.
    with pytest.raises(ValueError, match="boom"):
        main([*argv, "--fail-fast", "-o", str(tmp_path / "fast")])
    one = [str(tmp_path / "in/s1/im0.png"), str(tmp_path / "in/s1/im1.png")]
    with pytest.raises(ValueError, match="boom"):
        main([*argv[:3], *one, "-o", str(tmp_path / "one")])


def test_unrectified_folder_skips_a_pair_its_calibration_does_not_fit(
    checkpoint, tmp_path, capsys, monkeypatch
):
    """A rig's size check fails inside iter_unrectified, past the reading; the
    other pairs are rectified, predicted and written, each image decoded once."""
    import json

    for i, (scene, w) in enumerate([("s0", 31), ("s1", 40), ("s2", 31)]):
        write_pair(tmp_path / f"in/{scene}_L.png", tmp_path / f"in/{scene}_R.png", w=w, seed=i)
    k = [[50.0, 0, 15], [0, 50, 11], [0, 0, 1]]
    rig = {"K1": k, "D1": [0.0] * 5, "K2": k, "D2": [0.0] * 5, "R": np.eye(3).tolist(),
           "T": [-0.1, 0, 0], "image_size": [31, 23]}  # fmt: skip
    (tmp_path / "rig.json").write_text(json.dumps(rig))
    reads = count_reads(monkeypatch)
    out = tmp_path / "out"
    argv = ["predict", "--checkpoint", checkpoint, str(tmp_path / "in"), "-o", str(out),
            "--batch", "2", "--stereo-calib", str(tmp_path / "rig.json")]  # fmt: skip
    assert main(argv) == 1
    for scene in ("s0", "s2"):
        assert np.load(out / f"{scene}_depth.npy").shape == (23, 31)
        for name in (f"{scene}.ply", f"{scene}_rect.pfm", f"{scene}_rect.ply"):
            assert (out / name).is_file(), name
    assert not list(out.glob("s1*"))
    err = capsys.readouterr().err
    assert "1 of 3 pairs failed:\n  s1: " in err
    assert re.search(r"skipped s1: .*the calibration is for 31x23 images, these are 40x23", err)
    assert len(reads) == 6 and len(set(reads)) == 6
