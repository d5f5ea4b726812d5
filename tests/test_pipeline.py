"""The two-view pipeline's stages, one by one, and composed (dtvsfm_jax.pipeline)."""

import importlib.util
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtvsfm_jax.data.synthetic import SceneConfig, render_pair
from dtvsfm_jax.errors import InputError
from dtvsfm_jax.flow.base import FlowPrediction
from dtvsfm_jax.geometry import induced_flow, induced_targets
from dtvsfm_jax.metrics.pose import pose_error
from dtvsfm_jax.pipeline import PipelineConfig, TwoViewSfM
from dtvsfm_jax.pipeline.config import (JAX_RANSAC, HostRansacConfig, MaskConfig, RefinementConfig, SampleConfig,
                                        replace_fields)
from dtvsfm_jax.pipeline.bundle_refinement import first_bundle_adjustment, refinement_rounds
from dtvsfm_jax.pipeline.correspondences import (cell_index, confident_inlier_mask, epipolar_inliers,
                                                 sample_grid_correspondences, sample_grid_jax)
from dtvsfm_jax.pose.estimator_config import EssentialEstimatorConfig
from dtvsfm_jax.pipeline.initial_pose import DenseFlow, host_initial_pose, padded_sparse_matches
from dtvsfm_jax.pipeline.post_flow import refine_initial_pose_jit, weighted_evidence
from dtvsfm_jax.pipeline.refinement import mix_flow, rbf_reweight, refine_sites
from solvers.compilation import jit as solver_jit
from solvers.lie import se3_inverse


@pytest.fixture(scope="module")
def pair():
    return render_pair(3, SceneConfig(width=96, height=72))


class NoisyGroundTruthFlow:
    """A flow backend returning the ground-truth flow plus Gaussian noise and outliers.

    ``outlier_fraction`` of the reference pixels get a random flow error of 5 to 15 px
    while keeping full confidence: structured trouble the mask and the RBF re-weighting
    must deal with.
    """

    def __init__(self, pair, noise_px=0.2, outlier_fraction=0.0, seed=0):
        self.pair, self.noise_px, self.outlier_fraction, self.seed = pair, noise_px, outlier_fraction, seed

    def __call__(self, image_r, image_s):
        rng = np.random.default_rng(self.seed)
        pair = self.pair
        flow_r2s = pair.flow_r2s + rng.normal(0, self.noise_px, pair.flow_r2s.shape)
        flow_s2r = pair.flow_s2r + rng.normal(0, self.noise_px, pair.flow_s2r.shape)
        outliers = rng.uniform(size=pair.valid_r.shape) < self.outlier_fraction
        kick = rng.uniform(5, 15, size=outliers.shape + (1,)) * rng.choice([-1, 1], size=outliers.shape + (2,))
        flow_r2s = np.where(outliers[..., None], flow_r2s + kick, flow_r2s)
        return FlowPrediction(flow_r2s, flow_s2r, pair.valid_r.astype(np.float32), pair.valid_s.astype(np.float32))


@pytest.fixture(scope="module")
def noisy_flow(pair):
    """The :class:`NoisyGroundTruthFlow` of ``pair`` (0.2 px of noise, no outliers) as the pipeline's DenseFlow."""
    return DenseFlow.of(NoisyGroundTruthFlow(pair)(pair.image_r, pair.image_s))


