"""Depth, reprojection and PLY files against hand-computed geometry and OpenCV."""

import cv2
import numpy as np
import pytest

from nbs_jax.errors import InputError
from nbs_jax.inference import geometry

FX, CX, CY, BASELINE, DOFFS = 100.0, 20.0, 10.0, 0.5, 2.0


def test_depth_of_a_constant_disparity():
    disparity = np.full((4, 5), 8.0, np.float32)
    depth = geometry.disparity_to_depth(disparity, FX, BASELINE, DOFFS)
    np.testing.assert_allclose(depth, FX * BASELINE / (8.0 + DOFFS))


def test_q_matrix_matches_stereo_rectify():
    """Our Q equals the one cv2.stereoRectify builds for an ideal horizontal rig."""
    k = np.array([[FX, 0, CX], [0, FX, CY], [0, 0, 1]])
    _, _, p1, p2, q, _, _ = cv2.stereoRectify(
        k, np.zeros(5), k, np.zeros(5), (40, 20), np.eye(3), np.array([[-BASELINE], [0.0], [0.0]]),
        flags=cv2.CALIB_ZERO_DISPARITY, alpha=-1,
    )  # fmt: skip
    ours = geometry.q_matrix(p1[0, 0], p1[0, 2], p1[1, 2], BASELINE, p2[0, 2] - p1[0, 2])
    np.testing.assert_allclose(ours, q, atol=1e-9)


def test_plane_point_cloud_matches_hand_back_projection(tmp_path):
    """A constant disparity is a fronto-parallel plane at Z = f B / (d + doffs)."""
    h, w, d = 6, 9, 8.0
    disparity = np.full((h, w), d, np.float32)
    valid = np.ones((h, w), bool)
    valid[0, :3] = False
    colors = np.arange(h * w * 3, dtype=np.uint8).reshape(h, w, 3)
    q = geometry.q_matrix(FX, CX, CY, BASELINE, DOFFS)
    points, point_colors = geometry.point_cloud(disparity, q, colors, valid)

    z = FX * BASELINE / (d + DOFFS)
    ys, xs = np.nonzero(valid)  # row-major, as the cloud
    expected = np.stack([(xs - CX) * z / FX, (ys - CY) * z / FX, np.full(xs.shape, z)], axis=-1)
    np.testing.assert_allclose(points, expected, rtol=1e-6)
    np.testing.assert_array_equal(point_colors, colors[valid])

    for binary in (True, False):
        path = tmp_path / f"plane_{binary}.ply"
        geometry.write_ply(path, points, point_colors, binary=binary)
        read_points, read_colors = geometry.read_ply(path)
        assert len(read_points) == valid.sum() == h * w - 3
        np.testing.assert_allclose(read_points, expected, rtol=1e-6)
        np.testing.assert_array_equal(read_colors, colors[valid])
    assert (tmp_path / "plane_False.ply").read_text().startswith("ply\nformat ascii")


def test_reprojection_equals_opencv():
    rng = np.random.default_rng(0)
    disparity = rng.uniform(1.0, 30.0, (12, 17)).astype(np.float32)
    q = geometry.q_matrix(FX, CX, CY, BASELINE, DOFFS, fy=90.0)
    ours = geometry.reproject_to_3d(disparity, q)
    np.testing.assert_allclose(ours, cv2.reprojectImageTo3D(disparity, q), rtol=1e-5)
    # And a Q from a real rectification (rotated rig, non-zero principal offset).
    k = np.array([[FX, 0, CX], [0, FX, CY], [0, 0, 1]])
    r = cv2.Rodrigues(np.array([0.0, 0.02, 0.01]))[0]
    *_, q_rect, _, _ = cv2.stereoRectify(
        k, np.zeros(5), k, np.zeros(5), (17, 12), r, np.array([[-BASELINE], [0.01], [0.0]]), flags=0
    )
    np.testing.assert_allclose(
        geometry.reproject_to_3d(disparity, q_rect),
        cv2.reprojectImageTo3D(disparity, q_rect),
        rtol=1e-4,
    )


def test_point_cloud_drops_invalid_and_far_points():
    disparity = np.array([[10.0, 0.0, -DOFFS, np.nan, 1.0]], np.float32)
    q = geometry.q_matrix(FX, CX, CY, BASELINE, DOFFS)
    points, colors = geometry.point_cloud(disparity, q)
    assert colors is None
    assert len(points) == 3  # d = 0 is still in front (doffs > 0); -doffs and nan are not
    depth_of_1px = FX * BASELINE / (1.0 + DOFFS)  # between d = 10 and d = 0
    points, _ = geometry.point_cloud(disparity, q, max_depth=depth_of_1px + 1e-3)
    assert len(points) == 2
    np.testing.assert_allclose(points[:, 2], FX * BASELINE / (np.array([10.0, 1.0]) + DOFFS))


def test_bad_calibration_raises():
    with pytest.raises(InputError, match="baseline"):
        geometry.q_matrix(FX, CX, CY, 0.0)
    with pytest.raises(InputError, match="cx"):
        geometry.q_from_calib({"fx": FX, "baseline": BASELINE, "cy": CY})
    with pytest.raises(InputError, match="colours"):
        geometry.write_ply("/dev/null", np.zeros((3, 3)), np.zeros((2, 3)))
