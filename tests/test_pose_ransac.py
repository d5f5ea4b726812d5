"""Tests of the JAX essential-matrix RANSAC and its geometry (pose.essential,
pose.polish, pose.ransac)."""

import dataclasses

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtvsfm_jax.data.synthetic_correspondences import CorrespondenceSceneConfig, make_correspondences
from dtvsfm_jax.pose.essential import (
    decompose_essential,
    essential_from_pose,
    normalise_pixels,
    sampson_error_px,
    select_pose_by_cheirality,
    triangulate_depths,
    weighted_eight_point,
)
from dtvsfm_jax.metrics.pose import pose_error
from dtvsfm_jax.pose.ransac import RansacConfig, estimate_essential_ransac, sample_minimal_sets
from dtvsfm_jax.pose.estimator_config import EssentialEstimatorConfig
from dtvsfm_jax.pose.host_estimator import estimate_and_polish, estimate_relative_pose_opencv
from dtvsfm_jax.pose.polish import (POLISH_PROBLEM, POLISH_SOLVER, RotationAndDirection, polish_relative_pose,
                                    refine_pose_sampson)
from manifold_checks import check_manifold
from solvers import ProblemData, Variables, solve, tangent_gradient

#: A budget that keeps the tests quick and still finds 50%-outlier models.
CONFIG = RansacConfig(num_hypotheses=1024)
#: Every scene has this many correspondences and every call passes weights, so that the
#: estimator compiles once for the whole file (and once more under vmap).
NUM_POINTS = 200


def _estimate(scene, key=0, weights=None, points_r=None, points_s=None):
    weights = np.ones(NUM_POINTS) if weights is None else weights
    return estimate_essential_ransac(scene.points_r if points_r is None else points_r,
                                     scene.points_s if points_s is None else points_s,
                                     scene.K_r, scene.K_s, jax.random.key(key), weights, CONFIG)


def _scene(seed, **options):
    return make_correspondences(seed, CorrespondenceSceneConfig(num_points=NUM_POINTS, **options))


@pytest.fixture(scope="module")
def scene():
    return _scene(3, outlier_ratio=0.5)


def test_finds_true_pose_with_half_outliers(scene):
    result = _estimate(scene)
    error = pose_error(np.asarray(result.T_0to1), scene.T_0to1, sign_ambiguous=False)
    assert bool(result.success)
    assert float(error.rotation) < 0.5
    assert float(error.translation) < 2.0
    T = np.asarray(result.T_0to1)
    np.testing.assert_allclose(np.linalg.norm(T[:3, 3]), 1.0, rtol=1e-5)
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    mask = np.asarray(result.inlier_mask)
    assert mask[scene.is_inlier].mean() > 0.85          # recall (noise 0.5 px, threshold 1 px)
    assert mask[~scene.is_inlier].mean() < 0.05         # uniform outliers rarely fit
    assert int(result.num_inliers) == mask.sum()


def test_deterministic_for_a_fixed_key(scene):
    first, second = _estimate(scene, key=7), _estimate(scene, key=7)
    np.testing.assert_array_equal(np.asarray(first.T_0to1), np.asarray(second.T_0to1))
    np.testing.assert_array_equal(np.asarray(first.inlier_mask), np.asarray(second.inlier_mask))
    sample = jax.jit(sample_minimal_sets, static_argnums=2)
    sets_a = sample(jax.random.key(7), jnp.ones(NUM_POINTS, bool), 64)
    sets_b = sample(jax.random.key(8), jnp.ones(NUM_POINTS, bool), 64)
    assert not np.array_equal(np.asarray(sets_a), np.asarray(sets_b))


def test_vmap_over_a_batch_equals_a_loop():
    scenes = [_scene(seed) for seed in (10, 11, 12)]
    stack = lambda name: jnp.asarray(np.stack([getattr(s, name) for s in scenes]), jnp.float32)
    keys = jax.random.split(jax.random.key(1), 3)
    weights = jnp.ones((3, NUM_POINTS))
    batched = jax.vmap(estimate_essential_ransac, in_axes=(0, 0, 0, 0, 0, 0, None))(
        stack("points_r"), stack("points_s"), stack("K_r"), stack("K_s"), keys, weights, CONFIG)
    for i, s in enumerate(scenes):
        single = estimate_essential_ransac(s.points_r, s.points_s, s.K_r, s.K_s, keys[i], weights[i], CONFIG)
        np.testing.assert_allclose(np.asarray(batched.T_0to1[i]), np.asarray(single.T_0to1), atol=1e-4)
        np.testing.assert_array_equal(np.asarray(batched.inlier_mask[i]), np.asarray(single.inlier_mask))
        assert bool(batched.success[i]) and bool(single.success)
        assert float(pose_error(np.asarray(single.T_0to1), s.T_0to1).rotation) < 0.5


