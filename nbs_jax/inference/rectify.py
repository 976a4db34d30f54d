"""Unrectified stereo pairs: a two-camera calibration, rectification, and depth
back in the original left camera.

NBS matches along image rows, so a pair from a calibrated but unrectified rig
is rectified first (`cv2.stereoRectify` + `cv2.initUndistortRectifyMap`, with
CALIB_ZERO_DISPARITY and a stated `alpha`), the model predicts disparity in
the rectified left view, and the result is carried back:

- rectified left frame: disparity, depth Z = f' B / d and points (Q of
  `cv2.stereoRectify`, as `cv2.reprojectImageTo3D`);
- original left camera: for each original left pixel, its ray is undistorted
  and rotated into the rectified frame (`cv2.undistortPoints` with R1, P1),
  the rectified disparity is sampled there, the 3-D point is built with Q and
  rotated back with R1^T. So `depth[y, x]` and `points[y, x]` belong to pixel
  (x, y) of the image the user gave, in the unit of the calibration's T.

Calibration files (`read_stereo_calibration`; one file, or two merged):

- OpenCV YAML (FileStorage or plain YAML) / XML / JSON with K1, D1, K2, D2, R,
  T (also M1/M2 as OpenCV's stereo_calib sample writes, cameraMatrix1/2 and
  distCoeffs1/2 as `cv2.stereoCalibrate` names them), an optional image size
  (`image_size`/`imageSize` [w, h], or `image_width` + `image_height`, or
  `width` + `height`) and `distortion_model`. Its two files (intrinsics.yml
  with M1 D1 M2 D2, extrinsics.yml with R T ...) can be given together.
- ROS `camera_info`: the YAML of camera_calibration_parsers (`camera_matrix`,
  `distortion_coefficients`, `rectification_matrix`, `projection_matrix`,
  `image_width`, `image_height`, `distortion_model`) or a message dump (K, D,
  R, P, width, height; ROS 2's lower-case k, d, r, p), as two files (left
  first) or one file with `left` and `right` sections. The rig's R and T are
  derived from the stereo calibration's R_i (camera -> rectified) and P_i =
  K' [I | t_i]: R = R2^T R1, T = R2^T (t2 - t1) with t_i = K'^-1 P_i[:, 3].
- Kalibr camchain YAML (`cam0`/`cam1` with `intrinsics` [fu fv pu pv],
  `distortion_coeffs`, `distortion_model`, `resolution`, and cam1's
  `T_cn_cnm1`).

R and T map left-camera points to the right camera (X2 = R X1 + T, OpenCV's
convention), so a right camera to the right has T_x < 0. R may be a 3x3
matrix or a Rodrigues vector. Distortion: OpenCV's model (4, 5, 8, 12 or 14
coefficients; ROS plumb_bob / rational_polynomial, Kalibr radtan) or the
fisheye model (`distortion_model: fisheye`/`equidistant`, 4 coefficients,
`cv2.fisheye`, where `alpha` is its `balance`). A calibration made at another
image size of the same aspect ratio is scaled to the images' size.
"""

from __future__ import annotations

import dataclasses
import json
import re
from collections import deque
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import yaml  # PyYAML, a dependency of ml_collections

from nbs_jax.errors import InputError

if TYPE_CHECKING:
    from nbs_jax.inference.predictor import ImageLike, Prediction, Predictor

PathLike = str | Path

MODELS = ("pinhole", "fisheye")
# distortion_model names of OpenCV, ROS and Kalibr -> our two models.
_MODEL_NAMES = {
    "pinhole": "pinhole",
    "opencv": "pinhole",
    "plumb_bob": "pinhole",
    "rational_polynomial": "pinhole",
    "radtan": "pinhole",
    "radial-tangential": "pinhole",
    "fisheye": "fisheye",
    "equidistant": "fisheye",
    "kannala_brandt": "fisheye",
}
_PINHOLE_COEFFS = (4, 5, 8, 12, 14)  # what cv2.stereoRectify accepts

