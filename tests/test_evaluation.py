"""The evaluation library (dtvsfm_jax.evaluation) without the pipeline: scoring, chaining, baseline, plots."""

import dataclasses

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dtvsfm_jax.data.demon import DemonSample, DemonView
from dtvsfm_jax.data.synthetic import SceneConfig, render_pair
from dtvsfm_jax.evaluation.demon import score_demon_sample
from dtvsfm_jax.evaluation.pair_samples import PairSample
from dtvsfm_jax.evaluation.pairs import score_pair, summarise_pairs
from dtvsfm_jax.evaluation.plots import cumulative_curve, plot_cumulative_pose_error
from dtvsfm_jax.evaluation.sequences import PairMotion, chain_relative_poses, relative_scale
from dtvsfm_jax.evaluation.sift_baseline import SiftEssentialBaseline
from dtvsfm_jax.evaluation.two_view_estimate import TimedEstimate
from dtvsfm_jax.evaluation.xfeat_baseline import XFeatEssentialBaseline, xfeat_matches
from dtvsfm_jax.errors import InputError
from dtvsfm_jax.metrics.pose import pose_auc, pose_error, pose_map
from dtvsfm_jax.metrics.trajectory import absolute_trajectory_error


@dataclasses.dataclass(frozen=True)
class Estimate:
    """An estimator's result, written by the test (the attributes the evaluations read)."""

    T_0to1: np.ndarray
    depth_r: np.ndarray | None = None
    depth_s: np.ndarray | None = None
    failed: bool = False
    failure_reason: str | None = None
    flags: dict | None = None


def pose(rotvec, t):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def unit_translation(T):
    out = T.copy()
    out[:3, 3] /= np.linalg.norm(T[:3, 3])
    return out


# ----------------------------------------------------------------------------- pairs scoring


def test_score_pair_uses_the_superglue_errors_and_median_scaled_depth():
    rng = np.random.default_rng(0)
    T_gt = pose([0.1, -0.2, 0.05], [0.4, 0.1, -2.0])
    depth_gt = rng.uniform(1.0, 5.0, size=(12, 16)).astype(np.float32)
    depth_gt[0, :4] = 0.0  # invalid ground truth
    sample = PairSample("a.png", "b.png", np.zeros((12, 16, 3), np.float32), np.zeros((12, 16, 3), np.float32),
                        np.eye(3), np.eye(3), T_gt, depth_gt)
    T_est = pose([0.1, -0.2, 0.06], [0.5, 0.1, -2.0])
    outcome = score_pair(sample, TimedEstimate(Estimate(unit_translation(T_est), depth_r=0.37 * depth_gt), 12.5))
    expected = pose_error(T_est, T_gt)
    assert outcome.rotation_error == pytest.approx(float(expected.rotation), abs=1e-12)
    assert outcome.translation_error == pytest.approx(float(expected.translation), abs=1e-12)
    assert outcome.pose_error == max(outcome.rotation_error, outcome.translation_error) > 0.5
    # A depth off by a global factor is exact after median scaling.
    assert outcome.depth.n_valid == 12 * 16 - 4
    assert outcome.depth.scale == pytest.approx(1 / 0.37, rel=1e-6)
    assert outcome.depth.l1_rel < 1e-6 and outcome.depth.sc_inv < 1e-6 and outcome.depth.l1_inv < 1e-6
    entry = outcome.to_json()
    assert entry["time_ms"] == 12.5 and entry["T_0to1"] == unit_translation(T_est).tolist()


def test_failed_pairs_count_at_180_degrees_in_auc_and_map():
    T_gt = pose([0.0, 0.1, 0.0], [1.0, 0.0, 0.0])
    sample = PairSample("a", "b", None, None, np.eye(3), np.eye(3), T_gt, np.ones((4, 4), np.float32))
    good = score_pair(sample, TimedEstimate(Estimate(pose([0.0, 0.12, 0.0], [1.0, 0.05, 0.0]),
                                                     depth_r=np.ones((4, 4), np.float32)), 1.0))
    failed = score_pair(sample, TimedEstimate(Estimate(np.eye(4), depth_r=np.zeros((4, 4), np.float32), failed=True,
                                                       failure_reason="RANSAC failed"), 2.0))
    assert (failed.rotation_error, failed.translation_error, failed.pose_error) == (180.0, 180.0, 180.0)
    evaluation = summarise_pairs([good, failed])
    errors = [good.pose_error, 180.0]
    np.testing.assert_allclose(evaluation.auc, 100 * pose_auc(errors), rtol=1e-12)
    np.testing.assert_allclose(evaluation.map, 100 * pose_map(errors), rtol=1e-12)
    # One pair of two below every threshold: the curve is flat at 1/2 beyond its error.
    assert 0 < evaluation.auc[0] < evaluation.auc[2] < 50.0
    assert evaluation.n_failed == 1 and evaluation.depth.n_pairs == 1 and evaluation.depth.n_skipped == 1
    summary = evaluation.to_json()
    assert set(summary) == {"auc@5", "auc@10", "auc@20", "map@5", "map@10", "map@20", "n_pairs", "n_failed",
                            "n_ambiguous", "per_pair", "depth"}
    assert summary["per_pair"][1]["failure_reason"] == "RANSAC failed" and summary["per_pair"][1]["depth"] is None


