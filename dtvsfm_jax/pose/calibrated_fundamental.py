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
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dtvsfm_jax.pose.estimator_config import EssentialEstimatorConfig
from dtvsfm_jax.pose.focal_from_fundamental import cross_matrix, image_centre, size_prior_focal
from dtvsfm_jax.pose.focal_search import search_focal
from dtvsfm_jax.pose.host_estimator import estimate_and_polish

#: :func:`shared_focal_fundamental` searches on a random subset of at most this many correspondences. On the
#: ScanNet sample's dense correspondences one search on 1000 gave the focal length of one on 3000 within 1.5%, in
#: 60 to 85% of the time; inside the flow's passes the sample moves the outcome more (README, "Unknown focal length").
FIT_POINTS = 1000


def fundamental_from_pose(K_r: np.ndarray, K_s: np.ndarray, T_0to1: np.ndarray) -> np.ndarray:
    """``F = K_s^{-T} [t]_x R K_r^{-1}``, unit Frobenius norm (module docstring)."""
    F = np.linalg.inv(K_s).T @ cross_matrix(T_0to1[:3, 3]) @ T_0to1[:3, :3] @ np.linalg.inv(K_r)
    return F / np.linalg.norm(F)


def essential_fundamental(points_r, points_s, K_r: np.ndarray, K_s: np.ndarray, config: EssentialEstimatorConfig,
                          polish_iterations: int, seed: int = 0) -> tuple[np.ndarray | None, int, dict]:
    """``(F, inliers, flags)`` of the polished essential-matrix pose of correspondences ``(N, 2)`` at known intrinsics.

    ``F`` is None where the estimator finds no pose; ``flags`` is ``{"flow_pose_hypothesis":
    "essential" or "homography"}`` (which of the competing poses the polish kept).
    """
    polished = estimate_and_polish(points_r, points_s, K_r, K_s, config, polish_iterations, seed)
    if not np.isfinite(polished.cost):
        return None, 0, {"flow_pose_hypothesis": None}
    return (fundamental_from_pose(K_r, K_s, polished.T), int(polished.inliers.sum()),
            {"flow_pose_hypothesis": polished.hypothesis})


def shared_focal_fundamental(points_r, points_s, image_size: tuple[int, int], config: EssentialEstimatorConfig,
                             polish_iterations: int, seed: int = 0) -> tuple[np.ndarray | None, int, dict]:
    """``(F, inliers, flags)``: the fundamental matrix of the searched shared focal length (module docstring).

    For correspondences ``(N, 2)`` of images of ``image_size = (W, H)``, principal point at
    the image centre: :func:`~dtvsfm_jax.pose.focal_search.search_focal` on at most
    :data:`FIT_POINTS` of them (drawn with ``numpy.random.default_rng(seed)``; the plane
    hypotheses off, so that the profile is the essential matrix's; the size prior where no
    minimum is bracketed), then :func:`fundamental_from_pose` at its focal length and pose,
    with its inlier count among the searched subset. ``F`` is None where no searched focal
    length gave a pose. ``flags``: ``flow_focal`` (pixels) and ``flow_focal_determined``
    (the search's ``determined``).
    """
    width, height = image_size
    centre = image_centre(width, height)
    if len(points_r) > FIT_POINTS:
        subset = np.sort(np.random.default_rng(seed).choice(len(points_r), FIT_POINTS, replace=False))
        points_r, points_s = np.asarray(points_r)[subset], np.asarray(points_s)[subset]
    search = search_focal(points_r, points_s, centre, image_size, dataclasses.replace(config, homography_hypotheses=False),
                          polish_iterations, size_prior_focal(width, height), seed)
    if not search.success:
        return None, 0, {"flow_focal": None, "flow_focal_determined": False}
    K = np.array([[search.focal, 0.0, centre[0]], [0.0, search.focal, centre[1]], [0.0, 0.0, 1.0]])
    return (fundamental_from_pose(K, K, search.T_0to1), int(search.inlier_mask.sum()),
            {"flow_focal": float(search.focal), "flow_focal_determined": bool(search.determined)})
