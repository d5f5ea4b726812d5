"""Relative-pose hypotheses from the dominant homography of the correspondences.

Where most correspondences lie on one world plane (a floor, a wall, a table top filling
the view), the relative pose is nearly ambiguous. In normalised coordinates
``x = K^{-1} [p; 1]`` the homography of a plane ``n^T X_r = d`` is
``H ~ R + t n^T / d``, and its decomposition (Malis and Vargas 2007,
``cv2.decomposeHomographyMat``) has two readings with the plane in front of both cameras
(``cv2.filterHomographyDecompByVisibleRefpoints`` on the homography's inliers). Both
explain every point of the plane exactly, so an essential-matrix RANSAC, which counts
inliers, is decided by the few points off the plane and by noise, and can keep the wrong
reading: a pose tens of degrees off that still fits most correspondences to a pixel.
:func:`homography_pose_candidates` returns both readings, with ``||t|| = 1``.

The caller (:func:`dtvsfm_jax.pose.host_estimator.estimate_and_polish`) polishes them and
the essential matrix's pose on the same correspondences; a candidate that is another
solution (its rotation more than ``DISTINCT_ROTATION_DEG`` from the essential pose's) of
lower MSAC cost replaces it, so that the off-plane correspondences decide between the
plane's readings under one cost, after each has been refined. On a scene without a
dominant plane the candidates explain only the homography's few inliers and lose, or
polish into the essential pose's neighbourhood and are the same solution.

Conventions: ``T_0to1`` maps reference-camera points to source-camera points,
``X_s = R X_r + t``. OpenCV's RANSAC draws from its process-global generator, seeded here
(``seed``) so that a run is reproducible.
"""

from __future__ import annotations

import cv2
import jax.numpy as jnp
import numpy as np

from dtvsfm_jax.pose.essential import normalise_pixels

#: Fewest correspondences of a homography (four points in general position).
HOMOGRAPHY_MINIMAL_POINTS = 4
#: Translations shorter than this (of ``t / d``) are a rotation about the centre: no pose hypothesis.
MIN_TRANSLATION = 1e-6


def homography_pose_candidates(points_r, points_s, K_r, K_s, threshold_px: float, confidence: float,
                               max_iterations: int, seed: int) -> list[np.ndarray]:
    """The poses ``(4, 4)`` (``||t|| = 1``) of the dominant plane's homography with the plane in front of both cameras.

    Args:
      points_r, points_s: ``(N, 2)`` pixel correspondences ``(x, y)``.
      K_r, K_s: ``(3, 3)`` intrinsics.
      threshold_px: RANSAC's reprojection threshold in source pixels (divided by the
        source focal length for the normalised coordinates).
      confidence, max_iterations: OpenCV RANSAC's success probability and budget.
      seed: seed of OpenCV's generator for this RANSAC.

    Returns:
      Zero to two poses; none where there are too few correspondences or no homography.
    """
    points_r, points_s = np.asarray(points_r, np.float64), np.asarray(points_s, np.float64)
    if len(points_r) < HOMOGRAPHY_MINIMAL_POINTS:
        return []
    x_r, x_s = (np.asarray(normalise_pixels(jnp.asarray(K), jnp.asarray(points)), np.float64)[:, :2]
                for K, points in ((K_r, points_r), (K_s, points_s)))
    focal_s = 0.5 * (K_s[0, 0] + K_s[1, 1])
    cv2.setRNGSeed(int(seed))
    H, inliers = cv2.findHomography(x_r, x_s, cv2.RANSAC, threshold_px / focal_s, maxIters=max_iterations,
                                    confidence=confidence)
    if H is None or inliers is None or int(inliers.sum()) < HOMOGRAPHY_MINIMAL_POINTS:
        return []
    _, rotations, translations, normals = cv2.decomposeHomographyMat(H, np.eye(3))
    inliers = inliers.ravel().astype(bool)
    visible = cv2.filterHomographyDecompByVisibleRefpoints(
        rotations, normals, x_r[inliers][:, None].astype(np.float32), x_s[inliers][:, None].astype(np.float32))
    poses = []
    for index in ([] if visible is None else np.asarray(visible).ravel()):
        t = np.asarray(translations[index], np.float64).ravel()
        if np.linalg.norm(t) < MIN_TRANSLATION:
            continue
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = rotations[index], t / np.linalg.norm(t)
        poses.append(T)
    return poses