def test_ambiguous_poses_are_counted_among_the_successes_only():
    sample = PairSample("a", "b", None, None, np.eye(3), np.eye(3), pose([0.0, 0.1, 0.0], [1.0, 0.0, 0.0]))
    T = pose([0.0, 0.1, 0.0], [1.0, 0.0, 0.0])
    outcomes = [score_pair(sample, TimedEstimate(Estimate(T, flags=flags, failed=failed), 1.0))
                for flags, failed in (({"pose_ambiguous": True, "pose_rival_cost_ratio": 1.01,
                                        "focal_profile_determined": False, "residual_correlation_area": 420.0,
                                        "learned_seeds": "aliked_lightglue", "learned_matches": 120,
                                        "learned_layers": 6, "epipolar_fit": "essential"}, False),
                                      ({"pose_ambiguous": False, "pose_rival_cost_ratio": 3.5}, False),
                                      ({"pose_ambiguous": True}, True), (None, False))]
    assert [o.pose_ambiguous for o in outcomes] == [True, False, True, None]
    assert [o.pose_rival_cost_ratio for o in outcomes] == [1.01, 3.5, None, None]
    assert [o.focal_profile_determined for o in outcomes] == [False, None, None, None]
    assert [o.residual_correlation_area for o in outcomes] == [420.0, None, None, None]
    assert [(o.learned_seeds, o.learned_matches) for o in outcomes] == [("aliked_lightglue", 120)] + [(None, None)] * 3
    summary = summarise_pairs(outcomes).to_json()
    assert summary["n_ambiguous"] == 1 and summary["n_failed"] == 1
    assert [entry["pose_ambiguous"] for entry in summary["per_pair"]] == [True, False, True, None]
    assert summary["per_pair"][0]["focal_profile_determined"] is False
    assert summary["per_pair"][0]["residual_correlation_area"] == 420.0
    assert summary["per_pair"][0]["learned_seeds"] == "aliked_lightglue" and summary["per_pair"][0]["learned_matches"] == 120
    assert summary["per_pair"][0]["learned_layers"] == 6 and summary["per_pair"][0]["epipolar_fit"] == "essential"
    assert summary["per_pair"][1]["epipolar_fit"] is None


def test_demon_scoring_divides_the_ground_truth_by_the_baseline():
    T_gt = pose([0.02, 0.1, 0.0], [0.0, 0.0, 0.5])  # baseline 0.5 m
    depth = np.full((6, 8), 2.0, np.float32)
    view = DemonView(image=None, depth=depth, K=np.eye(3), world_to_camera=np.eye(4))
    sample = DemonSample(name="s", view0=view, view1=view, T_0to1=T_gt)
    exact = score_demon_sample(sample, Estimate(unit_translation(T_gt), depth_r=depth / 0.5), 3.0)
    assert exact.rotation_error == pytest.approx(0.0, abs=1e-6) and exact.translation_error == pytest.approx(0.0, abs=1e-6)
    assert exact.depth.l1_rel == pytest.approx(0.0, abs=1e-7)
    # The sign of t counts in DeMoN's protocol; an unscaled depth is wrong by the baseline.
    flipped = unit_translation(T_gt)
    flipped[:3, 3] *= -1
    wrong = score_demon_sample(sample, Estimate(flipped, depth_r=depth), 3.0)
    assert wrong.translation_error == pytest.approx(180.0, abs=1e-6)
    assert wrong.depth.l1_rel == pytest.approx(0.5, rel=1e-6)  # ground truth 2 / 0.5 = 4, prediction 2
    failed = score_demon_sample(sample, Estimate(np.eye(4), failed=True, failure_reason="no flow"), 3.0)
    assert (failed.rotation_error, failed.translation_error, failed.depth) == (180.0, 180.0, None)


# ----------------------------------------------------------------------------- sequences


def random_walk(rng, n):
    """Camera-to-world poses of a camera moving forward with small turns."""
    poses = [np.eye(4)]
    for _ in range(n - 1):
        step = pose(rng.normal(scale=0.05, size=3), rng.normal(scale=0.3, size=3) + [0.0, 0.0, 1.0])
        poses.append(poses[-1] @ step)
    return np.asarray(poses)


def exact_motions(camera_to_world, depths):
    """Per-pair motions with unit translations and depths in each pair's unit; the true scales."""
    motions, scales = [], []
    for k in range(len(camera_to_world) - 1):
        T = np.linalg.inv(camera_to_world[k + 1]) @ camera_to_world[k]  # X_{k+1} = T X_k
        scale = np.linalg.norm(T[:3, 3])
        motions.append(PairMotion(unit_translation(T), depth_r=depths[k] / scale, depth_s=depths[k + 1] / scale))
        scales.append(scale)
    return motions, np.asarray(scales)