def test_invalid_entries_are_ignored():
    """A fixed-size array whose invalid slots hold NaN, inf or garbage with weight 0 gives
    exactly the result of the same array with other garbage in those slots."""
    scene = _scene(13, outlier_ratio=0.3)
    n = len(scene.points_r)
    rng = np.random.default_rng(0)
    invalid = rng.random(n) < 0.3
    weights = np.where(invalid, 0.0, 1.0)
    points_s_a = scene.points_s.copy()
    points_s_a[invalid] = rng.uniform(0, 600, (invalid.sum(), 2))
    points_s_a[np.flatnonzero(invalid)[:5]] = np.nan
    points_r_b = scene.points_r.copy()
    points_r_b[np.flatnonzero(invalid)[:5]] = np.inf
    points_s_b = scene.points_s.copy()
    points_s_b[invalid] = -1e6

    weights_b = weights.copy()
    weights_b[np.flatnonzero(~invalid)[:3]] = np.nan         # NaN weight: also invalid
    weights_a = weights.copy()
    weights_a[np.flatnonzero(~invalid)[:3]] = 0.0
    a = _estimate(scene, key=2, weights=weights_a, points_s=points_s_a)
    b = _estimate(scene, key=2, weights=weights_b, points_r=points_r_b, points_s=points_s_b)
    np.testing.assert_array_equal(np.asarray(a.T_0to1), np.asarray(b.T_0to1))
    np.testing.assert_array_equal(np.asarray(a.inlier_mask), np.asarray(b.inlier_mask))
    assert not np.asarray(a.inlier_mask)[invalid].any()
    assert int(a.num_valid) == n - invalid.sum() - 3
    assert all(np.all(np.isfinite(np.asarray(leaf))) for leaf in jax.tree_util.tree_leaves(b))
    assert float(pose_error(np.asarray(a.T_0to1), scene.T_0to1).rotation) < 0.5


def test_too_few_points_gives_the_failure_flag(scene):
    weights = np.zeros(len(scene.points_r))
    weights[np.flatnonzero(scene.is_inlier)[:6]] = 1.0
    result = _estimate(scene, weights=weights)
    assert not bool(result.success) and not bool(result.enough_points)
    assert int(result.num_valid) == 6
    assert all(np.all(np.isfinite(np.asarray(leaf))) for leaf in jax.tree_util.tree_leaves(result))


def test_float32_stays_float32(scene):
    result = _estimate(scene)
    assert result.T_0to1.dtype == jnp.float32 and result.E.dtype == jnp.float32


def test_minimal_sets_are_distinct_valid_and_uniform():
    valid = np.ones(40, bool)
    valid[::3] = False
    sets = np.asarray(jax.jit(sample_minimal_sets, static_argnums=2)(jax.random.key(0), jnp.asarray(valid), 4000))
    assert sets.shape == (4000, 8)
    assert all(len(set(row)) == 8 for row in sets)
    assert valid[sets].all()
    counts = np.bincount(sets.ravel(), minlength=40)[valid]
    expected = 4000 * 8 / valid.sum()
    assert np.all(np.abs(counts - expected) < 5 * np.sqrt(expected))


def _pose(seed):
    return make_correspondences(seed, CorrespondenceSceneConfig(num_points=60, outlier_ratio=0.0, noise_px=0.0))


def test_eight_point_is_exact_on_noise_free_points(x64):
    scene = _pose(4)
    x_r = normalise_pixels(jnp.asarray(scene.K_r), jnp.asarray(scene.points_r))
    x_s = normalise_pixels(jnp.asarray(scene.K_s), jnp.asarray(scene.points_s))
    E_true = np.asarray(essential_from_pose(jnp.asarray(scene.T_0to1[:3, :3]), jnp.asarray(scene.T_0to1[:3, 3])))
    for count in (8, 60):
        E = np.asarray(jax.jit(weighted_eight_point)(x_r[:count], x_s[:count], jnp.ones(count)))
        E = E * np.sign(np.sum(E * E_true))
        np.testing.assert_allclose(E, E_true, atol=1e-8)
        np.testing.assert_allclose(np.linalg.svd(E, compute_uv=False), [1, 1, 0], atol=1e-8)


