"""Unrectified input: calibration files, rectification, and depth in the original camera.

The round trip: a procedural pair is rendered rectified on a canvas with a
margin, then warped into a virtual rig with rotated, distorted cameras (for
each original pixel, its ray is undistorted and rotated into the rectified
frame and the canvas is sampled there). `StereoRig` must rectify those views
back onto the canvas, and, fed the canvas' ground-truth disparity, return for
each original left pixel a 3-D point that (a) projects back onto that pixel
through the forward camera model (cv2.projectPoints with the distortion) and
(b) lies on the ground-truth surface. Together these pin the depth.
"""

import json
from dataclasses import replace

import cv2
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import TINY_MODEL, random_params

from nbs_jax.checkpoint import save_checkpoint
from nbs_jax.cli import main
from nbs_jax.config import load_config
from nbs_jax.data import io
from nbs_jax.data.synthetic import SyntheticStereo
from nbs_jax.errors import InputError
from nbs_jax.inference import geometry
from nbs_jax.inference.predictor import Predictor, model_forward
from nbs_jax.inference.rectify import (
    StereoCalibration,
    StereoRig,
    iter_unrectified,
    predict_unrectified,
    read_stereo_calibration,
    stereo_calibration_from_dict,
)

W, H = 320, 192
MARGIN = 48  # canvas margin: every original pixel's ray lands on the canvas
CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
# Ground truth is valid away from depth edges: where the canvas disparity
# varies by at most this much (px) over a 5x5 window.
EDGE_PX = 1.0


def pinhole_rig() -> StereoCalibration:
    """About 2 degrees of relative rotation, 4 % vertical/forward offset, barrel
    distortion that moves corners by ~15 px, different intrinsics per camera."""
    return StereoCalibration(
        K1=np.array([[300.0, 0, 158], [0, 305, 97], [0, 0, 1]]),
        D1=np.array([-0.25, 0.08, 0.001, -0.0015, 0.0]),
        K2=np.array([[310.0, 0, 163], [0, 308, 95], [0, 0, 1]]),
        D2=np.array([-0.2, 0.05, -0.001, 0.001, 0.0]),
        R=cv2.Rodrigues(np.array([0.01, -0.03, 0.02]))[0],
        T=np.array([-0.12, 0.004, 0.003]),
        image_size=(W, H),
    )


def fisheye_rig() -> StereoCalibration:
    return StereoCalibration(
        K1=np.array([[260.0, 0, 160], [0, 260, 96], [0, 0, 1]]),
        D1=np.array([0.05, -0.01, 0.002, 0.0]),
        K2=np.array([[262.0, 0, 158], [0, 261, 97], [0, 0, 1]]),
        D2=np.array([0.04, -0.008, 0.001, 0.0]),
        R=cv2.Rodrigues(np.array([-0.01, 0.02, 0.01]))[0],
        T=np.array([-0.1, 0.002, -0.002]),
        image_size=(W, H),
        model="fisheye",
    )


def canvas_sample(seed: int = 5) -> dict:
    source = SyntheticStereo(
        length=1, seed=seed, height=H + 2 * MARGIN, width=W + 2 * MARGIN,
        min_disp=3, max_disp=24, photometric=False,
    )  # fmt: skip
    return source[0]


def to_rectified(rig: StereoRig, k, d, r, p) -> np.ndarray:
    """(H, W, 2): each original pixel of one camera -> the rectified view."""
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    pixels = np.stack([xs, ys], -1).reshape(-1, 1, 2)
    lib = cv2.fisheye if rig.calibration.model == "fisheye" else cv2
    out = lib.undistortPoints(pixels, k, d, R=r, P=p, criteria=CRITERIA)
    return out.reshape(H, W, 2)


def render_unrectified(rig: StereoRig, sample: dict) -> tuple[np.ndarray, np.ndarray]:
    views = []
    c = rig.calibration
    for image, k, d, r, p in (
        (sample["left"], c.K1, c.D1, rig.R1, rig.P1),
        (sample["right"], c.K2, c.D2, rig.R2, rig.P2),
    ):
        coords = (to_rectified(rig, k, d, r, p) + MARGIN).astype(np.float32)
        assert coords.min() >= 0 and coords[..., 0].max() < W + 2 * MARGIN - 1
        views.append(cv2.remap(image, coords[..., 0], coords[..., 1], cv2.INTER_LINEAR))
    return views[0], views[1]


