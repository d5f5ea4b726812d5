"""The classical (weight-free) flow backend and its parts."""

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from dtvsfm_jax.data.images import read_image
from dtvsfm_jax.data.pairs_file import read_pairs, resize_with_intrinsics
from dtvsfm_jax.data.synthetic import SceneConfig, render_pair
from dtvsfm_jax.pose.essential import (
    essential_from_pose,
    normalise_pixels,
    sampson_error_px,
)
from dtvsfm_jax.flow import make_flow_backend
from dtvsfm_jax.flow.classical import ClassicalFlow, ClassicalFlowConfig
from dtvsfm_jax.flow.confidence import ConfidenceConfig
from dtvsfm_jax.flow.local_alignment import (
    LocalAlignmentConfig,
    alignment_hypotheses,
    sequential_homographies,
)
from dtvsfm_jax.flow.prewarp_refinement import (
    PrewarpRefinement,
    PrewarpRefinementConfig,
    apply_homography,
)
from dtvsfm_jax.flow import photometric
from dtvsfm_jax.flow.sparse_matching import (
    SparseMatchingConfig,
    epipolar_lines,
    sampson_distance,
    sampson_distance_to_lines,
    sift_candidates,
    verify,
)
from dtvsfm_jax.geometry import pixel_grid
from dtvsfm_jax.pose.calibrated_fundamental import fundamental_from_pose

SCANNET = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "scannet_sample"


def _textured_image(height, width, seed=0):
    """Grey 8-bit texture with structure at several scales (sums of blurred noise)."""
    rng = np.random.default_rng(seed)
    image = np.zeros((height, width), np.float32)
    for sigma in (1.0, 3.0, 8.0):
        image += cv2.GaussianBlur(rng.normal(size=(height, width)).astype(np.float32), (0, 0), sigma) * sigma
    image = (image - image.min()) / (image.max() - image.min())
    return np.round(image * 255).astype(np.uint8)


def _ground_truth_sampson(K_r, K_s, T, points_r, points_s):
    E = essential_from_pose(jnp.asarray(T[:3, :3]), jnp.asarray(T[:3, 3]))
    squared = sampson_error_px(E, normalise_pixels(jnp.asarray(K_r), jnp.asarray(points_r)),
                               normalise_pixels(jnp.asarray(K_s), jnp.asarray(points_s)),
                               jnp.asarray(K_r), jnp.asarray(K_s))
    return np.sqrt(np.asarray(squared))


def test_sampson_distance_of_a_rectified_pair():
    # x_s^T F x_r = 0 iff y_s = y_r (horizontal epipolar lines).
    F = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    points_r = np.array([[10.0, 20.0], [30.0, 5.0]])
    on_line = points_r + [[7.0, 0.0], [-3.0, 0.0]]
    np.testing.assert_allclose(sampson_distance(F, points_r, on_line), 0.0, atol=1e-12)
    # An offset delta across the line is shared by both images: Sampson gives delta / sqrt(2).
    np.testing.assert_allclose(sampson_distance(F, points_r, on_line + [0.0, 3.0]), 3.0 / np.sqrt(2.0))


def test_sampson_distance_matches_the_calibrated_one():
    rng = np.random.default_rng(1)
    K = np.array([[300.0, 0.0, 160.0], [0.0, 310.0, 120.0], [0.0, 0.0, 1.0]])
    angle = 0.2
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.3, -0.1, 0.05]
    E = np.asarray(essential_from_pose(jnp.asarray(R), jnp.asarray(T[:3, 3])))
    F = np.linalg.inv(K).T @ E @ np.linalg.inv(K)
    points_r = rng.uniform([0, 0], [320, 240], size=(50, 2))
    points_s = rng.uniform([0, 0], [320, 240], size=(50, 2))
    expected = _ground_truth_sampson(K, K, T, points_r, points_s)
    np.testing.assert_allclose(sampson_distance(F, points_r, points_s), expected, rtol=1e-3, atol=1e-3)


