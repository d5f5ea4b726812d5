"""Tests of the OpenCV relative-pose estimator (pose.host_estimator)."""

import cv2
import numpy as np
import pytest

from dtvsfm_jax.data.synthetic_correspondences import CorrespondenceSceneConfig, make_correspondences
from dtvsfm_jax.errors import InputError
from dtvsfm_jax.pose.estimator_config import EssentialEstimatorConfig
from dtvsfm_jax.pose.host_estimator import estimate_relative_pose_opencv
from dtvsfm_jax.metrics.pose import pose_error


@pytest.fixture
def scene():
    cv2.setRNGSeed(0)
    return make_correspondences(21, CorrespondenceSceneConfig(num_points=300, outlier_ratio=0.5))


def _errors(result, scene):
    return pose_error(result.T_0to1, scene.T_0to1, sign_ambiguous=False)


def _assert_recovers(result, scene):
    """OpenCV's RANSAC has no local optimisation: with 50% outliers and 0.5 px noise its
    pose is good to about a degree (the JAX estimator's test asks for 0.5)."""
    error = _errors(result, scene)
    assert result.success
    assert float(error.rotation) < 1.0 and float(error.translation) < 3.0
    np.testing.assert_allclose(np.linalg.norm(result.T_0to1[:3, 3]), 1.0, rtol=1e-12)
    assert result.inlier_mask[scene.is_inlier].mean() > 0.8
    assert result.inlier_mask[~scene.is_inlier].mean() < 0.1
    assert result.num_inliers == result.inlier_mask.sum() and result.num_in_front >= 0.9 * result.num_inliers


def test_recovers_a_known_pose(scene):
    result = estimate_relative_pose_opencv(scene.points_r, scene.points_s, scene.K_r, scene.K_s)
    _assert_recovers(result, scene)
    assert result.method == "ransac" and not result.fallback_used and result.message == ""


def test_different_intrinsics_per_view():
    cv2.setRNGSeed(0)
    scene = make_correspondences(22, CorrespondenceSceneConfig(num_points=300, outlier_ratio=0.3, focal_px_source=380.0))
    result = estimate_relative_pose_opencv(scene.points_r, scene.points_s, scene.K_r, scene.K_s,
                                           config=EssentialEstimatorConfig(method="usac_magsac"))
    _assert_recovers(result, scene)
    # The same points with the source focal length taken for the reference one are wrong.
    wrong = estimate_relative_pose_opencv(scene.points_r, scene.points_s, scene.K_r, scene.K_r,
                                          config=EssentialEstimatorConfig(method="usac_magsac"))
    assert not wrong.success or float(_errors(wrong, scene).pose) > 1.0


def test_fallback_when_ransac_raises(scene, monkeypatch):
    original = cv2.findEssentialMat
    calls = []

    def find_essential_mat(*args, **kwargs):
        calls.append(kwargs["method"])
        if kwargs["method"] == cv2.RANSAC:
            raise cv2.error("OpenCV(5.1.0) mathfuncs.cpp:1601: error: (-215:Assertion failed) in function 'solvePoly'")
        return original(*args, **kwargs)

    monkeypatch.setattr(cv2, "findEssentialMat", find_essential_mat)
    result = estimate_relative_pose_opencv(scene.points_r, scene.points_s, scene.K_r, scene.K_s)
    assert calls == [cv2.RANSAC, cv2.USAC_MAGSAC]
    assert result.fallback_used and result.method == "usac_magsac"
    assert "cv2.error" in result.message and "solvePoly" in result.message
    _assert_recovers(result, scene)

    disabled = estimate_relative_pose_opencv(scene.points_r, scene.points_s, scene.K_r, scene.K_s,
                                             config=EssentialEstimatorConfig(fallback_method=None))
    assert not disabled.success and not disabled.fallback_used and "solvePoly" in disabled.message
    np.testing.assert_array_equal(disabled.T_0to1, np.eye(4))
    assert not disabled.inlier_mask.any()


def test_fallback_when_ransac_returns_no_matrix(scene, monkeypatch):
    original = cv2.findEssentialMat

    def find_essential_mat(*args, **kwargs):
        return (None, None) if kwargs["method"] == cv2.RANSAC else original(*args, **kwargs)

    monkeypatch.setattr(cv2, "findEssentialMat", find_essential_mat)
    result = estimate_relative_pose_opencv(scene.points_r, scene.points_s, scene.K_r, scene.K_s)
    assert result.fallback_used and result.method == "usac_magsac"
    assert result.message == "ransac returned no essential matrix"
    _assert_recovers(result, scene)


