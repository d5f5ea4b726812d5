"""Settings of the host essential-matrix estimators, importable without OpenCV.

:func:`dtvsfm_jax.pose.host_estimator.estimate_relative_pose_opencv` runs one of
OpenCV's robust estimators (by the names of :data:`OPENCV_METHOD_NAMES`) or poselib's
LO-RANSAC (``"poselib"``, the optional extra ``pip install -e ".[poselib]"``). Building a
configuration checks its values only; whether poselib is installed is checked when the
estimator runs.
"""

from __future__ import annotations

from dataclasses import dataclass

from dtvsfm_jax.errors import InputError

#: OpenCV's robust estimators, by the names the configuration uses (``cv2.RANSAC``, ...).
OPENCV_METHOD_NAMES = ("ransac", "lmeds", "usac_default", "usac_accurate", "usac_fast", "usac_magsac",
                       "usac_prosac", "usac_parallel")
#: Every estimator ``EssentialEstimatorConfig.method`` accepts.
ESTIMATOR_METHODS = (*OPENCV_METHOD_NAMES, "poselib")
#: Fewest correspondences of any essential-matrix solver (the 5-point algorithm).
MINIMAL_POINTS = 5


@dataclass(frozen=True)
class EssentialEstimatorConfig:
    """Configuration of :func:`~dtvsfm_jax.pose.host_estimator.estimate_relative_pose_opencv`.

    The paper's defaults. ``method`` is one of :data:`ESTIMATOR_METHODS`;
    ``fallback_method`` (an OpenCV method) runs when ``method`` raises ``cv2.error`` or
    returns no ``E``, ``None`` disables the fallback. ``threshold_px`` is the Sampson /
    epipolar distance in pixels, ``confidence`` the success probability,
    ``max_iterations`` the estimator's hypothesis budget and ``min_points`` the fewest
    inliers of a successful estimate. ``homography_hypotheses``: where the estimate is
    polished (:func:`~dtvsfm_jax.pose.host_estimator.estimate_and_polish`), also polish the
    poses of the correspondences' dominant homography, and let one that is another solution
    of lower MSAC cost replace the estimator's
    (:mod:`dtvsfm_jax.pose.homography_hypotheses`: on a scene dominated by one plane both
    readings of its homography explain the plane, and RANSAC can keep the wrong one).
    ``ambiguous_cost_ratio``: with the plane hypotheses, the returned pose is reported
    ambiguous where another solution (a polished pose whose rotation lies more than
    :data:`~dtvsfm_jax.pose.host_estimator.DISTINCT_ROTATION_DEG` from it) reaches an MSAC
    cost below this many times its own: the correspondences then do not tell two poses
    apart (:attr:`~dtvsfm_jax.pose.host_estimator.PolishedEstimate.rival_cost_ratio`).
    """

    method: str = "ransac"
    fallback_method: str | None = "usac_magsac"
    threshold_px: float = 1.0
    confidence: float = 0.99
    max_iterations: int = 1000
    min_points: int = MINIMAL_POINTS
    homography_hypotheses: bool = True
    ambiguous_cost_ratio: float = 1.25

    def __post_init__(self):
        if self.method not in ESTIMATOR_METHODS:
            raise InputError(f"unknown essential-matrix method {self.method!r}; choose from {ESTIMATOR_METHODS}")
        if self.fallback_method is not None and self.fallback_method not in OPENCV_METHOD_NAMES:
            raise InputError(f"unknown fallback method {self.fallback_method!r}; "
                             f"choose from {OPENCV_METHOD_NAMES} or None")
        if not self.ambiguous_cost_ratio >= 1.0:
            raise InputError(f"ambiguous_cost_ratio must be at least 1, got {self.ambiguous_cost_ratio}")
        if not self.threshold_px > 0:
            raise InputError(f"threshold_px must be positive, got {self.threshold_px}")
        if not 0.0 < self.confidence < 1.0:
            raise InputError(f"confidence must lie in (0, 1), got {self.confidence}")
        if self.max_iterations < 1:
            raise InputError(f"max_iterations must be at least 1, got {self.max_iterations}")
