"""The pipeline with the intrinsics withheld: the fundamental-matrix start, the estimated K, the JAX backend."""

import dataclasses

import numpy as np
import pytest

from test_pipeline import NoisyGroundTruthFlow
from dtvsfm_jax.data.synthetic import SceneConfig, render_pair
from dtvsfm_jax.errors import InputError
from dtvsfm_jax.pipeline import initial_pose
from dtvsfm_jax.metrics.pose import pose_error
from dtvsfm_jax.pipeline import PipelineConfig, TwoViewSfM
from dtvsfm_jax.pipeline.config import JAX_RANSAC, replace_fields
from dtvsfm_jax.pose.calibrated_fundamental import fundamental_from_pose


@pytest.fixture(scope="module")
def pair():
    return render_pair(3, SceneConfig(width=96, height=72))


def test_shared_focal_without_intrinsics_starts_from_the_search_and_recovers_the_focal(pair):
    config = replace_fields(PipelineConfig(), {"wba.calibration": "shared_focal", "refinement.iterations": 1})
    result = TwoViewSfM(config, flow_backend=NoisyGroundTruthFlow(pair)).run(pair.image_r, pair.image_s)
    assert not result.failed and result.flags["fundamental_inliers"] > 0.9 * result.flags["num_correspondences"]
    assert result.flags["focal_source_r"] == "search" and result.flags["focal_observed"] == [True]
    focal = pair.K[0, 0]
    assert abs(result.flags["focal_start_r"] / focal - 1.0) < 0.05  # the focal search's start
    summary = result.to_json()
    assert summary["calibration"] == "shared_focal" and summary["focal_r"] == summary["focal_s"]
    assert abs(summary["focal_r"] / focal - 1.0) < 0.01
    np.testing.assert_allclose(result.K_r[:2, 2], [(96 - 1) / 2, (72 - 1) / 2])  # the image centre
    errors = pose_error(result.T_0to1, pair.T_0to1, sign_ambiguous=False)
    assert errors.rotation < 0.2 and errors.translation < 1.0
    assert np.asarray(summary["pose_covariance"]).shape == (7, 7) and summary["pose_covariance_tangent"][-1] == "log_focal"
    assert 0.0 < summary["focal_std_px"][0] < 0.05 * focal


def test_the_focal_profile_flags_come_from_the_search_and_change_no_estimate(pair, monkeypatch):
    config = replace_fields(PipelineConfig(), {"wba.calibration": "shared_focal", "refinement.iterations": 0})
    run = lambda: TwoViewSfM(config, flow_backend=NoisyGroundTruthFlow(pair)).run(pair.image_r, pair.image_s)  # noqa: E731
    sharp = run()
    assert sharp.flags["focal_profile_determined"] and sharp.flags["focal_profile_contrast"] >= 0.1
    assert sharp.flags["focal_observed"] == [True]
    search = initial_pose.search_focal
    monkeypatch.setattr(initial_pose, "search_focal",
                        lambda *args, **kwargs: dataclasses.replace(search(*args, **kwargs), contrast=0.01,
                                                                    determined=False))
    flat = run()
    assert flat.flags["focal_profile_contrast"] == 0.01 and flat.flags["focal_profile_determined"] is False
    assert flat.flags["focal_observed"] == [True]  # the bundle adjustment's own test is another flag
    np.testing.assert_array_equal(flat.T_0to1, sharp.T_0to1)  # a flag only: the estimate is the same
    np.testing.assert_array_equal(flat.K_r, sharp.K_r)


