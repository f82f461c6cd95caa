"""Augmentation on preprocessed YUV batches."""

from __future__ import annotations

import numpy as np
import pytest

from rolle.train.augment import (
    NONE,
    Augment,
    augment_batch,
    darken,
    flip,
    shadow_masks,
    shift,
    tilt,
)


def _batch(n=6, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, 255, (n, 3, 66, 200)).astype(np.float32)
    y = rng.uniform(-0.9, 0.9, n).astype(np.float32)
    return x, y


def test_flip_mirrors_the_frame_and_negates_steering():
    x, y = _batch()
    x0, y0 = x.copy(), y.copy()
    which = np.array([True, False, True, False, False, True])
    flip(x, y, which)
    np.testing.assert_array_equal(y[which], -y0[which])
    np.testing.assert_array_equal(y[~which], y0[~which])
    np.testing.assert_array_equal(x[0], x0[0][..., ::-1])
    np.testing.assert_array_equal(x[1], x0[1])


def test_flip_always_negates_steering_in_a_full_augmented_batch():
    x, y = _batch(200)
    aug = Augment(flip_p=1.0, brightness=(1.0, 1.0), shadow_p=0.0, shift_px=0, tilt_px=0)
    out_x, out_y = augment_batch(x.copy(), y.copy(), np.random.default_rng(1), aug)
    np.testing.assert_allclose(out_y, -y)
    np.testing.assert_allclose(out_x, x[..., ::-1])


def test_shift_right_moves_pixels_right_and_repeats_the_edge():
    x = np.tile(np.arange(200, dtype=np.float32), (2, 3, 66, 1))
    out = shift(x, np.array([3, -2]))
    np.testing.assert_array_equal(out[0, 0, 0, :5], [0, 0, 0, 0, 1])
    np.testing.assert_array_equal(out[0, 0, 0, 3:10], np.arange(7))
    np.testing.assert_array_equal(out[1, 0, 0, -3:], [199, 199, 199])


def test_shifting_the_picture_right_steers_right():
    x, y = _batch(300)
    aug = Augment(
        flip_p=0.0, brightness=(1.0, 1.0), shadow_p=0.0, shift_px=8, shift_steering_per_px=0.01
    )
    rng = np.random.default_rng(3)
    px = np.random.default_rng(3).integers(-8, 9, size=300)  # the draw augment_batch will make
    out_x, out_y = augment_batch(x.copy(), y.copy(), rng, aug)
    np.testing.assert_allclose(out_y, np.clip(y + 0.01 * px, -1, 1), atol=1e-6)
    assert np.corrcoef(px, out_y - y)[0, 1] > 0.99


def test_tilt_down_moves_rows_down_and_repeats_the_edge_row():
    x = np.tile(np.arange(66, dtype=np.float32)[:, None], (2, 3, 1, 200))
    out = tilt(x, np.array([4, -3]))
    np.testing.assert_array_equal(out[0, 0, :6, 0], [0, 0, 0, 0, 0, 1])
    np.testing.assert_array_equal(out[0, 1, 4:20, 7], np.arange(16))
    np.testing.assert_array_equal(out[1, 2, -5:, 0], [64, 65, 65, 65, 65])
    np.testing.assert_array_equal(tilt(x, np.array([0, 0])), x)


def test_tilting_the_camera_keeps_the_steering_and_stays_within_its_rows():
    x, y = _batch(100)
    aug = Augment(
        flip_p=0.0, brightness=(1.0, 1.0), shadow_p=0.0, shift_px=0, tilt_px=5, tilt_p=1.0
    )
    out_x, out_y = augment_batch(x.copy(), y.copy(), np.random.default_rng(2), aug)
    np.testing.assert_array_equal(out_y, y)  # the same car, the same right steering
    moved = []
    for i in range(len(x)):
        found = [s for s in range(-5, 6) if np.array_equal(out_x[i], tilt(x[i : i + 1], [s])[0])]
        assert len(found) == 1, "each frame is its own picture moved by a whole number of rows"
        moved.append(found[0])
    assert min(moved) == -5 and max(moved) == 5 and moved.count(0) < 30


