"""Input validation: accepted inputs come back as the library's arrays, rejected ones name the argument."""

import numpy as np
import pytest

from dtvsfm_jax.errors import InputError
from dtvsfm_jax.validation import check_image, check_image_pair, check_intrinsics

K = [[50.0, 0.0, 31.5], [0.0, 40.0, 23.5], [0.0, 0.0, 1.0]]


def test_check_intrinsics_returns_float64_and_keeps_values():
    checked = check_intrinsics(np.asarray(K, np.float32), "K_r")
    assert checked.dtype == np.float64
    np.testing.assert_array_equal(checked, K)


@pytest.mark.parametrize("bad, message", [
    (np.eye(4), r"K_s must be a finite 3x3 matrix, got shape \(4, 4\)"),
    (np.where(np.eye(3) > 0, np.nan, 0.0), r"K_s must be a finite 3x3 matrix, got \[\[nan"),
    (np.diag([0.0, 40.0, 1.0]), r"K_s must have positive focal lengths, got fx=0.0, fy=40.0"),
    (np.diag([50.0, -1.0, 1.0]), r"K_s must have positive focal lengths, got fx=50.0, fy=-1.0"),
])
def test_check_intrinsics_names_the_argument_and_the_fault(bad, message):
    with pytest.raises(InputError, match=message):
        check_intrinsics(bad, "K_s")


def test_check_image_returns_float32_and_keeps_values():
    image = np.random.default_rng(0).random((4, 6, 3))
    checked = check_image(image, "image")
    assert checked.dtype == np.float32
    np.testing.assert_array_equal(checked, image.astype(np.float32))


@pytest.mark.parametrize("bad, message", [
    (np.zeros((4, 6)), r"img must be an \(H, W, 3\) RGB image, got shape \(4, 6\)"),
    (np.zeros((4, 6, 4)), r"img must be an \(H, W, 3\) RGB image, got shape \(4, 6, 4\)"),
    (np.full((4, 6, 3), 2.0), r"img must be finite with values in \[0, 1\]"),
    (np.full((4, 6, 3), -0.1), r"img must be finite with values in \[0, 1\]"),
    (np.full((4, 6, 3), np.nan), r"img must be finite with values in \[0, 1\]"),
])
def test_check_image_names_the_argument_and_the_fault(bad, message):
    with pytest.raises(InputError, match=message):
        check_image(bad, "img")


def test_check_image_pair_names_the_bad_argument():
    good = np.zeros((4, 6, 3), np.float32)
    with pytest.raises(InputError, match=r"image_r \(4, 6, 3\) and image_s \(4, 5, 3\) must have the same size"):
        check_image_pair(good, np.zeros((4, 5, 3)))
    with pytest.raises(InputError, match="image_r"):
        check_image_pair(np.zeros((4, 6)), good)
    with pytest.raises(InputError, match="image_s"):
        check_image_pair(good, np.full((4, 6, 3), 2.0))
    with pytest.raises(InputError, match="image_s"):
        check_image_pair(good, np.full((4, 6, 3), np.nan))
    image_r, image_s = check_image_pair(good.astype(np.float64) + 0.5, good)
    assert image_r.dtype == np.float32 and image_s.dtype == np.float32
    np.testing.assert_array_equal(image_r, np.full((4, 6, 3), 0.5, np.float32))
