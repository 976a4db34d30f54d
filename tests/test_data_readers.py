"""Every reader on a tiny fixture written in the dataset's exact on-disk layout.

Each test writes 8x12 images and ground truth with known values, opens the set
through `open_source("kind:path")` and checks the decoded disparity, masks and
calibration against the numbers it wrote.
"""

import json
import pickle

import cv2
import h5py
import numpy as np
import pytest

from nbs_jax.data import SkipBad, io, open_source
from nbs_jax.errors import ConfigError, DataError

H, W = 8, 12


def rgb(seed: int, h: int = H, w: int = W) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


def smooth_rgb(seed: int, h: int = H, w: int = W) -> np.ndarray:
    """A flat colour: survives JPEG almost exactly, so colour order can be checked."""
    color = np.random.default_rng(seed).integers(30, 220, 3, dtype=np.uint8)
    return np.broadcast_to(color, (h, w, 3)).copy()


def write_views(left_path, right_path, seed: int = 0, h: int = H, w: int = W):
    """Writes a stereo pair (PNG exact, JPEG flat colours); returns the RGB arrays."""
    images = []
    for k, path in enumerate((left_path, right_path)):
        path.parent.mkdir(parents=True, exist_ok=True)
        jpeg = path.suffix.lower() in (".jpg", ".jpeg")
        image = smooth_rgb(seed + k, h, w) if jpeg else rgb(seed + k, h, w)
        io.write_image(path, image)
        images.append(image)
    return images


def check_views(sample, left, right, left_path):
    assert sample["left"].shape == (H, W, 3) == sample["right"].shape
    assert sample["left"].dtype == np.uint8
    if str(left_path).lower().endswith((".jpg", ".jpeg")):
        assert np.abs(sample["left"].astype(int) - left).max() <= 6  # RGB order kept
        assert np.abs(sample["right"].astype(int) - right).max() <= 6
    else:
        np.testing.assert_array_equal(sample["left"], left)
        np.testing.assert_array_equal(sample["right"], right)


def check_common(sample, dataset: str):
    assert sample["disparity"].dtype == np.float32 and sample["disparity"].shape == (H, W)
    assert sample["valid"].dtype == bool and sample["valid"].shape == (H, W)
    assert sample["meta"]["dataset"] == dataset
    assert {"left", "right", "disparity"} <= set(sample["meta"]["paths"])


def uint16_gt(seed: int, zero_frac: float = 0.25) -> np.ndarray:
    rng = np.random.default_rng(seed)
    values = rng.integers(1, 60000, (H, W)).astype(np.uint16)
    values[rng.random((H, W)) < zero_frac] = 0
    values[0, 0] = 0
    return values


def write_png16(path, values):
    path.parent.mkdir(parents=True, exist_ok=True)
    io.write_png16(path, values)


def write_pfm(path, values):
    path.parent.mkdir(parents=True, exist_ok=True)
    io.write_pfm(path, values)


def float_gt(seed: int) -> np.ndarray:
    return (np.random.default_rng(seed).random((H, W)) * 200 + 0.5).astype(np.float32)


# --------------------------------------------------------------------------- FSD


