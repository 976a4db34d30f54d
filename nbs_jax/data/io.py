"""Image, disparity and calibration file formats used by the stereo datasets.

Every reader raises `DataError` naming the file when it cannot decode it, so a
corrupt file in a million is one clear line, not a traceback from OpenCV.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from nbs_jax.data.sample import make_calib
from nbs_jax.errors import DataError

PathLike = str | Path

# Above this a "baseline" is taken to be in millimetres: no stereo rig in these
# datasets is wider than 5 m, and none is narrower than 5 mm.
_MM_BASELINE_THRESHOLD = 5.0


# --------------------------------------------------------------------------- images


def to_rgb8(image: np.ndarray, path: PathLike = "<array>") -> np.ndarray:
    """OpenCV channel order and depth -> (H, W, 3) uint8 RGB.

    Grayscale is repeated to three channels and alpha is dropped. 16-bit images
    keep their top 8 bits (a few datasets ship 16-bit PNG frames).
    """
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise DataError(f"{path}: unsupported image dtype {image.dtype}")
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    if image.ndim == 3 and image.shape[2] == 1:
        return cv2.cvtColor(image[:, :, 0], cv2.COLOR_GRAY2RGB)
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    raise DataError(f"{path}: unsupported image shape {image.shape}")


def read_image(path: PathLike) -> np.ndarray:
    """Reads a PNG/JPEG/... as (H, W, 3) uint8 RGB."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise DataError(f"cannot read image {path} (missing, truncated or not an image)")
    return to_rgb8(image, path)


def decode_image(data: bytes, name: str = "<bytes>") -> np.ndarray:
    """Decodes encoded image bytes (PNG/JPEG) to (H, W, 3) uint8 RGB."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise DataError(f"cannot decode image bytes of {name}")
    return to_rgb8(image, name)


def encode_image(image: np.ndarray, fmt: str = "png", jpeg_quality: int = 95) -> bytes:
    """(H, W, 3) uint8 RGB -> PNG or JPEG bytes."""
    bgr = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    if fmt == "png":
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    elif fmt in ("jpeg", "jpg"):
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    else:
        raise ValueError(f"unknown image format {fmt!r}; use 'png' or 'jpeg'")
    if not ok:
        raise DataError(f"OpenCV could not encode a {image.shape} image as {fmt}")
    return buf.tobytes()


def write_image(path: PathLike, image: np.ndarray) -> None:
    """Writes (H, W, 3) uint8 RGB (or (H, W) gray) to any format OpenCV knows."""
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), image):
        raise DataError(f"cannot write image {path}")


def read_png16(path: PathLike) -> np.ndarray:
    """Reads a single-channel 16-bit PNG as uint16 (KITTI-style disparity)."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise DataError(f"cannot read 16-bit PNG {path}")
    if image.dtype != np.uint16:
        raise DataError(f"{path}: expected a 16-bit PNG, got {image.dtype}")
    if image.ndim == 3:  # some tools save gray as 3 equal channels
        image = image[:, :, 0]
    return image


def write_png16(path: PathLike, values: np.ndarray) -> None:
    """Writes a (H, W) uint16 array as a 16-bit PNG."""
    if values.dtype != np.uint16 or values.ndim != 2:
        raise ValueError(f"write_png16 needs (H, W) uint16, got {values.shape} {values.dtype}")
    if not cv2.imwrite(str(path), values):
        raise DataError(f"cannot write PNG {path}")


# KITTI's disparity PNG: uint16 code = round(d * 256), 0 = no value.
DISP16_SCALE = 256.0


