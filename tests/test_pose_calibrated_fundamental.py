"""The classical flow's epipolar fits: fundamental matrices with the cameras' degrees of freedom."""

import cv2
import numpy as np
import pytest

from test_pose_focal import camera, correspondences
from dtvsfm_jax.flow.sparse_matching import sampson_distance
from dtvsfm_jax.pose.calibrated_fundamental import (FIT_POINTS, essential_fundamental, fundamental_from_pose,
                                                    shared_focal_fundamental)
from dtvsfm_jax.pose.estimator_config import EssentialEstimatorConfig
from dtvsfm_jax.pose.focal_from_fundamental import image_centre


def test_fundamental_from_pose_is_satisfied_by_the_pose_s_correspondences():
    rng = np.random.default_rng(3)
    K_r, K_s = camera(500.0, (300.0, 250.0)), camera(620.0, (330.0, 230.0))
    R, t = cv2.Rodrigues(np.array([0.1, -0.2, 0.05]))[0], np.array([0.5, 0.1, -0.2])
    p_r, p_s = correspondences(K_r, K_s, R, t, 50, rng)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    F = fundamental_from_pose(K_r, K_s, T)
    assert np.linalg.norm(F) == pytest.approx(1.0) and np.max(sampson_distance(F, p_r, p_s)) < 1e-9
    assert np.median(sampson_distance(fundamental_from_pose(K_s, K_r, T), p_r, p_s)) > 1.0  # the intrinsics' order


def test_essential_fundamental_is_the_polished_pose_at_the_known_intrinsics():
    rng = np.random.default_rng(5)
    K = camera(560.0, image_centre(640, 480))
    R, t = cv2.Rodrigues(np.array([0.08, 0.3, -0.05]))[0], np.array([0.9, 0.15, 0.25])
    p_r, p_s = correspondences(K, K, R, t, 600, rng, noise_px=0.3, outliers=60)
    config = EssentialEstimatorConfig()
    F, inliers, flags = essential_fundamental(p_r, p_s, K, K, config, polish_iterations=30, seed=0)
    assert flags["flow_pose_hypothesis"] in ("essential", "homography") and 520 <= inliers <= 540
    distance = sampson_distance(F, p_r, p_s)
    assert np.median(distance[60:]) < 0.5 and np.median(distance[:60]) > 5.0
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t / np.linalg.norm(t)
    true_F = fundamental_from_pose(K, K, T)
    assert min(np.linalg.norm(F - true_F), np.linalg.norm(F + true_F)) < 0.01
    # fewer correspondences than the five-point solver needs: no pose, no F
    assert essential_fundamental(p_r[:3], p_s[:3], K, K, config, 30)[0] is None


def test_shared_focal_fundamental_is_the_searched_focal_cameras_F():
    rng = np.random.default_rng(7)
    K = camera(540.0, image_centre(640, 480))
    R, t = cv2.Rodrigues(np.array([0.05, -0.35, 0.04]))[0], np.array([0.85, -0.1, 0.3])
    p_r, p_s = correspondences(K, K, R, t, 600, rng, noise_px=0.3, outliers=60)
    config = EssentialEstimatorConfig(method="usac_magsac")
    F, inliers, flags = shared_focal_fundamental(p_r, p_s, (640, 480), config, polish_iterations=30, seed=0)
    assert flags["flow_focal"] == pytest.approx(540.0, rel=0.03) and flags["flow_focal_determined"]
    assert 520 <= inliers <= 540  # the 540 correct of 600
    assert np.linalg.norm(F) == pytest.approx(1.0)
    # the correct correspondences satisfy x_s^T F x_r = 0, the outliers do not
    distance = sampson_distance(F, p_r, p_s)
    assert np.median(distance[60:]) < 0.5 and np.median(distance[:60]) > 5.0
    # it is an essential matrix of the searched focal length: two equal singular values, one zero
    K_found = camera(flags["flow_focal"], image_centre(640, 480))
    singular = np.linalg.svd(K_found.T @ F @ K_found, compute_uv=False)
    assert singular[1] == pytest.approx(singular[0], rel=1e-6) and singular[2] < 1e-6 * singular[0]
    # more correspondences than FIT_POINTS: the search runs on a subset of them, and finds the same
    p_r, p_s = correspondences(K, K, R, t, 4 * FIT_POINTS, rng, noise_px=0.3, outliers=400)
    _, inliers, flags = shared_focal_fundamental(p_r, p_s, (640, 480), config, polish_iterations=30, seed=0)
    assert flags["flow_focal"] == pytest.approx(540.0, rel=0.03) and 0.85 * FIT_POINTS < inliers <= 0.95 * FIT_POINTS
    # too few correspondences for any essential matrix: no F
    assert shared_focal_fundamental(p_r[:3], p_s[:3], (640, 480), config, 30)[0] is None
