"""Checks of the images and intrinsics a caller hands to the library, in one place.

Each check returns its input as the array the library computes with (float32 images,
float64 intrinsics) and raises :class:`dtvsfm_jax.errors.InputError` with a one-line
message naming the argument when the input is not acceptable. Non-finite values are
rejected rather than guessed at. Only numpy is imported, so that any layer (flow, depth,
pose, pipeline, command line) can check its inputs without pulling in more.
"""

from __future__ import annotations

import numpy as np

from dtvsfm_jax.errors import InputError


def check_intrinsics(K, name: str) -> np.ndarray:
    """``K`` as a finite float64 3x3 pinhole matrix with positive focal lengths ``fx``, ``fy``."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise InputError(f"{name} must be a finite 3x3 matrix, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise InputError(f"{name} must be a finite 3x3 matrix, got {K.tolist()}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"{name} must have positive focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}")
    return K


def check_image(image, name: str) -> np.ndarray:
    """``image`` as a float32 ``(H, W, 3)`` RGB array, finite with values in ``[0, 1]``."""
    array = np.asarray(image, dtype=np.float32)
    if array.ndim != 3 or array.shape[2] != 3:
        raise InputError(f"{name} must be an (H, W, 3) RGB image, got shape {array.shape}")
    if not np.all(np.isfinite(array)) or array.min() < 0.0 or array.max() > 1.0:
        raise InputError(f"{name} must be finite with values in [0, 1]")
    return array


def check_image_pair(image_r, image_s) -> tuple[np.ndarray, np.ndarray]:
    """Both images checked by :func:`check_image` (as ``image_r``, ``image_s``), of the same size."""
    image_r, image_s = check_image(image_r, "image_r"), check_image(image_s, "image_s")
    if image_r.shape != image_s.shape:
        raise InputError(f"image_r {image_r.shape} and image_s {image_s.shape} must have the same size")
    return image_r, image_s
