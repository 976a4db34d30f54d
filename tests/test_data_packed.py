"""Packed ArrayRecord shards and their TFDS form read back exactly what was packed."""

import json
import os
import pickle
import subprocess
import sys

import cv2
import numpy as np
import pytest

from nbs_jax.cli import main as nbs
from nbs_jax.data import io, open_source
from nbs_jax.data.packed import (
    INDEX_FILE,
    PackedSource,
    decode_record,
    encode_record,
    pack,
    split_record,
)
from nbs_jax.errors import DataError

H, W = 8, 12


def _write_kitti(root, n=5, jpeg_views=False):
    """A KITTI-2015-style set (nocc + calib); `jpeg_views` makes the right views JPEG bytes."""
    base = root / "training"
    for d in ("image_2", "image_3", "disp_occ_0", "disp_noc_0", "calib_cam_to_cam"):
        (base / d).mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for i in range(n):
        name = f"{i:06d}_10.png"
        io.write_image(base / "image_2" / name, rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
        right = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        if jpeg_views:  # KITTI names, JPEG content: OpenCV reads by content
            (base / "image_3" / name).write_bytes(io.encode_image(right, "jpeg"))
        else:
            io.write_image(base / "image_3" / name, right)
        occ = rng.integers(0, 60000, (H, W)).astype(np.uint16)
        occ[0, 0] = 1
        io.write_png16(base / "disp_occ_0" / name, occ)
        io.write_png16(base / "disp_noc_0" / name, occ // 2)
        p = "700 0 600 {} 0 700 180 0 0 0 1 0"
        (base / "calib_cam_to_cam" / f"{i:06d}.txt").write_text(
            f"P_rect_02: {p.format(40)}\nP_rect_03: {p.format(-340 - i)}\n"
        )
    return f"kitti2015:{root}"


def _gray_folder(root):
    """A folder set with grayscale views and inf in the disparity (no nocc, no calib)."""
    for d in ("left", "right", "disparity"):
        (root / d).mkdir(parents=True)
    rng = np.random.default_rng(1)
    for i in range(2):
        cv2.imwrite(str(root / "left" / f"{i}.png"), rng.integers(0, 256, (H, W), dtype=np.uint8))
        cv2.imwrite(str(root / "right" / f"{i}.png"), rng.integers(0, 256, (H, W), dtype=np.uint8))
        disp = rng.random((H, W), dtype=np.float32) * 40
        disp[0] = np.inf
        io.write_pfm(root / "disparity" / f"{i}.pfm", disp)
    return f"folder:{root}"


def assert_same_sample(a, b):
    assert set(a) == set(b)
    for key in ("left", "right", "disparity", "valid", "nocc"):
        if key in a:
            assert a[key].dtype == b[key].dtype, key
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert a.get("calib") == b.get("calib")
    assert a["meta"] == b["meta"]


def test_record_roundtrip_is_exact(tmp_path):
    source = open_source(_gray_folder(tmp_path / "g"))
    for i in range(len(source)):
        sample = source[i]
        assert_same_sample(decode_record(encode_record(sample)), sample)
        raw = encode_record(sample, disparity_codec="raw")
        assert split_record(raw)[0]["arrays"]["disparity"]["codec"] == "raw-f4"
        assert_same_sample(decode_record(raw), sample)
    assert np.isinf(decode_record(encode_record(source[0]))["disparity"][0]).all()
    with pytest.raises(DataError, match="bad magic"):
        decode_record(b"garbage")


def test_pack_shards_and_read_back(tmp_path):
    spec = _write_kitti(tmp_path / "kitti", n=5, jpeg_views=True)
    source = open_source(spec)
    index = pack(source, tmp_path / "packed", shards=2, spec=spec)
    assert index["num_records"] == 5 and [s["num_records"] for s in index["shards"]] == [2, 3]
    assert sorted(p.name for p in (tmp_path / "packed").iterdir()) == [
        "data-00000-of-00002.array_record",
        "data-00001-of-00002.array_record",
        INDEX_FILE,
    ]
    packed = open_source(f"packed:{tmp_path / 'packed'}")
    assert isinstance(packed, PackedSource) and len(packed) == 5
    for i in range(5):
        assert_same_sample(packed[i], source[i])
    assert "nocc" in packed[0] and packed[4]["calib"]["baseline"] == pytest.approx(384 / 700)

    # The source PNG/JPEG bytes are stored as they are, not re-encoded.
    header, payload = split_record(packed.record(3))
    arrays = header["arrays"]
    assert arrays["left"]["codec"] == "png" and arrays["right"]["codec"] == "jpeg"
    right = bytes(payload[arrays["right"]["offset"] :][: arrays["right"]["length"]])
    assert right == open(source[3]["meta"]["paths"]["right"], "rb").read()

    with pytest.raises(DataError, match="already holds"):
        pack(source, tmp_path / "packed", spec=spec)


def test_pack_reencodes_gray_views_exactly(tmp_path):
    spec = _gray_folder(tmp_path / "g")
    source = open_source(spec)
    pack(source, tmp_path / "p", spec=spec, image_format="auto")
    packed = PackedSource(tmp_path / "p")
    assert split_record(packed.record(0))[0]["arrays"]["left"]["codec"] == "png"
    for i in range(len(source)):
        assert_same_sample(packed[i], source[i])


def test_pack_skip_bad(tmp_path):
    spec = _write_kitti(tmp_path / "kitti", n=4)
    (tmp_path / "kitti/training/disp_occ_0/000002_10.png").write_bytes(b"corrupt")
    source = open_source(spec)
    with pytest.raises(DataError, match=r"sample 2: .*000002_10\.png.*--skip-bad"):
        pack(source, tmp_path / "strict", spec=spec)
    index = pack(source, tmp_path / "lenient", spec=spec, skip_bad=True, shards=2)
    assert index["num_records"] == 3 and index["skipped"][0]["index"] == 2
    packed = PackedSource(tmp_path / "lenient")
    assert [packed[i]["meta"]["scene"] for i in range(3)] == ["000000_10", "000001_10", "000003_10"]


def test_pack_with_worker_processes_matches_inline(tmp_path):
    spec = _write_kitti(tmp_path / "kitti", n=3)
    pack(open_source(spec), tmp_path / "inline", spec=spec)
    pack(open_source(spec), tmp_path / "workers", spec=spec, workers=1)
    a, b = PackedSource(tmp_path / "inline"), PackedSource(tmp_path / "workers")
    assert [a.record(i) for i in range(3)] == [b.record(i) for i in range(3)]


def test_packed_source_in_grain_and_missing_shard(tmp_path):
    import grain

    spec = _write_kitti(tmp_path / "kitti", n=3)
    pack(open_source(spec), tmp_path / "p", spec=spec, shards=3)
    source = PackedSource(tmp_path / "p")
    ds = grain.MapDataset.source(source).map(lambda s: s["meta"]["scene"])
    assert list(ds) == ["000000_10", "000001_10", "000002_10"]
    clone = pickle.loads(pickle.dumps(source))  # as grain ships it to worker processes
    assert clone[2]["meta"]["scene"] == "000002_10"
    os.remove(tmp_path / "p" / "data-00001-of-00003.array_record")
    with pytest.raises(DataError, match="missing shards"):
        PackedSource(tmp_path / "p")
    with pytest.raises(DataError, match="not a packed set"):
        PackedSource(tmp_path)


def test_tfds_data_source_reads_the_packed_set(tmp_path):
    pytest.importorskip("tensorflow_datasets")
    from nbs_jax.data.tfds_packed import TfdsPackedSource, write_tfds

    spec = _write_kitti(tmp_path / "kitti", n=3, jpeg_views=True)
    source = open_source(spec)
    pack(source, tmp_path / "p", spec=spec, shards=2)
    write_tfds(tmp_path / "p", tmp_path / "tfds")
    tfds_source = open_source(f"tfds:{tmp_path / 'tfds'}")
    assert isinstance(tfds_source, TfdsPackedSource) and len(tfds_source) == 3
    for i in range(3):
        assert_same_sample(tfds_source[i], source[i])

    # A fresh process without TensorFlow and without nbs_jax reads it by name alone.
    script = (
        "import json, sys, numpy as np, tensorflow_datasets as tfds\n"
        "assert 'tensorflow' not in sys.modules\n"
        f"ds = tfds.data_source('nbs_stereo', split='train', data_dir={str(tmp_path / 'tfds')!r})\n"
        "ex = ds[2]\n"
        "print(json.dumps({'n': len(ds), 'left': ex['left'].tolist(),"
        " 'disp': ex['disparity'].tolist(), 'nocc': ex['nocc'].tolist(),"
        " 'meta': json.loads(ex['meta'])}))\n"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["n"] == 3
    np.testing.assert_array_equal(np.array(got["left"], np.uint8), source[2]["left"])
    np.testing.assert_array_equal(np.array(got["disp"], np.float32), source[2]["disparity"])
    np.testing.assert_array_equal(np.array(got["nocc"], bool), source[2]["nocc"])
    assert got["meta"]["meta"]["scene"] == "000002_10"


def test_cli_info_and_pack(tmp_path, capsys):
    pytest.importorskip("tensorflow_datasets")
    spec = _write_kitti(tmp_path / "kitti", n=2)
    assert nbs(["data", "info", "--data", spec, "--index", "1"]) == 0
    out = capsys.readouterr().out
    assert "2 samples" in out and "disparity" in out and "(8, 12) float32" in out
    out_dir = tmp_path / "packed"
    assert (
        nbs(["data", "pack", "--data", spec, "--out", str(out_dir), "--no-progress", "--tfds"]) == 0
    )
    assert "packed 2 of 2 samples" in capsys.readouterr().out
    assert len(open_source(f"packed:{out_dir}")) == 2
    assert len(open_source(f"tfds:{out_dir / 'tfds'}")) == 2
    assert nbs(["data", "pack", "--data", spec, "--out", str(out_dir), "--no-progress"]) == 2
    assert "already holds" in capsys.readouterr().err
    assert nbs(["data", "info", "--data", f"nope:{tmp_path}"]) == 2