def test_float32_lines_give_the_float64_sampson_distance_to_a_thousandth_of_a_pixel():
    # The dense confidence keeps its epipolar lines in float32; at 1280x960 the distances
    # of near-epipolar and far-off matches must still be those of float64 arithmetic.
    rng = np.random.default_rng(3)
    K = np.array([[1000.0, 0.0, 640.0], [0.0, 1000.0, 480.0], [0.0, 0.0, 1.0]])
    angle = 0.3
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    E = np.asarray(essential_from_pose(jnp.asarray(R), jnp.asarray([0.5, 0.1, -0.2])))
    F = np.linalg.inv(K).T @ E @ np.linalg.inv(K)
    F /= np.linalg.norm(F)
    points_r = rng.uniform([0, 0], [1280, 960], size=(2000, 2))
    lines = epipolar_lines(F, points_r)
    # Targets on the epipolar line plus offsets of 0 to 50 px across it.
    direction = lines[:, :2] / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    foot = points_r - direction * (np.sum(lines[:, :2] * points_r, axis=1, keepdims=True) + lines[:, 2:]) / \
        np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    points_s = (foot + direction * rng.uniform(0.0, 50.0, size=(2000, 1))).astype(np.float32)
    exact = sampson_distance_to_lines(F, lines, points_s)
    single = sampson_distance_to_lines(F, lines.astype(np.float32), points_s)
    assert exact.dtype == np.float64 and single.dtype == np.float32
    np.testing.assert_allclose(single, exact, rtol=1e-4, atol=1e-3)


def test_sift_candidates_and_seeds_are_the_same_in_any_thread():
    # The FLANN trees draw from OpenCV's per-thread generator (another seed gives other
    # matches); the classical flow finds the SIFT candidates in a worker thread.
    pair = render_pair(3, SceneConfig(width=160, height=120))
    gray_r, gray_s = photometric.to_gray_uint8(pair.image_r), photometric.to_gray_uint8(pair.image_s)
    config = SparseMatchingConfig()
    cv2.setRNGSeed(7)
    expected = sift_candidates(gray_r, gray_s, config)
    cv2.setRNGSeed(12345)  # this thread's generator elsewhere
    again = sift_candidates(gray_r, gray_s, config)
    with ThreadPoolExecutor(max_workers=1) as pool:  # a fresh thread's generator
        threaded = pool.submit(sift_candidates, gray_r, gray_s, config).result()
    assert len(expected[0]) > 100
    for candidates in (again, threaded):
        np.testing.assert_array_equal(candidates[0], expected[0])
        np.testing.assert_array_equal(candidates[1], expected[1])
    seeds = verify([expected], config)
    cv2.setRNGSeed(7)
    np.testing.assert_array_equal(verify([threaded], config).fundamental, seeds.fundamental)
    nothing = verify([], config)
    assert nothing.fundamental is None and nothing.candidates == 0 and "only 0 candidate matches" in nothing.status
    # The verified seeds fit the true geometry: a median within a pixel of the true epipolar lines.
    truth = _ground_truth_sampson(pair.K, pair.K, pair.T_0to1, seeds.points_r, seeds.points_s)
    assert len(seeds.points_r) >= config.min_verified and np.median(truth) < 1.0


def test_apply_homography_matches_the_float64_formula_and_sends_the_horizon_far_away():
    grid = np.asarray(pixel_grid(48, 64)).reshape(-1, 2)
    rng = np.random.default_rng(4)
    H = np.eye(3) + rng.normal(size=(3, 3)) * [[0.1, 0.1, 5.0], [0.1, 0.1, 5.0], [1e-3, 1e-3, 0.1]]
    homogeneous = grid.astype(np.float64) @ H[:, :2].T + H[:, 2]
    np.testing.assert_allclose(apply_homography(H, grid), homogeneous[:, :2] / homogeneous[:, 2:], rtol=1e-6)
    # Row y = 24 goes to infinity: its points must land far outside the image, not at 0.
    horizon = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, -1.0 / 24.0, 1.0]])
    mapped = apply_homography(horizon, grid)
    on_horizon = grid[:, 1] == 24.0
    assert on_horizon.sum() == 64
    assert np.all(np.isfinite(mapped)) and np.all(np.abs(mapped[on_horizon]).max(axis=1) > 1e9)