def test_sampson_error_matches_the_pixel_fundamental_matrix_formula(x64):
    scene = make_correspondences(5, CorrespondenceSceneConfig(num_points=50, outlier_ratio=0.2, focal_px_source=420.0))
    R, t = scene.T_0to1[:3, :3], scene.T_0to1[:3, 3]
    E = np.asarray(essential_from_pose(jnp.asarray(R), jnp.asarray(t)))
    F = np.linalg.inv(scene.K_s).T @ E @ np.linalg.inv(scene.K_r)
    p_r = np.c_[scene.points_r, np.ones(50)]
    p_s = np.c_[scene.points_s, np.ones(50)]
    Fp_r, Ftp_s = p_r @ F.T, p_s @ F
    expected = np.sum(p_s * Fp_r, axis=1) ** 2 / (Fp_r[:, 0] ** 2 + Fp_r[:, 1] ** 2 + Ftp_s[:, 0] ** 2 + Ftp_s[:, 1] ** 2)
    x_r = normalise_pixels(jnp.asarray(scene.K_r), jnp.asarray(scene.points_r))
    x_s = normalise_pixels(jnp.asarray(scene.K_s), jnp.asarray(scene.points_s))
    actual = np.asarray(sampson_error_px(jnp.asarray(E), x_r, x_s, jnp.asarray(scene.K_r), jnp.asarray(scene.K_s)))
    np.testing.assert_allclose(actual, expected, rtol=1e-9)
    assert np.sqrt(actual[scene.is_inlier]).max() < 3.0 and np.median(np.sqrt(actual[~scene.is_inlier])) > 10.0


def test_decomposition_and_cheirality_pick_the_true_pose(x64):
    scene = _pose(6)
    R, t = scene.T_0to1[:3, :3], scene.T_0to1[:3, 3]
    E = essential_from_pose(jnp.asarray(R), jnp.asarray(t)) * -3.0      # scale and sign do not matter
    rotations, translations = decompose_essential(E)
    matches = [np.allclose(rotations[k], R, atol=1e-9) and np.allclose(translations[k], t, atol=1e-9) for k in range(4)]
    assert sum(matches) == 1
    for k in range(4):
        np.testing.assert_allclose(np.linalg.det(rotations[k]), 1.0, atol=1e-12)
    x_r = normalise_pixels(jnp.asarray(scene.K_r), jnp.asarray(scene.points_r))
    x_s = normalise_pixels(jnp.asarray(scene.K_s), jnp.asarray(scene.points_s))
    R_best, t_best, in_front = jax.jit(select_pose_by_cheirality)(E, x_r, x_s, jnp.ones(60))
    np.testing.assert_allclose(R_best, R, atol=1e-9)
    np.testing.assert_allclose(t_best, t, atol=1e-9)
    z_r, _ = triangulate_depths(jnp.asarray(R), jnp.asarray(t), x_r, x_s)
    X_r = np.asarray(x_r) * np.asarray(z_r)[:, None]
    reprojected = X_r @ np.asarray(scene.K_r).T
    np.testing.assert_allclose(reprojected[:, :2] / reprojected[:, 2:], scene.points_r, atol=1e-6)
    assert np.asarray(in_front).all()


def test_pose_refinement_converges_from_a_perturbed_pose(x64):
    scene = make_correspondences(8, CorrespondenceSceneConfig(num_points=100, outlier_ratio=0.0, noise_px=0.0))
    R, t = jnp.asarray(scene.T_0to1[:3, :3]), jnp.asarray(scene.T_0to1[:3, 3])
    R0, t0 = RotationAndDirection(R, t).retract(jnp.asarray([0.01, -0.01, 0.002, -0.003, 0.002]))
    x_r = normalise_pixels(jnp.asarray(scene.K_r), jnp.asarray(scene.points_r))
    x_s = normalise_pixels(jnp.asarray(scene.K_s), jnp.asarray(scene.points_s))
    K_r, K_s = jnp.asarray(scene.K_r), jnp.asarray(scene.K_s)
    weights = jnp.ones(100)
    refine = jax.jit(refine_pose_sampson, static_argnames="iterations")
    R1, t1, cost = refine(R0, t0, x_r, x_s, K_r, K_s, weights, 5.0, iterations=20)
    T1 = np.eye(4)
    T1[:3, :3], T1[:3, 3] = R1, t1
    error = pose_error(T1, scene.T_0to1, sign_ambiguous=False)
    assert float(error.rotation) < 1e-5 and float(error.translation) < 1e-5
    cost_start = jnp.sum(jnp.minimum(sampson_error_px(essential_from_pose(R0, t0), x_r, x_s, K_r, K_s), 25.0))
    assert float(cost_start) > 1.0
    assert float(cost) < 1e-12
    assert float(jnp.max(sampson_error_px(essential_from_pose(R1, t1), x_r, x_s, K_r, K_s))) < 1e-12