def window(x: np.ndarray) -> np.ndarray:
    """The part of the canvas the rig's rectified views show."""
    return x[MARGIN : MARGIN + H, MARGIN : MARGIN + W]


def bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0

    def at(yy, xx):
        return image[np.clip(yy, 0, image.shape[0] - 1), np.clip(xx, 0, image.shape[1] - 1)]

    return (at(y0, x0) * (1 - fx) * (1 - fy) + at(y0, x0 + 1) * fx * (1 - fy)
            + at(y0 + 1, x0) * (1 - fx) * fy + at(y0 + 1, x0 + 1) * fx * fy)  # fmt: skip


def depth_errors(rig: StereoRig, sample: dict, points: np.ndarray, valid: np.ndarray):
    """(a) reprojection error (px) of every valid point onto its own pixel, and
    (b) relative depth error against the canvas surface where the ground truth
    is valid (inside the rectified view, away from depth edges); also the share
    of pixels with valid ground truth."""
    c = rig.calibration
    ys, xs = np.nonzero(valid)
    p = points[valid].astype(np.float64)
    if c.model == "fisheye":
        proj = cv2.fisheye.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), c.K1, c.D1)
    else:
        proj = cv2.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), c.K1, c.D1)
    reprojection = np.abs(proj[0].reshape(-1, 2) - np.stack([xs, ys], -1)).max()

    rectified = p @ rig.R1.T  # original camera -> rectified frame
    uv = rectified @ rig.P1[:, :3].T
    u, v = uv[:, 0] / uv[:, 2] + MARGIN, uv[:, 1] / uv[:, 2] + MARGIN
    disparity = sample["disparity"].astype(np.float64)
    edge = cv2.dilate(sample["disparity"], np.ones((5, 5))) - cv2.erode(
        sample["disparity"], np.ones((5, 5))
    )
    smooth = edge[np.round(v).astype(int), np.round(u).astype(int)] <= EDGE_PX
    # Beyond the last row/column of samples the view says nothing about depth.
    smooth &= (u >= MARGIN) & (u <= MARGIN + W - 1) & (v >= MARGIN) & (v <= MARGIN + H - 1)
    calib = rig.rectified_calib
    gt_depth = calib["fx"] * calib["baseline"] / bilinear(disparity, u, v)
    relative = np.abs(rectified[:, 2] - gt_depth) / gt_depth
    return reprojection, relative[smooth], smooth.sum() / valid.size


@pytest.fixture(scope="module")
def scene():
    rig = StereoRig(pinhole_rig())
    sample = canvas_sample()
    left, right = render_unrectified(rig, sample)
    return rig, sample, left, right


# --------------------------------------------------------------------------- geometry


def test_rectification_maps_the_rendered_views_back_onto_the_canvas(scene):
    rig, sample, left, right = scene
    left_r, right_r = rig.rectify(left, right)
    for view, rectified in (("left", left_r), ("right", right_r)):
        target = window(sample[view]).astype(np.float64)
        # Two bilinear resamplings of 2-px texture: ~7 grey levels of 255 on
        # average, against ~60 for the unrectified view itself.
        assert np.abs(rectified - target).mean() < 10, view
    assert np.abs(left.astype(np.float64) - window(sample["left"])).mean() > 40
    # The rows line up: StereoSGBM on the rectified pair finds the ground truth.
    sgbm = cv2.StereoSGBM_create(
        0, 32, 5, P1=600, P2=2400, disp12MaxDiff=1, uniquenessRatio=10,
        speckleWindowSize=50, speckleRange=2,
    )  # fmt: skip
    gray = [cv2.cvtColor(x, cv2.COLOR_RGB2GRAY) for x in (left_r, right_r)]
    found = sgbm.compute(*gray).astype(np.float32) / 16
    matched = found > 0
    assert matched.mean() > 0.7
    assert (np.abs(found - window(sample["disparity"])) > 2)[matched].mean() < 0.15


