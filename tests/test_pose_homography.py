"""Pose hypotheses of the dominant plane (dtvsfm_jax.pose.homography_hypotheses) and their place in the polish."""

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from dtvsfm_jax.metrics.pose import pose_error
from dtvsfm_jax.pose.estimator_config import EssentialEstimatorConfig
from dtvsfm_jax.pose.homography_hypotheses import homography_pose_candidates
from dtvsfm_jax.pipeline.config import HostRansacConfig
from dtvsfm_jax.pipeline.initial_pose import pose_ambiguity_flags
from dtvsfm_jax.pose.host_estimator import DISTINCT_ROTATION_DEG, estimate_and_polish, rotation_apart_deg
from solvers.lie import se3_exp

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])


def true_pose():
    T = np.asarray(se3_exp(jnp.asarray([0.6, 0.05, 0.2, 0.05, -0.3, 0.04])), np.float64)
    T[:3, 3] /= np.linalg.norm(T[:3, 3])
    return T


def project(points):
    pixels = points @ K.T
    return pixels[:, :2] / pixels[:, 2:]


def planar_scene(seed, n_plane=300, n_off=15, noise_px=0.3):
    """Points on the tilted plane ``z = 4 + 0.3 x + 0.2 y``, ``n_off`` points off it, Gaussian pixel noise."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-2, 2, (n_plane, 2))
    plane = np.c_[xy, 4 + 0.3 * xy[:, 0] + 0.2 * xy[:, 1]]
    off = np.c_[rng.uniform(-2, 2, (n_off, 2)), rng.uniform(2, 7, n_off)]
    points = np.concatenate([plane, off])
    T = true_pose()
    pixels_r = project(points) + rng.normal(0, noise_px, (len(points), 2))
    pixels_s = project(points @ T[:3, :3].T + T[:3, 3]) + rng.normal(0, noise_px, (len(points), 2))
    return pixels_r, pixels_s, T


def scene_in_depth(seed=5, n=300, noise_px=0.3):
    """Points at depths 2 to 8 (no dominant plane), Gaussian pixel noise."""
    rng = np.random.default_rng(seed)
    points = np.c_[rng.uniform(-2, 2, (n, 2)), rng.uniform(2, 8, n)]
    T = true_pose()
    pixels_r = project(points) + rng.normal(0, noise_px, (n, 2))
    pixels_s = project(points @ T[:3, :3].T + T[:3, 3]) + rng.normal(0, noise_px, (n, 2))
    return pixels_r, pixels_s, T


def test_one_candidate_of_a_noise_free_plane_is_the_true_pose():
    pixels_r, pixels_s, T = planar_scene(0, n_off=0, noise_px=0.0)
    candidates = homography_pose_candidates(pixels_r, pixels_s, K, K, 1.0, 0.99, 1000, seed=0)
    assert 1 <= len(candidates) <= 2
    errors = [pose_error(candidate, T, sign_ambiguous=False) for candidate in candidates]
    assert min(float(e.rotation) for e in errors) < 1e-4 and min(float(e.translation) for e in errors) < 1e-3
    for candidate in candidates:
        np.testing.assert_allclose(np.linalg.norm(candidate[:3, 3]), 1.0, rtol=1e-12)
        np.testing.assert_allclose(candidate[:3, :3] @ candidate[:3, :3].T, np.eye(3), atol=1e-9)


def test_too_few_correspondences_give_no_candidate():
    pixels_r, pixels_s, _ = planar_scene(0)
    assert homography_pose_candidates(pixels_r[:3], pixels_s[:3], K, K, 1.0, 0.99, 1000, seed=0) == []


def test_the_plane_hypotheses_recover_the_pose_where_the_essential_matrix_alone_may_not():
    """Ten planar scenes with 15 points off the plane: with the plane's poses competing, every
    polished pose is within a fraction of a degree, and its MSAC cost is never above the
    essential matrix's alone, which keeps the plane's wrong reading on some of them (with
    OpenCV 5.1: 5 of the 10, 15 deg and 90 deg off)."""
    wrong_without = 0
    for seed in range(10):
        pixels_r, pixels_s, T = planar_scene(seed)
        outcome = {}
        for hypotheses in (False, True):
            cv2.setRNGSeed(seed)
            outcome[hypotheses] = estimate_and_polish(pixels_r, pixels_s, K, K,
                                                      EssentialEstimatorConfig(homography_hypotheses=hypotheses), 10,
                                                      seed)
        error = pose_error(outcome[True].T, T, sign_ambiguous=False)
        assert float(error.rotation) < 0.2 and float(error.translation) < 1.0, seed
        assert outcome[True].cost <= outcome[False].cost
        assert outcome[False].hypothesis == "essential"
        wrong_without += float(pose_error(outcome[False].T, T, sign_ambiguous=False).rotation) > 5.0
    assert wrong_without >= 1


def test_without_a_dominant_plane_the_essential_pose_is_kept():
    """Points at depths 2 to 8: the homography fits few of them. Its hypothesis polishes into the
    essential pose's neighbourhood (with a lower cost by a hair, here) and is the same solution,
    so the estimator's polished pose is returned unchanged."""
    pixels_r, pixels_s, T = scene_in_depth()
    cv2.setRNGSeed(0)
    plain = estimate_and_polish(pixels_r, pixels_s, K, K, EssentialEstimatorConfig(homography_hypotheses=False), 10)
    cv2.setRNGSeed(0)
    with_plane = estimate_and_polish(pixels_r, pixels_s, K, K, EssentialEstimatorConfig(), 10)
    assert with_plane.hypothesis == "essential" and with_plane.cost == plain.cost
    np.testing.assert_array_equal(with_plane.T, plain.T)
    error = pose_error(with_plane.T, T, sign_ambiguous=False)
    assert float(error.rotation) < 0.2 and float(error.translation) < 1.0


