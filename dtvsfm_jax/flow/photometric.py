"""Photometric comparison of images on the OpenCV side: grey conversion, sampling, NCC.

The classical flow backend works on numpy arrays with OpenCV, so these are the numpy
counterparts of :func:`dtvsfm_jax.geometry.bilinear_sample` and friends (no JAX
dispatch per call, OpenCV's multi-threaded kernels).

* Sampling follows OpenCV's ``remap``: pixel ``(i, j)`` has its centre at
  ``(x, y) = (j, i)``; positions beyond the border read the replicated border and must
  be masked with :func:`inside`.
* Zero-mean normalised cross-correlation over a ``w x w`` window,
  ``NCC = (E[ab] - E[a] E[b]) / sqrt(Var a Var b)``, with box-filtered moments; it is 0
  where either window is flat (no evidence either way).
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from dtvsfm_jax import geometry

#: Product of window variances below which NCC is undefined (reported as 0).
MIN_VARIANCE_PRODUCT = 1e-10


def to_gray_uint8(image: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` RGB in ``[0, 1]`` to an 8-bit grey image."""
    return cv2.cvtColor(np.round(image * 255.0).astype(np.uint8), cv2.COLOR_RGB2GRAY)


@functools.lru_cache(maxsize=8)
def pixel_grid(height: int, width: int) -> np.ndarray:
    """``(H, W, 2)`` float32 pixel centres ``(x, y)`` as a read-only numpy array (cached per size)."""
    grid = np.array(geometry.pixel_grid(height, width))
    grid.flags.writeable = False
    return grid


def homogeneous_transform(matrix: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``(..., 3)`` float64 ``M (x, y, 1)`` of pixel positions ``(..., 2)``, elementwise (no matmul of a
    stacked array): a homography's image before the division, or a fundamental matrix's epipolar lines."""
    x = points[..., 0].astype(np.float64)
    y = points[..., 1].astype(np.float64)
    return np.stack([matrix[i, 0] * x + matrix[i, 1] * y + matrix[i, 2] for i in range(3)], axis=-1)


def sample(image: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``image`` at ``positions`` ``(H, W, 2)``, border replicated."""
    return cv2.remap(image, positions[..., 0], positions[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def inside(positions: np.ndarray, height: int, width: int) -> np.ndarray:
    """True where positions lie within the pixel-centre extent ``[0, W-1] x [0, H-1]``."""
    x, y = positions[..., 0], positions[..., 1]
    return (x >= 0) & (y >= 0) & (x <= width - 1) & (y <= height - 1)


def local_statistics(image: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Box-filtered mean and variance of a float32 image over ``window x window``."""
    mean = cv2.blur(image, (window, window))
    variance = np.maximum(cv2.blur(image * image, (window, window)) - mean * mean, 0.0)
    return mean, variance


def normalised_cross_correlation(a: np.ndarray, b: np.ndarray, window: int,
                                 statistics_a: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Zero-mean NCC in ``[-1, 1]`` of two aligned float32 images over each window.

    ``statistics_a``: ``local_statistics(a, window)`` where the caller already has it.
    """
    mean_a, var_a = local_statistics(a, window) if statistics_a is None else statistics_a
    mean_b, var_b = local_statistics(b, window)
    covariance = cv2.blur(a * b, (window, window)) - mean_a * mean_b
    variance_product = var_a * var_b
    defined = variance_product > MIN_VARIANCE_PRODUCT
    ncc = covariance / np.sqrt(np.where(defined, variance_product, 1.0))
    return np.clip(np.where(defined, ncc, 0.0), -1.0, 1.0).astype(np.float32)


def round_trip_error(flow_ab: np.ndarray, flow_ba: np.ndarray) -> np.ndarray:
    """Forward-backward error ``|Y_ab(p) + Y_ba(p + Y_ab(p))|`` in pixels, ``(H, W)``."""
    height, width = flow_ab.shape[:2]
    difference = flow_ab + sample(flow_ba, pixel_grid(height, width) + flow_ab)
    return np.sqrt(np.square(difference[..., 0]) + np.square(difference[..., 1]))