def test_depth_in_the_original_camera_from_the_oracle_disparity(scene):
    rig, sample, _, _ = scene
    depth, points, valid = rig.to_original(window(sample["disparity"]))
    # alpha = 0 crops the rectified view to valid pixels; ~80 % of the original
    # left image (this distortion bends its corners outside) is covered.
    assert 0.75 < valid.mean() < 0.9
    assert np.isinf(depth[~valid]).all() and np.isnan(points[~valid]).all()
    np.testing.assert_array_equal(depth[valid], points[valid][:, 2])
    reprojection, relative, gt_share = depth_errors(rig, sample, points, valid)
    assert reprojection < 1e-3  # px: each point lies on its own pixel's ray (measured 1.2e-5)
    assert gt_share > 0.7
    # Exact up to the float32 outputs: measured median 2e-8, max 1.4e-7.
    assert relative.max() < 1e-5


def test_fisheye_rig_round_trip():
    rig = StereoRig(fisheye_rig())
    sample = canvas_sample(seed=6)
    left, right = render_unrectified(rig, sample)
    left_r, _ = rig.rectify(left, right)
    assert np.abs(left_r - window(sample["left"]).astype(np.float64)).mean() < 12
    depth, points, valid = rig.to_original(window(sample["disparity"]))
    reprojection, relative, gt_share = depth_errors(rig, sample, points, valid)
    assert valid.mean() > 0.6 and gt_share > 0.5
    assert reprojection < 1e-3
    assert relative.max() < 1e-5


def test_rectified_frame_outputs(scene):
    rig, sample, _, _ = scene
    calib = rig.rectified_calib
    assert calib["doffs"] == 0.0  # CALIB_ZERO_DISPARITY
    assert calib["baseline"] == pytest.approx(np.linalg.norm(pinhole_rig().T), rel=1e-9)
    gt = window(sample["disparity"])
    points = rig.rectified_points(gt)
    np.testing.assert_allclose(points, cv2.reprojectImageTo3D(gt, rig.Q), rtol=1e-5)
    np.testing.assert_allclose(points[..., 2], calib["fx"] * calib["baseline"] / gt, rtol=1e-5)


def test_calibration_at_another_size_is_scaled():
    small = pinhole_rig()

    def double(k):  # pixel centres at integers: x -> (x + 0.5) * 2 - 0.5
        k = k.copy()
        k[:2, :2] *= 2
        k[:2, 2] = (k[:2, 2] + 0.5) * 2 - 0.5
        return k

    full = replace(small, K1=double(small.K1), K2=double(small.K2), image_size=(2 * W, 2 * H))
    scaled, same = StereoRig(full, (W, H)), StereoRig(small)
    np.testing.assert_allclose(scaled.calibration.K1, small.K1, atol=1e-12)
    np.testing.assert_allclose(scaled.P1, same.P1, atol=1e-9)
    with pytest.raises(InputError, match="aspect ratio"):
        StereoRig(full, (W, W))


def test_rig_refuses_vertical_and_swapped_cameras():
    base = pinhole_rig()
    with pytest.raises(InputError, match="vertically"):
        StereoRig(replace(base, T=np.array([0.004, -0.12, 0.0])))
    with pytest.raises(InputError, match="left camera first"):
        StereoRig(replace(base, T=np.array([0.12, 0.004, 0.003])))
    with pytest.raises(InputError, match="alpha"):
        StereoRig(base, alpha=2.0)
    with pytest.raises(InputError, match="rotation"):
        replace(base, R=2 * np.eye(3))
    with pytest.raises(InputError, match="coefficients"):
        replace(base, D1=np.zeros(3))
    rig = StereoRig(base)
    with pytest.raises(InputError, match="rectified for 320x192"):
        rig.rectify(np.zeros((H, W + 2, 3), np.uint8))


# --------------------------------------------------------------------------- prediction


def oracle_predictor(disparity: np.ndarray, batch_size: int = 1) -> Predictor:
    """A predictor at the views' own size (no resampling) that returns `disparity`."""

    def apply(params, left, right):
        return jnp.broadcast_to(params, left.shape[:3])

    return Predictor(
        apply, jnp.asarray(disparity), resolution=(H, W), patch_size=16, batch_size=batch_size
    )


