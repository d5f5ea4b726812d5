"""Focal lengths from the fundamental matrix (Bougnoux), the focal search, and the fundamental-matrix RANSAC."""

import cv2
import numpy as np
import pytest

from dtvsfm_jax.errors import InputError
from dtvsfm_jax.pose.estimator_config import EssentialEstimatorConfig
from dtvsfm_jax.pose.focal_from_fundamental import bougnoux_focals, image_centre, size_prior_focal
from dtvsfm_jax.pose.focal_search import CONTRAST_RATIO, MIN_CONTRAST, profile_contrast, search_focal
from dtvsfm_jax.pose.fundamental_estimator import estimate_fundamental_opencv


def camera(focal, principal):
    return np.array([[focal, 0.0, principal[0]], [0.0, focal, principal[1]], [0.0, 0.0, 1.0]])


def fundamental(K_r, K_s, R, t):
    t_x = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    return np.linalg.inv(K_s).T @ t_x @ R @ np.linalg.inv(K_r)


def correspondences(K_r, K_s, R, t, count, rng, noise_px=0.0, outliers=0):
    points = rng.uniform([-2.0, -1.5, 4.0], [2.0, 1.5, 9.0], (count, 3))
    project = lambda K, X: (X @ K.T)[:, :2] / X[:, 2:]  # noqa: E731
    p_r, p_s = project(K_r, points), project(K_s, points @ R.T + t)
    p_r, p_s = p_r + noise_px * rng.normal(size=p_r.shape), p_s + noise_px * rng.normal(size=p_s.shape)
    p_s[:outliers] += rng.uniform(20, 60, (outliers, 2)) * rng.choice([-1, 1], (outliers, 2))
    return p_r, p_s


def test_bougnoux_recovers_two_focal_lengths_of_a_noise_free_F():
    rng = np.random.default_rng(0)
    for _ in range(5):
        focal_r, focal_s = rng.uniform(300, 900, 2)
        principal_r, principal_s = rng.uniform(200, 400, 2), rng.uniform(200, 400, 2)
        R, t = cv2.Rodrigues(rng.normal(size=3) * 0.3)[0], rng.normal(size=3)
        F = fundamental(camera(focal_r, principal_r), camera(focal_s, principal_s), R, t)
        # any scale and sign of F
        np.testing.assert_allclose(bougnoux_focals(-3.0 * F, principal_r, principal_s, 640.0), (focal_r, focal_s),
                                   rtol=1e-9)


def test_degenerate_F_gives_no_focal_and_the_size_prior_is_45_degrees():
    K = camera(500.0, image_centre(640, 480))
    # pure translation along the optical axis: the optical axes meet, the formula is undefined
    F = fundamental(K, K, np.eye(3), np.array([0.0, 0.0, 1.0]))
    assert np.all(np.isnan(bougnoux_focals(F, K[:2, 2], K[:2, 2], 640.0)))
    assert size_prior_focal(640, 480) == pytest.approx(768.0)
    assert np.rad2deg(2 * np.arctan(320.0 / size_prior_focal(640, 480))) == pytest.approx(45.2, abs=0.1)


def test_focal_search_finds_the_focal_of_least_msac_cost_and_its_pose():
    rng = np.random.default_rng(4)
    K = camera(560.0, image_centre(640, 480))
    R, t = cv2.Rodrigues(np.array([0.08, 0.3, -0.05]))[0], np.array([0.9, 0.15, 0.25])
    p_r, p_s = correspondences(K, K, R, t, 600, rng, noise_px=0.3, outliers=60)
    config = EssentialEstimatorConfig(method="usac_magsac")
    search = search_focal(p_r, p_s, K[:2, 2], (640, 480), config, polish_iterations=30, fallback=768.0, seed=0)
    assert search.success and search.bracketed and search.focal == pytest.approx(560.0, rel=0.03)
    assert np.isfinite(search.costs).all() and search.costs.min() == search.costs[search.candidates == search.focal]
    assert search.costs.max() > 1.5 * search.costs.min()  # the profile says something
    rotation_error = np.rad2deg(np.linalg.norm(cv2.Rodrigues(search.T_0to1[:3, :3] @ R.T)[0]))
    assert rotation_error < 0.5 and not search.inlier_mask[:60].any()
    # an extra candidate inside the range is tried; one outside is not
    with_extra = search_focal(p_r, p_s, K[:2, 2], (640, 480), config, 30, 768.0, 0, extra_candidates=(560.0, 50.0))
    assert 560.0 in with_extra.candidates and 50.0 not in with_extra.candidates
    # a true focal far below the grid: the least cost at the grid's end brackets nothing, the fallback comes back
    K_wide = camera(120.0, image_centre(640, 480))
    p_r, p_s = correspondences(K_wide, K_wide, R, t, 600, rng, noise_px=0.1)
    edge = search_focal(p_r, p_s, K[:2, 2], (640, 480), config, 30, 768.0, 0)
    assert not edge.bracketed and edge.focal == 768.0 and edge.costs[0] == edge.costs.min()


