"""The classical flow's epipolar fits: fundamental matrices with the cameras' degrees of freedom."""

import cv2
import numpy as np
import pytest

from test_pose_focal import camera, correspondences
from dtvsfm_jax.flow.sparse_matching import sampson_distance
from dtvsfm_jax.pose.calibrated_fundamental import (FIT_POINTS, essential_fundamental, fundamental_from_pose,
                                                    pose_from_fundamental, shared_focal_fundamental)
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


def test_pose_from_fundamental_inverts_fundamental_from_pose():
    rng = np.random.default_rng(9)
    K_r, K_s = camera(480.0, (320.0, 240.0)), camera(610.0, (300.0, 260.0))
    for _ in range(4):
        R, t = cv2.Rodrigues(rng.normal(size=3) * 0.2)[0], rng.normal(size=3)
        t[2] = abs(t[2])  # keep the points of correspondences() in front of both cameras
        p_r, p_s = correspondences(K_r, K_s, R, t, 40, rng)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t / np.linalg.norm(t)
        F = fundamental_from_pose(K_r, K_s, T)
        for sign in (1.0, -1.0):  # F's sign does not matter: cheirality picks t's
            np.testing.assert_allclose(pose_from_fundamental(sign * F, K_r, K_s, p_r, p_s), T, atol=1e-6)


def test_the_fits_keep_the_previous_F_where_its_pose_costs_less():
    """A one-sample RANSAC on 40% outliers misses the pose: the true previous F is kept, a wrong one is not."""
    rng = np.random.default_rng(11)
    K = camera(520.0, image_centre(640, 480))
    R, t = cv2.Rodrigues(np.array([0.06, -0.25, 0.03]))[0], np.array([0.8, 0.1, 0.3])
    p_r, p_s = correspondences(K, K, R, t, 400, rng, noise_px=0.3, outliers=160)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t / np.linalg.norm(t)
    true_F = fundamental_from_pose(K, K, T)
    T_wrong = np.eye(4)
    T_wrong[:3, :3], T_wrong[:3, 3] = cv2.Rodrigues(np.array([0.3, 0.2, -0.2]))[0] @ R, [0.1, 0.95, -0.3]
    wrong_F = fundamental_from_pose(K, K, T_wrong)
    config = EssentialEstimatorConfig(max_iterations=1, homography_hypotheses=False)
    apart = lambda F: min(np.linalg.norm(F - true_F), np.linalg.norm(F + true_F))  # noqa: E731

    missed, inliers, flags = essential_fundamental(p_r, p_s, K, K, config, 3, 0)
    assert flags["flow_pose_hypothesis"] == "essential" and apart(missed) > 0.02 and inliers < 100
    F, inliers, flags = essential_fundamental(p_r, p_s, K, K, config, 3, 0, previous=true_F)
    assert flags["flow_pose_hypothesis"] == "previous" and apart(F) < 1e-3 and inliers == 240
    F, _, flags = essential_fundamental(p_r, p_s, K, K, config, 3, 0, previous=wrong_F)
    assert flags["flow_pose_hypothesis"] == "essential" and np.array_equal(F, missed)

    missed, inliers, flags = shared_focal_fundamental(p_r, p_s, (640, 480), config, 3, 0)
    assert flags["flow_pose_hypothesis"] == "essential" and apart(missed) > 0.02 and inliers < 100
    F, inliers, flags = shared_focal_fundamental(p_r, p_s, (640, 480), config, 3, 0, previous=true_F)
    # the previous F's focal length is Bougnoux's, exact for the F of one shared focal length
    assert flags["flow_pose_hypothesis"] == "previous" and flags["flow_focal"] == pytest.approx(520.0, rel=1e-6)
    assert apart(F) < 1e-3 and inliers == 240 and not flags["flow_focal_determined"]
    F, _, flags = shared_focal_fundamental(p_r, p_s, (640, 480), config, 3, 0, previous=wrong_F)
    assert flags["flow_pose_hypothesis"] == "essential" and np.array_equal(F, missed)