def test_grid_sample_covers_every_cell_and_respects_quantile():
    height, width = 40, 60
    rng = np.random.default_rng(0)
    confidence = rng.uniform(0, 1, size=(height, width)).astype(np.float32)
    flow = np.zeros((height, width, 2), np.float32)
    points_from, points_to, conf = sample_grid_correspondences(
        flow, confidence, 0.1, SampleConfig(grid_cells=(4, 4), cell_quantile=0.5, samples_per_cell=20), rng)
    assert len(points_from) == 16 * 20
    np.testing.assert_array_equal(points_from, points_to)  # zero flow
    cells = {(int(y // 10), int(x // 15)) for x, y in points_from}
    assert len(cells) == 16
    for (r, c) in cells:
        block = confidence[10 * r:10 * (r + 1), 15 * c:15 * (c + 1)]
        in_cell = (points_from[:, 1] // 10 == r) & (points_from[:, 0] // 15 == c)
        assert conf[in_cell].min() >= np.quantile(block[block >= 0.1], 0.5) - 1e-6
    # Pixels whose target leaves the image, or below gamma, are never drawn.
    flow[:, : width // 2, 0] = -1000.0
    confidence[:, -5:] = 0.05
    points_from, points_to, _ = sample_grid_correspondences(flow, confidence, 0.1, SampleConfig((4, 4), 0.0, 1000), rng)
    assert points_from[:, 0].min() >= width // 2 and points_from[:, 0].max() < width - 5


def test_epipolar_inliers_accept_true_flow_and_reject_perturbed(pair):
    T = jnp.asarray(pair.T_0to1, jnp.float32)
    K = jnp.asarray(pair.K, jnp.float32)
    inliers = np.asarray(epipolar_inliers(jnp.asarray(pair.flow_r2s), T, K, K, 1.0))
    assert inliers[pair.valid_r].mean() > 0.999
    # Move the targets perpendicular to nothing in particular: 4 px in y breaks most.
    perturbed = pair.flow_r2s + np.array([0.0, 4.0], np.float32)
    assert np.asarray(epipolar_inliers(jnp.asarray(perturbed), T, K, K, 1.0))[pair.valid_r].mean() < 0.5
    backward = np.asarray(epipolar_inliers(jnp.asarray(pair.flow_s2r), se3_inverse(T), K, K, 1.0))
    assert backward[pair.valid_s].mean() > 0.999
    nan_flow = pair.flow_r2s.copy()
    nan_flow[0, 0] = np.nan
    assert not bool(epipolar_inliers(jnp.asarray(nan_flow), T, K, K, 1.0)[0, 0])


def test_mask_is_confident_and_inlier():
    confidence = jnp.asarray([[0.05, 0.5], [0.9, 0.1]])
    inliers = jnp.asarray([[True, False], [True, True]])
    np.testing.assert_array_equal(confident_inlier_mask(confidence, inliers, 0.1), [[0, 0], [1, 1]])
    np.testing.assert_array_equal(confident_inlier_mask(confidence, inliers, 0.1, "confidence"), [[0, 1], [1, 1]])
    np.testing.assert_array_equal(confident_inlier_mask(confidence, inliers, 0.1, "ransac"), [[1, 0], [1, 1]])
    with pytest.raises(ValueError, match="mask mode"):
        confident_inlier_mask(confidence, inliers, 0.1, "both")


def test_rbf_reweighting_and_mixing_follow_the_formulas():
    flow = jnp.asarray([[[0.0, 0.0], [3.0, 4.0]]])
    induced = jnp.zeros_like(flow)
    weight = jnp.asarray([[0.5, 1.0]])
    valid = jnp.asarray([[True, True]])
    reweighted = rbf_reweight(weight, flow, induced, valid, sigma=2.0)
    np.testing.assert_allclose(reweighted, [[0.5, np.exp(-25.0 / 8.0)]], rtol=1e-6)
    assert float(rbf_reweight(weight, flow, induced, ~valid, 2.0).sum()) == 0.0
    np.testing.assert_allclose(mix_flow(flow, induced, 0.5), flow / 2)


def test_pipeline_recovers_pose_from_noisy_flow(pair):
    pipeline = TwoViewSfM(PipelineConfig(refinement=RefinementConfig(iterations=1)), flow_backend=NoisyGroundTruthFlow(pair))
    result = pipeline.run(pair.image_r, pair.image_s, pair.K, pair.K)
    assert not result.failed
    errors = pose_error(result.T_0to1, pair.T_0to1, sign_ambiguous=False)
    assert errors.rotation < 0.2 and errors.translation < 1.0
    assert abs(np.linalg.norm(result.t) - 1.0) < 1e-5
    assert len(result.history) == 2 and result.flags["ransac_method"] == "ransac"
    # Depth: in the unit of t, so ground truth scaled by 1/|t_gt| should match.
    scale = np.linalg.norm(pair.T_0to1[:3, 3])
    good = (result.mask_r > 0) & pair.valid_r
    relative = np.abs(result.depth_r[good] * scale - pair.depth_r[good]) / pair.depth_r[good]
    assert np.median(relative) < 0.05
    assert set(result.timings_ms) >= {"flow", "ransac", "wba_and_refinement"}


def test_depths_the_flow_cannot_tell_from_infinity_are_reported_unknown(pair):
    """A block of confident reference flow that points at infinity (rotation only: it lies on
    the epipolar lines, so the mask keeps it) gets depth 0, not the far depths the solve ran to;
    pixels whose true parallax is a few pixels keep their depth."""
    block = np.zeros(pair.valid_r.shape, bool)
    block[20:40, 30:60] = True
    at_infinity = np.asarray(induced_flow(jnp.asarray(pair.T_0to1), pair.K, pair.K,
                                          jnp.full(pair.valid_r.shape, 1e12))[0])

    class FlowToInfinity(NoisyGroundTruthFlow):
        def __call__(self, image_r, image_s):
            prediction = super().__call__(image_r, image_s)
            flow_r2s = np.where(block[..., None], at_infinity, prediction.flow_r2s)
            return FlowPrediction(flow_r2s, prediction.flow_s2r, prediction.confidence_r, prediction.confidence_s)

    pipeline = TwoViewSfM(PipelineConfig(refinement=RefinementConfig(iterations=1)), flow_backend=FlowToInfinity(pair))
    result = pipeline.run(pair.image_r, pair.image_s, pair.K, pair.K)
    assert not result.failed
    masked = result.mask_r > 0
    assert masked[block].mean() > 0.9
    assert np.all(result.depth_r[block] == 0.0)
    # elsewhere only pixels of little true parallax (the scene's far wall) may be unknown
    true_flow = np.asarray(induced_flow(jnp.asarray(pair.T_0to1), pair.K, pair.K, jnp.asarray(pair.depth_r))[0])
    true_parallax = np.linalg.norm(true_flow - at_infinity, axis=-1)
    assert np.all(result.depth_r[masked & ~block & (true_parallax >= 2.0)] > 0)
    assert np.mean(result.depth_r[masked & ~block] > 0) > 0.95


def test_the_stages_compiled_one_by_one_give_the_pose_of_the_one_post_flow_function(pair, noisy_flow):
    """The mask, round 0 and the refinement rounds, each compiled alone (as
    benchmarks/pipeline_speed.py times them), give refine_initial_pose's masks, poses and depths."""
    config = PipelineConfig(refinement=RefinementConfig(iterations=1))
    sparse = padded_sparse_matches(None)
    K = jnp.asarray(pair.K, jnp.float32)
    initial = host_initial_pose(noisy_flow, None, pair.K, pair.K, config).initial
    whole = refine_initial_pose_jit(noisy_flow, initial, K, K, sparse, config=config)
    evidence = solver_jit(weighted_evidence, static_argnames="config")(noisy_flow, initial, K, K, sparse,
                                                                      config=config)
    first = solver_jit(first_bundle_adjustment, static_argnames=("wba", "depth_start"))(
        initial.T, evidence.forward, evidence.backward, K, K, wba=config.wba, depth_start=config.wba_depth_start)
    split = solver_jit(refinement_rounds, static_argnames=("refinement", "wba"))(
        first, evidence.forward, evidence.backward, K, K, refinement=config.refinement, wba=config.wba)
    assert bool(whole.success)
    errors = pose_error(np.asarray(whole.T), pair.T_0to1, sign_ambiguous=False)
    assert errors.rotation < 0.2 and errors.translation < 1.0
    np.testing.assert_array_equal(evidence.mask_r, whole.mask_r)
    np.testing.assert_array_equal(evidence.mask_s, whole.mask_s)
    # The same float32 arithmetic in differently fused programs: the WBA's sums over its two
    # site blocks (dtvsfm_jax.wba.closed_form.SITE_BLOCKS) may be added in another order, which
    # moved the cost after a refinement round by 2.4e-5 and the depths, whose parallax is small,
    # by up to 1.5e-4 relative; the poses agree to 1e-5.
    np.testing.assert_allclose(split.history.T, whole.history.T, atol=1e-5)
    np.testing.assert_allclose(split.history.cost, whole.history.cost, rtol=1e-4)
    np.testing.assert_allclose(split.T, whole.T, atol=1e-5)
    np.testing.assert_allclose(split.depth_r, whole.depth_r, rtol=1e-3, atol=1e-6)
    np.testing.assert_allclose(split.depth_s, whole.depth_s, rtol=1e-3, atol=1e-6)


def test_refinement_downweights_confident_outliers():
    """Three refinement rounds against 30% confident outliers: lower mean pose error over five pairs.

    Round 0 is the first WBA of the same run (its pose is ``history[0]``). Single pairs move
    either way by a few hundredths of a degree; no pair may get worse by more than 0.1 deg.
    """
    round_0, refined = [], []
    for seed in range(3, 8):
        pair = render_pair(seed, SceneConfig(width=96, height=72))
        backend = NoisyGroundTruthFlow(pair, noise_px=0.2, outlier_fraction=0.3)
        result = TwoViewSfM(PipelineConfig(refinement=RefinementConfig(iterations=3, rbf_sigma=1.0),
                                           use_backward_flow=False), flow_backend=backend).run(
            pair.image_r, pair.image_s, pair.K, pair.K)
        assert len(result.history) == 4
        round_0.append(pose_error(result.history[0].T_0to1, pair.T_0to1, sign_ambiguous=False).pose)
        refined.append(pose_error(result.T_0to1, pair.T_0to1, sign_ambiguous=False).pose)
    round_0, refined = np.array(round_0), np.array(refined)
    assert refined.mean() < 0.95 * round_0.mean()
    assert np.all(refined <= round_0 + 0.1)


def test_no_confident_pixels_is_a_reported_failure(pair):
    class Blind:
        def __call__(self, image_r, image_s):
            zeros = np.zeros(image_r.shape[:2], np.float32)
            return FlowPrediction(np.zeros(image_r.shape[:2] + (2,)), np.zeros(image_r.shape[:2] + (2,)), zeros, zeros)

    result = TwoViewSfM(PipelineConfig(), flow_backend=Blind()).run(pair.image_r, pair.image_s, pair.K, pair.K)
    assert result.failed and "too few" in result.failure_reason
    np.testing.assert_array_equal(result.T_0to1, np.eye(4))
    assert result.to_json()["failed"] is True


def test_bad_inputs_raise_input_error(pair):
    pipeline = TwoViewSfM(PipelineConfig(), flow_backend=NoisyGroundTruthFlow(pair))
    with pytest.raises(InputError, match="focal"):
        pipeline.run(pair.image_r, pair.image_s, np.diag([0.0, 1.0, 1.0]), pair.K)
    with pytest.raises(InputError, match="same size"):
        pipeline.run(pair.image_r, pair.image_s[:-2], pair.K, pair.K)
    with pytest.raises(InputError, match="gamma"):
        MaskConfig(gamma=2.0)


def test_ransac_method_choice_reaches_the_estimator(pair, noisy_flow):
    """``ransac_method`` picks the host estimator: USAC_MAGSAC, and poselib where it is installed."""
    methods = ["usac_magsac"] + (["poselib"] if importlib.util.find_spec("poselib") else [])
    for method in methods:
        config = PipelineConfig(ransac=HostRansacConfig(EssentialEstimatorConfig(method=method)))
        host = host_initial_pose(noisy_flow, None, pair.K, pair.K, config)
        assert host.failure_reason is None and host.flags["ransac_method"] == method
        errors = pose_error(np.asarray(host.initial.T, np.float64), pair.T_0to1, sign_ambiguous=False)
        assert errors.rotation < 0.2 and errors.translation < 1.0
    with pytest.raises(InputError, match="unknown essential-matrix method"):
        EssentialEstimatorConfig(method="magic")
    with pytest.raises(InputError, match="ransac must be a HostRansacConfig or a RansacConfig"):
        PipelineConfig(ransac="jax")
    if importlib.util.find_spec("poselib") is None:
        config = PipelineConfig(ransac=HostRansacConfig(EssentialEstimatorConfig(method="poselib")))
        with pytest.raises(InputError, match="optional package poselib"):
            TwoViewSfM(config, flow_backend=NoisyGroundTruthFlow(pair)).run(pair.image_r, pair.image_s,
                                                                             pair.K, pair.K)


def test_wba_keeps_a_nearly_exact_initial_pose(pair):
    """USAC_MAGSAC's pose is 0.01 deg off on this pair. From depth ones (the paper's start) 10
    iterations end 20 deg off; from the triangulated start, and so with the default "both"
    (which keeps the lower final cost), they stay within 0.2 deg."""
    for start, bound in (("both", 0.2), ("triangulated", 0.2), ("ones", None)):
        config = PipelineConfig(ransac=HostRansacConfig(EssentialEstimatorConfig(method="usac_magsac")),
                                refinement=RefinementConfig(iterations=0), wba_depth_start=start)
        result = TwoViewSfM(config, flow_backend=NoisyGroundTruthFlow(pair)).run(pair.image_r, pair.image_s,
                                                                                  pair.K, pair.K)
        assert pose_error(result.T_ransac, pair.T_0to1, sign_ambiguous=False).rotation < 0.1
        assert not result.failed and np.all(np.isfinite(result.T_0to1))
        errors = pose_error(result.T_0to1, pair.T_0to1, sign_ambiguous=False)
        if bound is not None:
            assert errors.rotation < bound and errors.translation < 1.0
    with pytest.raises(InputError, match="wba_depth_start"):
        PipelineConfig(wba_depth_start="zeros")


def test_polish_brings_the_opencv_ransac_pose_to_the_msac_minimum(pair, noisy_flow):
    """OpenCV's RANSAC keeps a minimal-sample pose (0.3 to 0.9 deg off here, depending on the
    sample); the MSAC polish takes every seed's start to within 0.02 deg."""
    for seed in (0, 1, 2):
        poses = {}
        for iterations in (0, 30):
            config = PipelineConfig(ransac=HostRansacConfig(polish_iterations=iterations), seed=seed)
            initial = host_initial_pose(noisy_flow, None, pair.K, pair.K, config).initial
            poses[iterations] = pose_error(np.asarray(initial.T, np.float64), pair.T_0to1, sign_ambiguous=False)
        assert poses[0].rotation > 0.2
        assert poses[30].rotation < 0.02 and poses[30].translation < 0.1
    with pytest.raises(InputError, match="polish_iterations must be non-negative"):
        HostRansacConfig(polish_iterations=-1)


def test_refine_sites_on_the_pixel_grid_is_the_induced_flow_formula(pair):
    """On the grid, site refinement is the dense formula; an off-grid (sparse) outlier site loses its weight."""
    rng = np.random.default_rng(0)
    T, K = jnp.asarray(pair.T_0to1, jnp.float32), jnp.asarray(pair.K, jnp.float32)
    height, width = pair.valid_r.shape
    flow = pair.flow_r2s + rng.normal(0.0, 1.0, pair.flow_r2s.shape).astype(np.float32)
    weight = rng.uniform(0.2, 1.0, pair.valid_r.shape).astype(np.float32)
    grid = np.stack(np.meshgrid(np.arange(width), np.arange(height)), axis=-1).reshape(-1, 2).astype(np.float32)
    mixed, reweighted = refine_sites(T, K, K, jnp.asarray(grid), jnp.asarray(grid + flow.reshape(-1, 2)),
                                     jnp.asarray(weight.reshape(-1)), jnp.asarray(pair.depth_r.reshape(-1)),
                                     (height, width), 1.5, 0.5)
    flow_induced, valid = induced_flow(T, K, K, jnp.asarray(pair.depth_r))
    np.testing.assert_allclose(np.asarray(mixed).reshape(height, width, 2) - grid.reshape(height, width, 2),
                               mix_flow(jnp.asarray(flow), flow_induced, 0.5), atol=1e-4)
    np.testing.assert_allclose(np.asarray(reweighted).reshape(height, width),
                               rbf_reweight(jnp.asarray(weight), jnp.asarray(flow), flow_induced, valid, 1.5),
                               atol=1e-5)
    # Two off-grid sites at the same point's depth: the exact match keeps its weight, a 6 px outlier loses it.
    pixel = np.array([[40.3, 30.6]], np.float32)
    exact, _ = induced_targets(T, K, K, jnp.asarray(pixel), jnp.asarray([pair.depth_r[31, 40]]), (height, width))
    targets = jnp.concatenate([exact, exact + jnp.asarray([[6.0, 0.0]])])
    _, site_weights = refine_sites(T, K, K, jnp.asarray(np.repeat(pixel, 2, 0)), targets, jnp.ones(2),
                                   jnp.full(2, pair.depth_r[31, 40]), (height, width), 1.5, 0.5)
    np.testing.assert_allclose(site_weights, [1.0, np.exp(-36.0 / (2 * 1.5**2))], rtol=1e-4)


def test_jax_grid_sample_draws_from_the_same_cells_above_each_cells_quantile():
    """The JAX sampler keeps the host's cells and quantile rule: every drawn pixel is usable, at or
    above its cell's quantile, and every cell gives ``samples_per_cell`` distinct pixels."""
    height, width = 40, 60
    rng = np.random.default_rng(1)
    confidence = rng.uniform(0, 1, size=(height, width)).astype(np.float32)
    flow = np.zeros((height, width, 2), np.float32)
    sampling = SampleConfig(grid_cells=(4, 4), cell_quantile=0.5, samples_per_cell=20)
    points, _, weights = sample_grid_jax(jnp.asarray(flow), jnp.asarray(confidence), 0.1, sampling,
                                         jax.random.key(0))
    points, weights = np.asarray(points), np.asarray(weights)
    assert np.all(weights > 0) and len(points) == 16 * 20
    cells = cell_index(height, width, (4, 4))
    drawn_cells = cells[points[:, 1].astype(int), points[:, 0].astype(int)]
    for cell in range(16):
        usable = confidence[(cells == cell) & (confidence >= 0.1)]
        in_cell = drawn_cells == cell
        assert in_cell.sum() == 20 and len(np.unique(points[in_cell], axis=0)) == 20
        assert weights[in_cell].min() >= np.quantile(usable, 0.5)
    # The host sampler uses the same cells.
    host_points, _, _ = sample_grid_correspondences(flow, confidence, 0.1, sampling, np.random.default_rng(0))
    host_cells = cells[host_points[:, 1].astype(int), host_points[:, 0].astype(int)]
    np.testing.assert_array_equal(np.bincount(host_cells, minlength=16), np.bincount(drawn_cells, minlength=16))


def test_both_ransac_backends_share_the_post_flow_path(pair):
    """Both RANSAC backends end in the one post-flow path: each reaches the true pose through the
    same mask, WBA and refinement, and the result carries the same history and flags."""
    backend = NoisyGroundTruthFlow(pair)
    poses = {}
    for name, ransac in (("opencv", HostRansacConfig()), ("jax", JAX_RANSAC)):
        config = PipelineConfig(ransac=ransac, refinement=RefinementConfig(iterations=1))
        result = TwoViewSfM(config, flow_backend=backend).run(pair.image_r, pair.image_s, pair.K, pair.K)
        assert not result.failed and len(result.history) == 2
        poses[name] = pose_error(result.T_0to1, pair.T_0to1, sign_ambiguous=False)
        assert poses[name].rotation < 0.2 and poses[name].translation < 1.0
        assert result.flags["wba_status"] in ("converged", "max_iterations")


def test_replace_fields_rebuilds_every_level_and_checks_it():
    config = replace_fields(PipelineConfig(), {"mask.mode": "ransac", "refinement.iterations": 0, "seed": 3})
    assert (config.mask.mode, config.refinement.iterations, config.seed) == ("ransac", 0, 3)
    assert config.refinement.rbf_sigma == PipelineConfig().refinement.rbf_sigma
    with pytest.raises(InputError, match="gamma must lie"):
        replace_fields(PipelineConfig(), {"mask.gamma": -1.0})
    with pytest.raises(InputError, match="no field 'colour'"):
        replace_fields(PipelineConfig(), {"mask.colour": 1})


def test_the_configuration_imports_neither_opencv_nor_a_flow_backend():
    """Building a config probes nothing: no OpenCV, no flow backend, no network module is loaded."""
    code = ("import sys\nfrom dtvsfm_jax.pipeline import PipelineConfig\nfrom dtvsfm_jax.pipeline.config import JAX_RANSAC\n"
            "PipelineConfig(ransac=JAX_RANSAC)\n"
            "print(sorted(m for m in ('cv2', 'poselib', 'dtvsfm_jax.flow.base', 'dtvsfm_jax.depth.network')"
            " if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
