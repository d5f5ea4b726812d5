"""The fundamental matrix by OpenCV's robust estimators.

Where the focal lengths are unknown, RANSAC cannot run on the essential matrix without a
``K``; it runs on ``F`` (``x_s^T F x_r = 0`` in pixels), which needs nothing but the
correspondences, and Bougnoux's focal lengths come from it
(:mod:`dtvsfm_jax.pose.focal_from_fundamental`).

OpenCV 5 (5.1, the release the tests are checked with): ``cv2.findFundamentalMat`` takes
the method (``FM_RANSAC``, ``FM_LMEDS`` or a ``USAC_*`` flag; the configuration's names of
:data:`~dtvsfm_jax.pose.estimator_config.OPENCV_METHOD_NAMES`), the threshold (distance to
the epipolar line, pixels), the confidence and ``maxIters``. Its random draws use OpenCV's
global generator, so :func:`estimate_fundamental_opencv` seeds it (``cv2.setRNGSeed``)
before each call: without that a run depends on what OpenCV drew before. ``FM_RANSAC``
refits its final ``F`` on its inliers. An ``F`` of the wrong shape or none at all is a
failure with the reason, not an exception; poselib's estimator is not offered here.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from dtvsfm_jax.errors import InputError
from dtvsfm_jax.pose.estimator_config import EssentialEstimatorConfig
from dtvsfm_jax.pose.host_estimator import OPENCV_METHODS

#: Fewest correspondences of OpenCV's robust fundamental-matrix estimators (the 8-point algorithm).
MINIMAL_POINTS_F = 8
#: ``cv2.FM_RANSAC`` and ``cv2.FM_LMEDS`` are the fundamental-matrix flags of "ransac" and "lmeds".
_FUNDAMENTAL_METHODS = {**OPENCV_METHODS, "ransac": cv2.FM_RANSAC, "lmeds": cv2.FM_LMEDS}


@dataclasses.dataclass(frozen=True)
class FundamentalEstimate:
    """Result of :func:`estimate_fundamental_opencv`.

    ``F`` ``(3, 3)`` (unit Frobenius norm) or None; ``inlier_mask`` ``(N,)`` bool over the input
    (False for dropped entries); ``method``; ``success``; ``num_used`` the correspondences
    given to OpenCV; ``message`` why it failed ("" otherwise).
    """

    F: np.ndarray | None
    inlier_mask: np.ndarray
    method: str
    success: bool
    num_used: int
    message: str = ""


def estimate_fundamental_opencv(points_r, points_s, config: EssentialEstimatorConfig = EssentialEstimatorConfig(),
                                seed: int = 0) -> FundamentalEstimate:
    """``F`` with ``x_s^T F x_r = 0`` from pixel correspondences ``(N, 2)`` by ``config.method``.

    Non-finite correspondences are dropped. ``config.threshold_px``, ``confidence`` and
    ``max_iterations`` are passed on; ``seed`` seeds OpenCV's generator. InputError for
    ``method="poselib"``.
    """
    if config.method not in _FUNDAMENTAL_METHODS:
        raise InputError(f"the fundamental-matrix RANSAC (unknown focal lengths) runs OpenCV's estimators; "
                         f"{config.method!r} is not one of them")
    points_r, points_s = np.asarray(points_r, np.float64), np.asarray(points_s, np.float64)
    used = np.all(np.isfinite(points_r), axis=1) & np.all(np.isfinite(points_s), axis=1)
    num_used = int(used.sum())
    mask = np.zeros(len(points_r), bool)
    fewest = max(config.min_points, MINIMAL_POINTS_F)
    if num_used < fewest:
        return FundamentalEstimate(None, mask, config.method, False, num_used,
                                   f"too few correspondences for F: {num_used} < {fewest}")
    cv2.setRNGSeed(int(seed))
    try:
        F, inliers = cv2.findFundamentalMat(np.ascontiguousarray(points_r[used]), np.ascontiguousarray(points_s[used]),
                                            _FUNDAMENTAL_METHODS[config.method], config.threshold_px,
                                            config.confidence, config.max_iterations)
    except cv2.error as error:
        return FundamentalEstimate(None, mask, config.method, False, num_used,
                                   f"{config.method} raised cv2.error: {str(error).strip().splitlines()[-1]}")
    if F is None or F.shape != (3, 3) or inliers is None or not np.all(np.isfinite(F)):
        return FundamentalEstimate(None, mask, config.method, False, num_used,
                                   f"{config.method} returned no fundamental matrix")
    mask[np.nonzero(used)[0]] = inliers.ravel().astype(bool)
    if int(mask.sum()) < config.min_points:
        return FundamentalEstimate(None, mask, config.method, False, num_used,
                                   f"{int(mask.sum())} inliers of F, fewer than {config.min_points}")
    return FundamentalEstimate(F / np.linalg.norm(F), mask, config.method, True, num_used)