def encode_disp16(
    disparity: np.ndarray,
    valid: np.ndarray | None = None,
    offset: float = 0.0,
    name: str = "disparity",
) -> np.ndarray:
    """(H, W) disparity -> uint16 code round((d + offset) * 256), 0 where invalid.

    `offset` = 0 is KITTI's format, which has no room for negative values: a
    valid disparity below -offset is refused (DataError) rather than clipped,
    since a clipped value would read back as a wrong positive disparity. A
    signed map is stored with a stated `offset` >= -min(d) and read back with
    the same one (`decode_disp16`). Valid values in [0, 1/256) px are stored as
    code 1 (so they stay valid) and values above the top, 65535 / 256 - offset,
    saturate there (KITTI's convention).
    """
    d = np.asarray(disparity, np.float64)
    valid = np.isfinite(d) if valid is None else np.asarray(valid, bool) & np.isfinite(d)
    shifted = np.where(valid, d + offset, 0.0)
    if valid.any() and shifted[valid].min() < 0:
        low = float(d[valid].min())
        raise DataError(
            f"{name}: disparity {low:.3f} px is below -offset ({-offset:g}); a 16-bit PNG "
            f"stores d + offset >= 0 only: use an offset of at least {np.ceil(-low):g} px, "
            "or the PFM, which holds negative values"
        )
    code = np.clip(np.round(shifted * DISP16_SCALE), 1, 65535)
    return np.where(valid, code, 0).astype(np.uint16)