def test_profile_contrast_is_the_smaller_rise_a_fifth_either_side_in_log_focal():
    candidates, costs = np.array([100.0, 200.0, 400.0]), np.array([3.0, 1.0, 2.0])
    fraction = np.log(CONTRAST_RATIO) / np.log(2.0)  # of the way from 200 to 400 (or to 100) in log f
    assert profile_contrast(candidates, costs, 200.0) == pytest.approx(min(fraction * 1.0, fraction * 2.0))
    # an infinite cost (a failed RANSAC) is left out; beyond the ends the profile is constant
    with_failure = profile_contrast(np.array([100.0, 150.0, 200.0, 400.0]), np.array([3.0, np.inf, 1.0, 2.0]), 200.0)
    assert with_failure == pytest.approx(fraction)
    # at the end: the cost beyond it is its own, the cost inside lower, so the contrast is negative
    assert profile_contrast(candidates, costs, 400.0) == pytest.approx(-fraction / 2.0)
    assert profile_contrast(candidates, np.array([np.inf, 1.0, np.inf]), 200.0) == 0.0


def test_a_pure_translation_leaves_the_focal_undetermined_a_rotation_determines_it():
    """Without rotation ``F ~ [K t]_x`` fits every focal length exactly: the profile is flat."""
    rng = np.random.default_rng(7)
    K = camera(560.0, image_centre(640, 480))
    config = EssentialEstimatorConfig(method="usac_magsac")
    searches = {}
    for name, rotation in (("translation", np.zeros(3)), ("rotation", np.array([0.08, 0.3, -0.05]))):
        p_r, p_s = correspondences(K, K, cv2.Rodrigues(rotation)[0], np.array([0.9, 0.15, 0.25]), 600, rng,
                                   noise_px=0.3)
        searches[name] = search_focal(p_r, p_s, K[:2, 2], (640, 480), config, 30, 768.0, 0)
    flat, sharp = searches["translation"], searches["rotation"]
    assert flat.success and not flat.determined and flat.contrast < 0.02
    assert sharp.determined and sharp.contrast > 5 * MIN_CONTRAST and sharp.focal == pytest.approx(560.0, rel=0.03)


def test_fundamental_ransac_is_seeded_finds_the_outliers_and_its_F_gives_the_focal():
    rng = np.random.default_rng(2)
    K = camera(520.0, image_centre(640, 480))
    R, t = cv2.Rodrigues(np.array([0.05, 0.25, -0.03]))[0], np.array([0.8, 0.1, 0.3])
    p_r, p_s = correspondences(K, K, R, t, 300, rng, noise_px=0.3, outliers=40)
    config = EssentialEstimatorConfig(method="usac_magsac")
    first, again = (estimate_fundamental_opencv(p_r, p_s, config, seed=3) for _ in range(2))
    assert first.success and np.array_equal(first.F, again.F) and np.array_equal(first.inlier_mask,
                                                                                  again.inlier_mask)
    assert not first.inlier_mask[:40].any() and first.inlier_mask[40:].mean() > 0.95
    f_r, f_s = bougnoux_focals(first.F, K[:2, 2], K[:2, 2], 640.0)
    assert f_r == pytest.approx(520.0, rel=0.05) and f_s == pytest.approx(520.0, rel=0.05)


def test_fundamental_ransac_reports_failure_and_refuses_poselib():
    few = np.zeros((5, 2))
    estimate = estimate_fundamental_opencv(few, few + 1.0)
    assert not estimate.success and "too few" in estimate.message and estimate.F is None
    with pytest.raises(InputError, match="poselib"):
        estimate_fundamental_opencv(few, few, EssentialEstimatorConfig(method="poselib"))