def test_host_polish_reaches_the_pose_through_padding_and_outliers():
    """``polish_relative_pose`` pads the host correspondences to a size bucket with weight 0;
    the padding must not pull the pose, and outliers beyond the threshold must not either."""
    scene = make_correspondences(5, CorrespondenceSceneConfig(num_points=300, outlier_ratio=0.2, noise_px=0.0))
    R, t = jnp.asarray(scene.T_0to1[:3, :3]), jnp.asarray(scene.T_0to1[:3, 3])
    R0, t0 = RotationAndDirection(R, t).retract(jnp.asarray([0.01, -0.01, 0.002, -0.003, 0.002]))
    T0 = np.eye(4)
    T0[:3, :3], T0[:3, 3] = R0, t0
    unchanged, _, start_cost = polish_relative_pose(T0, scene.points_r, scene.points_s, scene.K_r, scene.K_s, 1.0, 0)
    np.testing.assert_array_equal(unchanged, T0)
    T1, inliers, cost = polish_relative_pose(T0, scene.points_r, scene.points_s, scene.K_r, scene.K_s, 1.0, 30)
    error = pose_error(T1, scene.T_0to1, sign_ambiguous=False)
    assert float(error.rotation) < 1e-3 and float(error.translation) < 1e-2
    assert inliers.shape == (300,)
    np.testing.assert_array_equal(inliers[scene.is_inlier], True)
    assert inliers[~scene.is_inlier].mean() < 0.1
    # the MSAC cost: each outlier at most tau^2 = 1, the noise-free inliers nearly 0
    assert cost < start_cost and cost <= (~inliers).sum() + 1e-3



def test_estimate_and_polish_is_the_host_estimate_then_the_polish():
    """``estimate_and_polish``: OpenCV's estimate, polished, with its MSAC cost; the estimator's own inliers
    where nothing is polished; infinite cost and the estimator's verdict where it fails."""
    scene = make_correspondences(6, CorrespondenceSceneConfig(num_points=300, outlier_ratio=0.2, noise_px=0.3))
    config = EssentialEstimatorConfig(method="usac_magsac")
    cv2.setRNGSeed(0)
    polished = estimate_and_polish(scene.points_r, scene.points_s, scene.K_r, scene.K_s, config, 30)
    cv2.setRNGSeed(0)
    estimate = estimate_relative_pose_opencv(scene.points_r, scene.points_s, scene.K_r, scene.K_s, config=config)
    T, inliers, cost = polish_relative_pose(estimate.T_0to1, scene.points_r, scene.points_s, scene.K_r, scene.K_s,
                                            config.threshold_px, 30)
    assert polished.estimate.success and polished.cost == pytest.approx(cost)
    np.testing.assert_allclose(polished.T, T)
    np.testing.assert_array_equal(polished.inliers, inliers)
    error = pose_error(polished.T, scene.T_0to1, sign_ambiguous=False)
    assert float(error.rotation) < 0.2
    cv2.setRNGSeed(0)
    unpolished = estimate_and_polish(scene.points_r, scene.points_s, scene.K_r, scene.K_s, config, 0)
    np.testing.assert_array_equal(unpolished.T, unpolished.estimate.T_0to1)
    np.testing.assert_array_equal(unpolished.inliers, unpolished.estimate.inlier_mask)
    assert unpolished.cost >= polished.cost
    few = estimate_and_polish(scene.points_r[:3], scene.points_s[:3], scene.K_r, scene.K_s, config, 30)
    assert not few.estimate.success and few.cost == float("inf") and few.estimate.message

