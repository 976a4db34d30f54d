"""Infinigen-rendered stereo: the Jing et al. 2024 stereo-video set (Infinigen SV,
"Match Stereo Videos via Bidirectional Alignment") and the Yan et al. 2025
procedural set (Infinigen-Stereo-150k, "What Makes Good Synthetic Training Data
for Zero-Shot Stereo Matching?").

Both use Infinigen's frame layout, `<scene>/frames/<Type>/camera_<c>/` with files
named `<Type>_<id>_<c>.<ext>` (e.g. `Image_0_0_0048_0.png`); camera 0 is the left
view. `camview/camera_<c>/camview_<id>_<c>.npz` holds `K` (3x3 intrinsics), `T`
(4x4 camera pose) and `HW`; the baseline is |T0[:3, 3] - T1[:3, 3]|.

- Infinigen SV (format from the authors' loader in the bidavideo repository,
  `InfinigenStereoVideoDataset`): `<root>/<split>/<seq>/frames/{Image,Depth,camview}/`
  with depth `Depth_<id>_0.npy` (metres; inf for sky). disp = K[0, 0] * baseline /
  depth, with the depth resized (nearest) to the image if it was rendered at
  another size and fx scaled if `HW` differs from the image.
- Infinigen-Stereo (format from the dataset README and `util_scripts.py` of
  princeton-vl/InfinigenStereo): `<root>/{indoor,flying,nature}/<seed>/frames/`
  with `Image/camera_{0,1}`, `disparity/camera_0` (float disparity in pixels,
  `.npy`), `occ_mask/camera_0` and `sky_mask/camera_0`. The masks follow
  util_scripts: occ_mask is True where the left pixel is visible in the right
  view (-> `nocc`), sky_mask is True away from the sky (-> part of `valid`).
  Masks may be `.npy` (bool) or `.png` (nonzero = True).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import cv2
import numpy as np

from nbs_jax.data import io
from nbs_jax.data.readers.base import Entry, StereoReader, depth_to_disparity
from nbs_jax.data.sample import make_calib
from nbs_jax.errors import DataError

# <type>_<id>_<cam>.<ext>, where <type> may hold underscores (occ_mask) and <id>
# is digit groups (camera rig, subcam, frame: 0_0_0048).
_NAME = re.compile(r"^(?P<type>.*?)_(?P<key>\d+(?:_\d+)*)_(?P<cam>\d+)\.[A-Za-z0-9]+$")


def frame_key(name: str) -> str:
    """'Image_0_0_0048_0.png' -> '0_0_0048' (the id shared by all types and cameras)."""
    m = _NAME.match(name)
    return m.group("key") if m else Path(name).stem


def _files_by_key(folder: Path) -> dict[str, str]:
    if not folder.is_dir():
        return {}
    return {frame_key(f.name): str(f) for f in sorted(folder.iterdir()) if f.is_file()}


def _frames_dirs(root: Path):
    """Every `.../frames` folder that has `Image/camera_0`."""
    for dirpath, dirnames, _ in os.walk(root):
        dirnames.sort()
        if Path(dirpath).name == "frames" and (Path(dirpath) / "Image" / "camera_0").is_dir():
            dirnames[:] = []  # nothing to find inside a frames folder
            yield Path(dirpath)


def read_camview(path: str) -> tuple[np.ndarray, np.ndarray, tuple[int, int] | None]:
    try:
        with np.load(path, allow_pickle=False) as z:
            hw = tuple(int(v) for v in np.asarray(z["HW"]).reshape(-1)[:2]) if "HW" in z else None
            return np.asarray(z["K"], np.float64), np.asarray(z["T"], np.float64), hw
    except (OSError, KeyError, ValueError) as e:
        raise DataError(f"cannot read Infinigen camview {path}: {e!r}") from e


def infinigen_calib(left_cam: str, right_cam: str, image_hw: tuple[int, int]) -> dict[str, float]:
    k, t0, hw = read_camview(left_cam)
    _, t1, _ = read_camview(right_cam)
    sx = sy = 1.0
    if hw is not None and hw != tuple(image_hw):
        sy, sx = image_hw[0] / hw[0], image_hw[1] / hw[1]
    baseline = float(np.linalg.norm(t0[:3, 3] - t1[:3, 3]))
    return make_calib(k[0, 0] * sx, k[1, 1] * sy, k[0, 2] * sx, k[1, 2] * sy, baseline)


def read_bool_mask(path: str) -> np.ndarray:
    if path.endswith(".npy"):
        return io.read_npy(path).astype(bool)
    return io.read_mask(path) > 0


class _Infinigen(StereoReader):
    # Roles a frame must have to be indexed; the others are optional.
    required: tuple[str, ...] = ("left", "right", "disparity")

    def _camera_files(self, frames: Path) -> dict[str, dict[str, str]]:
        """role -> {frame key -> file} for one `frames` folder."""
        raise NotImplementedError

    def _index(self):
        for frames in _frames_dirs(self.root):
            files = self._camera_files(frames)
            for key in sorted(files["left"]):
                if not all(key in f for role, f in files.items() if role in self.required):
                    continue  # an incomplete frame: the render of a view is missing
                yield Entry(
                    scene=f"{self._relative(frames.parent)}/{key}",
                    left=files["left"][key],
                    right=files["right"][key],
                    disparity=files["disparity"][key],
                    extra=tuple(
                        (role, f[key])
                        for role, f in files.items()
                        if role not in ("left", "right", "disparity") and key in f
                    ),
                )

    def _calib(self, entry: Entry, hw: tuple[int, int]) -> dict[str, float] | None:
        cams = entry.get("camview_0"), entry.get("camview_1")
        return infinigen_calib(cams[0], cams[1], hw) if all(cams) else None


class InfinigenSV(_Infinigen):
    dataset = "infinigen_sv"
    layout = "<split>/<seq>/frames/{Image/camera_0,Image/camera_1,Depth/camera_0,camview/camera_*}/"
    required = ("left", "right", "disparity", "camview_0", "camview_1")

    def _camera_files(self, frames: Path):
        return {
            "left": _files_by_key(frames / "Image" / "camera_0"),
            "right": _files_by_key(frames / "Image" / "camera_1"),
            "disparity": _files_by_key(frames / "Depth" / "camera_0"),
            "camview_0": _files_by_key(frames / "camview" / "camera_0"),
            "camview_1": _files_by_key(frames / "camview" / "camera_1"),
        }

    def _load(self, entry: Entry):
        left, right = io.read_image(entry.left), io.read_image(entry.right)
        hw = left.shape[:2]
        depth = io.read_npy(entry.disparity).astype(np.float32)
        if depth.ndim == 3:
            depth = depth[:, :, 0]
        if depth.shape != hw:
            depth = cv2.resize(depth, (hw[1], hw[0]), interpolation=cv2.INTER_NEAREST)
        calib = self._calib(entry, hw)
        disparity = depth_to_disparity(depth, calib["fx"] * calib["baseline"])
        return self._sample(entry, left, right, disparity, disparity > 0, calib=calib)


class InfinigenStereo(_Infinigen):
    dataset = "infinigen_stereo"
    layout = (
        "<indoor|flying|nature>/<seed>/frames/{Image/camera_0,Image/camera_1,disparity/camera_0}/"
    )

    def _camera_files(self, frames: Path):
        return {
            "left": _files_by_key(frames / "Image" / "camera_0"),
            "right": _files_by_key(frames / "Image" / "camera_1"),
            "disparity": _files_by_key(frames / "disparity" / "camera_0"),
            "occ_mask": _files_by_key(frames / "occ_mask" / "camera_0"),
            "sky_mask": _files_by_key(frames / "sky_mask" / "camera_0"),
            "camview_0": _files_by_key(frames / "camview" / "camera_0"),
            "camview_1": _files_by_key(frames / "camview" / "camera_1"),
        }

    def _load(self, entry: Entry):
        left, right = io.read_image(entry.left), io.read_image(entry.right)
        disparity = io.read_disparity(entry.disparity)
        valid = np.isfinite(disparity) & (disparity > 0)
        if (sky := entry.get("sky_mask")) is not None:
            valid &= read_bool_mask(sky)
        occ = entry.get("occ_mask")
        nocc = read_bool_mask(occ) if occ is not None else None
        return self._sample(
            entry,
            left,
            right,
            disparity,
            valid,
            nocc=nocc,
            calib=self._calib(entry, left.shape[:2]),
        )