def test_predictor_path_with_an_oracle(scene):
    rig, sample, left, right = scene
    gt = window(sample["disparity"])
    predictor = oracle_predictor(gt, batch_size=2)
    results = list(iter_unrectified(predictor, [(left, right)] * 3, pinhole_rig()))
    assert len(results) == 3
    result = results[2]
    np.testing.assert_array_equal(result.disparity, gt)
    calib = rig.rectified_calib
    np.testing.assert_allclose(result.rectified.depth, calib["fx"] * calib["baseline"] / gt,
                               rtol=1e-5)  # fmt: skip
    depth, points, valid = rig.to_original(gt)
    np.testing.assert_array_equal(result.valid, valid)
    np.testing.assert_allclose(result.depth[valid], depth[valid], rtol=1e-6)
    assert result.left_rectified.dtype == np.float32 and result.left_rectified.max() <= 1
    # uint8 inputs are read as [0, 255] images: the same rectified views.
    np.testing.assert_allclose(result.left_rectified * 255, rig.rectify(left)[0], atol=0.51)


def test_smoke_real_model_on_an_unrectified_pair(scene):
    rig, _, left, right = scene
    config = load_config("nbs_tiny", [*TINY_MODEL, "resolution=(28,56)"])
    predictor = Predictor(model_forward(config), random_params(config), resolution=(28, 56),
                          patch_size=config.model.patch_size, config=config)  # fmt: skip
    result = predict_unrectified(predictor, left, right, pinhole_rig(), alpha=0.5)
    assert result.disparity.shape == (H, W) and result.depth.shape == (H, W)
    assert result.points.shape == (H, W, 3)
    assert result.valid.mean() > 0.5
    np.testing.assert_array_equal(result.depth[result.valid], result.points[result.valid][:, 2])
    assert result.rig.alpha == 0.5
    mono = predict_unrectified(predictor, left, None, pinhole_rig(), mono=True)
    assert mono.right_rectified is None and mono.depth.shape == (H, W)


# --------------------------------------------------------------------------- calibration files


def assert_same(a: StereoCalibration, b: StereoCalibration, atol: float = 1e-9) -> None:
    for name in ("K1", "D1", "K2", "D2", "R", "T"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), atol=atol, err_msg=name)
    assert a.image_size == b.image_size and a.model == b.model


def write_storage(path, values: dict) -> None:
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in values.items():
        storage.write(key, value)
    storage.release()


def test_opencv_stereo_calib_sample_files(tmp_path):
    """stereo_calib.cpp writes intrinsics.yml (M1 D1 M2 D2) and extrinsics.yml (R T ...)."""
    c = pinhole_rig()
    write_storage(tmp_path / "intrinsics.yml",
                  {"M1": c.K1, "D1": c.D1[None], "M2": c.K2, "D2": c.D2[None]})  # fmt: skip
    rig = StereoRig(c)
    extrinsics = {"R": c.R, "T": c.T[:, None], "R1": rig.R1, "P1": rig.P1, "Q": rig.Q}
    write_storage(tmp_path / "extrinsics.yml", extrinsics)
    got = read_stereo_calibration(tmp_path / "intrinsics.yml", tmp_path / "extrinsics.yml")
    assert_same(got, replace(c, image_size=None))
    # OpenCV 4 writes "%YAML:1.0"; 5 writes "%YAML 1.2". Both read.
    text = (tmp_path / "intrinsics.yml").read_text()
    assert text.startswith("%YAML")
    (tmp_path / "old.yml").write_text("%YAML:1.0\n" + text.split("\n", 1)[1])
    got = read_stereo_calibration(tmp_path / "old.yml", tmp_path / "extrinsics.yml")
    assert_same(got, replace(c, image_size=None))


def test_opencv_xml_and_json(tmp_path):
    c = pinhole_rig()
    write_storage(tmp_path / "rig.xml", {"K1": c.K1, "D1": c.D1, "K2": c.K2, "D2": c.D2,
                                         "R": c.R, "T": c.T, "image_width": W,
                                         "image_height": H})  # fmt: skip
    assert_same(read_stereo_calibration(tmp_path / "rig.xml"), c)
    data = {
        "cameraMatrix1": c.K1.ravel().tolist(), "distCoeffs1": c.D1.tolist(),
        "cameraMatrix2": c.K2.tolist(), "distCoeffs2": c.D2.tolist(),
        "R": cv2.Rodrigues(c.R)[0].ravel().tolist(),  # a Rodrigues vector
        "T": c.T.tolist(), "image_size": [W, H],
    }  # fmt: skip
    (tmp_path / "rig.json").write_text(json.dumps(data))
    assert_same(read_stereo_calibration(tmp_path / "rig.json"), c)
    # to_dict round-trips
    (tmp_path / "again.json").write_text(json.dumps(c.to_dict()))
    assert_same(read_stereo_calibration(tmp_path / "again.json"), c)