# Accepted names of each field, compared case-insensitively.
STEREO_FIELDS: dict[str, tuple[str, ...]] = {
    "K1": ("K1", "M1", "cameraMatrix1", "camera_matrix1", "camera_matrix_1"),
    "D1": ("D1", "distCoeffs1", "dist_coeffs1", "dist_coeffs_1", "distortion1"),
    "K2": ("K2", "M2", "cameraMatrix2", "camera_matrix2", "camera_matrix_2"),
    "D2": ("D2", "distCoeffs2", "dist_coeffs2", "dist_coeffs_2", "distortion2"),
    "R": ("R", "rotation"),
    "T": ("T", "translation"),
}
ROS_FIELDS: dict[str, tuple[str, ...]] = {
    "K": ("camera_matrix", "K"),
    "D": ("distortion_coefficients", "D"),
    "R": ("rectification_matrix", "R"),
    "P": ("projection_matrix", "P"),
}
_SIZE_PAIRS = (("image_width", "image_height"), ("width", "height"))
_SIZE_KEYS = ("image_size", "imageSize", "size", "resolution")
_MODEL_KEYS = ("distortion_model", "model")

# Sampling the rectified disparity for an original pixel: a bilinear value this
# far (px) from the nearest sample straddles a depth edge, so the nearest is used.
_EDGE_PX = 1.0
# cv2.undistortPoints iterates; OpenCV's default (5 steps) is off by ~0.01 px
# under strong distortion, this converges to ~1e-12.
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


# --------------------------------------------------------------------------- calibration


