import numpy as np
import pytest

from nbs_jax.data import sizing
from nbs_jax.errors import InputError


def ramp_image(h, w):
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([x % 256, y % 256, (x + y) % 256], -1).astype(np.uint8)


@pytest.mark.parametrize("orig", [(37, 53), (14, 28), (61, 99)])
def test_resize_round_trip_scales_disparity(orig):
    native = (28, 42)
    plan = sizing.fit_to(orig, native, "resize")
    assert sizing.apply(plan, ramp_image(*orig)).shape == (*native, 3)
    # A constant disparity of 10 native pixels is 10 * w / W original pixels.
    back = sizing.undo_disparity(plan, np.full(native, 10.0, np.float32))
    assert back.shape == orig
    assert np.allclose(back, 10.0 * orig[1] / native[1], atol=1e-4)
    # Batched input works the same.
    batch = sizing.undo_disparity(plan, np.full((2, *native), 10.0, np.float32))
    assert batch.shape == (2, *orig) and np.allclose(batch[1], back)


def test_resize_ground_truth_to_native_and_back():
    orig, native = (31, 47), (28, 42)
    plan = sizing.fit_to(orig, native)
    disp = np.full(orig, 20.0, np.float32)
    gt, ok = sizing.apply_disparity(plan, disp, np.ones(orig, bool))
    assert ok.all() and np.allclose(gt, 20.0 * 42 / 47, atol=1e-4)
    assert np.allclose(sizing.undo_disparity(plan, gt), disp, atol=1e-3)


@pytest.mark.parametrize("orig", [(21, 33), (28, 42), (35, 51), (20, 50)])
def test_pad_mode_is_exact_and_undoes(orig):
    native = (28, 42)
    plan = sizing.fit_to(orig, native, "pad")
    image = ramp_image(*orig)
    placed = sizing.apply(plan, image)
    assert placed.shape == (*native, 3)
    disp = np.random.default_rng(0).uniform(0, 9, orig).astype(np.float32)
    gt, ok = sizing.apply_disparity(plan, disp, np.ones(orig, bool))
    back = sizing.undo_disparity(plan, gt)
    seen = sizing.coverage(plan)
    assert seen.shape == orig
    # Values are untouched where the model saw the pixel; cropped pixels are NaN.
    assert np.array_equal(back[seen], disp[seen])
    assert np.isnan(back[~seen]).all()
    if orig[0] <= native[0] and orig[1] <= native[1]:
        assert seen.all() and ok.sum() == disp.size
        top, left = plan.top, plan.left
        assert np.array_equal(placed[top : top + orig[0], left : left + orig[1]], image)
        # Padding replicates the edge (both views alike, disparity unchanged).
        assert np.array_equal(
            placed[:top, left : left + orig[1]], np.broadcast_to(image[:1], (top, orig[1], 3))
        )
    else:
        assert not seen.all()


def test_fit_mode_letterboxes():
    plan = sizing.fit_to((50, 200), (28, 42), "fit")
    assert plan.scaled_hw == (10, 42) and plan.top == 9 and plan.left == 0
    back = sizing.undo_disparity(plan, np.full((28, 42), 4.2, np.float32))
    assert back.shape == (50, 200) and np.allclose(back, 4.2 * 200 / 42, atol=1e-4)


def test_bad_input():
    with pytest.raises(InputError, match="mode"):
        sizing.fit_to((10, 10), (14, 14), "stretch")
    plan = sizing.fit_to((10, 12), (14, 14))
    with pytest.raises(InputError):
        sizing.apply(plan, np.zeros((11, 12, 3), np.uint8))
    with pytest.raises(InputError):
        sizing.undo_disparity(plan, np.zeros((10, 12), np.float32))
    with pytest.raises(InputError):
        sizing.fit_to((0, 12), (14, 14))
