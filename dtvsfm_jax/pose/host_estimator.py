"""Relative pose from pixel correspondences with OpenCV's essential-matrix estimators.

The estimator the pipeline's mask and initial-pose stages use on the host (numpy in,
numpy out). Conventions: ``T_0to1`` maps reference-camera points to source-camera points,
``X_s = R X_r + t`` (the convention of ``cv2.recoverPose``), with ``||t|| = 1``.

Steps:

1. Correspondences with a non-positive or non-finite weight or non-finite coordinates
   are dropped (their mask entry is False); fewer than ``min_points`` left gives
   ``success = False`` with the reason, not an exception.
2. Both views are mapped to one virtual camera ``K_0 = (K_r + K_s) / 2``:
   ``p' = K_0 K^{-1} [p; 1]``, each with its own ``K`` (the identity map when
   ``K_r == K_s``), so the threshold stays in pixels and means the same for every
   OpenCV method. This is what OpenCV 5's two-camera overload
   ``findEssentialMat(p1, p2, K1, d1, K2, d2, ...)`` does internally, but that overload
   takes no ``maxIters``. (Passing normalised points with ``K = I`` and the threshold
   divided by the focal length is equivalent for ``RANSAC`` but not for
   ``USAC_MAGSAC``, whose inlier set then shrinks: measured 119 against 149 inliers on
   the same synthetic pair.)
3. ``cv2.findEssentialMat(p'_r, p'_s, K_0, method, confidence, threshold_px, maxIters)``.
   OpenCV 5's ``cv2.RANSAC`` path (the 5-point solver) raises ``cv2.error`` (an assertion
   in ``solvePoly``) on some inputs; that error, or an empty ``E``, is answered by one
   retry with ``fallback_method`` (default ``USAC_MAGSAC``), and ``fallback_used`` and
   ``method`` record what ran. Where ``E`` holds several stacked ``3x3`` solutions the one
   with most points passing the cheirality test is kept.
4. ``cv2.recoverPose(E, p'_r, p'_s, K_0, mask)``: the decomposition of ``E`` and the
   cheirality check on the RANSAC inliers. Fewer than ``min_points`` inliers in front of
   both cameras (correspondences without parallax, such as zero motion, where ``E`` is
   undefined and the 5-point solver's ``solvePoly`` assertion fires) is a failure.

``method="poselib"`` uses poselib's LO-RANSAC (``estimate_relative_pose``) where that
package is installed (the optional extra ``pip install -e ".[poselib]"``); where it is
not, :func:`estimate_relative_pose_opencv` raises :class:`~dtvsfm_jax.errors.InputError`.
Fewer than ``min_points`` poselib inliers (or its zero-translation "no solution") is a
failure, as for OpenCV.

:func:`estimate_and_polish` is the estimate followed by the MSAC polish of
:mod:`dtvsfm_jax.pose.polish`, with the polished pose's MSAC cost; with
``homography_hypotheses`` it also polishes the poses of the dominant plane's homography
(:mod:`dtvsfm_jax.pose.homography_hypotheses`, the essential matrix's ambiguity on planar
scenes); one that is another solution of lower cost replaces the estimator's pose.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np

from dtvsfm_jax.errors import InputError
from dtvsfm_jax.metrics.pose import rotation_angle_error
from dtvsfm_jax.pose.estimator_config import MINIMAL_POINTS, OPENCV_METHOD_NAMES, EssentialEstimatorConfig
from dtvsfm_jax.pose.homography_hypotheses import homography_pose_candidates
from dtvsfm_jax.pose.polish import polish_relative_pose
from dtvsfm_jax.validation import check_intrinsics

#: OpenCV's robust estimators by the configuration's names.
OPENCV_METHODS = dict(zip(OPENCV_METHOD_NAMES, (cv2.RANSAC, cv2.LMEDS, cv2.USAC_DEFAULT, cv2.USAC_ACCURATE, cv2.USAC_FAST,
                                                cv2.USAC_MAGSAC, cv2.USAC_PROSAC, cv2.USAC_PARALLEL)))


@dataclass(frozen=True)
class RelativePoseEstimate:
    """Result of :func:`estimate_relative_pose_opencv`.

    Attributes:
      T_0to1: ``(4, 4)`` float64 reference-to-source pose, ``||t|| = 1``; the identity when
        ``success`` is False.
      inlier_mask: ``(N,)`` bool over the input correspondences: the estimator's inliers
        (False for dropped entries).
      method: the method that produced the result (the fallback's name when it ran).
      success: False when too few points were usable, every estimator failed, or fewer
        than ``min_points`` inliers passed the cheirality test.
      fallback_used: True when ``method`` failed and ``fallback_method`` ran.
      num_used: correspondences passed to the estimator (after dropping invalid ones).
      num_inliers: ``inlier_mask.sum()``.
      num_in_front: inliers in front of both cameras (``cv2.recoverPose``'s count; for
        poselib, whose estimate already passed its own cheirality test, its inlier count).
      message: why the fallback ran or why the estimate failed ("" otherwise).
    """

    T_0to1: np.ndarray
    inlier_mask: np.ndarray
    method: str
    success: bool
    fallback_used: bool
    num_used: int
    num_inliers: int
    num_in_front: int
    message: str = ""


def _check_inputs(points_r, points_s, K_r, K_s, weights):
    points_r = np.asarray(points_r, np.float64)
    points_s = np.asarray(points_s, np.float64)
    if points_r.ndim != 2 or points_r.shape[1] != 2 or points_s.shape != points_r.shape:
        raise InputError(f"points_r and points_s must both be (N, 2), got {points_r.shape} and {points_s.shape}")
    K_r, K_s = check_intrinsics(K_r, "K_r"), check_intrinsics(K_s, "K_s")
    if weights is None:
        weights = np.ones(points_r.shape[0])
    weights = np.asarray(weights, np.float64)
    if weights.shape != points_r.shape[:1]:
        raise InputError(f"weights must be ({points_r.shape[0]},), got {weights.shape}")
    return points_r, points_s, K_r, K_s, weights


def _to_virtual_camera(K_0, K, pixels):
    """``K_0 K^{-1} [p; 1]`` as ``(N, 2)`` pixels of the virtual camera ``K_0``."""
    homogeneous = np.concatenate([pixels, np.ones_like(pixels[:, :1])], axis=1) @ (K_0 @ np.linalg.inv(K)).T
    return np.ascontiguousarray(homogeneous[:, :2] / homogeneous[:, 2:])


def _find_essential(p_r, p_s, K_0, method: str, config):
    """``(E (3k, 3) or None, mask (M,) bool)`` from OpenCV; raises ``cv2.error`` as OpenCV does."""
    E, mask = cv2.findEssentialMat(
        p_r, p_s, K_0, method=OPENCV_METHODS[method], prob=config.confidence,
        threshold=config.threshold_px, maxIters=config.max_iterations,
    )
    if E is None or E.size == 0 or mask is None:
        return None, np.zeros(len(p_r), bool)
    return E, mask.ravel().astype(bool)


def _recover_pose(E_stack, p_r, p_s, K_0, inliers):
    """The pose of the stacked solution with most inliers in front of both cameras."""
    best = None
    for k in range(E_stack.shape[0] // 3):
        E = np.ascontiguousarray(E_stack[3 * k: 3 * k + 3])
        count, R, t, _ = cv2.recoverPose(E, p_r, p_s, K_0, mask=inliers.astype(np.uint8)[:, None].copy())
        if np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and (best is None or count > best[0]):
            best = (int(count), R, t.ravel())
    return best


def _estimate_poselib(points_r, points_s, K_r, K_s, config):
    """``(R, t, inliers)`` from poselib's relative-pose LO-RANSAC; raises InputError without poselib."""
    try:
        import poselib
    except ImportError as error:
        raise InputError("method 'poselib' needs the optional package poselib (pip install poselib)") from error

    def camera(K):  # width and height are not used by the PINHOLE model's projection
        return {"model": "PINHOLE", "width": int(2 * K[0, 2] + 1), "height": int(2 * K[1, 2] + 1),
                "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]}

    pose, info = poselib.estimate_relative_pose(
        points_r, points_s, camera(K_r), camera(K_s),
        {"max_epipolar_error": config.threshold_px, "success_prob": config.confidence,
         "max_iterations": config.max_iterations},
        {},
    )
    return np.asarray(pose.R), np.asarray(pose.t), np.asarray(info["inliers"], bool)


def estimate_relative_pose_opencv(points_r, points_s, K_r, K_s, weights=None,
                                  config: EssentialEstimatorConfig = EssentialEstimatorConfig()) -> RelativePoseEstimate:
    """Relative pose ``T_0to1`` and inlier mask from pixel correspondences ``(N, 2)``.

    Args:
      points_r, points_s: pixel coordinates ``(x, y)``, ``p_r[i] <-> p_s[i]``.
      K_r, K_s: ``(3, 3)`` intrinsics of the reference and source image.
      weights: optional ``(N,)``; entries with weight ``<= 0`` (or non-finite) are ignored.
      config: :class:`EssentialEstimatorConfig`.

    Raises:
      InputError: for arrays of the wrong shape, invalid intrinsics, or poselib asked for and not installed.
    """
    points_r, points_s, K_r, K_s, weights = _check_inputs(points_r, points_s, K_r, K_s, weights)
    num_points = points_r.shape[0]
    used = (np.isfinite(weights) & (weights > 0)
            & np.all(np.isfinite(points_r), axis=1) & np.all(np.isfinite(points_s), axis=1))
    num_used = int(used.sum())

    def failure(method, fallback_used, message):
        return RelativePoseEstimate(np.eye(4), np.zeros(num_points, bool), method, False, fallback_used,
                                    num_used, 0, 0, message)

    min_points = max(config.min_points, MINIMAL_POINTS)
    if num_used < min_points:
        return failure(config.method, False, f"too few correspondences: {num_used} < {min_points}")

    def success(method, fallback_used, R, t, inliers, num_in_front, message):
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = t / np.linalg.norm(t)
        mask = np.zeros(num_points, bool)
        mask[np.nonzero(used)[0]] = inliers
        return RelativePoseEstimate(T, mask, method, True, fallback_used, num_used, int(mask.sum()), num_in_front, message)

    if config.method == "poselib":
        R, t, inliers = _estimate_poselib(points_r[used], points_s[used], K_r, K_s, config)
        if int(inliers.sum()) < min_points or not np.linalg.norm(t) > 0 or not np.all(np.isfinite(R)):
            return failure("poselib", False, f"poselib found no pose with at least {min_points} inliers "
                                             f"({int(inliers.sum())} inliers)")
        return success("poselib", False, R, t, inliers, int(inliers.sum()), "")

    K_0 = (K_r + K_s) / 2.0
    p_r = _to_virtual_camera(K_0, K_r, points_r[used])
    p_s = _to_virtual_camera(K_0, K_s, points_s[used])

    method, fallback_used, message = config.method, False, ""
    try:
        E, inliers = _find_essential(p_r, p_s, K_0, method, config)
        if E is None:
            message = f"{method} returned no essential matrix"
    except cv2.error as error:
        E, inliers = None, None
        message = f"{method} raised cv2.error: {str(error).strip().splitlines()[-1]}"
    if E is None and config.fallback_method is not None:
        method, fallback_used = config.fallback_method, True
        try:
            E, inliers = _find_essential(p_r, p_s, K_0, method, config)
            if E is None:
                message += f"; fallback {method} returned no essential matrix"
        except cv2.error as error:
            E = None
            message += f"; fallback {method} raised cv2.error: {str(error).strip().splitlines()[-1]}"
    if E is None:
        return failure(method, fallback_used, message)

    best = _recover_pose(E, p_r, p_s, K_0, inliers)
    if best is None:
        return failure(method, fallback_used, (message + "; " if message else "") + "recoverPose gave no finite pose")
    num_in_front, R, t = best
    if num_in_front < config.min_points:
        return failure(method, fallback_used, (message + "; " if message else "")
                       + f"cheirality: {num_in_front} of {int(inliers.sum())} inliers in front of both cameras"
                       " (no parallax?)")
    return success(method, fallback_used, R, t, inliers, num_in_front, message)


#: A plane hypothesis whose polished rotation is within this angle (degrees) of the estimator's polished pose is
#: the same solution (:func:`estimate_and_polish`); the two readings of a plane lie tens of degrees apart.
DISTINCT_ROTATION_DEG = 5.0


class PolishedEstimate(NamedTuple):
    """:func:`estimate_and_polish`'s result: the estimator's verdict, the polished pose, its inliers and MSAC cost.

    ``estimate`` the estimator's :class:`RelativePoseEstimate`; ``T`` ``(4, 4)`` and
    ``inliers`` ``(N,)`` as :func:`~dtvsfm_jax.pose.polish.polish_relative_pose` gives them
    (the estimator's own inliers where nothing was polished); ``cost`` ``sum_i min(d_i^2,
    tau^2)`` (px^2) of ``T``, ``inf`` where the estimator failed; ``hypothesis`` where ``T``
    came from: "essential" (the estimator's pose) or "homography" (a distinct pose of the
    dominant plane, :mod:`dtvsfm_jax.pose.homography_hypotheses`, of lower cost).

    ``rival_cost_ratio`` and ``rival_rotation_deg``: among the other polished solutions
    (the estimator's pose and the plane's, where :func:`with_plane_hypotheses` ran), those
    whose rotation lies more than :data:`DISTINCT_ROTATION_DEG` from ``T``, the lowest MSAC
    cost over ``cost`` and that solution's rotation from ``T`` (degrees); ``inf`` and
    ``nan`` where there is no such solution or none was tried. A ratio near 1 means the
    correspondences fit two different poses equally well (the pipeline's flag
    ``pose_ambiguous``, :func:`dtvsfm_jax.pipeline.initial_pose.pose_ambiguity_flags`).
    """

    estimate: RelativePoseEstimate
    T: np.ndarray
    inliers: np.ndarray
    cost: float
    hypothesis: str = "essential"
    rival_cost_ratio: float = float("inf")
    rival_rotation_deg: float = float("nan")


def rotation_apart_deg(T_a: np.ndarray, T_b: np.ndarray) -> float:
    """The angle (degrees) of the rotation between the rotations of two ``(4, 4)`` poses (numpy, on the host)."""
    return float(rotation_angle_error(T_a[:3, :3], T_b[:3, :3]))


def estimate_and_polish(points_r, points_s, K_r, K_s, config: EssentialEstimatorConfig, iterations: int,
                        seed: int = 0) -> PolishedEstimate:
    """:func:`estimate_relative_pose_opencv` on pixel correspondences ``(N, 2)``, then ``iterations`` of the polish.

    OpenCV's generator is process-global, so it is seeded with ``seed`` first, and the same
    correspondences give the same pose whatever drew from it before (OpenCV 5.1.0's
    essential-matrix RANSAC and USAC_MAGSAC gave the same pose for any state of it; the
    seed keeps that true of builds whose RANSAC draws from it). With
    ``config.homography_hypotheses`` the dominant plane's poses then compete with the
    polished pose (:func:`with_plane_hypotheses`, its RANSAC seeded with ``seed``). Only a
    successful estimate is polished: where the estimator fails, so does this.
    """
    cv2.setRNGSeed(int(seed))
    estimate = estimate_relative_pose_opencv(points_r, points_s, K_r, K_s, config=config)
    if not estimate.success:
        return PolishedEstimate(estimate, estimate.T_0to1, estimate.inlier_mask, float("inf"))
    T, inliers, cost = polish_relative_pose(estimate.T_0to1, points_r, points_s, K_r, K_s, config.threshold_px,
                                            iterations)
    polished = PolishedEstimate(estimate, T, inliers if iterations > 0 else estimate.inlier_mask, cost)
    if not config.homography_hypotheses:
        return polished
    return with_plane_hypotheses(polished, points_r, points_s, K_r, K_s, config, iterations, seed)


def with_plane_hypotheses(polished: PolishedEstimate, points_r, points_s, K_r, K_s,
                          config: EssentialEstimatorConfig, iterations: int, seed: int = 0) -> PolishedEstimate:
    """``polished``, or a pose of the correspondences' dominant plane that replaces it.

    The plane's poses
    (:func:`~dtvsfm_jax.pose.homography_hypotheses.homography_pose_candidates`, its RANSAC
    seeded with ``seed``) get ``iterations`` of the same polish. One replaces ``polished``
    only where it is another solution, its rotation more than :data:`DISTINCT_ROTATION_DEG`
    from ``polished``'s, and of lower MSAC cost (the lowest such wins). A plane hypothesis
    that polishes into ``polished``'s neighbourhood is the same solution refined from
    another start: the sample's cost then ranks two nearby poses by noise, and the bundle
    adjustment refines either. The solutions distinct from the returned one give its
    :attr:`PolishedEstimate.rival_cost_ratio`. A failed ``polished`` (infinite cost) is
    returned as it is.
    """
    if not np.isfinite(polished.cost):
        return polished
    solutions = [polished]
    for candidate in homography_pose_candidates(points_r, points_s, K_r, K_s, config.threshold_px, config.confidence,
                                                config.max_iterations, seed):
        T, inliers, cost = polish_relative_pose(candidate, points_r, points_s, K_r, K_s, config.threshold_px,
                                                iterations)
        solutions.append(PolishedEstimate(polished.estimate, T, inliers, cost, "homography"))
    best = polished
    for solution in solutions[1:]:
        if solution.cost < best.cost and rotation_apart_deg(solution.T, polished.T) > DISTINCT_ROTATION_DEG:
            best = solution
    rivals = [(solution.cost, apart) for solution in solutions
              if (apart := rotation_apart_deg(solution.T, best.T)) > DISTINCT_ROTATION_DEG]
    if not rivals:
        return best
    cost, apart = min(rivals)
    return best._replace(rival_cost_ratio=cost / max(best.cost, np.finfo(np.float64).tiny), rival_rotation_deg=apart)