def test_chaining_recovers_a_known_trajectory_and_the_scales_between_pairs():
    rng = np.random.default_rng(3)
    gt = random_walk(rng, 7)
    depths = rng.uniform(1.0, 20.0, size=(7, 24, 32))
    depths[:, :3] = 0.0  # pixels without depth
    motions, scales = exact_motions(gt, depths)
    # Outliers in a minority of pixels of each map leave the median ratio exact.
    for motion in motions:
        motion.depth_r[5:8] = rng.uniform(0.1, 100.0, size=(3, 32))
    trajectory = chain_relative_poses(motions)
    np.testing.assert_allclose(trajectory.pair_scales, scales / scales[0], rtol=1e-12)
    assert trajectory.scale_recovered.all() and not trajectory.failed.any()
    expected = gt.copy()
    expected[:, :3, 3] /= scales[0]  # the trajectory's unit is the first pair's translation
    np.testing.assert_allclose(trajectory.camera_to_world, expected, atol=1e-10)
    ate = absolute_trajectory_error(trajectory.camera_to_world, gt)
    assert ate.rmse < 1e-9 and ate.alignment.scale == pytest.approx(scales[0], rel=1e-9)


def test_relative_scale_is_the_median_depth_ratio_over_shared_valid_pixels():
    prev = np.array([[2.0, 4.0, 0.0], [6.0, np.nan, 8.0]])
    next_ = np.array([[1.0, 1.0, 5.0], [2.0, 3.0, 0.0]])
    # Valid in both: ratios 2, 4, 3 -> median 3.
    assert relative_scale(prev, next_, min_pixels=3) == 3.0
    assert relative_scale(prev, next_, min_pixels=4) is None
    assert relative_scale(None, next_) is None


def test_a_failed_pair_or_missing_overlap_keeps_the_previous_scale_and_is_flagged():
    rng = np.random.default_rng(4)
    gt = random_walk(rng, 5)
    depths = rng.uniform(1.0, 10.0, size=(5, 16, 16))
    motions, scales = exact_motions(gt, depths)
    motions[1] = dataclasses.replace(motions[1], failed=True, depth_r=np.zeros((16, 16)), depth_s=np.zeros((16, 16)))
    motions[3] = dataclasses.replace(motions[3], depth_r=np.zeros((16, 16)))  # no overlap with pair 2
    trajectory = chain_relative_poses(motions)
    np.testing.assert_array_equal(trajectory.failed, [False, True, False, False])
    np.testing.assert_array_equal(trajectory.scale_recovered, [True, False, False, False])
    np.testing.assert_allclose(trajectory.pair_scales, np.ones(4))
    np.testing.assert_allclose(trajectory.camera_to_world[2], trajectory.camera_to_world[1])  # no motion


# ----------------------------------------------------------------------------- SIFT baseline


def test_sift_baseline_recovers_a_synthetic_pose_and_fails_on_flat_images():
    pair = render_pair(5, SceneConfig(width=256, height=192))
    baseline = SiftEssentialBaseline()
    estimate = baseline(pair.image_r, pair.image_s, pair.K, pair.K)
    assert not estimate.failed and estimate.num_inliers >= 20
    errors = pose_error(estimate.T_0to1, pair.T_0to1, sign_ambiguous=False)
    assert errors.rotation < 2.0 and errors.translation < 10.0
    assert estimate.depth_r is None
    flat = np.full((96, 128, 3), 0.5, np.float32)
    failed = baseline(flat, flat, pair.K, pair.K)
    assert failed.failed and failed.failure_reason and failed.num_matches == 0


def test_xfeat_baseline_recovers_a_synthetic_pose_at_a_size_it_must_resize():
    try:
        baseline = XFeatEssentialBaseline()
    except InputError as error:
        pytest.skip(f"XFeat weights absent ({error})")
    pair = render_pair(5, SceneConfig(width=272, height=200))  # resized to 256 x 192 for the network
    estimate = baseline(pair.image_r, pair.image_s, pair.K, pair.K)
    assert not estimate.failed and estimate.num_inliers >= 20
    errors = pose_error(estimate.T_0to1, pair.T_0to1, sign_ambiguous=False)
    assert errors.rotation < 2.0 and errors.translation < 10.0
    points_r, _ = xfeat_matches(baseline.variables, pair.image_r, pair.image_s)
    assert points_r[:, 0].max() > 256 and points_r[:, 1].max() > 192  # scaled back to the input's pixels


# ----------------------------------------------------------------------------- plots


def test_cumulative_curve_and_png(tmp_path):
    x, recall = cumulative_curve([3.0, 180.0, 1.0, np.nan])
    np.testing.assert_array_equal(x, [0.0, 1.0, 3.0, 180.0, np.inf])
    np.testing.assert_array_equal(recall, [0.0, 0.25, 0.5, 0.75, 1.0])
    path = tmp_path / "curve.png"
    plot_cumulative_pose_error({"a": [1.0, 3.0, 180.0], "b": [12.0, 25.0]}, path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    image = cv2.imread(str(path))
    assert image is not None and image.shape[0] > 100 and image.shape[1] > 100 and image.std() > 0