def test_the_classical_flow_gets_the_epipolar_fit_of_the_cameras_degrees_of_freedom(pair):
    shared = replace_fields(PipelineConfig(), {"wba.calibration": "shared_focal"})
    fit = initial_pose.flow_epipolar_fit(None, None, shared)
    assert fit.__name__ == "shared_focal"
    assert initial_pose.flow_epipolar_fit(pair.K, pair.K, shared) is None  # a given starting K
    assert initial_pose.flow_epipolar_fit(None, None, dataclasses.replace(shared, focal_prior=100.0)) is None
    assert initial_pose.flow_epipolar_fit(None, None, dataclasses.replace(shared, calibrated_flow=False)) is None
    assert initial_pose.flow_epipolar_fit(None, None, dataclasses.replace(shared, ransac=JAX_RANSAC)) is None
    two_focals = replace_fields(PipelineConfig(), {"wba.calibration": "two_focals"})
    assert initial_pose.flow_epipolar_fit(None, None, two_focals) is None  # seven degrees of freedom, as a free F
    known = initial_pose.flow_epipolar_fit(pair.K, pair.K, PipelineConfig())
    assert known.__name__ == "essential"
    assert initial_pose.flow_epipolar_fit(pair.K, pair.K, dataclasses.replace(PipelineConfig(),
                                                                                calibrated_flow=False)) is None
    # both fits on the true correspondences of the pair: the shared one finds the focal length, the known one the pose
    rows, cols = np.nonzero(pair.valid_r)
    points_r = np.stack([cols, rows], axis=1).astype(np.float64)
    points_s = points_r + pair.flow_r2s[rows, cols]
    _, inliers, flags = fit(points_r, points_s, (96, 72))
    assert inliers > 0.9 * min(len(points_r), 1000) and abs(flags["flow_focal"] / pair.K[0, 0] - 1.0) < 0.02
    F, inliers, _ = known(points_r, points_s, (96, 72))
    true_F = fundamental_from_pose(pair.K, pair.K, pair.T_0to1)
    assert inliers > 0.9 * len(points_r) and min(np.linalg.norm(F - true_F), np.linalg.norm(F + true_F)) < 0.01


def test_the_pipeline_passes_the_fit_to_its_own_classical_flow_and_not_to_one_passed_in(pair, monkeypatch):
    from dtvsfm_jax.flow.classical import ClassicalFlow

    calls = []
    monkeypatch.setattr(ClassicalFlow, "__call__", lambda self, image_r, image_s, epipolar_fit=None: calls.append(
        epipolar_fit) or NoisyGroundTruthFlow(pair)(image_r, image_s))
    config = replace_fields(PipelineConfig(), {"wba.calibration": "shared_focal", "refinement.iterations": 0})
    TwoViewSfM(config).run(pair.image_r, pair.image_s)
    TwoViewSfM(config).run(pair.image_r, pair.image_s, pair.K)
    TwoViewSfM(dataclasses.replace(config, calibrated_flow=False)).run(pair.image_r, pair.image_s)
    TwoViewSfM(replace_fields(config, {"wba.calibration": "known"})).run(pair.image_r, pair.image_s, pair.K)
    assert [None if fit is None else fit.__name__ for fit in calls] == ["shared_focal", None, None, "essential"]
    TwoViewSfM(config, flow_backend=ClassicalFlow()).run(pair.image_r, pair.image_s)
    assert calls[-1] is None


def test_jax_backend_starts_from_the_focal_prior_and_two_focals_come_back(pair):
    config = replace_fields(PipelineConfig(ransac=JAX_RANSAC), {"wba.calibration": "two_focals",
                                                                "refinement.iterations": 0, "focal_prior": 100.0})
    result = TwoViewSfM(config, flow_backend=NoisyGroundTruthFlow(pair)).run(pair.image_r, pair.image_s)
    assert not result.failed and result.flags["focal_source_s"] == "focal_prior"
    assert result.flags["focal_start_r"] == result.flags["focal_start_s"] == 100.0
    for K in (result.K_r, result.K_s):
        assert abs(K[0, 0] / pair.K[0, 0] - 1.0) < 0.03
    assert np.asarray(result.pose_covariance).shape == (8, 8) and len(result.focal_std_px) == 2


def test_known_calibration_needs_the_intrinsics_and_the_focal_prior_must_be_positive(pair):
    with pytest.raises(InputError, match="intrinsics are needed"):
        TwoViewSfM(PipelineConfig(), flow_backend=NoisyGroundTruthFlow(pair)).run(pair.image_r, pair.image_s)
    with pytest.raises(InputError, match="focal_prior must be a positive focal length"):
        replace_fields(PipelineConfig(), {"wba.calibration": "shared_focal", "focal_prior": -5.0})
    with pytest.raises(InputError, match="focal_prior applies only where the focal length is unknown"):
        PipelineConfig(focal_prior=500.0)
    with pytest.raises(InputError, match="K_s is given without K_r"):
        TwoViewSfM(replace_fields(PipelineConfig(), {"wba.calibration": "shared_focal"}),
                   flow_backend=NoisyGroundTruthFlow(pair)).run(pair.image_r, pair.image_s, None, pair.K)
