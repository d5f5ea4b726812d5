"""The classical peer of the pose tables: SIFT matches + essential-matrix RANSAC.

The sparse baseline of the two-view benchmarks (the "SIFT + RANSAC" rows of SuperGlue's
and the paper's tables), measured in the same run as the pipeline:

1. the images are converted to 8-bit grey and OpenCV's SIFT keeps the ``max_features``
   strongest keypoints of each (``cv2.SIFT_create(4096)``, default detector settings);
2. every reference descriptor is matched to its two nearest source descriptors
   (brute force, L2) and kept when ``d_1 < ratio * d_2`` (Lowe's ratio test, 0.8);
3. ``T_0to1`` comes from :func:`dtvsfm_jax.pose.host_estimator.estimate_relative_pose_opencv`
   on those matches (OpenCV's essential-matrix RANSAC and ``recoverPose``, the pipeline's
   own initial-pose estimator and its defaults), ``||t|| = 1``.

Fewer matches than the estimator needs, or a failed estimate, is a failed pair with the
reason. The baseline gives no dense depth (``depth_r = depth_s = None``). OpenCV's random
generator is seeded before each pair, so that runs repeat.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from dtvsfm_jax.pose.estimator_config import EssentialEstimatorConfig
from dtvsfm_jax.pose.host_estimator import estimate_relative_pose_opencv

#: Keypoints kept per image and ratio-test threshold of the published baseline.
SIFT_FEATURES = 4096
SIFT_RATIO = 0.8
#: Seed of OpenCV's RANSAC sampling.
RANSAC_SEED = 0


@dataclasses.dataclass(frozen=True)
class SiftBaselineConfig:
    """Keypoints per image, ratio-test threshold and the essential-matrix estimator's settings."""

    max_features: int = SIFT_FEATURES
    ratio: float = SIFT_RATIO
    essential: EssentialEstimatorConfig = EssentialEstimatorConfig()


@dataclasses.dataclass(frozen=True)
class SparsePoseEstimate:
    """A pose from sparse matches; no dense depth."""

    T_0to1: np.ndarray
    failed: bool
    failure_reason: str | None
    num_matches: int
    num_inliers: int
    depth_r: None = None
    depth_s: None = None


def _grey_uint8(image: np.ndarray) -> np.ndarray:
    rgb = np.round(np.clip(np.asarray(image, np.float32), 0.0, 1.0) * 255.0).astype(np.uint8)
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)


def ratio_test_matches(image_r: np.ndarray, image_s: np.ndarray, max_features: int = SIFT_FEATURES,
                       ratio: float = SIFT_RATIO) -> tuple[np.ndarray, np.ndarray]:
    """``(points_r, points_s)``, ``(M, 2)`` pixel positions ``(x, y)`` of SIFT ratio-test matches."""
    sift = cv2.SIFT_create(max_features)
    keypoints_r, descriptors_r = sift.detectAndCompute(_grey_uint8(image_r), None)
    keypoints_s, descriptors_s = sift.detectAndCompute(_grey_uint8(image_s), None)
    if descriptors_r is None or descriptors_s is None or len(descriptors_s) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(descriptors_r, descriptors_s, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    points_r = np.array([keypoints_r[m.queryIdx].pt for m in good], np.float64).reshape(-1, 2)
    points_s = np.array([keypoints_s[m.trainIdx].pt for m in good], np.float64).reshape(-1, 2)
    return points_r, points_s


class SiftEssentialBaseline:
    """``SiftEssentialBaseline(config)(image_r, image_s, K_r, K_s) -> SparsePoseEstimate``."""

    def __init__(self, config: SiftBaselineConfig = SiftBaselineConfig()):
        self.config = config

    def __call__(self, image_r, image_s, K_r, K_s) -> SparsePoseEstimate:
        points_r, points_s = ratio_test_matches(image_r, image_s, self.config.max_features, self.config.ratio)
        return pose_from_matches(points_r, points_s, K_r, K_s, self.config.essential)


def pose_from_matches(points_r: np.ndarray, points_s: np.ndarray, K_r, K_s,
                      essential: EssentialEstimatorConfig) -> SparsePoseEstimate:
    """Step 3 of the module docstring on any sparse matches ``(M, 2)``, OpenCV's generator seeded first."""
    cv2.setRNGSeed(RANSAC_SEED)
    estimate = estimate_relative_pose_opencv(points_r, points_s, K_r, K_s, config=essential)
    return SparsePoseEstimate(T_0to1=estimate.T_0to1, failed=not estimate.success,
                              failure_reason=None if estimate.success else estimate.message,
                              num_matches=len(points_r), num_inliers=estimate.num_inliers)