def decode_disp16(code: np.ndarray, offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """uint16 code -> (disparity code / 256 - offset as float32, valid = code > 0)."""
    code = np.asarray(code)
    disparity = code.astype(np.float32) / np.float32(DISP16_SCALE) - np.float32(offset)
    return disparity, code > 0


def write_disp16(
    path: PathLike, disparity: np.ndarray, valid: np.ndarray | None = None, offset: float = 0.0
) -> None:
    """Writes a disparity map as a 16-bit PNG with `encode_disp16`."""
    write_png16(path, encode_disp16(disparity, valid, offset, name=str(path)))


def read_disp16(path: PathLike, offset: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Reads a 16-bit disparity PNG: (disparity, valid) with `decode_disp16`."""
    return decode_disp16(read_png16(path), offset)


def read_mask(path: PathLike) -> np.ndarray:
    """Reads an 8/16-bit mask PNG as its raw (H, W) values (first channel)."""
    mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if mask is None:
        raise DataError(f"cannot read mask {path}")
    return mask[:, :, 0] if mask.ndim == 3 else mask


# --------------------------------------------------------------------------- PFM


def _read_token_line(f, path: PathLike) -> bytes:
    line = f.readline()
    while line.startswith(b"#"):  # a few writers put comments in the header
        line = f.readline()
    if not line:
        raise DataError(f"{path}: truncated PFM header")
    return line


def read_pfm(path: PathLike) -> np.ndarray:
    """Reads a PFM as float32, top row first: (H, W) for 'Pf', (H, W, 3) for 'PF'.

    PFM stores rows bottom-up and says the byte order by the sign of its scale
    line: negative means little-endian.
    """
    try:
        with open(path, "rb") as f:
            kind = _read_token_line(f, path).strip()
            if kind not in (b"PF", b"Pf"):
                raise DataError(f"{path}: not a PFM file (header {kind[:8]!r})")
            dims = _read_token_line(f, path).split()
            if len(dims) == 1:  # width and height on separate lines
                dims += _read_token_line(f, path).split()
            width, height = (int(v) for v in dims[:2])
            scale = float(_read_token_line(f, path).strip())
            channels = 3 if kind == b"PF" else 1
            count = width * height * channels
            data = np.frombuffer(f.read(count * 4), dtype="<f4" if scale < 0 else ">f4")
    except (OSError, ValueError) as e:
        raise DataError(f"cannot read PFM {path}: {e}") from e
    if data.size != count:
        raise DataError(f"{path}: PFM has {data.size} values, header says {width}x{height}")
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.ascontiguousarray(data.reshape(shape)[::-1]).astype(np.float32)


def write_pfm(path: PathLike, values: np.ndarray, scale: float = 1.0) -> None:
    """Writes (H, W) or (H, W, 3) float values as little-endian PFM."""
    values = np.asarray(values, dtype="<f4")
    if values.ndim == 2:
        kind = b"Pf"
    elif values.ndim == 3 and values.shape[2] == 3:
        kind = b"PF"
    else:
        raise ValueError(f"write_pfm needs (H, W) or (H, W, 3), got {values.shape}")
    h, w = values.shape[:2]
    with open(path, "wb") as f:
        f.write(kind + b"\n" + f"{w} {h}\n".encode() + f"{-abs(scale)}\n".encode())
        f.write(np.ascontiguousarray(values[::-1]).tobytes())


# --------------------------------------------------------------------------- other arrays


def read_npy(path: PathLike) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise DataError(f"cannot read .npy {path}: {e}") from e


def read_exr(path: PathLike) -> np.ndarray:
    """Reads an OpenEXR image as float32: (H, W) for one channel, else (H, W, C).

    OpenCV's wheels ship without EXR support, so this uses the OpenEXR bindings.
    Channels come in the file's order except that R, G, B (and Y) lead.
    """
    import OpenEXR  # only IRS needs it; a plain import cost would hit every reader

    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            channels = dict(f.channels())
    except Exception as e:  # OpenEXR raises bare RuntimeErrors for corrupt files
        raise DataError(f"cannot read EXR {path}: {e}") from e
    if not channels:
        raise DataError(f"{path}: EXR has no channels")
    order = sorted(channels, key=lambda n: ({"R": 0, "G": 1, "B": 2, "Y": 3}.get(n, 4), n))
    planes = [np.asarray(channels[n].pixels, dtype=np.float32) for n in order]
    return planes[0] if len(planes) == 1 else np.stack(planes, axis=-1)


def write_exr(path: PathLike, values: np.ndarray, channel: str = "Y") -> None:
    """Writes a (H, W) float32 array as a single-channel EXR (for tests/tools)."""
    import OpenEXR

    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {channel: np.asarray(values, dtype=np.float32)}) as f:
        f.write(str(path))


def read_hdf5_dataset(path: PathLike, key: str) -> np.ndarray:
    """Reads one dataset of an HDF5 file (Spring's .dsp5 disparities)."""
    import h5py

    try:
        with h5py.File(path, "r", locking=False) as f:
            if key not in f:
                raise DataError(f"{path}: HDF5 file has no '{key}' dataset (keys: {list(f)})")
            return np.asarray(f[key][()])
    except OSError as e:
        raise DataError(f"cannot read HDF5 {path}: {e}") from e


def read_disparity(path: PathLike, png_scale: float | None = None) -> np.ndarray:
    """Reads a disparity map by extension: .pfm, .npy, .exr, or 16-bit .png / scale.

    For PNG a `png_scale` must be given (KITTI uses 256): 16-bit PNG has no
    standard scale and guessing one silently corrupts every label.
    """
    suffix = Path(path).suffix.lower()
    if suffix == ".pfm":
        values = read_pfm(path)
    elif suffix == ".npy":
        values = read_npy(path)
    elif suffix == ".exr":
        values = read_exr(path)
    elif suffix == ".png":
        if png_scale is None:
            raise DataError(f"{path}: a 16-bit PNG disparity needs a declared scale")
        return read_png16(path).astype(np.float32) / np.float32(png_scale)
    else:
        raise DataError(f"{path}: unknown disparity format '{suffix}'")
    values = np.asarray(values, dtype=np.float32)
    if values.ndim == 3:
        values = values[:, :, 0]
    if values.ndim != 2:
        raise DataError(f"{path}: disparity must be 2-D, got shape {values.shape}")
    return values


# --------------------------------------------------------------------------- calibration


def _parse_matrix(text: str) -> np.ndarray:
    rows = [r.split() for r in text.strip().strip("[]").split(";")]
    return np.array([[float(v) for v in r] for r in rows], dtype=np.float64)


def parse_calib_txt(text: str) -> dict[str, Any]:
    """Parses Middlebury/ETH3D `calib.txt` (`key=value` lines; cam0/cam1 as
    `[fx 0 cx; 0 fy cy; 0 0 1]`). Matrices become arrays, the rest floats."""
    out: dict[str, Any] = {}
    for line in text.splitlines():
        if "=" not in line:
            continue
        key, value = (s.strip() for s in line.split("=", 1))
        out[key] = _parse_matrix(value) if value.startswith("[") else float(value)
    return out


def read_calib(path: PathLike) -> dict[str, float]:
    """Middlebury/ETH3D `calib.txt` -> the sample calib dict.

    Both datasets give the baseline in millimetres; the calib dict is in metres.
    `doffs` is cx of cam1 minus cx of cam0, as the file states it.
    """
    try:
        raw = parse_calib_txt(Path(path).read_text())
        cam0 = raw["cam0"]
        baseline_mm = raw["baseline"]
    except (OSError, KeyError, ValueError) as e:
        raise DataError(f"cannot parse calibration {path}: {e!r}") from e
    doffs = raw.get("doffs")
    if doffs is None and "cam1" in raw:
        doffs = raw["cam1"][0, 2] - cam0[0, 2]
    return make_calib(
        cam0[0, 0], cam0[1, 1], cam0[0, 2], cam0[1, 2], baseline_mm / 1000.0, doffs or 0.0
    )


def baseline_to_metres(value: float) -> float:
    """Baselines given without a unit: values above 5 are millimetres."""
    value = abs(float(value))
    return value / 1000.0 if value > _MM_BASELINE_THRESHOLD else value


def _lower_keys(d: Mapping[str, Any]) -> dict[str, Any]:
    return {str(k).lower(): v for k, v in d.items()}


def calib_from_stereo_rectify(
    data: Mapping[str, Any], path: PathLike = "<dict>"
) -> dict[str, float]:
    """The output of `cv2.stereoRectify` (R1, R2, P1, P2, Q, ...) plus a baseline
    -> the sample calib dict. This is XYZ-IBD's `calib.json`.

    P1/P2 are the rectified 3x4 projections: fx, fy, cx, cy come from P1, doffs
    is P2's cx minus P1's (zero unless CALIB_ZERO_DISPARITY was off). The
    baseline is the stored one, else -P2[0, 3] / P2[0, 0], else 1 / Q[3, 2];
    see `baseline_to_metres` for its unit.
    """
    d = _lower_keys(data)
    try:
        p1 = np.asarray(d["p1"], dtype=np.float64).reshape(3, 4)
    except (KeyError, ValueError) as e:
        raise DataError(f"{path}: calibration needs a 3x4 'P1' (cv2.stereoRectify output)") from e
    p2 = np.asarray(d["p2"], dtype=np.float64).reshape(3, 4) if "p2" in d else None
    if "baseline" in d:
        baseline = float(np.asarray(d["baseline"], dtype=np.float64).reshape(-1)[0])
    elif p2 is not None and p2[0, 0]:
        baseline = -p2[0, 3] / p2[0, 0]
    elif "q" in d:
        baseline = 1.0 / np.asarray(d["q"], dtype=np.float64).reshape(4, 4)[3, 2]
    else:
        raise DataError(f"{path}: calibration has no baseline, P2 or Q")
    doffs = (p2[0, 2] - p1[0, 2]) if p2 is not None else 0.0
    return make_calib(p1[0, 0], p1[1, 1], p1[0, 2], p1[1, 2], baseline_to_metres(baseline), doffs)


def read_calib_json(path: PathLike) -> dict[str, float]:
    """XYZ-IBD `calib.json` (cv2.stereoRectify output + baseline) -> calib dict."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DataError(f"cannot read calibration {path}: {e}") from e
    if not isinstance(data, dict):
        raise DataError(f"{path}: calibration must be a JSON object")
    return calib_from_stereo_rectify(data, path)


def read_opencv_storage(path: PathLike, keys: tuple[str, ...]) -> dict[str, np.ndarray | float]:
    """Reads named nodes of an OpenCV FileStorage XML/YAML (Booster's calib)."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    if not fs.isOpened():
        raise DataError(f"cannot open OpenCV calibration file {path}")
    try:
        out: dict[str, np.ndarray | float] = {}
        for key in keys:
            node = fs.getNode(key)
            if node.empty():
                continue
            out[key] = node.real() if node.isReal() or node.isInt() else node.mat()
        return out
    finally:
        fs.release()


_CALIB_LINE = re.compile(r"^\s*([A-Za-z_0-9]+)\s*:\s*(.*)$")


def read_kitti_calib(path: PathLike) -> dict[str, np.ndarray]:
    """KITTI calib text (`KEY: v v v ...` per line) -> arrays by key."""
    out: dict[str, np.ndarray] = {}
    try:
        for line in Path(path).read_text().splitlines():
            m = _CALIB_LINE.match(line)
            if not m:
                continue
            try:
                out[m.group(1)] = np.array([float(v) for v in m.group(2).split()])
            except ValueError:
                continue  # e.g. calib_time: 09-Jan-2012 13:57:47
    except OSError as e:
        raise DataError(f"cannot read KITTI calibration {path}: {e}") from e
    return out
