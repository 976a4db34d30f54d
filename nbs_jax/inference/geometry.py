"""Disparity -> depth and coloured point clouds for a rectified stereo pair.

For a rectified pair with focal length f (pixels), baseline B and principal
point offset doffs = cx_right - cx_left,

    Z = f * B / (d + doffs),   X = (x - cx) * Z / f,   Y = (y - cy) * Z / f.

The point cloud goes through OpenCV's reprojection matrix Q (what
`cv2.stereoRectify` returns): [X Y Z W]^T = Q [x y d 1]^T, point = (X, Y, Z) / W,
so that a Q from rectification gives exactly `cv2.reprojectImageTo3D`.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import plyfile

from nbs_jax.errors import InputError
from nbs_jax.eval.metrics import disparity_to_depth

__all__ = [
    "disparity_to_depth",
    "point_cloud",
    "q_from_calib",
    "q_matrix",
    "read_ply",
    "reproject_to_3d",
    "write_ply",
]


def q_matrix(
    fx: float, cx: float, cy: float, baseline: float, doffs: float = 0.0, fy: float | None = None
) -> np.ndarray:
    """OpenCV's 4x4 reprojection matrix of a rectified rig with the left camera at the origin.

    `cv2.stereoRectify` writes Q[3, 2] = -1 / Tx with Tx = -baseline for a
    left/right rig, and Q[3, 3] = (cx - cx') / Tx = doffs / baseline. A non-square
    pixel (fy != fx) scales Y, which a Q built by OpenCV never has; we allow it.
    """
    if baseline <= 0 or fx <= 0:
        raise InputError(f"calibration needs fx > 0 and baseline > 0, got fx={fx} B={baseline}")
    fy = fx if fy is None else fy
    return np.array(
        [
            [1.0, 0.0, 0.0, -cx],
            [0.0, fx / fy, 0.0, -cy * fx / fy],
            [0.0, 0.0, 0.0, fx],
            [0.0, 0.0, 1.0 / baseline, doffs / baseline],
        ]
    )


def q_from_calib(calib: Mapping[str, float]) -> np.ndarray:
    """Q from the sample calib dict (fx, fy, cx, cy, baseline, doffs)."""
    missing = [k for k in ("fx", "cx", "cy", "baseline") if k not in calib]
    if missing:
        raise InputError(f"a point cloud needs {', '.join(missing)} in the calibration")
    return q_matrix(
        calib["fx"],
        calib["cx"],
        calib["cy"],
        calib["baseline"],
        calib.get("doffs", 0.0),
        calib.get("fy") or None,
    )


def reproject_to_3d(disparity: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(H, W) disparity -> (H, W, 3) points, as `cv2.reprojectImageTo3D(disparity, q)`.

    Pixels with W = 0 come out infinite, as in OpenCV; `point_cloud` drops them.
    """
    d = np.asarray(disparity, np.float64)
    q = np.asarray(q, np.float64).reshape(4, 4)
    ys, xs = np.indices(d.shape, dtype=np.float64)
    homogeneous = np.stack([xs, ys, d, np.ones_like(d)], axis=-1) @ q.T  # (H, W, 4)
    with np.errstate(divide="ignore", invalid="ignore"):
        points = homogeneous[..., :3] / homogeneous[..., 3:]
    return points.astype(np.float32)


def point_cloud(
    disparity: np.ndarray,
    q: np.ndarray,
    colors: np.ndarray | None = None,
    valid: np.ndarray | None = None,
    max_depth: float | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Back-projects valid pixels: (N, 3) float32 points and (N, 3) uint8 colours.

    Points are kept in row-major pixel order where `valid`, finite, in front of
    the camera (Z > 0) and, if given, not farther than `max_depth`.
    """
    points = reproject_to_3d(disparity, q)
    keep = np.all(np.isfinite(points), axis=-1) & (points[..., 2] > 0)
    if valid is not None:
        keep &= np.asarray(valid, bool)
    if max_depth is not None:
        keep &= points[..., 2] <= max_depth
    if colors is None:
        return points[keep], None
    colors = np.asarray(colors)
    if colors.shape[:2] != keep.shape:
        raise InputError(f"colours {colors.shape[:2]} and disparity {keep.shape} differ in size")
    return points[keep], colors[keep][:, :3].astype(np.uint8)


def write_ply(
    path: str | Path,
    points: np.ndarray,
    colors: np.ndarray | None = None,
    binary: bool = True,
) -> None:
    """Writes a point cloud as PLY (binary little-endian or ASCII), with RGB if given."""
    points = np.asarray(points, np.float32).reshape(-1, 3)
    fields = [("x", "f4"), ("y", "f4"), ("z", "f4")]
    if colors is not None:
        colors = np.asarray(colors, np.uint8).reshape(-1, 3)
        if len(colors) != len(points):
            raise InputError(f"{len(points)} points but {len(colors)} colours")
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertex = np.empty(len(points), dtype=fields)
    vertex["x"], vertex["y"], vertex["z"] = points.T
    if colors is not None:
        vertex["red"], vertex["green"], vertex["blue"] = colors.T
    element = plyfile.PlyElement.describe(vertex, "vertex")
    plyfile.PlyData([element], text=not binary, byte_order="<").write(str(path))


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Reads the vertices of a PLY file: (N, 3) float32 points and (N, 3) uint8 colours."""
    vertex = plyfile.PlyData.read(str(path))["vertex"].data
    points = np.stack([vertex[k] for k in ("x", "y", "z")], axis=-1).astype(np.float32)
    if "red" not in vertex.dtype.names:
        return points, None
    return points, np.stack([vertex[k] for k in ("red", "green", "blue")], axis=-1)