@dataclasses.dataclass(frozen=True)
class StereoCalibration:
    """A two-camera calibration: X2 = R X1 + T maps left-camera points to the right."""

    K1: np.ndarray  # (3, 3) left intrinsics
    D1: np.ndarray  # (n,) left distortion
    K2: np.ndarray
    D2: np.ndarray
    R: np.ndarray  # (3, 3)
    T: np.ndarray  # (3,), in the unit depth comes out in
    image_size: tuple[int, int] | None = None  # (width, height) it was made at
    model: str = "pinhole"  # one of MODELS
    source: str = "<dict>"

    def __post_init__(self) -> None:
        def fail(message: str) -> None:
            raise InputError(f"{self.source}: {message}")

        # Lists, (n, 1) columns, a Rodrigues R: normalised once, checked here.
        normalised = {
            "K1": _matrix(self.K1, (3, 3), "K1", self.source),
            "D1": _vector(self.D1, "D1", self.source),
            "K2": _matrix(self.K2, (3, 3), "K2", self.source),
            "D2": _vector(self.D2, "D2", self.source),
            "R": _rotation(self.R, self.source),
            "T": _matrix(self.T, (3,), "T", self.source),
        }
        if self.image_size is not None:
            normalised["image_size"] = tuple(int(v) for v in self.image_size)
        for name, value in normalised.items():
            object.__setattr__(self, name, value)
        if self.model not in MODELS:
            fail(f"distortion model must be one of {MODELS}, got {self.model!r}")
        for name in ("K1", "D1", "K2", "D2", "R", "T"):
            if not np.all(np.isfinite(getattr(self, name))):
                fail(f"{name} holds NaN or inf")
        for name in ("K1", "K2"):
            k = getattr(self, name)
            if not (k[0, 0] > 0 and k[1, 1] > 0 and np.allclose(k[2], (0, 0, 1))):
                fail(f"{name} is not a camera matrix (fx, fy > 0, last row 0 0 1): {k.tolist()}")
        for name in ("D1", "D2"):
            n = getattr(self, name).size
            allowed = (4,) if self.model == "fisheye" else _PINHOLE_COEFFS
            if n not in allowed:
                fail(f"{name} has {n} coefficients; the {self.model} model takes {allowed}")
        if not np.allclose(self.R @ self.R.T, np.eye(3), atol=1e-5) or np.linalg.det(self.R) < 0:
            fail(f"R is not a rotation matrix: {self.R.tolist()}")
        if not np.linalg.norm(self.T) > 0:
            fail("T is zero: the cameras share a centre, so there is no baseline")
        if self.image_size is not None and min(self.image_size) < 1:
            fail(f"image size must be positive, got {self.image_size}")

    @property
    def baseline(self) -> float:
        return float(np.linalg.norm(self.T))

    def at_size(self, size: tuple[int, int]) -> StereoCalibration:
        """This calibration for images of `size` (width, height): the same one, or
        one with both K scaled when it was made at another size of the same aspect
        ratio (distortion is in normalised coordinates and does not change)."""
        size = (int(size[0]), int(size[1]))
        if self.image_size is None or tuple(self.image_size) == size:
            return dataclasses.replace(self, image_size=size)
        (w0, h0), (w, h) = self.image_size, size
        sx, sy = w / w0, h / h0
        if abs(sx - sy) > 1e-3 * max(sx, sy):
            raise InputError(
                f"{self.source}: the calibration is for {w0}x{h0} images, these are {w}x{h} "
                "(another aspect ratio, so it cannot be scaled to them)"
            )

        def scale(k: np.ndarray) -> np.ndarray:
            out = k.copy()
            out[0, 0], out[0, 1], out[1, 1] = k[0, 0] * sx, k[0, 1] * sx, k[1, 1] * sy
            # Pixel centres sit at integers: x -> (x + 0.5) s - 0.5.
            out[0, 2], out[1, 2] = (k[0, 2] + 0.5) * sx - 0.5, (k[1, 2] + 0.5) * sy - 0.5
            return out

        return dataclasses.replace(self, K1=scale(self.K1), K2=scale(self.K2), image_size=size)

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly; `read_stereo_calibration` reads it back."""
        out: dict[str, Any] = {
            k: np.asarray(getattr(self, k)).tolist() for k in ("K1", "D1", "K2", "D2", "R", "T")
        }
        out["distortion_model"] = self.model
        if self.image_size is not None:
            out["image_size"] = list(self.image_size)
        return out


def _lookup(data: Mapping[str, Any], names: Sequence[str]) -> Any:
    lower = {str(k).lower(): v for k, v in data.items()}
    for name in names:
        if name.lower() in lower and lower[name.lower()] is not None:
            return lower[name.lower()]
    return None


def _matrix(value: Any, shape: tuple[int, ...], name: str, source: str) -> np.ndarray:
    """A nested list, flat list, array or {rows, cols, data} mapping -> float64 `shape`."""
    if isinstance(value, Mapping):
        value = _lookup(value, ("data",))
    try:
        array = np.asarray(value, np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(f"{source}: {name} is not numeric: {value!r}") from e
    if array.size != int(np.prod(shape)):
        raise InputError(
            f"{source}: {name} has {array.size} values, expected {'x'.join(map(str, shape))}"
        )
    return array.reshape(shape)


def _vector(value: Any, name: str, source: str) -> np.ndarray:
    if isinstance(value, Mapping):
        value = _lookup(value, ("data",))
    try:
        return np.asarray(value, np.float64).reshape(-1)
    except (TypeError, ValueError) as e:
        raise InputError(f"{source}: {name} is not numeric: {value!r}") from e


def _rotation(value: Any, source: str) -> np.ndarray:
    flat = _vector(value, "R", source)
    if flat.size == 3:  # a Rodrigues vector
        return cv2.Rodrigues(flat)[0]
    return _matrix(flat, (3, 3), "R", source)


def _image_size(data: Mapping[str, Any], source: str) -> tuple[int, int] | None:
    for wkey, hkey in _SIZE_PAIRS:
        w, h = _lookup(data, (wkey,)), _lookup(data, (hkey,))
        if w is not None and h is not None:
            size = _vector([w, h], f"{wkey}/{hkey}", source)
            return int(size[0]), int(size[1])
    value = _lookup(data, _SIZE_KEYS)
    if value is None:
        return None
    size = _vector(value, "image_size", source)
    if size.size != 2:
        raise InputError(f"{source}: image_size must be [width, height], got {value!r}")
    return int(size[0]), int(size[1])


def _model(data: Mapping[str, Any], source: str) -> str:
    name = _lookup(data, _MODEL_KEYS)
    if name is None:
        return "pinhole"
    model = _MODEL_NAMES.get(str(name).lower())
    if model is None:
        raise InputError(
            f"{source}: unsupported distortion model {name!r} (known: {', '.join(_MODEL_NAMES)})"
        )
    return model


def _missing_message(source: str, kind: str, missing: Sequence[str], fields: Mapping) -> str:
    names = "; ".join(f"{k}: {' | '.join(fields[k])}" for k in missing)
    return f"{source}: {kind} calibration lacks {', '.join(missing)} (accepted names: {names})"


def _from_opencv(data: Mapping[str, Any], source: str) -> StereoCalibration:
    values = {field: _lookup(data, names) for field, names in STEREO_FIELDS.items()}
    missing = [field for field, value in values.items() if value is None]
    if missing:
        raise InputError(_missing_message(source, "the stereo", missing, STEREO_FIELDS))
    return StereoCalibration(
        **values,
        image_size=_image_size(data, source),
        model=_model(data, source),
        source=source,
    )


def _is_ros(data: Mapping[str, Any]) -> bool:
    return _lookup(data, ("camera_matrix", "projection_matrix", "P")) is not None and (
        _lookup(data, STEREO_FIELDS["K1"]) is None
    )


def _ros_camera(data: Mapping[str, Any], source: str) -> dict[str, Any]:
    values = {field: _lookup(data, names) for field, names in ROS_FIELDS.items()}
    missing = [field for field, value in values.items() if value is None]
    if missing:
        raise InputError(_missing_message(source, "a ROS camera_info", missing, ROS_FIELDS))
    return {
        "K": _matrix(values["K"], (3, 3), "K", source),
        "D": _vector(values["D"], "D", source),
        "R": _matrix(values["R"], (3, 3), "R", source),
        "P": _matrix(values["P"], (3, 4), "P", source),
        "size": _image_size(data, source),
        "model": _model(data, source),
    }


def _from_ros(left: Mapping[str, Any], right: Mapping[str, Any], source: str) -> StereoCalibration:
    cams = [_ros_camera(left, f"{source} (left)"), _ros_camera(right, f"{source} (right)")]
    if any(abs(np.linalg.det(c["P"][:, :3])) < 1e-12 for c in cams):
        raise InputError(f"{source}: a camera_info has an all-zero P (an uncalibrated camera)")
    t1, t2 = (np.linalg.solve(c["P"][:, :3], c["P"][:, 3]) for c in cams)
    if not np.linalg.norm(t2 - t1) > 0:
        raise InputError(
            f"{source}: the two camera_info have the same P translation (P[0, 3] = 0 in "
            "both), so they are not one stereo calibration's left and right (the right "
            "P has Tx = -fx * baseline); give R and T in an OpenCV YAML/JSON instead"
        )
    r1, r2 = cams[0]["R"], cams[1]["R"]
    sizes = {c["size"] for c in cams if c["size"] is not None}
    if len(sizes) > 1:
        raise InputError(f"{source}: the two camera_info are for different image sizes {sizes}")
    if cams[0]["model"] != cams[1]["model"]:
        raise InputError(f"{source}: the cameras use different distortion models")
    return StereoCalibration(
        K1=cams[0]["K"],
        D1=cams[0]["D"],
        K2=cams[1]["K"],
        D2=cams[1]["D"],
        R=r2.T @ r1,
        T=r2.T @ (t2 - t1),
        image_size=sizes.pop() if sizes else None,
        model=cams[0]["model"],
        source=source,
    )


def _from_kalibr(data: Mapping[str, Any], source: str) -> StereoCalibration:
    cams = []
    for name in ("cam0", "cam1"):
        cam = data[name]
        fu, fv, pu, pv = _matrix(_lookup(cam, ("intrinsics",)), (4,), f"{name}.intrinsics", source)
        coeffs = _lookup(cam, ("distortion_coeffs",))
        cams.append(
            {
                "K": np.array([[fu, 0, pu], [0, fv, pv], [0, 0, 1]]),
                "D": _vector(coeffs if coeffs is not None else [0, 0, 0, 0], "D", source),
                "size": _image_size(cam, source),
                "model": _model(cam, source),
            }
        )
    extrinsics = _lookup(data["cam1"], ("T_cn_cnm1",))
    if extrinsics is None:
        raise InputError(f"{source}: a Kalibr camchain needs cam1.T_cn_cnm1 (cam0 -> cam1)")
    pose = _matrix(extrinsics, (4, 4), "cam1.T_cn_cnm1", source)
    return StereoCalibration(
        K1=cams[0]["K"],
        D1=cams[0]["D"],
        K2=cams[1]["K"],
        D2=cams[1]["D"],
        R=pose[:3, :3],
        T=pose[:3, 3],
        image_size=cams[0]["size"],
        model=cams[0]["model"],
        source=source,
    )


def stereo_calibration_from_dict(
    data: Mapping[str, Any], source: str = "<dict>"
) -> StereoCalibration:
    """Any accepted layout (see the module docstring) given as a mapping."""
    if not isinstance(data, Mapping):
        raise InputError(f"{source}: a calibration must be a mapping, got {type(data).__name__}")
    left, right = _lookup(data, ("left",)), _lookup(data, ("right",))
    if isinstance(left, Mapping) and isinstance(right, Mapping):
        return _from_ros(left, right, source)
    if isinstance(data.get("cam0"), Mapping) and isinstance(data.get("cam1"), Mapping):
        return _from_kalibr(data, source)
    if _is_ros(data):
        raise InputError(
            f"{source}: this is one camera's camera_info; give the left and the right "
            "one (two files, left first, or one file with 'left' and 'right')"
        )
    return _from_opencv(data, source)


class _YamlLoader(yaml.SafeLoader):
    """SafeLoader that reads OpenCV's `!!opencv-matrix` / `!!opencv-nd-matrix`
    nodes as plain mappings (their `data` is what `_matrix` reads)."""


for _tag in ("opencv-matrix", "opencv-nd-matrix"):
    _YamlLoader.add_constructor(
        f"tag:yaml.org,2002:{_tag}", lambda loader, node: loader.construct_mapping(node, True)
    )
# OpenCV writes "%YAML:1.0" (4.x) or "%YAML 1.2" (5.x); PyYAML knows neither.
_YAML_DIRECTIVE = re.compile(r"\A\s*%YAML[: ]?\s*\d+\.\d+[^\n]*\n")


def _storage_value(node: Any) -> Any:
    if node.isMap():
        keys = node.keys()
        if "dt" in keys:  # an opencv-matrix
            return node.mat()
        return {k: _storage_value(node.getNode(k)) for k in keys}
    if node.isSeq():
        return [_storage_value(node.at(i)) for i in range(node.size())]
    if node.isInt() or node.isReal():
        return node.real()
    if node.isString():
        return node.string()
    return None


def _read_mapping(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise InputError(f"stereo calibration file not found: {path}")
    suffix = path.suffix.lower()
    try:
        if suffix == ".xml":
            storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
            try:
                root = storage.root()
                data = {k: _storage_value(root.getNode(k)) for k in root.keys()}
            finally:
                storage.release()
        elif suffix == ".json":
            data = json.loads(path.read_text())
        else:  # YAML: OpenCV's, ROS' and Kalibr's
            data = yaml.load(_YAML_DIRECTIVE.sub("", path.read_text(), count=1), _YamlLoader)
    except (OSError, UnicodeDecodeError, ValueError, yaml.YAMLError, cv2.error, SystemError) as e:
        raise InputError(f"cannot read stereo calibration {path}: {e}") from e
    if not isinstance(data, dict):
        raise InputError(f"{path}: a stereo calibration must be a mapping of named fields")
    return data


def read_stereo_calibration(*paths: PathLike) -> StereoCalibration:
    """One calibration file, or two: a ROS camera_info pair (left, then right)
    or two files whose fields together make one calibration (OpenCV's
    intrinsics.yml + extrinsics.yml)."""
    if not 1 <= len(paths) <= 2:
        raise InputError(f"give one or two stereo calibration files, got {len(paths)}")
    mappings = [_read_mapping(Path(p)) for p in paths]
    source = " + ".join(str(p) for p in paths)
    if len(mappings) == 2 and all(_is_ros(m) for m in mappings):
        return _from_ros(mappings[0], mappings[1], source)
    merged: dict[str, Any] = {}
    for m in mappings:
        merged.update(m)
    return stereo_calibration_from_dict(merged, source)


CalibrationLike = StereoCalibration | PathLike | Sequence[PathLike] | Mapping[str, Any]


def as_stereo_calibration(calibration: CalibrationLike) -> StereoCalibration:
    """A StereoCalibration, a mapping, or one or two file paths -> StereoCalibration."""
    if isinstance(calibration, StereoCalibration):
        return calibration
    if isinstance(calibration, Mapping):
        return stereo_calibration_from_dict(calibration)
    if isinstance(calibration, (str, Path)):
        return read_stereo_calibration(calibration)
    if isinstance(calibration, (list, tuple)):
        return read_stereo_calibration(*calibration)
    raise InputError(f"unusable stereo calibration {calibration!r}")


# --------------------------------------------------------------------------- rectification


class StereoRig:
    """The rectification of one calibrated rig at one image size.

    Attributes (OpenCV's `stereoRectify` outputs): R1, R2 (camera -> rectified
    rotations), P1, P2 (rectified 3x4 projections), Q (disparity -> points).
    The rectified views have the input's size.
    """

    def __init__(
        self,
        calibration: StereoCalibration,
        image_size: tuple[int, int] | None = None,
        alpha: float = 0.0,
    ):
        """`image_size` (width, height) of the images; default the calibration's.
        `alpha` in [0, 1]: 0 crops the rectified views to valid pixels only (the
        default: the model sees no black borders), 1 keeps every source pixel."""
        if not 0.0 <= alpha <= 1.0:
            raise InputError(f"rectification alpha must be in [0, 1], got {alpha}")
        size = image_size or calibration.image_size
        if size is None:
            raise InputError(f"{calibration.source}: no image size in the calibration or given")
        self.calibration = calib = calibration.at_size(size)
        self.size = (int(size[0]), int(size[1]))  # (width, height)
        self.alpha = float(alpha)
        t = calib.T.reshape(3, 1)
        if calib.model == "fisheye":
            self.R1, self.R2, self.P1, self.P2, self.Q = cv2.fisheye.stereoRectify(
                calib.K1, calib.D1, calib.K2, calib.D2, self.size, calib.R, t,
                flags=cv2.CALIB_ZERO_DISPARITY, balance=self.alpha,
            )  # fmt: skip
        else:
            self.R1, self.R2, self.P1, self.P2, self.Q, _, _ = cv2.stereoRectify(
                calib.K1, calib.D1, calib.K2, calib.D2, self.size, calib.R, t,
                flags=cv2.CALIB_ZERO_DISPARITY, alpha=self.alpha,
            )  # fmt: skip
        tx, ty = self.P2[0, 3], self.P2[1, 3]
        if abs(ty) > abs(tx):
            raise InputError(
                f"{calib.source}: the cameras are stacked vertically (|T_y| > |T_x|); NBS "
                "matches along rows, so rotate both images (and the calibration) by 90 degrees"
            )
        if tx > 0:
            raise InputError(
                f"{calib.source}: the second camera is left of the first (T_x > 0 in the "
                "rectified frame); give the left camera first"
            )
        self._maps = [self._map(k, d, r, p) for k, d, r, p in self._cameras()]
        self._to_rectified: np.ndarray | None = None

    def _cameras(self):
        c = self.calibration
        return ((c.K1, c.D1, self.R1, self.P1), (c.K2, c.D2, self.R2, self.P2))

    def _map(self, k, d, r, p) -> tuple[np.ndarray, np.ndarray]:
        init = cv2.fisheye if self.calibration.model == "fisheye" else cv2
        return init.initUndistortRectifyMap(k, d, r, p, self.size, cv2.CV_32FC1)

    @property
    def rectified_calib(self) -> dict[str, float]:
        """The rectified pair as the predictor's calib dict (baseline in T's unit)."""
        p1, p2 = self.P1, self.P2
        return {
            "fx": float(p1[0, 0]),
            "fy": float(p1[1, 1]),
            "cx": float(p1[0, 2]),
            "cy": float(p1[1, 2]),
            "baseline": float(-p2[0, 3] / p2[0, 0]),
            "doffs": float(p2[0, 2] - p1[0, 2]),  # 0 with CALIB_ZERO_DISPARITY
        }

    def rectify(
        self, left: np.ndarray, right: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Original views (H, W[, C]) -> rectified views, bilinear, black outside."""
        out = []
        for name, image, (map_x, map_y) in zip(
            ("left", "right"), (left, right), self._maps, strict=True
        ):
            if image is None:
                out.append(None)
                continue
            image = np.asarray(image)
            if (image.shape[1], image.shape[0]) != self.size:
                raise InputError(
                    f"{name} image is {image.shape[1]}x{image.shape[0]}, the rig is "
                    f"rectified for {self.size[0]}x{self.size[1]}"
                )
            out.append(cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, cv2.BORDER_CONSTANT, 0))
        return out[0], out[1]

    def original_to_rectified(self) -> np.ndarray:
        """(H, W, 2) float64: where each original left pixel's ray meets the
        rectified left view (cached; computed once per rig)."""
        if self._to_rectified is None:
            w, h = self.size
            ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
            pixels = np.stack([xs, ys], -1).reshape(-1, 1, 2)
            c = self.calibration
            if c.model == "fisheye":
                undistort = cv2.fisheye.undistortPoints(
                    pixels, c.K1, c.D1, R=self.R1, P=self.P1, criteria=_UNDISTORT_CRITERIA
                )
            else:
                undistort = cv2.undistortPoints(
                    pixels, c.K1, c.D1, R=self.R1, P=self.P1, criteria=_UNDISTORT_CRITERIA
                )
            self._to_rectified = undistort.reshape(h, w, 2)
        return self._to_rectified

    def rectified_points(self, disparity: np.ndarray) -> np.ndarray:
        """(H, W) rectified disparity -> (H, W, 3) points in the rectified left frame."""
        from nbs_jax.inference.geometry import reproject_to_3d

        return reproject_to_3d(disparity, self.Q)

    def to_original(
        self, disparity: np.ndarray, valid: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rectified-left disparity -> (depth, points, valid) in the original left camera.

        depth (H, W) float32 is inf and points (H, W, 3) float32 NaN where no
        valid disparity reaches the pixel (outside the rectified view, or an
        invalid or non-positive-depth prediction). The disparity is sampled
        bilinearly where its 2x2 support is valid and smooth, else at the
        nearest sample, so depth edges get no flying points between surfaces.
        """
        disparity = np.asarray(disparity, np.float32)
        w, h = self.size
        if disparity.shape != (h, w):
            raise InputError(f"disparity is {disparity.shape}, the rig's views are {(h, w)}")
        ok = np.isfinite(disparity) if valid is None else np.asarray(valid) & np.isfinite(disparity)
        coords = self.original_to_rectified()
        map_x, map_y = coords[..., 0], coords[..., 1]
        sampled, reached = _sample_disparity(disparity, ok, map_x, map_y)

        homogeneous = (
            np.stack([map_x, map_y, sampled, np.ones_like(sampled)], axis=-1).astype(np.float64)
            @ self.Q.T
        )
        with np.errstate(divide="ignore", invalid="ignore"):
            rectified = homogeneous[..., :3] / homogeneous[..., 3:]
            points = rectified @ self.R1  # row vectors: R1^T p, rectified -> original camera
        keep = reached & np.all(np.isfinite(points), axis=-1) & (points[..., 2] > 0)
        depth = np.where(keep, points[..., 2], np.inf).astype(np.float32)
        points = np.where(keep[..., None], points, np.nan).astype(np.float32)
        return depth, points, keep

    def to_dict(self) -> dict[str, Any]:
        """The rectification, for a JSON next to the outputs."""
        return {
            "alpha": self.alpha,
            "image_size": list(self.size),
            "flags": "CALIB_ZERO_DISPARITY",
            **{k: getattr(self, k).tolist() for k in ("R1", "R2", "P1", "P2", "Q")},
            "calibration": self.calibration.to_dict(),
        }


def _sample_disparity(
    disparity: np.ndarray, ok: np.ndarray, x: np.ndarray, y: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Disparity at subpixel (x, y), and where it has a value.

    Bilinear where the 2x2 support is valid and within _EDGE_PX of the nearest
    sample (exact on the planes a disparity map is made of), else the nearest
    valid sample, so a depth edge gives no point between its two surfaces. In
    float64: cv2.remap rounds bilinear weights to 1/32 px, which costs ~1e-3 of
    relative depth on slanted surfaces.
    """
    h, w = disparity.shape
    d = np.where(ok, disparity, 0).astype(np.float64)
    # Within half a pixel of the view, the border sample extends outwards.
    inside = (x > -0.5) & (x < w - 0.5) & (y > -0.5) & (y < h - 0.5)
    x, y = np.clip(x, 0, w - 1), np.clip(y, 0, h - 1)
    x0 = np.minimum(np.floor(x).astype(np.int64), w - 1)
    y0 = np.minimum(np.floor(y).astype(np.int64), h - 1)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    linear = (d[y0, x0] * (1 - fx) * (1 - fy) + d[y0, x1] * fx * (1 - fy)
              + d[y1, x0] * (1 - fx) * fy + d[y1, x1] * fx * fy)  # fmt: skip
    support = inside & ok[y0, x0] & ok[y0, x1] & ok[y1, x0] & ok[y1, x1]
    xn, yn = np.round(x).astype(np.int64), np.round(y).astype(np.int64)
    nearest = d[yn, xn]
    near_ok = inside & ok[yn, xn]
    smooth = support & (np.abs(linear - nearest) <= _EDGE_PX)
    return np.where(smooth, linear, nearest), smooth | near_ok


# --------------------------------------------------------------------------- prediction


@dataclasses.dataclass
class RigPrediction:
    """One unrectified pair's result."""

    rectified: Prediction  # disparity, valid, colored, depth: rectified left frame
    left_rectified: np.ndarray  # (H, W, 3) float32 in [0, 1]: what the model saw
    right_rectified: np.ndarray | None
    depth: np.ndarray  # (H, W) float32, original left camera, inf where invalid
    points: np.ndarray  # (H, W, 3) float32, original left camera frame, NaN where invalid
    valid: np.ndarray  # (H, W) bool, original left pixels with a depth
    rig: StereoRig

    @property
    def disparity(self) -> np.ndarray:
        """Disparity in the rectified left view (disparity needs rectified views)."""
        return self.rectified.disparity


def iter_unrectified(
    predictor: Predictor,
    pairs: Iterable[tuple[ImageLike, ImageLike | None]],
    calibration: CalibrationLike,
    *,
    alpha: float = 0.0,
    mono: bool = False,
) -> Iterator[RigPrediction]:
    """(left, right) pairs of an unrectified rig -> `RigPrediction`s in order,
    batched by the predictor. `calibration`: a StereoCalibration, a mapping, or
    one or two files. One rig is built per image size."""
    from nbs_jax.inference.predictor import load_image

    calibration = as_stereo_calibration(calibration)
    rigs: dict[tuple[int, int], StereoRig] = {}
    pending: deque[tuple[StereoRig, np.ndarray, np.ndarray | None]] = deque()

    def rectified() -> Iterator[tuple[np.ndarray, np.ndarray | None, dict[str, float]]]:
        for i, (left, right) in enumerate(pairs):
            left, left_name = load_image(left, f"left image #{i}")
            if mono:
                right = None
            else:
                if right is None:
                    raise InputError(f"{left_name}: no right image given (pass mono=True)")
                right, right_name = load_image(right, f"right image #{i}")
                if right.shape != left.shape:
                    raise InputError(
                        f"left and right images differ in size: {left_name} is "
                        f"{left.shape[1]}x{left.shape[0]}, {right_name} is "
                        f"{right.shape[1]}x{right.shape[0]}"
                    )
            size = (left.shape[1], left.shape[0])
            if size not in rigs:
                rigs[size] = StereoRig(calibration, size, alpha)
            rig = rigs[size]
            left_r, right_r = rig.rectify(left, right)
            pending.append((rig, left_r, right_r))
            yield left_r, right_r, rig.rectified_calib

    for prediction in predictor.iter_predictions(rectified(), mono=mono):
        rig, left_r, right_r = pending.popleft()
        depth, points, valid = rig.to_original(prediction.disparity, prediction.valid)
        yield RigPrediction(prediction, left_r, right_r, depth, points, valid, rig)


def predict_unrectified(
    predictor: Predictor,
    left: ImageLike,
    right: ImageLike | None,
    calibration: CalibrationLike,
    *,
    alpha: float = 0.0,
    mono: bool = False,
) -> RigPrediction:
    """One unrectified pair (arrays or paths) -> its `RigPrediction`."""
    return next(iter_unrectified(predictor, [(left, right)], calibration, alpha=alpha, mono=mono))