def test_sequential_homographies_recover_a_planar_motion():
    rng = np.random.default_rng(2)
    H = np.array([[0.9, -0.2, 30.0], [0.15, 1.05, -12.0], [1e-4, -2e-4, 1.0]])
    points_r = rng.uniform([0, 0], [640, 480], size=(60, 2)).astype(np.float32)
    points_s = apply_homography(H, points_r)
    outliers = rng.uniform([0, 0], [640, 480], size=(20, 2)).astype(np.float32)
    config = LocalAlignmentConfig()
    found = sequential_homographies(np.concatenate([points_r, outliers]),
                                    np.concatenate([points_s, rng.permutation(outliers)]), config, 1)
    assert len(found) == 1
    np.testing.assert_allclose(apply_homography(found[0], points_r), points_s, atol=1e-2)
    hypotheses = alignment_hypotheses(points_r, points_s, config)
    assert len(hypotheses) >= 2
    for hypothesis in hypotheses:
        assert hypothesis[2, 2] == pytest.approx(1.0)
        np.testing.assert_allclose(apply_homography(hypothesis, points_r), points_s, atol=0.05)


def test_prewarp_recovers_a_large_homography_that_dis_alone_misses():
    height, width = 96, 128
    gray_r = _textured_image(height, width)
    # 25 degree rotation about the centre with 1.2x zoom: far outside what DIS alone follows.
    H = np.vstack([cv2.getRotationMatrix2D((width / 2, height / 2), 25.0, 1.2), [0.0, 0.0, 1.0]])
    # gray_s(H p) = gray_r(p): the true flow is H p - p.
    gray_s = cv2.warpPerspective(gray_r, H, (width, height), flags=cv2.INTER_LINEAR)
    grid = np.asarray(pixel_grid(height, width))
    true_flow = apply_homography(H, grid) - grid
    centre = np.zeros((height, width), bool)
    centre[24:72, 32:96] = True
    refinement = PrewarpRefinement(PrewarpRefinementConfig(), ConfidenceConfig())
    flow_prewarped, _ = refinement(gray_r, gray_s, [np.eye(3), H])
    flow_plain, _ = refinement(gray_r, gray_s, [np.eye(3)])
    error_prewarped = np.linalg.norm(flow_prewarped - true_flow, axis=-1)[centre]
    error_plain = np.linalg.norm(flow_plain - true_flow, axis=-1)[centre]
    assert np.median(error_prewarped) < 0.25
    assert np.median(error_plain) > 3.0


@pytest.mark.parametrize("seed", [0, 2])
def test_confident_flow_is_accurate_on_a_synthetic_pair(seed):
    pair = render_pair(seed, SceneConfig(width=160, height=120))
    prediction = make_flow_backend("classical")(pair.image_r, pair.image_s)
    assert prediction.status == "ok"
    for flow, truth, valid, confidence in ((prediction.flow_r2s, pair.flow_r2s, pair.valid_r, prediction.confidence_r),
                                           (prediction.flow_s2r, pair.flow_s2r, pair.valid_s, prediction.confidence_s)):
        epe = np.linalg.norm(flow - truth, axis=-1)
        confident = valid & (confidence >= 0.1)
        assert confident.mean() > 0.3
        assert epe[confident].mean() < epe[valid].mean()
        # The held-out benchmark's mean (benchmarks/flow_quality.py) is 1.14 px; seed 2's backward
        # flow scores 1.06 px with OpenCV 5.1.0.
        assert epe[confident].mean() < 1.2
    # The sparse matches are correct correspondences too.
    points_r, points_s, weights = prediction.sparse
    assert len(weights) >= 15
    rows, cols = np.round(points_r[:, 1]).astype(int), np.round(points_r[:, 0]).astype(int)
    visible = pair.valid_r[rows, cols]
    error = np.linalg.norm(points_r + pair.flow_r2s[rows, cols] - points_s, axis=-1)[visible]
    assert np.median(error) < 1.0