def test_a_raising_estimator_falls_back_and_zero_motion_is_reported(scene, monkeypatch):
    """OpenCV 5's 5-point RANSAC raises in solvePoly on some inputs (whether it does on a given
    input varies between OpenCV releases and RNG states, so the raise is simulated here): the
    fallback runs, and identical points (no motion) fail the cheirality test: a flagged
    failure, no exception."""
    find_essential = cv2.findEssentialMat

    def raising_for_ransac(*args, method, **kwargs):
        if method == cv2.RANSAC:
            raise cv2.error("OpenCV(5.0.0) solvePoly: (-215:Assertion failed) in function 'solvePoly'")
        return find_essential(*args, method=method, **kwargs)

    monkeypatch.setattr(cv2, "findEssentialMat", raising_for_ransac)
    result = estimate_relative_pose_opencv(scene.points_r, scene.points_s, scene.K_r, scene.K_s)
    assert result.success and result.fallback_used and result.method == "usac_magsac"
    assert "solvePoly" in result.message
    _assert_recovers(result, scene)
    result = estimate_relative_pose_opencv(scene.points_r, scene.points_r.copy(), scene.K_r, scene.K_s)
    assert result.fallback_used and result.method == "usac_magsac"
    assert not result.success and "cheirality" in result.message and "solvePoly" in result.message
    np.testing.assert_array_equal(result.T_0to1, np.eye(4))


def test_too_few_points_gives_the_failure_flag(scene):
    result = estimate_relative_pose_opencv(scene.points_r[:4], scene.points_s[:4], scene.K_r, scene.K_s)
    assert not result.success and result.num_used == 4 and "too few" in result.message
    assert result.inlier_mask.shape == (4,) and not result.inlier_mask.any()
    np.testing.assert_array_equal(result.T_0to1, np.eye(4))
    # Invalid entries do not count: 9 points of which 5 are NaN or have zero weight.
    points_s = scene.points_s[:9].copy()
    points_s[:3] = np.nan
    weights = np.ones(9)
    weights[3:5] = 0.0
    result = estimate_relative_pose_opencv(scene.points_r[:9], points_s, scene.K_r, scene.K_s, weights=weights)
    assert not result.success and result.num_used == 4
    # A configurable minimum.
    result = estimate_relative_pose_opencv(scene.points_r, scene.points_s, scene.K_r, scene.K_s,
                                           config=EssentialEstimatorConfig(min_points=301))
    assert not result.success and "300 < 301" in result.message


def test_invalid_entries_are_dropped(scene):
    points_r = scene.points_r.copy()
    points_r[:20] = np.inf
    weights = np.ones(len(points_r))
    weights[20:40] = 0.0
    result = estimate_relative_pose_opencv(points_r, scene.points_s, scene.K_r, scene.K_s, weights=weights)
    assert result.num_used == len(points_r) - 40
    assert not result.inlier_mask[:40].any()
    error = _errors(result, scene)
    assert result.success and float(error.rotation) < 1.0


def test_bad_input_raises_input_error(scene):
    with pytest.raises(InputError, match="points_r"):
        estimate_relative_pose_opencv(scene.points_r[:, :1], scene.points_s, scene.K_r, scene.K_s)
    K_bad = scene.K_s.copy()
    K_bad[0, 0] = -1.0
    with pytest.raises(InputError, match="K_s"):
        estimate_relative_pose_opencv(scene.points_r, scene.points_s, scene.K_r, K_bad)
    with pytest.raises(InputError, match="unknown essential-matrix method"):
        estimate_relative_pose_opencv(scene.points_r, scene.points_s, scene.K_r, scene.K_s,
                                      config=EssentialEstimatorConfig(method="magic"))


def test_poselib_estimator_where_installed(scene):
    config = EssentialEstimatorConfig(method="poselib")
    try:
        import poselib  # noqa: F401
    except ImportError:
        with pytest.raises(InputError, match="poselib"):
            estimate_relative_pose_opencv(scene.points_r, scene.points_s, scene.K_r, scene.K_s, config=config)
        return
    result = estimate_relative_pose_opencv(scene.points_r, scene.points_s, scene.K_r, scene.K_s, config=config)
    _assert_recovers(result, scene)
    assert result.method == "poselib"



def test_poselib_without_a_pose_is_a_failure_not_nan():
    """Five random correspondences at a 0.01 px threshold: poselib finds no pose; success False, T finite."""
    pytest.importorskip("poselib", reason="poselib (the optional extra) is not installed")
    rng = np.random.default_rng(0)
    K = np.array([[100.0, 0.0, 48.0], [0.0, 100.0, 36.0], [0.0, 0.0, 1.0]])
    result = estimate_relative_pose_opencv(rng.uniform(0, 90, (5, 2)), rng.uniform(0, 90, (5, 2)), K, K,
                                           config=EssentialEstimatorConfig(method="poselib", threshold_px=0.01))
    assert not result.success and "poselib found no pose" in result.message
    np.testing.assert_array_equal(result.T_0to1, np.eye(4))
