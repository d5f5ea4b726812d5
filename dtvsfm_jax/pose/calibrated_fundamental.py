"""Fundamental matrices with the cameras' degrees of freedom, fitted to correspondences: the classical flow's epipolar fits.

Convention: ``x_s^T F x_r = 0`` for pixels ``x = (x, y, 1)``, and for the pose ``T_0to1 =
(R, t)`` of the reference camera to the source camera

    F = K_s^{-T} [t]_x R K_r^{-1}                                        (:func:`fundamental_from_pose`)

with unit Frobenius norm. A free fundamental matrix has seven degrees of freedom; two
cameras of known intrinsics have five (the essential matrix), two of one unknown focal
length (principal point known) six. The classical flow selects and scores its dense pixels
by their agreement with a fundamental matrix it re-estimates from them
(:mod:`dtvsfm_jax.flow.classical`); a free one fits the flow's errors with the degrees of
freedom the cameras do not have, and the flow then agrees with that fit (in a development
analysis of the ScanNet sample its confident correspondences lay a median 0.1 to 0.35 px
from one fitted ``F`` and 0.7 to 4 px from the ground-truth pose's; README, "Unknown focal
length"). The fits here
give the flow an ``F`` of the cameras' kind instead; the pipeline passes them
(:func:`dtvsfm_jax.pipeline.initial_pose.flow_epipolar_fit`):

- :func:`essential_fundamental`: known ``K_r``, ``K_s``; the essential-matrix RANSAC and
  MSAC polish of the pipeline's initial pose (:func:`dtvsfm_jax.pose.host_estimator.estimate_and_polish`,
  with the dominant plane's poses competing where the estimator config says so).
- :func:`shared_focal_fundamental`: one unknown focal length, principal point at the
  image centre; the focal search (:func:`dtvsfm_jax.pose.focal_search.search_focal`) on
  a subset of at most :data:`FIT_POINTS` correspondences.

Each returns ``(F or None, inlier count, flags)``, the classical flow's
:data:`~dtvsfm_jax.flow.classical.EpipolarFit`.

The previous pass's ``F``. The flow re-estimates ``F`` once per pass on that pass's
dense pixels, and each fit also takes the ``F`` the flow holds (the seeds' free ``F``
before the first dense pass). Its pose (:func:`pose_from_fundamental`, at the fit's
intrinsics) gets the same MSAC polish on the new pixels and replaces the fitted pose
where its truncated cost ``sum_i min(d_i^2, tau^2)`` is lower. The dense pixels are far
more accurate than the RANSAC's inlier threshold: on the small synthetic pairs
(192x144) of ``benchmarks/depth_quality.py`` they lay a median 0.07 px from the true
epipolar lines, where poses 5 deg and 40 deg off still had 95 % of them within the
1 px threshold. The RANSAC then stops after a few samples at the first such pose, the
polish stays in its basin, and without the previous pose a pass could replace a good
``F`` by a worse one, which the next passes' pixels then agreed with (a development
trace of one such pair: 2 deg off after the third pass, 43 deg after the fourth). With
it, each pass's fit costs at most what the previous ``F``'s pose costs on its pixels.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from dtvsfm_jax.pose.estimator_config import EssentialEstimatorConfig
from dtvsfm_jax.pose.focal_from_fundamental import bougnoux_focals, cross_matrix, image_centre, size_prior_focal
from dtvsfm_jax.pose.focal_search import search_focal
from dtvsfm_jax.pose.host_estimator import estimate_and_polish
from dtvsfm_jax.pose.polish import polish_relative_pose

#: :func:`shared_focal_fundamental` searches on a random subset of at most this many correspondences. On the
#: ScanNet sample's dense correspondences one search on 1000 gave the focal length of one on 3000 within 1.5%, in
#: 60 to 85% of the time; inside the flow's passes the sample moves the outcome more (README, "Unknown focal length").
FIT_POINTS = 1000


def fundamental_from_pose(K_r: np.ndarray, K_s: np.ndarray, T_0to1: np.ndarray) -> np.ndarray:
    """``F = K_s^{-T} [t]_x R K_r^{-1}``, unit Frobenius norm (module docstring)."""
    F = np.linalg.inv(K_s).T @ cross_matrix(T_0to1[:3, 3]) @ T_0to1[:3, :3] @ np.linalg.inv(K_r)
    return F / np.linalg.norm(F)


def pose_from_fundamental(F: np.ndarray, K_r: np.ndarray, K_s: np.ndarray, points_r, points_s) -> np.ndarray:
    """The ``(4, 4)`` pose ``(R, t)``, ``||t|| = 1``, of ``E = K_s^T F K_r`` with most correspondences in front.

    ``cv2.recoverPose`` on the correspondences ``(N, 2)`` in normalised coordinates
    ``K^{-1} (x, y, 1)``: of the four decompositions of ``E``, the one with most points in
    front of both cameras. The inverse of :func:`fundamental_from_pose` up to the scale of ``t``.
    """
    def normalised(K, points):
        homogeneous = np.concatenate([np.asarray(points, np.float64), np.ones((len(points), 1))], axis=1)
        homogeneous = homogeneous @ np.linalg.inv(K).T
        return np.ascontiguousarray(homogeneous[:, :2] / homogeneous[:, 2:])

    E = np.asarray(K_s, np.float64).T @ np.asarray(F, np.float64) @ np.asarray(K_r, np.float64)
    _, R, t, _ = cv2.recoverPose(E, normalised(K_r, points_r), normalised(K_s, points_s), np.eye(3))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t.ravel() / np.linalg.norm(t)
    return T


def previous_pose_if_cheaper(previous: np.ndarray | None, points_r, points_s, K_r, K_s,
                             config: EssentialEstimatorConfig, polish_iterations: int, cost: float):
    """``(T, inliers)`` of ``previous``'s polished pose at ``K_r``, ``K_s`` where it costs less than ``cost``; else None.

    The module docstring's "previous pass's ``F``": :func:`pose_from_fundamental`, then
    :func:`~dtvsfm_jax.pose.polish.polish_relative_pose` with the estimator's threshold;
    None also where ``previous`` is None.
    """
    if previous is None:
        return None
    start = pose_from_fundamental(previous, K_r, K_s, points_r, points_s)
    T, inliers, previous_cost = polish_relative_pose(start, points_r, points_s, K_r, K_s, config.threshold_px,
                                                     polish_iterations)
    return (T, inliers) if previous_cost < cost else None


def essential_fundamental(points_r, points_s, K_r: np.ndarray, K_s: np.ndarray, config: EssentialEstimatorConfig,
                          polish_iterations: int, seed: int = 0, previous: np.ndarray | None = None
                          ) -> tuple[np.ndarray | None, int, dict]:
    """``(F, inliers, flags)`` of the polished essential-matrix pose of correspondences ``(N, 2)`` at known intrinsics.

    ``previous``: the flow's current ``F``, whose polished pose replaces the estimator's
    where it costs less (module docstring). ``F`` is None where the estimator finds no
    pose; ``flags`` is ``{"flow_pose_hypothesis": "essential", "homography" or
    "previous"}`` (which of the competing poses was kept).
    """
    polished = estimate_and_polish(points_r, points_s, K_r, K_s, config, polish_iterations, seed)
    if not np.isfinite(polished.cost):
        return None, 0, {"flow_pose_hypothesis": None}
    T, inliers, hypothesis = polished.T, polished.inliers, polished.hypothesis
    kept = previous_pose_if_cheaper(previous, points_r, points_s, K_r, K_s, config, polish_iterations, polished.cost)
    if kept is not None:
        (T, inliers), hypothesis = kept, "previous"
    return fundamental_from_pose(K_r, K_s, T), int(inliers.sum()), {"flow_pose_hypothesis": hypothesis}


def shared_focal_fundamental(points_r, points_s, image_size: tuple[int, int], config: EssentialEstimatorConfig,
                             polish_iterations: int, seed: int = 0, previous: np.ndarray | None = None
                             ) -> tuple[np.ndarray | None, int, dict]:
    """``(F, inliers, flags)``: the fundamental matrix of the searched shared focal length (module docstring).

    For correspondences ``(N, 2)`` of images of ``image_size = (W, H)``, principal point at
    the image centre: :func:`~dtvsfm_jax.pose.focal_search.search_focal` on at most
    :data:`FIT_POINTS` of them (drawn with ``numpy.random.default_rng(seed)``; the plane
    hypotheses off, so that the profile is the essential matrix's; the size prior where no
    minimum is bracketed), then :func:`fundamental_from_pose` at its focal length and pose,
    with its inlier count among the searched subset. ``F`` is None where no searched focal
    length gave a pose.

    ``previous``: the flow's current ``F``. Its focal length (the mean of the two of
    Bougnoux's formula that exist, :func:`~dtvsfm_jax.pose.focal_from_fundamental.bougnoux_focals`;
    exact for an ``F`` this fit returned) and pose at that focal length, polished on the
    subset, replace the search's where they cost less (module docstring; the costs of
    different focal lengths compare as in the search, in pixels).

    ``flags``: ``flow_focal`` (pixels), ``flow_focal_determined`` (the search's
    ``determined``; False where the previous focal length was kept, which is not the
    profile's minimum) and ``flow_pose_hypothesis`` ("essential", or "previous").
    """
    width, height = image_size
    centre = image_centre(width, height)
    if len(points_r) > FIT_POINTS:
        subset = np.sort(np.random.default_rng(seed).choice(len(points_r), FIT_POINTS, replace=False))
        points_r, points_s = np.asarray(points_r)[subset], np.asarray(points_s)[subset]
    search = search_focal(points_r, points_s, centre, image_size, dataclasses.replace(config, homography_hypotheses=False),
                          polish_iterations, size_prior_focal(width, height), seed)
    if not search.success:
        return None, 0, {"flow_focal": None, "flow_focal_determined": False, "flow_pose_hypothesis": None}

    def intrinsics(focal):
        return np.array([[focal, 0.0, centre[0]], [0.0, focal, centre[1]], [0.0, 0.0, 1.0]])

    focal, T, inliers = search.focal, search.T_0to1, search.inlier_mask
    flags = {"flow_focal_determined": bool(search.determined), "flow_pose_hypothesis": "essential"}
    previous_focals = [] if previous is None else [
        f for f in bougnoux_focals(previous, centre, centre, max(width, height)) if np.isfinite(f)]
    if previous_focals:
        K = intrinsics(focal)
        _, _, cost = polish_relative_pose(T, points_r, points_s, K, K, config.threshold_px, 0)
        previous_focal = float(np.mean(previous_focals))
        K_previous = intrinsics(previous_focal)
        kept = previous_pose_if_cheaper(previous, points_r, points_s, K_previous, K_previous, config,
                                        polish_iterations, cost)
        if kept is not None:
            (T, inliers), focal = kept, previous_focal
            flags = {"flow_focal_determined": False, "flow_pose_hypothesis": "previous"}
    K = intrinsics(focal)
    return fundamental_from_pose(K, K, T), int(inliers.sum()), {"flow_focal": float(focal), **flags}