def _polish_data(scene, threshold_px, dtype):
    """The scene's correspondences as the polish's :class:`solvers.ProblemData` (unit weights)."""
    K_r, K_s = jnp.asarray(scene.K_r, dtype), jnp.asarray(scene.K_s, dtype)
    x_r = normalise_pixels(K_r, jnp.asarray(scene.points_r, dtype))
    x_s = normalise_pixels(K_s, jnp.asarray(scene.points_s, dtype))
    weights = jnp.ones(len(scene.points_r), dtype)
    return ProblemData(sites=((x_r, x_s),), weights=(weights,), shared=((K_r, K_s, jnp.asarray(threshold_px, dtype)),))


def _msac_cost(R, t, data):
    (x_r, x_s), (weights,), ((K_r, K_s, threshold),) = data.sites[0], data.weights, data.shared
    return float(jnp.sum(weights * jnp.minimum(sampson_error_px(essential_from_pose(R, t), x_r, x_s, K_r, K_s),
                                               threshold**2)))


@pytest.mark.parametrize("t", [None, (0.0, 0.0, 1.0), (1.0, 1.0, 1.0)])
def test_rotation_and_direction_is_a_manifold(x64, t):
    """SO(3) x S^2 of the polish: the interface properties, with the polish's own residual
    (unclipped: a threshold above every distance), also where ``t`` is axis-aligned or has
    equal components (the tangent basis' axis choice ties)."""
    scene = _pose(4)
    R = jnp.asarray(scene.T_0to1[:3, :3])
    t = jnp.asarray(scene.T_0to1[:3, 3] if t is None else np.asarray(t) / np.linalg.norm(t))
    data = _polish_data(scene, 1e6, jnp.float64)
    residual_fn = POLISH_PROBLEM.global_residual_fns[0]

    def residual(pose):
        return jax.vmap(residual_fn, in_axes=(None, 0, None))(pose, data.sites[0], data.shared[0])

    def on_manifold(pose):
        return jnp.concatenate([(pose.R.T @ pose.R - jnp.eye(3)).ravel(), (jnp.linalg.det(pose.R) - 1.0)[None],
                                (pose.t @ pose.t - 1.0)[None]])

    point = RotationAndDirection(R, t)
    assert point.tangent_dim == 5
    check_manifold(point, residual, on_manifold)


def test_polish_never_raises_the_msac_cost_and_reaches_the_true_pose(x64):
    """Noise 0.5 px, 20% outliers, a start 0.5 deg off: every iteration keeps or lowers the
    MSAC cost, the result is a stationary point of the clipped least squares, costs no
    more than the true pose, and is close to it."""
    scene = make_correspondences(12, CorrespondenceSceneConfig(num_points=300, outlier_ratio=0.2, noise_px=0.5))
    R, t = jnp.asarray(scene.T_0to1[:3, :3]), jnp.asarray(scene.T_0to1[:3, 3])
    R0, t0 = RotationAndDirection(R, t).retract(jnp.asarray([0.02, -0.02, 0.004, -0.006, 0.004]))
    data = _polish_data(scene, 1.0, jnp.float64)
    (x_r, x_s), (weights,), ((K_r, K_s, _),) = data.sites[0], data.weights, data.shared
    R1, t1, cost = jax.jit(refine_pose_sampson, static_argnames="iterations")(R0, t0, x_r, x_s, K_r, K_s, weights, 1.0,
                                                                              iterations=30)
    np.testing.assert_allclose(float(cost), _msac_cost(R1, t1, data), rtol=1e-12)
    assert _msac_cost(R1, t1, data) <= _msac_cost(R, t, data) < 0.8 * _msac_cost(R0, t0, data)
    T1 = np.eye(4)
    T1[:3, :3], T1[:3, 3] = R1, t1
    error = pose_error(T1, scene.T_0to1, sign_ambiguous=False)
    assert float(error.rotation) < 0.05 and float(error.translation) < 0.3

    solver = dataclasses.replace(POLISH_SOLVER, max_iterations=30)
    solution = jax.jit(lambda x, d: solve(POLISH_PROBLEM, x, d, solver))(Variables(RotationAndDirection(R0, t0), ()),
                                                                         data)
    history = 2.0 * np.asarray(solution.cost_history)
    assert np.all(np.diff(history) <= 0.0) and history[-1] < history[0]
    np.testing.assert_allclose(history[-1], float(cost), rtol=1e-12)
    g_p, _ = tangent_gradient(POLISH_PROBLEM, solution.x, data)
    assert float(jnp.max(jnp.abs(g_p))) < 1e-6 * float(jnp.max(jnp.abs(tangent_gradient(
        POLISH_PROBLEM, Variables(RotationAndDirection(R0, t0), ()), data)[0])))