def test_a_scene_that_is_one_plane_has_two_poses_of_equal_cost_and_is_flagged_ambiguous():
    """Every point on the plane: both readings of its homography explain every noise-free
    correspondence exactly. With 0.3 px of noise their Sampson costs differ (each measures the
    noise across its own epipolar lines; here by 2 to 18%), but stay within the default
    ambiguity ratio of each other, and the rival lies well apart (15 deg)."""
    ransac = HostRansacConfig()
    for seed in range(3):
        pixels_r, pixels_s, T = planar_scene(seed, n_off=0)
        cv2.setRNGSeed(seed)
        polished = estimate_and_polish(pixels_r, pixels_s, K, K, EssentialEstimatorConfig(), 10, seed)
        assert 1.0 <= polished.rival_cost_ratio < 1.2, seed
        assert polished.rival_rotation_deg > 2.0 * DISTINCT_ROTATION_DEG, seed
        flags = pose_ambiguity_flags(polished.rival_cost_ratio, polished.rival_rotation_deg, ransac)
        assert flags["pose_ambiguous"] is True and flags["pose_rival_cost_ratio"] == polished.rival_cost_ratio


def test_points_off_the_plane_or_a_scene_in_depth_leave_no_close_rival():
    """15 points off the plane break the tie between its two readings (each costs the wrong one
    up to the truncation tau^2 = 1 px^2): the rival, where one polishes to a distinct pose, costs
    more than the ambiguity ratio. A scene in depth fits its plane's distinct reading far worse."""
    ransac = HostRansacConfig()
    for seed in range(3):
        pixels_r, pixels_s, T = planar_scene(seed)
        cv2.setRNGSeed(seed)
        polished = estimate_and_polish(pixels_r, pixels_s, K, K, EssentialEstimatorConfig(), 10, seed)
        assert float(pose_error(polished.T, T, sign_ambiguous=False).rotation) < 0.2, seed
        assert polished.rival_cost_ratio > ransac.estimator.ambiguous_cost_ratio, seed
        assert pose_ambiguity_flags(polished.rival_cost_ratio, polished.rival_rotation_deg, ransac)[
            "pose_ambiguous"] is False
    pixels_r, pixels_s, T = scene_in_depth()
    cv2.setRNGSeed(0)
    polished = estimate_and_polish(pixels_r, pixels_s, K, K, EssentialEstimatorConfig(), 10)
    assert polished.rival_cost_ratio > 5.0 and polished.rival_rotation_deg > DISTINCT_ROTATION_DEG
    flags = pose_ambiguity_flags(polished.rival_cost_ratio, polished.rival_rotation_deg, ransac)
    assert flags["pose_ambiguous"] is False
    assert pose_ambiguity_flags(float("inf"), float("nan"), ransac) == {
        "pose_ambiguous": False, "pose_rival_cost_ratio": None, "pose_rival_rotation_deg": None}


def test_without_the_plane_hypotheses_ambiguity_is_unknown():
    off = HostRansacConfig(estimator=EssentialEstimatorConfig(homography_hypotheses=False))
    assert pose_ambiguity_flags(float("inf"), float("nan"), off)["pose_ambiguous"] is None


def test_rotation_apart_is_the_angle_of_the_relative_rotation():
    a = np.asarray(se3_exp(jnp.asarray([0.0, 0.0, 0.0, 0.1, 0.2, -0.3])), np.float64)
    b = np.asarray(se3_exp(jnp.asarray([0.0, 0.0, 0.0, 0.1, 0.2, -0.3])), np.float64) @ \
        np.asarray(se3_exp(jnp.asarray([0.0, 0.0, 0.0, 0.0, 0.0, np.radians(30.0)])), np.float64)
    assert rotation_apart_deg(a, b) == pytest.approx(30.0, abs=1e-3)
    assert rotation_apart_deg(a, a) == pytest.approx(0.0, abs=1e-3)
