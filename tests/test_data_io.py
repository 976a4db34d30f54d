"""File formats: PFM byte order and row order, images, 16-bit PNG, EXR, calibration."""

import json

import cv2
import numpy as np
import pytest

from nbs_jax.data import io
from nbs_jax.errors import DataError


def _raw_pfm(path, values, little_endian: bool, kind=b"Pf"):
    """Writes a PFM by hand, bottom row first, so the reader is checked against the spec."""
    h, w = values.shape[:2]
    dtype = "<f4" if little_endian else ">f4"
    scale = b"-1.0" if little_endian else b"1.0"
    body = np.ascontiguousarray(values[::-1]).astype(dtype).tobytes()
    path.write_bytes(kind + b"\n" + f"{w} {h}\n".encode() + scale + b"\n" + body)


@pytest.mark.parametrize("little_endian", [True, False])
def test_read_pfm_rows_bottom_up_and_endianness(tmp_path, little_endian):
    values = np.arange(12, dtype=np.float32).reshape(3, 4) * 1.5
    values[0, 0] = np.inf
    _raw_pfm(tmp_path / "d.pfm", values, little_endian)
    out = io.read_pfm(tmp_path / "d.pfm")
    assert out.dtype == np.float32 and out.shape == (3, 4)
    np.testing.assert_array_equal(out, values)  # top row first, inf kept


def test_read_pfm_color_and_roundtrip(tmp_path):
    color = np.random.default_rng(0).random((2, 3, 3), dtype=np.float32)
    _raw_pfm(tmp_path / "c.pfm", color, little_endian=True, kind=b"PF")
    np.testing.assert_array_equal(io.read_pfm(tmp_path / "c.pfm"), color)
    gray = np.random.default_rng(1).random((5, 7), dtype=np.float32)
    io.write_pfm(tmp_path / "g.pfm", gray)
    assert (tmp_path / "g.pfm").read_bytes().startswith(b"Pf\n7 5\n-1.0\n")
    np.testing.assert_array_equal(io.read_pfm(tmp_path / "g.pfm"), gray)


def test_read_pfm_rejects_truncated_and_foreign_files(tmp_path):
    io.write_pfm(tmp_path / "d.pfm", np.ones((4, 4), np.float32))
    data = (tmp_path / "d.pfm").read_bytes()
    (tmp_path / "cut.pfm").write_bytes(data[:-5])
    with pytest.raises(DataError, match="cut.pfm"):
        io.read_pfm(tmp_path / "cut.pfm")
    (tmp_path / "x.pfm").write_bytes(b"P6\n4 4\n255\n")
    with pytest.raises(DataError, match="not a PFM"):
        io.read_pfm(tmp_path / "x.pfm")


def test_read_image_converts_to_rgb8(tmp_path):
    bgr = np.zeros((4, 6, 3), np.uint8)
    bgr[..., 0] = 200  # blue in OpenCV order
    cv2.imwrite(str(tmp_path / "c.png"), bgr)
    rgb = io.read_image(tmp_path / "c.png")
    assert rgb.shape == (4, 6, 3) and rgb.dtype == np.uint8
    assert (rgb[..., 2] == 200).all() and (rgb[..., 0] == 0).all()

    gray = np.arange(24, dtype=np.uint8).reshape(4, 6)
    cv2.imwrite(str(tmp_path / "g.png"), gray)
    np.testing.assert_array_equal(
        io.read_image(tmp_path / "g.png"), np.repeat(gray[..., None], 3, 2)
    )

    bgra = np.concatenate([bgr, np.full((4, 6, 1), 7, np.uint8)], axis=2)
    cv2.imwrite(str(tmp_path / "a.png"), bgra)
    np.testing.assert_array_equal(io.read_image(tmp_path / "a.png"), rgb)

    sixteen = np.full((4, 6), 0x1234, np.uint16)
    cv2.imwrite(str(tmp_path / "s.png"), sixteen)
    assert (io.read_image(tmp_path / "s.png") == 0x12).all()


def test_read_image_names_unreadable_file(tmp_path):
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    with pytest.raises(DataError, match="bad.png"):
        io.read_image(tmp_path / "bad.png")
    with pytest.raises(DataError, match="missing.png"):
        io.read_image(tmp_path / "missing.png")


def test_encode_decode_image_roundtrip():
    image = np.random.default_rng(0).integers(0, 256, (5, 9, 3), dtype=np.uint8)
    np.testing.assert_array_equal(io.decode_image(io.encode_image(image, "png")), image)
    smooth = np.broadcast_to(np.array([10, 120, 240], np.uint8), (16, 16, 3)).copy()
    jpeg = io.decode_image(io.encode_image(smooth, "jpeg", jpeg_quality=95))
    assert jpeg.shape == smooth.shape and np.abs(jpeg.astype(int) - smooth).max() <= 4


def test_png16_roundtrip_and_8bit_rejected(tmp_path):
    values = np.array([[0, 1, 256], [65535, 1000, 7]], np.uint16)
    io.write_png16(tmp_path / "d.png", values)
    np.testing.assert_array_equal(io.read_png16(tmp_path / "d.png"), values)
    cv2.imwrite(str(tmp_path / "e.png"), values.astype(np.uint8))
    with pytest.raises(DataError, match="16-bit"):
        io.read_png16(tmp_path / "e.png")


def test_pfm_keeps_negative_disparities(tmp_path):
    values = np.array([[-12.5, -0.25, 0.0], [3.75, np.inf, -1e-3]], np.float32)
    io.write_pfm(tmp_path / "d.pfm", values)
    np.testing.assert_array_equal(io.read_pfm(tmp_path / "d.pfm"), values)