def ros_camera_info(rig: StereoRig, which: int, dump: bool = False) -> dict:
    """camera_calibration_parsers' YAML layout (or a message dump) from the rig's
    own stereo rectification: what ROS' stereo calibrator writes."""
    c = rig.calibration
    k, d = (c.K1, c.D1) if which == 0 else (c.K2, c.D2)
    r, p = (rig.R1, rig.P1) if which == 0 else (rig.R2, rig.P2)
    if dump:  # `ros2 topic echo` of sensor_msgs/CameraInfo
        return {"height": H, "width": W, "distortion_model": "plumb_bob",
                "d": d.tolist(), "k": k.ravel().tolist(), "r": r.ravel().tolist(),
                "p": p.ravel().tolist()}  # fmt: skip

    def mat(x, rows, cols):
        return {"rows": rows, "cols": cols, "data": np.asarray(x).ravel().tolist()}

    return {
        "image_width": W, "image_height": H, "camera_name": f"cam{which}",
        "camera_matrix": mat(k, 3, 3), "distortion_model": "plumb_bob",
        "distortion_coefficients": mat(d, 1, d.size),
        "rectification_matrix": mat(r, 3, 3), "projection_matrix": mat(p, 3, 4),
    }  # fmt: skip


def test_ros_camera_info_pairs(tmp_path):
    import yaml

    c = pinhole_rig()
    rig = StereoRig(c)
    for i, name in enumerate(("left.yaml", "right.yaml")):
        (tmp_path / name).write_text(yaml.safe_dump(ros_camera_info(rig, i)))
    # R and T come back from R1, R2, P1, P2 alone.
    got = read_stereo_calibration(tmp_path / "left.yaml", tmp_path / "right.yaml")
    assert_same(got, c, atol=1e-9)
    both = {"left": ros_camera_info(rig, 0, dump=True), "right": ros_camera_info(rig, 1, dump=True)}
    (tmp_path / "stereo.yaml").write_text(yaml.safe_dump(both))
    assert_same(read_stereo_calibration(tmp_path / "stereo.yaml"), c, atol=1e-9)
    # Swapped files: the "right" camera is then on the left.
    swapped = read_stereo_calibration(tmp_path / "right.yaml", tmp_path / "left.yaml")
    with pytest.raises(InputError, match="left camera first"):
        StereoRig(swapped)
    with pytest.raises(InputError, match="one camera's camera_info"):
        read_stereo_calibration(tmp_path / "left.yaml")
    mono = ros_camera_info(rig, 1)
    mono["projection_matrix"]["data"][3] = 0.0  # a monocular calibration: no Tx
    (tmp_path / "mono.yaml").write_text(yaml.safe_dump(mono))
    with pytest.raises(InputError, match="same P translation"):
        read_stereo_calibration(tmp_path / "left.yaml", tmp_path / "mono.yaml")


def test_kalibr_camchain(tmp_path):
    import yaml

    c = pinhole_rig()
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = c.R, c.T

    def cam(k, d):
        return {"camera_model": "pinhole", "distortion_model": "radtan",
                "distortion_coeffs": d[:4].tolist(), "resolution": [W, H],
                "intrinsics": [float(v) for v in (k[0, 0], k[1, 1], k[0, 2], k[1, 2])]}  # fmt: skip

    chain = {"cam0": cam(c.K1, c.D1), "cam1": {**cam(c.K2, c.D2), "T_cn_cnm1": pose.tolist()}}
    (tmp_path / "camchain.yaml").write_text(yaml.safe_dump(chain))
    got = read_stereo_calibration(tmp_path / "camchain.yaml")
    assert_same(got, replace(c, D1=c.D1[:4], D2=c.D2[:4]))