@pytest.mark.parametrize("share", [0.0, 0.5])
def test_tilt_p_tilts_only_its_share_of_the_frames(share):
    rng = np.random.default_rng(0)
    x = rng.uniform(0, 255, (3000, 3, 12, 8)).astype(np.float32)  # small frames, many of them
    y = np.zeros(len(x), np.float32)
    aug = Augment(
        flip_p=0.0, brightness=(1.0, 1.0), shadow_p=0.0, shift_px=0, tilt_px=5, tilt_p=share
    )
    out_x, _ = augment_batch(x.copy(), y.copy(), np.random.default_rng(4), aug)
    kept = np.mean([np.array_equal(a, b) for a, b in zip(out_x, x, strict=True)])
    # Untilted frames: those not chosen, and the chosen ones that drew 0 rows (1 in 11).
    expected = (1 - share) + share / 11
    assert abs(kept - expected) < 0.04  # 4 standard deviations of 3,000 draws


def test_darken_scales_light_like_rgb_and_keeps_grey_grey():
    planes = np.empty((1, 3, 2, 2), np.float32)
    planes[:, 0], planes[:, 1], planes[:, 2] = 200.0, 128.0, 168.0
    darken(planes, np.array([0.5], np.float32)[:, None, None])
    assert planes[0, 0, 0, 0] == 100.0
    assert planes[0, 1, 0, 0] == 128.0  # neutral chroma stays neutral
    assert planes[0, 2, 0, 0] == 148.0  # colour fades towards neutral with the light


def test_shadow_darkens_one_side_of_a_line_and_leaves_the_rest():
    masks = shadow_masks(50, 66, 200, np.random.default_rng(0))
    assert masks.shape == (50, 66, 200)
    share = masks.mean(axis=(1, 2))
    assert share.min() >= 0.0 and share.max() <= 1.0 and 0.2 < share.mean() < 0.8
    # Each row of a mask is one contiguous run: a shadow edge is a single line.
    changes = np.abs(np.diff(masks.astype(int), axis=2)).sum(axis=2)
    assert changes.max() <= 1


def test_shadowed_frames_only_get_darker():
    x, y = _batch(40)
    aug = Augment(flip_p=0.0, brightness=(1.0, 1.0), shadow_p=1.0, shift_px=0, tilt_px=0)
    out, _ = augment_batch(x.copy(), y.copy(), np.random.default_rng(0), aug)
    assert np.all(out[:, 0] <= x[:, 0] + 1e-4)
    assert (out[:, 0] < x[:, 0] - 1).mean() > 0.2


def test_augmented_batches_stay_in_range():
    x, y = _batch(64)
    y[:4] = [1.0, -1.0, 0.99, -0.99]
    out_x, out_y = augment_batch(x, y, np.random.default_rng(0), Augment(brightness=(0.2, 2.0)))
    assert out_x.dtype == np.float32 and out_x.shape == (64, 3, 66, 200)
    assert out_x.min() >= 0 and out_x.max() <= 255
    assert out_y.min() >= -1 and out_y.max() <= 1


def test_no_augmentation_leaves_the_batch_unchanged():
    x, y = _batch()
    out_x, out_y = augment_batch(x.copy(), y.copy(), np.random.default_rng(0), NONE)
    np.testing.assert_array_equal(out_x, x)
    np.testing.assert_array_equal(out_y, y)


@pytest.mark.parametrize("seed", [0, 1])
def test_same_seed_gives_the_same_augmentation(seed):
    x, y = _batch()
    a = augment_batch(x.copy(), y.copy(), np.random.default_rng(seed), Augment())
    b = augment_batch(x.copy(), y.copy(), np.random.default_rng(seed), Augment())
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