def test_disp16_is_kitti_format_and_offset_encodes_negatives(tmp_path):
    d = np.array([[0.0, 1 / 1024, 3.5, 300.0], [-2.0, 10.0, np.nan, 7.25]], np.float32)
    valid = np.array([[True, True, True, True], [False, True, True, True]])
    # Offset 0 is KITTI's code: round(d * 256), 0 = invalid; valid values round
    # to at least 1 and saturate at 65535 (300 px).
    code = io.encode_disp16(d, valid)
    np.testing.assert_array_equal(code, [[1, 1, 896, 65535], [0, 2560, 0, 1856]])
    with pytest.raises(DataError, match=r"-2.000 px is below -offset.*at least 2 px.*PFM"):
        io.encode_disp16(d, np.isfinite(d), name="x.png")
    io.write_disp16(tmp_path / "d.png", d, np.isfinite(d), offset=2.5)
    decoded, ok = io.read_disp16(tmp_path / "d.png", offset=2.5)
    np.testing.assert_array_equal(ok, np.isfinite(d))
    stored = ok & (d < 200)
    np.testing.assert_allclose(decoded[stored], d[stored], atol=1 / 512)
    assert decoded[0, 3] == pytest.approx(65535 / 256 - 2.5)  # saturated


def test_exr_roundtrip(tmp_path):
    values = np.random.default_rng(0).random((3, 5), dtype=np.float32) * 100
    io.write_exr(tmp_path / "d.exr", values)
    np.testing.assert_array_equal(io.read_exr(tmp_path / "d.exr"), values)
    np.testing.assert_array_equal(io.read_disparity(tmp_path / "d.exr"), values)
    (tmp_path / "bad.exr").write_bytes(b"nope")
    with pytest.raises(DataError, match="bad.exr"):
        io.read_exr(tmp_path / "bad.exr")


def test_read_disparity_dispatch(tmp_path):
    values = np.array([[1.5, 0.0], [2.25, 3.0]], np.float32)
    np.save(tmp_path / "d.npy", values)
    np.testing.assert_array_equal(io.read_disparity(tmp_path / "d.npy"), values)
    io.write_png16(tmp_path / "d.png", (values * 4).astype(np.uint16))
    np.testing.assert_array_equal(io.read_disparity(tmp_path / "d.png", png_scale=4), values)
    with pytest.raises(DataError, match="declared scale"):
        io.read_disparity(tmp_path / "d.png")


MIDDLEBURY_CALIB = """cam0=[3997.684 0 1176.728; 0 3997.684 1011.728; 0 0 1]
cam1=[3997.684 0 1307.839; 0 3997.684 1011.728; 0 0 1]
doffs=131.111
baseline=193.001
width=2964
height=1988
ndisp=280
isint=0
vmin=31
vmax=257
"""


def test_read_calib_middlebury(tmp_path):
    (tmp_path / "calib.txt").write_text(MIDDLEBURY_CALIB)
    calib = io.read_calib(tmp_path / "calib.txt")
    assert calib == pytest.approx(
        dict(fx=3997.684, fy=3997.684, cx=1176.728, cy=1011.728, baseline=0.193001, doffs=131.111)
    )
    raw = io.parse_calib_txt(MIDDLEBURY_CALIB)
    assert raw["ndisp"] == 280 and raw["cam1"].shape == (3, 3)


def test_read_calib_eth3d_without_doffs_uses_cam1(tmp_path):
    text = "cam0=[541.764 0 553.869; 0 541.764 232.396; 0 0 1]\n"
    text += "cam1=[541.764 0 553.869; 0 541.764 232.396; 0 0 1]\nbaseline=59.8332\n"
    (tmp_path / "calib.txt").write_text(text)
    calib = io.read_calib(tmp_path / "calib.txt")
    assert calib["baseline"] == pytest.approx(0.0598332) and calib["doffs"] == 0.0
    (tmp_path / "broken.txt").write_text("width=3\n")
    with pytest.raises(DataError, match="broken.txt"):
        io.read_calib(tmp_path / "broken.txt")


def test_calib_json_from_stereo_rectify(tmp_path):
    k = np.array([[1000.0, 0, 960], [0, 1000.0, 540], [0, 0, 1]])
    t = np.array([[-120.0], [0.0], [0.0]])  # 120 mm between the cameras
    r1, r2, p1, p2, q, roi1, roi2 = cv2.stereoRectify(
        k, np.zeros(5), k, np.zeros(5), (1920, 1080), np.eye(3), t
    )
    data = {"R1": r1, "R2": r2, "P1": p1, "P2": p2, "Q": q, "roi1": roi1, "roi2": roi2}
    data = {k: np.asarray(v).tolist() for k, v in data.items()}
    (tmp_path / "nobaseline.json").write_text(json.dumps(data))
    calib = io.read_calib_json(tmp_path / "nobaseline.json")  # from P2: -P2[0,3] / fx
    assert calib["fx"] == pytest.approx(p1[0, 0]) and calib["cx"] == pytest.approx(p1[0, 2])
    assert calib["baseline"] == pytest.approx(0.120)
    assert calib["doffs"] == pytest.approx(p2[0, 2] - p1[0, 2])
    (tmp_path / "calib.json").write_text(json.dumps({**data, "baseline": 0.0875}))
    assert io.read_calib_json(tmp_path / "calib.json")["baseline"] == pytest.approx(0.0875)
    (tmp_path / "bad.json").write_text(json.dumps({"Q": data["Q"]}))
    with pytest.raises(DataError, match="P1"):
        io.read_calib_json(tmp_path / "bad.json")