def test_bad_files_name_what_is_missing(tmp_path):
    c = pinhole_rig()
    (tmp_path / "partial.json").write_text(json.dumps({"K1": c.K1.tolist(), "M2": c.K2.tolist(),
                                                       "D1": [0, 0, 0, 0, 0]}))  # fmt: skip
    with pytest.raises(InputError) as info:
        read_stereo_calibration(tmp_path / "partial.json")
    message = str(info.value)
    assert "partial.json" in message and "lacks D2, R, T" in message
    assert "distCoeffs2" in message  # the accepted spellings are listed
    ros = ros_camera_info(StereoRig(c), 0)
    del ros["projection_matrix"]
    (tmp_path / "l.json").write_text(json.dumps({"left": ros, "right": ros}))
    with pytest.raises(InputError, match=r"\(left\): a ROS camera_info calibration lacks P"):
        read_stereo_calibration(tmp_path / "l.json")
    (tmp_path / "short.json").write_text(json.dumps({**c.to_dict(), "K2": [1, 2, 3]}))
    with pytest.raises(InputError, match="K2 has 3 values, expected 3x3"):
        read_stereo_calibration(tmp_path / "short.json")
    (tmp_path / "broken.yaml").write_text("K1: [1, 2\n")
    with pytest.raises(InputError, match="cannot read stereo calibration"):
        read_stereo_calibration(tmp_path / "broken.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(InputError, match="mapping"):
        read_stereo_calibration(tmp_path / "list.yaml")
    with pytest.raises(InputError, match="not found"):
        read_stereo_calibration(tmp_path / "nothing.yaml")
    with pytest.raises(InputError, match="distortion model"):
        stereo_calibration_from_dict({**c.to_dict(), "distortion_model": "mei"})
    with pytest.raises(InputError, match="no image size"):
        StereoRig(replace(c, image_size=None))


# --------------------------------------------------------------------------- CLI


def test_cli_writes_rectified_and_original_frame_outputs(tmp_path, scene, capsys):
    rig, _, left, right = scene
    config = load_config("nbs_tiny", [*TINY_MODEL, "resolution=(28,56)"])
    save_checkpoint(tmp_path / "run", 1, random_params(config), config)
    io.write_image(tmp_path / "scene_L.png", left)
    io.write_image(tmp_path / "scene_R.png", right)
    calib = tmp_path / "rig.yml"
    c = pinhole_rig()
    write_storage(calib, {"K1": c.K1, "D1": c.D1, "K2": c.K2, "D2": c.D2, "R": c.R, "T": c.T})
    out = tmp_path / "out"
    args = ["predict", "--checkpoint", str(tmp_path / "run"), str(tmp_path / "scene_L.png"),
            str(tmp_path / "scene_R.png"), "-o", str(out),
            "--stereo-calib", str(calib)]  # fmt: skip
    assert main(args) == 0
    depth = np.load(out / "scene_depth.npy")
    points = np.load(out / "scene_points.npy")
    assert depth.shape == (H, W) and points.shape == (H, W, 3)
    finite = np.isfinite(depth)
    np.testing.assert_array_equal(depth[finite], points[finite][:, 2])
    assert io.read_pfm(out / "scene_rect.pfm").shape == (H, W)
    assert io.read_image(out / "scene_rect_left.png").shape == (H, W, 3)
    assert np.load(out / "scene_rect_depth.npy").shape == (H, W)
    for name in ("scene_rect_right.png", "scene_rect_color.png", "scene_rect_disp16.png",
                 "scene_rect.ply"):  # fmt: skip
        assert (out / name).is_file(), name
    cloud, colors = geometry.read_ply(out / "scene.ply")
    assert len(cloud) == finite.sum() and colors.shape == (len(cloud), 3)
    saved = json.loads((out / f"rectification_{W}x{H}.json").read_text())
    np.testing.assert_allclose(saved["P1"], rig.P1)
    assert saved["alpha"] == 0.0

    capsys.readouterr()
    assert main([*args, "--fx", "300", "--baseline", "0.1"]) == 2
    assert "drop --fx, --baseline" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text("{}")
    assert main([*args[:-1], str(tmp_path / "bad.json")]) == 2
    assert "bad.json: the stereo calibration lacks K1, D1, K2, D2, R, T" in capsys.readouterr().err