def test_an_epipolar_fit_replaces_the_dense_reestimation_of_F():
    pair = render_pair(2, SceneConfig(width=160, height=120))
    true_F = fundamental_from_pose(pair.K, pair.K, pair.T_0to1)
    calls = []

    def ground_truth(points_r, points_s, image_size):
        calls.append(image_size)
        return true_F, len(points_r), {"ground_truth_calls": len(calls)}

    prediction = ClassicalFlow()(pair.image_r, pair.image_s, epipolar_fit=ground_truth)
    passes = ClassicalFlowConfig().densification_passes
    assert prediction.status == "ok" and calls == [(160, 120)] * (passes + 1)
    assert prediction.flags["epipolar_fit"] == "ground_truth" and prediction.flags["ground_truth_calls"] == passes + 1
    # the confidence's epipolar factor is the fit's F: the confident pixels lie on the true epipolar lines
    confident = prediction.confidence_r >= 0.1
    grid = np.asarray(pixel_grid(120, 160))
    distance = sampson_distance(true_F, grid[confident], (grid + prediction.flow_r2s)[confident])
    assert confident.mean() > 0.3 and np.median(distance) < 0.3
    assert ClassicalFlow()(pair.image_r, pair.image_s).flags["epipolar_fit"] == "fundamental"


def test_pair_without_dense_support_is_reported_unmatched():
    # The same pair passes with the default support and fails when the demanded confident
    # area exceeds what the refined flow reaches (its mean confidence).
    pair = render_pair(0, SceneConfig(width=160, height=120))
    matched = ClassicalFlow()(pair.image_r, pair.image_s)
    support = min(matched.confidence_r.mean(), matched.confidence_s.mean())
    assert matched.status == "ok" and support > ClassicalFlowConfig().min_dense_support
    strict = ClassicalFlow(ClassicalFlowConfig(min_dense_support=float(support) + 0.01))(pair.image_r, pair.image_s)
    assert strict.status.startswith("unmatched") and "dense support" in strict.status
    assert np.all(strict.confidence_r == 0) and np.all(strict.confidence_s == 0)
    assert strict.sparse is None
    np.testing.assert_array_equal(strict.flow_r2s, matched.flow_r2s)


def _scannet_pair(index):
    if not SCANNET.is_dir():
        pytest.skip(f"ScanNet sample not found at {SCANNET} (../shared/data/scannet_sample beside the repository)")
    record = read_pairs(SCANNET / "pairs_with_gt.txt")[index]
    image_r, K_r = resize_with_intrinsics(read_image(SCANNET / record.name0), record.K0, (640, 480))
    image_s, K_s = resize_with_intrinsics(read_image(SCANNET / record.name1), record.K1, (640, 480))
    return image_r, image_s, K_r, K_s, record.T_0to1


def test_scannet_pair_with_verified_seeds_gives_accurate_confident_flow():
    # scene0722_00 frames 45/735: a wide-baseline pair whose seeds verify.
    image_r, image_s, K_r, K_s, T = _scannet_pair(3)
    prediction = make_flow_backend("classical")(image_r, image_s)
    points_r = np.asarray(pixel_grid(480, 640)).reshape(-1, 2)
    error = _ground_truth_sampson(K_r, K_s, T, points_r, points_r + prediction.flow_r2s.reshape(-1, 2))
    confident = prediction.confidence_r.ravel() >= 0.1
    assert confident.mean() >= 0.03
    assert np.median(error[confident]) < 2.0
    assert np.median(error) > 5.0  # the flow overall is far worse: confidence does the selecting


def test_scannet_pair_without_consistent_seeds_is_not_confidently_wrong():
    # scene0747_00 frames 0/1530: SIFT/ASIFT find no correct geometry on this pair.
    image_r, image_s, K_r, K_s, T = _scannet_pair(9)
    prediction = make_flow_backend("classical")(image_r, image_s)
    points_r = np.asarray(pixel_grid(480, 640)).reshape(-1, 2)
    error = _ground_truth_sampson(K_r, K_s, T, points_r, points_r + prediction.flow_r2s.reshape(-1, 2))
    confident_and_wrong = (prediction.confidence_r.ravel() >= 0.1) & (error > 10.0)
    assert confident_and_wrong.mean() < 0.005


def test_scannet_pair_with_a_chance_fundamental_matrix_is_reported_unmatched():
    # scene0721_00 frames 375/2745: the seeds verify a wrong F, which the dense flow does
    # not support; its few "confident" pixels were tens of pixels off the true epipolar lines.
    image_r, image_s, *_ = _scannet_pair(2)
    prediction = make_flow_backend("classical")(image_r, image_s)
    assert prediction.status.startswith("unmatched")
    assert np.all(prediction.confidence_r == 0) and np.all(prediction.confidence_s == 0)
    assert prediction.sparse is None
