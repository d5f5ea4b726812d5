"""Sparse seed correspondences: SIFT matching with a ratio test and geometric verification.

Steps, on 8-bit grey images:

1. Keypoints and SIFT descriptors, optionally with affine simulation (ASIFT, OpenCV's
   ``AffineFeature``: the image is re-sampled under a set of tilts and rotations so that
   strongly foreshortened surfaces of wide-baseline pairs still match).
2. RootSIFT descriptors (L1-normalised, element-wise square root), so that Euclidean
   distance compares them by the Hellinger kernel.
3. Mutual (approximate, FLANN kd-tree) nearest neighbours that also pass Lowe's ratio test
   ``d_1 / d_2 < ratio`` (best over second-best distance).
4. A fundamental matrix ``F`` (``x_s^T F x_r = 0`` in homogeneous pixels) by OpenCV's
   USAC MAGSAC++ with a Sampson threshold in pixels; matches within the threshold are the
   verified seeds. A fundamental matrix needs no intrinsics, so the backend stays a pure
   function of the two images.

Fewer than :attr:`SparseMatchingConfig.min_verified` verified matches, or an estimation
that OpenCV cannot complete (its USAC code raises ``cv2.error`` on some degenerate
inputs; MAGSAC++ is then retried with USAC_ACCURATE), is reported as
``fundamental = None`` with the reason in ``status``: the caller must then treat the
pair as unmatched rather than guess.

Steps 1-3 are :func:`sift_candidates`, step 4 is :func:`verify`, which may join the
candidates of other matchers. OpenCV's random generator, one per thread, is seeded (0) at
the start of each, so that a pair always gives the same result in whichever thread it
runs (the classical flow runs steps 1-3 beside the learned matcher).
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from dtvsfm_jax.flow import photometric

#: FLANN randomised kd-trees for descriptor search (ASIFT yields ~10^4 descriptors per image).
FLANN_INDEX_KDTREE = 1
FLANN_TREES = 4
FLANN_CHECKS = 64

#: Robust estimators tried in turn; the next one only when OpenCV raises on the previous.
FUNDAMENTAL_METHODS = (("USAC_MAGSAC", cv2.USAC_MAGSAC), ("USAC_ACCURATE", cv2.USAC_ACCURATE))
#: Fewest matches to estimate a fundamental matrix (7 degrees of freedom) with one left to check it.
MIN_POINTS_FOR_FUNDAMENTAL = 8


@dataclasses.dataclass(frozen=True)
class SparseMatchingConfig:
    """Options of seed matching.

    Attributes:
      affine_simulation: match ASIFT features (slower, many more correct matches on
        wide baselines) instead of plain SIFT.
      max_features: SIFT keypoints kept per image (per simulated view with ASIFT).
      contrast_threshold: SIFT detector contrast threshold (low for blurry frames).
      ratio: Lowe ratio-test threshold.
      sampson_threshold_px: MAGSAC++ inlier threshold on the Sampson distance.
      ransac_confidence, ransac_max_iterations: MAGSAC++ stopping rule.
      min_verified: fewest verified matches for which ``F`` is trusted.
      max_tilt: ASIFT's largest tilt (``1 / cos`` of the simulated latitude).
    """

    affine_simulation: bool = True
    max_features: int = 2000
    contrast_threshold: float = 0.02
    ratio: float = 0.9
    sampson_threshold_px: float = 1.0
    ransac_confidence: float = 0.9999
    ransac_max_iterations: int = 20000
    min_verified: int = 15
    max_tilt: int = 3


@dataclasses.dataclass(frozen=True)
class VerifiedMatches:
    """Seeds verified by a fundamental matrix.

    Attributes:
      points_r, points_s: ``(M, 2)`` float32 pixel positions ``(x, y)`` of the verified
        matches (empty when verification failed).
      sampson_px: ``(M,)`` Sampson distance of each verified match to ``fundamental``.
      fundamental: ``(3, 3)`` float64 with ``x_s^T F x_r = 0``, or ``None`` when too few
        matches were verified to trust it.
      candidates: number of candidate matches before verification (the ratio-test matches
        and any extra candidates).
      status: ``"ok"``, or why no fundamental matrix is trusted.
    """

    points_r: np.ndarray
    points_s: np.ndarray
    sampson_px: np.ndarray
    fundamental: np.ndarray | None
    candidates: int
    status: str = "ok"


def sampson_distance(fundamental: np.ndarray, points_r: np.ndarray, points_s: np.ndarray) -> np.ndarray:
    """First-order geometric distance (pixels) of matches ``(..., 2)`` to ``x_s^T F x_r = 0``.

    ``d = |x_s^T F x_r| / sqrt((F x_r)_1^2 + (F x_r)_2^2 + (F^T x_s)_1^2 + (F^T x_s)_2^2)``.
    """
    return sampson_distance_to_lines(fundamental, epipolar_lines(fundamental, points_r), points_s)


def epipolar_lines(fundamental: np.ndarray, points_r: np.ndarray) -> np.ndarray:
    """``(..., 3)`` float64 lines ``l = F (x_r, y_r, 1)`` in the second image of points ``(..., 2)``."""
    return photometric.homogeneous_transform(fundamental, points_r)


def sampson_distance_to_lines(fundamental: np.ndarray, lines: np.ndarray, points_s: np.ndarray) -> np.ndarray:
    """:func:`sampson_distance` of ``points_s`` ``(..., 2)`` given their partners' :func:`epipolar_lines`.

    The lines depend only on the first image's points, so a caller scoring many
    candidate matches of the same pixels computes them once. The distance is computed in
    the floating-point type of ``lines``: float32 lines (the dense confidence's) give
    float32 distances, accurate to about ``1e-4`` px at image coordinates of a few
    thousand pixels, at a third of the float64 time.
    """
    dtype = lines.dtype
    f = fundamental.astype(dtype)
    x = points_s[..., 0].astype(dtype)
    y = points_s[..., 1].astype(dtype)
    algebraic = lines[..., 0] * x + lines[..., 1] * y + lines[..., 2]
    back_1 = f[0, 0] * x + f[1, 0] * y + f[2, 0]
    back_2 = f[0, 1] * x + f[1, 1] * y + f[2, 1]
    norm_sq = lines[..., 0] ** 2 + lines[..., 1] ** 2 + back_1 ** 2 + back_2 ** 2
    return np.abs(algebraic) / np.sqrt(np.maximum(norm_sq, np.finfo(dtype).tiny))


def make_detector(config: SparseMatchingConfig):
    """The OpenCV feature detector/descriptor that ``config`` names."""
    sift = cv2.SIFT_create(nfeatures=config.max_features, contrastThreshold=config.contrast_threshold)
    if not config.affine_simulation:
        return sift
    return cv2.AffineFeature_create(sift, maxTilt=config.max_tilt, minTilt=0)


def root_sift(descriptors: np.ndarray) -> np.ndarray:
    """RootSIFT: L1-normalise, then take the element-wise square root."""
    l1 = np.abs(descriptors).sum(axis=1, keepdims=True)
    return np.sqrt(descriptors / np.maximum(l1, np.finfo(np.float32).tiny)).astype(np.float32)


def mutual_ratio_matches(descriptors_r: np.ndarray, descriptors_s: np.ndarray, ratio: float) -> np.ndarray:
    """Index pairs ``(K, 2)`` that are mutual nearest neighbours and pass the ratio test."""
    if len(descriptors_r) < 2 or len(descriptors_s) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    matcher = cv2.FlannBasedMatcher({"algorithm": FLANN_INDEX_KDTREE, "trees": FLANN_TREES}, {"checks": FLANN_CHECKS})
    forward = matcher.knnMatch(descriptors_r, descriptors_s, k=2)
    backward = {m.queryIdx: m.trainIdx for m in matcher.match(descriptors_s, descriptors_r)}
    pairs = [
        (best.queryIdx, best.trainIdx)
        for best, second in (m for m in forward if len(m) == 2)
        if best.distance < ratio * second.distance and backward.get(best.trainIdx) == best.queryIdx
    ]
    return np.asarray(pairs, dtype=np.int64).reshape(-1, 2)


def estimate_fundamental(points_r: np.ndarray, points_s: np.ndarray, config: SparseMatchingConfig):
    """``(F or None, inlier mask, status)`` by USAC MAGSAC++ (USAC_ACCURATE if it raises)."""
    inliers = np.zeros(len(points_r), dtype=bool)
    if len(points_r) < MIN_POINTS_FOR_FUNDAMENTAL:
        return None, inliers, f"only {len(points_r)} candidate matches"
    errors = []
    for name, method in FUNDAMENTAL_METHODS:
        try:
            fundamental, mask = cv2.findFundamentalMat(
                points_r, points_s, method, config.sampson_threshold_px,
                config.ransac_confidence, config.ransac_max_iterations)
        except cv2.error as error:
            errors.append(f"{name}: {str(error).strip().splitlines()[-1]}")
            continue
        if fundamental is None or fundamental.shape != (3, 3) or mask is None:
            return None, inliers, f"{name} found no fundamental matrix"
        return fundamental.astype(np.float64), mask.ravel().astype(bool), "ok"
    return None, inliers, "fundamental matrix estimation failed (" + "; ".join(errors) + ")"


def sift_candidates(gray_r: np.ndarray, gray_s: np.ndarray, config: SparseMatchingConfig
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Candidate matches ``(points_r (K, 2), points_s (K, 2))`` float32 of steps 1-3.

    OpenCV's random generator (the FLANN trees draw from it) is seeded first in the calling
    thread: OpenCV keeps one generator per thread, so the candidates are the same in
    whichever thread this runs.
    """
    cv2.setRNGSeed(0)
    detector = make_detector(config)
    keypoints_r, descriptors_r = detector.detectAndCompute(gray_r, None)
    keypoints_s, descriptors_s = detector.detectAndCompute(gray_s, None)
    if descriptors_r is None or descriptors_s is None:
        index = np.zeros((0, 2), np.int64)
    else:
        index = mutual_ratio_matches(root_sift(descriptors_r), root_sift(descriptors_s), config.ratio)
    points_r = np.float32([keypoints_r[i].pt for i in index[:, 0]]).reshape(-1, 2)
    points_s = np.float32([keypoints_s[i].pt for i in index[:, 1]]).reshape(-1, 2)
    return points_r, points_s


def verify(candidates: list[tuple[np.ndarray, np.ndarray]], config: SparseMatchingConfig) -> VerifiedMatches:
    """Step 4 on the candidate sets ``[(points_r (K, 2), points_s (K, 2)), ...]`` joined in order.

    All sets (SIFT's, a learned matcher's) are verified by the same ``F``; no set at all is
    no candidate match.
    """
    cv2.setRNGSeed(0)
    empty = np.zeros((0, 2), dtype=np.float32)
    points_r = np.concatenate([empty] + [np.asarray(p, np.float32).reshape(-1, 2) for p, _ in candidates])
    points_s = np.concatenate([empty] + [np.asarray(p, np.float32).reshape(-1, 2) for _, p in candidates])
    total = len(points_r)
    fundamental, inliers, status = estimate_fundamental(points_r, points_s, config)
    if fundamental is not None and inliers.sum() < config.min_verified:
        fundamental, status = None, f"only {inliers.sum()} verified matches (fewer than {config.min_verified})"
    if fundamental is None:
        return VerifiedMatches(empty, empty, np.zeros(0, np.float32), None, total, status)
    points_r, points_s = points_r[inliers], points_s[inliers]
    residual = sampson_distance(fundamental, points_r, points_s).astype(np.float32)
    return VerifiedMatches(points_r, points_s, residual, fundamental, total)