def test_fsd(tmp_path):
    data = tmp_path / "scene_a" / "dataset" / "data"
    left, right = write_views(data / "left/rgb/0000.jpg", data / "right/rgb/0000.jpg")
    ints = np.random.default_rng(3).integers(0, 255**3 - 1, (H, W))
    ints[0, :3] = [0, 70000, 255 * 255 * 7 + 255 * 3 + 9]  # zero, and values using all 3 digits
    png = np.stack([ints // (255 * 255), (ints // 255) % 255, ints % 255], -1).astype(np.uint8)
    (data / "left/disparity").mkdir(parents=True)
    io.write_image(data / "left/disparity/0000.png", png)  # R, G, B = base-255 digits

    source = open_source(f"fsd:{tmp_path}")
    assert len(source) == 1
    s = source[0]
    check_common(s, "fsd")
    check_views(s, left, right, data / "left/rgb/0000.jpg")
    np.testing.assert_array_equal(s["disparity"], (ints / 1000.0).astype(np.float32))
    np.testing.assert_array_equal(s["valid"], ints > 0)
    assert s["disparity"][0, 1] == pytest.approx(70.0)
    assert len(open_source(f"fsd:{tmp_path / 'scene_a'}")) == 1  # a single scene folder


# --------------------------------------------------------------------------- SceneFlow


def _sceneflow_frame(root, rel, name, seed, passes=("clean", "final")):
    disp = float_gt(seed)
    for p in passes:
        write_views(
            root / f"frames_{p}pass" / rel / "left" / name,
            root / f"frames_{p}pass" / rel / "right" / name,
            seed,
        )
    write_pfm(root / "disparity" / rel / "left" / name.replace(".png", ".pfm"), disp)
    return disp


def test_sceneflow(tmp_path):
    things = tmp_path / "FlyingThings3D"
    d_train = _sceneflow_frame(things, "TRAIN/A/0000", "0006.png", 1)
    _sceneflow_frame(things, "TEST/A/0001", "0007.png", 2)
    d_monkaa = _sceneflow_frame(tmp_path / "Monkaa", "a_rain_of_stones_x2", "0000.png", 3)
    _sceneflow_frame(tmp_path / "Driving", "15mm_focallength/scene_forwards/fast", "0001.png", 4)

    source = open_source(f"sceneflow:{tmp_path}")
    assert len(source) == 6  # Things TRAIN, Monkaa, Driving, each clean + final
    datasets = sorted({source[i]["meta"]["dataset"] for i in range(len(source))})
    assert datasets == ["driving", "flyingthings3d", "monkaa"]
    s = source[0]
    check_common(s, "flyingthings3d")
    assert "clean" in s["meta"]["scene"] and "TRAIN" in s["meta"]["scene"]
    np.testing.assert_array_equal(s["disparity"], d_train)
    assert s["valid"].all()
    finals = [source[i] for i in range(len(source)) if "/final/" in source[i]["meta"]["scene"]]
    assert len(finals) == 3
    monkaa = next(x for x in finals if x["meta"]["dataset"] == "monkaa")
    np.testing.assert_array_equal(monkaa["disparity"], d_monkaa)

    assert len(open_source(f"sceneflow:{tmp_path}@passes=clean")) == 3
    assert len(open_source(f"sceneflow:{tmp_path}@split=all")) == 8
    assert len(open_source(f"sceneflow:{tmp_path}@subsets=monkaa+driving")) == 4
    assert len(open_source(f"flyingthings3d:{things}@split=TEST")) == 2
    assert len(open_source(f"monkaa:{tmp_path}")) == 2


# --------------------------------------------------------------------------- KITTI


def test_kitti2015(tmp_path):
    base = tmp_path / "training"
    left, right = write_views(base / "image_2/000000_10.png", base / "image_3/000000_10.png")
    write_views(base / "image_2/000000_11.png", base / "image_3/000000_11.png")  # no GT: skipped
    occ = uint16_gt(5)
    noc = occ.copy()
    noc[:, :3] = 0
    write_png16(base / "disp_occ_0/000000_10.png", occ)
    write_png16(base / "disp_noc_0/000000_10.png", noc)
    (base / "calib_cam_to_cam").mkdir()
    row = "7.215377e+02 0 6.095593e+02 {} 0 7.215377e+02 1.728540e+02 {} 0 0 1 {}"
    p2 = row.format("4.485728e+01", "2.163791e-01", "2.745884e-03")
    p3 = row.format("-3.395242e+02", "2.199936e+00", "2.729905e-03")
    text = f"calib_time: 09-Jan-2012 13:57:47\nP_rect_02: {p2}\nP_rect_03: {p3}\n"
    (base / "calib_cam_to_cam/000000.txt").write_text(text)

    source = open_source(f"kitti2015:{tmp_path}")
    assert len(source) == 1
    s = source[0]
    check_common(s, "kitti2015")
    check_views(s, left, right, base / "image_2/000000_10.png")
    np.testing.assert_array_equal(s["disparity"][occ > 0], occ[occ > 0] / np.float32(256))
    np.testing.assert_array_equal(s["valid"], occ > 0)
    np.testing.assert_array_equal(s["nocc"], noc > 0)
    assert s["calib"]["fx"] == pytest.approx(721.5377)
    assert s["calib"]["baseline"] == pytest.approx((44.85728 + 339.5242) / 721.5377)
    assert len(open_source(f"kitti2015:{base}")) == 1  # root may be training/


def test_kitti2012(tmp_path):
    base = tmp_path / "training"
    write_views(base / "colored_0/000003_10.png", base / "colored_1/000003_10.png")
    occ, noc = uint16_gt(6), uint16_gt(7, zero_frac=0.5)
    write_png16(base / "disp_occ/000003_10.png", occ)
    write_png16(base / "disp_noc/000003_10.png", noc)
    (base / "calib").mkdir()
    (base / "calib/000003.txt").write_text(
        "P0: 700 0 600 0 0 700 180 0 0 0 1 0\nP1: 700 0 600 -378 0 700 180 0 0 0 1 0\n"
        "P2: 700 0 600 40 0 700 180 0 0 0 1 0\nP3: 700 0 600 -340 0 700 180 0 0 0 1 0\n"
    )
    s = open_source(f"kitti2012:{tmp_path}")[0]
    check_common(s, "kitti2012")
    np.testing.assert_array_equal(s["disparity"], occ / np.float32(256))
    np.testing.assert_array_equal(s["valid"], occ > 0)
    np.testing.assert_array_equal(s["nocc"], noc > 0)
    assert s["calib"]["baseline"] == pytest.approx(380 / 700)
    assert s["meta"]["scene"] == "000003_10"


# --------------------------------------------------------------------------- ETH3D / Middlebury


ETH3D_CALIB = (
    "cam0=[541.764 0 553.869; 0 541.764 232.396; 0 0 1]\n"
    "cam1=[541.764 0 553.869; 0 541.764 232.396; 0 0 1]\n"
    "doffs=0\nbaseline=59.8332\nwidth=12\nheight=8\nndisp=64\n"
)


def test_eth3d(tmp_path):
    scene = tmp_path / "two_view_training" / "delivery_area_1l"
    gt = tmp_path / "two_view_training_gt" / "delivery_area_1l"
    left, right = write_views(scene / "im0.png", scene / "im1.png")
    (scene / "calib.txt").write_text(ETH3D_CALIB)
    disp = float_gt(8)
    disp[:2] = np.inf
    write_pfm(gt / "disp0GT.pfm", disp)
    mask = np.where(np.arange(W)[None] % 2 == 0, 255, 0).astype(np.uint8).repeat(H, 0)
    cv2.imwrite(str(gt / "mask0nocc.png"), mask)

    s = open_source(f"eth3d:{tmp_path}")[0]
    check_common(s, "eth3d")
    check_views(s, left, right, scene / "im0.png")
    np.testing.assert_array_equal(s["valid"], np.isfinite(disp))
    np.testing.assert_array_equal(s["disparity"][2:], disp[2:])
    np.testing.assert_array_equal(s["nocc"], mask == 255)
    assert s["calib"] == pytest.approx(
        dict(fx=541.764, fy=541.764, cx=553.869, cy=232.396, baseline=0.0598332, doffs=0.0)
    )


def _middlebury_scene(folder, gt_name, seed, mask=None):
    write_views(folder / "im0.png", folder / "im1.png", seed)
    disp = float_gt(seed)
    disp[-1] = np.inf
    write_pfm(folder / gt_name, disp)
    (folder / "calib.txt").write_text(
        "cam0=[3997.684 0 1176.728; 0 3997.684 1011.728; 0 0 1]\n"
        "cam1=[3997.684 0 1307.839; 0 3997.684 1011.728; 0 0 1]\n"
        "doffs=131.111\nbaseline=193.001\nwidth=12\nheight=8\nndisp=280\n"
    )
    if mask is not None:
        cv2.imwrite(str(folder / "mask0nocc.png"), mask)
    return disp


def test_middlebury_2014_2021_and_eval3(tmp_path):
    mask = np.full((H, W), 255, np.uint8)
    mask[:, :4] = 128
    mask[-1] = 0
    d_eval = _middlebury_scene(tmp_path / "MiddEval3/trainingF/Adirondack", "disp0GT.pfm", 1, mask)
    _middlebury_scene(tmp_path / "MiddEval3/trainingH/Adirondack", "disp0GT.pfm", 2, mask)
    write_views(
        tmp_path / "MiddEval3/testF/Australia/im0.png",
        tmp_path / "MiddEval3/testF/Australia/im1.png",
    )
    d_2014 = _middlebury_scene(tmp_path / "2014/Motorcycle-perfect", "disp0.pfm", 3)
    _middlebury_scene(tmp_path / "2021/data/artroom1", "disp0.pfm", 4)

    source = open_source(f"middlebury:{tmp_path}")
    assert len(source) == 3  # trainingF only, test scenes have no GT
    scenes = {source[i]["meta"]["scene"]: source[i] for i in range(len(source))}
    eval3 = scenes["MiddEval3/trainingF/Adirondack"]
    check_common(eval3, "middlebury")
    np.testing.assert_array_equal(eval3["disparity"][:-1], d_eval[:-1])
    np.testing.assert_array_equal(eval3["valid"], np.isfinite(d_eval))
    np.testing.assert_array_equal(eval3["nocc"], mask == 255)
    assert eval3["calib"]["doffs"] == pytest.approx(131.111)
    assert eval3["calib"]["baseline"] == pytest.approx(0.193001)
    m2014 = scenes["2014/Motorcycle-perfect"]
    assert "nocc" not in m2014
    np.testing.assert_array_equal(m2014["disparity"][:-1], d_2014[:-1])
    assert "2021/data/artroom1" in scenes

    half = open_source(f"middlebury:{tmp_path / 'MiddEval3'}@res=H")
    assert len(half) == 1 and half[0]["meta"]["scene"] == "trainingH/Adirondack"
    with pytest.raises(ConfigError, match="res"):
        open_source(f"middlebury:{tmp_path}@res=X")


# --------------------------------------------------------------------------- TartanAir / Ground


def test_tartanair(tmp_path):
    traj = tmp_path / "abandonedfactory" / "Easy" / "P000"
    left, right = write_views(
        traj / "image_left/000000_left.png", traj / "image_right/000000_right.png"
    )
    depth = (np.random.default_rng(2).random((H, W)) * 20 + 0.5).astype(np.float32)
    depth[0, :4] = 0
    (traj / "depth_left").mkdir()
    np.save(traj / "depth_left/000000_left_depth.npy", depth)

    s = open_source(f"tartanair:{tmp_path}")[0]
    check_common(s, "tartanair")
    check_views(s, left, right, traj / "image_left/000000_left.png")
    ok = depth > 0
    np.testing.assert_array_equal(s["valid"], ok)
    np.testing.assert_array_equal(s["disparity"][ok], np.float32(80.0) / depth[ok])
    assert s["calib"]["fx"] == 320.0 and s["calib"]["baseline"] == 0.25


def test_tartanground(tmp_path):
    traj = tmp_path / "AbandonedCable" / "Data_omni" / "P0000"
    depths = {}
    for cam in ("front", "left"):
        write_views(
            traj / f"image_lcam_{cam}/000000_lcam_{cam}.png",
            traj / f"image_rcam_{cam}/000000_rcam_{cam}.png",
        )
        depth = (np.random.default_rng(len(cam)).random((H, W)) * 30 + 1).astype(np.float32)
        (traj / f"depth_lcam_{cam}").mkdir()
        # TartanAir-v2 stores float32 depth as the 4 bytes of an RGBA PNG.
        cv2.imwrite(
            str(traj / f"depth_lcam_{cam}/000000_lcam_{cam}_depth.png"),
            depth.view(np.uint8).reshape(H, W, 4),
        )
        depths[cam] = depth

    source = open_source(f"tartanground:{tmp_path}")
    assert len(source) == 2
    front = open_source(f"tartanground:{tmp_path}@cams=front")
    assert len(front) == 1
    s = front[0]
    check_common(s, "tartanground")
    np.testing.assert_array_equal(s["disparity"], np.float32(80.0) / depths["front"])
    assert s["calib"]["cy"] == 320.0


# ------------------------------------------------------------------------- Falling Things / VKITTI2


def test_fallingthings(tmp_path):
    folder = tmp_path / "fat" / "mixed" / "kitchen_0"
    left, right = write_views(folder / "000000.left.jpg", folder / "000000.right.jpg")
    depth = uint16_gt(9)
    write_png16(folder / "000000.left.depth.png", depth)
    fx = 768.1605834960938
    settings = {
        "camera_settings": [
            {
                "name": "left",
                "intrinsic_settings": {"fx": fx, "fy": fx, "cx": 480, "cy": 270, "s": 0},
            },
            {
                "name": "right",
                "intrinsic_settings": {"fx": fx, "fy": fx, "cx": 480, "cy": 270, "s": 0},
            },
        ]
    }
    (folder / "_camera_settings.json").write_text(json.dumps(settings))

    s = open_source(f"fallingthings:{tmp_path}")[0]
    check_common(s, "fallingthings")
    check_views(s, left, right, folder / "000000.left.jpg")
    ok = depth > 0
    np.testing.assert_array_equal(s["valid"], ok)
    np.testing.assert_array_equal(
        s["disparity"][ok], np.float32(fx * 6.0 * 100) / depth[ok].astype(np.float32)
    )
    assert s["calib"]["fx"] == pytest.approx(fx) and s["calib"]["baseline"] == 0.06


def test_vkitti2(tmp_path):
    frames = tmp_path / "Scene01" / "clone" / "frames"
    left, right = write_views(
        frames / "rgb/Camera_0/rgb_00000.jpg", frames / "rgb/Camera_1/rgb_00000.jpg"
    )
    depth_cm = np.random.default_rng(4).integers(100, 65000, (H, W)).astype(np.uint16)
    depth_cm[0, :3] = [0, 65535, 65499]  # invalid, sky (655.35 m), just valid (654.99 m)
    write_png16(frames / "depth/Camera_0/depth_00000.png", depth_cm)

    s = open_source(f"vkitti2:{tmp_path}")[0]
    check_common(s, "vkitti2")
    check_views(s, left, right, frames / "rgb/Camera_0/rgb_00000.jpg")
    depth_m = depth_cm.astype(np.float32) / 100.0
    ok = (depth_m > 0) & (depth_m < 655)
    assert ok[0, :3].tolist() == [False, False, True]
    np.testing.assert_array_equal(s["valid"], ok)
    np.testing.assert_array_equal(s["disparity"][ok], np.float32(0.532725 * 725.0087) / depth_m[ok])

    # The depth archive unpacked elsewhere.
    other = tmp_path / "depth_root"
    (other / "Scene01/clone/frames/depth/Camera_0").mkdir(parents=True)
    (frames / "depth/Camera_0/depth_00000.png").rename(
        other / "Scene01/clone/frames/depth/Camera_0/depth_00000.png"
    )
    s2 = open_source(f"vkitti2:{tmp_path}@depth_root='{other}'")[0]
    np.testing.assert_array_equal(s2["valid"], ok)


# --------------------------------------------------------------------------- Sintel


def test_sintel_decodes_in_float(tmp_path):
    base = tmp_path / "training"
    for p in ("clean", "final"):
        write_views(
            base / f"{p}_left/alley_1/frame_0001.png", base / f"{p}_right/alley_1/frame_0001.png"
        )
    rgb_gt = np.random.default_rng(5).integers(0, 256, (H, W, 3)).astype(np.uint8)
    rgb_gt[0, 0] = [200, 10, 30]  # R*4 = 800: wraps in uint8 arithmetic
    (base / "disparities/alley_1").mkdir(parents=True)
    io.write_image(base / "disparities/alley_1/frame_0001.png", rgb_gt)
    occ = np.zeros((H, W), np.uint8)
    occ[:, :2] = 255
    oof = np.zeros((H, W), np.uint8)
    oof[:, -1] = 255
    for name, mask in (("occlusions", occ), ("outofframe", oof)):
        (base / name / "alley_1").mkdir(parents=True)
        cv2.imwrite(str(base / name / "alley_1/frame_0001.png"), mask)

    source = open_source(f"sintel:{tmp_path}")
    assert len(source) == 2
    s = source[0]
    check_common(s, "sintel")
    r, g, b = (rgb_gt[..., i].astype(np.float64) for i in range(3))
    expected = (r * 4 + g / 2**6 + b / 2**14).astype(np.float32)
    np.testing.assert_array_equal(s["disparity"], expected)
    assert s["disparity"][0, 0] == pytest.approx(800 + 10 / 64 + 30 / 16384)
    np.testing.assert_array_equal(s["nocc"], (occ == 0) & (oof == 0))
    np.testing.assert_array_equal(s["valid"], expected > 0)
    assert len(open_source(f"sintel:{base}@passes=final")) == 1


# --------------------------------------------------------------------------- InStereo2K / CREStereo


def test_instereo2k(tmp_path):
    for k, folder in enumerate((tmp_path / "train/part1/000000", tmp_path / "test/000001")):
        write_views(folder / "left.png", folder / "right.png", seed=k)
        write_png16(folder / "left_disp.png", uint16_gt(10 + k))
        write_png16(folder / "right_disp.png", uint16_gt(20 + k))
    source = open_source(f"instereo2k:{tmp_path}")
    assert len(source) == 2
    s = next(source[i] for i in range(2) if source[i]["meta"]["scene"] == "train/part1/000000")
    check_common(s, "instereo2k")
    gt = uint16_gt(10)
    np.testing.assert_array_equal(s["disparity"], gt / np.float32(100))
    np.testing.assert_array_equal(s["valid"], gt > 0)


def test_crestereo(tmp_path):
    folder = tmp_path / "tree"
    left, right = write_views(folder / "a1b2_left.jpg", folder / "a1b2_right.jpg")
    gt = uint16_gt(11)
    write_png16(folder / "a1b2_left.disp.png", gt)
    write_png16(folder / "a1b2_right.disp.png", gt)
    s = open_source(f"crestereo:{tmp_path}")[0]
    check_common(s, "crestereo")
    check_views(s, left, right, folder / "a1b2_left.jpg")
    np.testing.assert_array_equal(s["disparity"], gt / np.float32(32))
    np.testing.assert_array_equal(s["valid"], gt > 0)
    assert s["meta"]["scene"] == "tree/a1b2"


# --------------------------------------------------------------------------- Spring


def test_spring(tmp_path):
    scene = tmp_path / "train" / "0001"
    left, right = write_views(
        scene / "frame_left/frame_left_0002.png", scene / "frame_right/frame_right_0002.png"
    )
    full = (np.random.default_rng(6).random((2 * H, 2 * W)) * 50).astype(np.float32)
    full[0::2, 0] = np.nan  # lands on the subsampled grid
    full[1, 1] = np.nan  # does not
    (scene / "disp1_left").mkdir()
    with h5py.File(scene / "disp1_left/disp1_left_0002.dsp5", "w") as f:
        f.create_dataset("disparity", data=full)
    (scene / "cam_data").mkdir()
    (scene / "cam_data/intrinsics.txt").write_text("1000 1001 960 540\n1100 1101 961 541\n")

    s = open_source(f"spring:{tmp_path}")[0]
    check_common(s, "spring")
    check_views(s, left, right, scene / "frame_left/frame_left_0002.png")
    sub = full[::2, ::2]
    np.testing.assert_array_equal(s["valid"], ~np.isnan(sub))
    np.testing.assert_array_equal(s["disparity"][s["valid"]], sub[~np.isnan(sub)])
    assert s["calib"]["fx"] == 1100 and s["calib"]["baseline"] == 0.065  # frame 2 = line 2


# --------------------------------------------------------------------------- IRS / UnrealStereo4K


def test_irs(tmp_path):
    scene = tmp_path / "Home" / "ArchVizInterior03Data"
    left, right = write_views(scene / "l_1.png", scene / "r_1.png")
    disp = float_gt(12)
    disp[0, 0] = 0
    io.write_exr(scene / "d_1.exr", disp)
    other = tmp_path / "Office" / "Office1"
    write_views(other / "l_2.png", other / "r_2.png", seed=3)
    write_pfm(other / "d_2.pfm", float_gt(13))

    source = open_source(f"irs:{tmp_path}")
    assert len(source) == 2
    s = source[0]
    assert s["meta"]["scene"] == "Home/ArchVizInterior03Data/1"
    check_common(s, "irs")
    check_views(s, left, right, scene / "l_1.png")
    np.testing.assert_array_equal(s["disparity"], disp)
    np.testing.assert_array_equal(s["valid"], disp > 0)
    np.testing.assert_array_equal(source[1]["disparity"], float_gt(13))


def test_unrealstereo4k(tmp_path):
    scene = tmp_path / "00003"
    left, right = write_views(scene / "Image0/00042.png", scene / "Image1/00042.png")
    disp = float_gt(14)
    disp[1, 1] = np.inf
    (scene / "Disp0").mkdir()
    np.save(scene / "Disp0/00042.npy", disp)
    s = open_source(f"unrealstereo4k:{tmp_path}")[0]
    check_common(s, "unrealstereo4k")
    check_views(s, left, right, scene / "Image0/00042.png")
    np.testing.assert_array_equal(s["valid"], np.isfinite(disp))
    np.testing.assert_array_equal(s["disparity"][s["valid"]], disp[np.isfinite(disp)])
    assert open_source(f"smd:{scene}")[0]["meta"]["scene"] == "00003/00042"


# --------------------------------------------------------------------------- Infinigen


def _camview(path, fx, tx):
    path.parent.mkdir(parents=True, exist_ok=True)
    k = np.array([[fx, 0, W / 2], [0, fx, H / 2], [0, 0, 1]])
    t = np.eye(4)
    t[0, 3] = tx
    np.savez(path, K=k, T=t, HW=np.array([H, W]))


def test_infinigen_sv_jing2024(tmp_path):
    frames = tmp_path / "train" / "seq_000" / "frames"
    depths = {}
    for frame in ("0001", "0002"):
        key = f"0_0_{frame}"
        write_views(
            frames / f"Image/camera_0/Image_{key}_0.png",
            frames / f"Image/camera_1/Image_{key}_1.png",
        )
        depth = (np.random.default_rng(int(frame)).random((H, W)) * 10 + 1).astype(np.float32)
        depth[0, 0] = np.inf  # sky
        (frames / "Depth/camera_0").mkdir(parents=True, exist_ok=True)
        np.save(frames / f"Depth/camera_0/Depth_{key}_0.npy", depth)
        _camview(frames / f"camview/camera_0/camview_{key}_0.npz", 500.0, 1.0)
        _camview(frames / f"camview/camera_1/camview_{key}_1.npz", 500.0, 1.12)
        depths[frame] = depth

    source = open_source(f"jing2024:{tmp_path}")
    assert len(source) == 2
    s = source[1]
    check_common(s, "infinigen_sv")
    assert s["meta"]["scene"] == "train/seq_000/0_0_0002"
    ok = np.isfinite(depths["0002"])
    np.testing.assert_array_equal(s["valid"], ok)
    fb = np.float32(500.0 * np.float64(np.linalg.norm([1.12 - 1.0])))
    np.testing.assert_array_equal(s["disparity"][ok], fb / depths["0002"][ok])
    assert s["calib"]["baseline"] == pytest.approx(0.12) and s["calib"]["fx"] == 500.0


def test_infinigen_stereo_yan2025(tmp_path):
    frames = tmp_path / "indoor" / "seed_17" / "frames"
    key = "0_0_0048"
    left, right = write_views(
        frames / f"Image/camera_0/Image_{key}_0.png", frames / f"Image/camera_1/Image_{key}_1.png"
    )
    disp = float_gt(15)
    occ = np.ones((H, W), bool)
    occ[:, :3] = False
    sky = np.ones((H, W), bool)
    sky[0] = False
    for folder, name, value in (
        ("disparity", "disparity", disp),
        ("occ_mask", "occ_mask", occ),
        ("sky_mask", "sky_mask", sky),
    ):
        (frames / folder / "camera_0").mkdir(parents=True)
        np.save(frames / folder / f"camera_0/{name}_{key}_0.npy", value)
    _camview(frames / f"camview/camera_0/camview_{key}_0.npz", 700.0, 0.0)
    _camview(frames / f"camview/camera_1/camview_{key}_1.npz", 700.0, 0.3)

    s = open_source(f"yan2025:{tmp_path}")[0]
    check_common(s, "infinigen_stereo")
    check_views(s, left, right, frames / f"Image/camera_0/Image_{key}_0.png")
    np.testing.assert_array_equal(s["disparity"], disp)
    np.testing.assert_array_equal(s["valid"], sky)
    np.testing.assert_array_equal(s["nocc"], occ)
    assert s["calib"]["baseline"] == pytest.approx(0.3) and s["calib"]["fx"] == 700.0


# --------------------------------------------------------------------------- Booster / XYZ-IBD


def test_booster(tmp_path):
    scene = tmp_path / "train" / "balanced" / "Bathroom"
    for k in range(2):  # two illuminations of the same scene
        write_views(scene / f"camera_00/im{k}.png", scene / f"camera_02/im{k}.png", seed=k)
    disp = float_gt(16)
    np.save(scene / "disp_00.npy", disp)
    mask = np.full((H, W), 255, np.uint8)
    mask[:, -2:] = 0
    cv2.imwrite(str(scene / "mask_00.png"), mask)
    fs = cv2.FileStorage(str(scene / "calib_00-02.xml"), cv2.FILE_STORAGE_WRITE)
    fs.write("mtxL", np.array([[5000.0, 0, 2000], [0, 5000.0, 1500], [0, 0, 1]]))
    fs.write("mtxR", np.array([[5000.0, 0, 2100], [0, 5000.0, 1500], [0, 0, 1]]))
    fs.write("baselineLR", 78.5)  # mm
    fs.release()

    source = open_source(f"booster:{tmp_path}")
    assert len(source) == 2
    s = source[1]
    check_common(s, "booster")
    assert s["meta"]["scene"] == "train/balanced/Bathroom/im1"
    np.testing.assert_array_equal(s["valid"], mask > 0)
    np.testing.assert_array_equal(s["disparity"], disp)
    assert s["calib"] == pytest.approx(
        dict(fx=5000, fy=5000, cx=2000, cy=1500, baseline=0.0785, doffs=100)
    )


def test_xyz_ibd(tmp_path):
    k = np.array([[1400.0, 0, 960], [0, 1400.0, 540], [0, 0, 1]])
    r1, r2, p1, p2, q, roi1, roi2 = cv2.stereoRectify(
        k, np.zeros(5), k, np.zeros(5), (1920, 1080), np.eye(3), np.array([[-250.0], [0], [0]])
    )
    calib = {
        "R1": r1,
        "R2": r2,
        "P1": p1,
        "P2": p2,
        "Q": q,
        "validPixROI1": roi1,
        "validPixROI2": roi2,
    }
    calib = {k: np.asarray(v).tolist() for k, v in calib.items()} | {"baseline": 250.0}
    for n in range(3):
        folder = tmp_path / f"{n:06d}"
        write_views(folder / "left_image.jpeg", folder / "right_image.jpeg", seed=n)
        write_png16(folder / "disp.png", uint16_gt(30 + n))
        (folder / "calib.json").write_text(json.dumps(calib))

    source = open_source(f"xyz_ibd:{tmp_path}")
    assert len(source) == 3
    s = source[2]
    check_common(s, "xyz_ibd")
    gt = uint16_gt(32)
    np.testing.assert_array_equal(s["disparity"], gt / np.float32(2))
    np.testing.assert_array_equal(s["valid"], gt > 0)
    assert s["calib"]["fx"] == pytest.approx(p1[0, 0])
    assert s["calib"]["baseline"] == pytest.approx(0.25)  # 250 (mm) -> metres
    assert s["meta"]["scene"] == "000002"


# --------------------------------------------------------------------------- generic folder


def test_folder(tmp_path):
    left_a, right_a = write_views(tmp_path / "left/a.png", tmp_path / "right/a.png")
    write_views(tmp_path / "left/b.png", tmp_path / "right/b.jpg", seed=5)
    write_views(tmp_path / "left/c.png", tmp_path / "right/c.png", seed=7)
    d_a = float_gt(17)
    d_a[0, 0] = np.nan
    write_pfm(tmp_path / "disparity/a.pfm", d_a)
    raw_b = uint16_gt(18)
    write_png16(tmp_path / "disparity/b.png", raw_b)
    d_c = float_gt(19)
    np.save(tmp_path / "disparity/c.npy", d_c)
    (tmp_path / "nocc").mkdir()
    nocc = np.zeros((H, W), np.uint8)
    nocc[2:] = 1
    cv2.imwrite(str(tmp_path / "nocc/a.png"), nocc)
    (tmp_path / "calib.txt").write_text(ETH3D_CALIB)

    with pytest.raises(ConfigError, match="scale"):
        open_source(f"folder:{tmp_path}")
    source = open_source(f"folder:{tmp_path}@scale=256,name='mine'")
    assert len(source) == 3
    a, b, c = source[0], source[1], source[2]
    check_common(a, "mine")
    check_views(a, left_a, right_a, tmp_path / "left/a.png")
    np.testing.assert_array_equal(a["valid"], np.isfinite(d_a))
    np.testing.assert_array_equal(a["nocc"], nocc > 0)
    assert a["calib"]["baseline"] == pytest.approx(0.0598332)
    np.testing.assert_array_equal(b["disparity"], raw_b / np.float32(256))
    np.testing.assert_array_equal(b["valid"], raw_b > 0)
    np.testing.assert_array_equal(c["disparity"], d_c)
    assert "nocc" not in c


# --------------------------------------------------------------------------- bad data and specs


def _kitti_set(tmp_path, n=3):
    base = tmp_path / "training"
    for i in range(n):
        name = f"{i:06d}_10.png"
        write_views(base / "image_2" / name, base / "image_3" / name, seed=i)
        write_png16(base / "disp_occ_0" / name, uint16_gt(i))
    return base


def test_bad_files_raise_data_error_naming_the_file(tmp_path):
    base = _kitti_set(tmp_path, n=4)
    (base / "image_3/000000_10.png").write_bytes(b"not a png")
    io.write_image(base / "image_3/000001_10.png", rgb(0, H + 1, W))  # size mismatch
    write_png16(base / "disp_occ_0/000002_10.png", np.zeros((H, W), np.uint16))  # no valid GT
    write_png16(base / "disp_occ_0/000003_10.png", uint16_gt(3)[:, :-1])  # GT of another size
    source = open_source(f"kitti2015:{tmp_path}")
    with pytest.raises(DataError, match=r"image_3/000000_10\.png"):
        source[0]
    with pytest.raises(DataError, match=r"differ in size.*000001_10\.png"):
        source[1]
    with pytest.raises(DataError, match=r"disp_occ_0/000002_10\.png.*no valid"):
        source[2]
    with pytest.raises(DataError, match=r"disp_occ_0/000003_10\.png: disparity has shape"):
        source[3]
    with pytest.raises(IndexError):
        source[4]


def test_skip_bad_substitutes_and_counts(tmp_path):
    base = _kitti_set(tmp_path, n=4)
    (base / "disp_occ_0/000001_10.png").write_bytes(b"corrupt")
    source = SkipBad(open_source(f"kitti2015:{tmp_path}"))
    assert len(source) == 4
    good = source[0]
    assert "skipped" not in good["meta"] and source.num_skipped == 0
    s = source[1]
    assert source.num_skipped == 1
    assert (
        s["meta"]["skipped"][0]["index"] == 1
        and "000001_10.png" in s["meta"]["skipped"][0]["error"]
    )
    assert s["meta"]["scene"] != "000001_10"
    again = source[1]  # the substitute is a fixed function of the index
    assert again["meta"]["scene"] == s["meta"]["scene"]
    for name in ("000000_10.png", "000002_10.png", "000003_10.png"):
        (base / "disp_occ_0" / name).write_bytes(b"corrupt")
    with pytest.raises(DataError, match="in a row"):
        SkipBad(open_source(f"kitti2015:{tmp_path}"), max_attempts=8)[0]


def test_specs_and_errors(tmp_path):
    _kitti_set(tmp_path, n=1)
    with pytest.raises(ConfigError, match="unknown data kind 'kiti2015'.*kitti2015"):
        open_source(f"kiti2015:{tmp_path}")
    with pytest.raises(ConfigError, match="KIND:PATH"):
        open_source(str(tmp_path))
    with pytest.raises(ConfigError, match="unknown option.*bogus"):
        open_source(f"kitti2015:{tmp_path}@bogus=1")
    with pytest.raises(DataError, match="does not exist"):
        open_source(f"eth3d:{tmp_path / 'nowhere'}")
    with pytest.raises(DataError, match="no samples found"):
        open_source(f"eth3d:{tmp_path}")


def test_readers_pickle_for_grain_workers(tmp_path):
    _kitti_set(tmp_path, n=2)
    source = open_source(f"kitti2015:{tmp_path}")
    clone = pickle.loads(pickle.dumps(SkipBad(source)))
    assert len(clone) == 2
    np.testing.assert_array_equal(clone[1]["disparity"], source[1]["disparity"])
