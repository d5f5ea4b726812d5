"""The plane-and-parallax hypotheses (dtvsfm_jax.pose.plane_parallax) and the JAX RANSAC on a scene dominated by a plane."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtvsfm_jax.errors import InputError
from dtvsfm_jax.pose.essential import essential_from_pose, normalise_pixels
from dtvsfm_jax.metrics.pose import pose_error
from dtvsfm_jax.pipeline import PipelineConfig
from dtvsfm_jax.pipeline.config import JAX_RANSAC, replace_fields
from dtvsfm_jax.pose.plane_parallax import (epipole_from_parallax, essential_from_plane, four_point_homography,
                                       refine_homography)
from dtvsfm_jax.pose.ransac import RansacConfig, estimate_essential_ransac
from solvers.lie import so3_exp

K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
#: The plane n^T X = d of the scene (n not unit: H = R + t n^T / d holds for any scale).
PLANE_NORMAL, PLANE_DISTANCE = np.array([0.1, -0.2, 1.0]), 5.0


def planar_scene(seed, count=2000, off_plane=0.03, noise_px=0.3, outliers=0.05):
    """Pixels of a plane seen from two views, ``off_plane`` of the points moved off it
    (depth times 0.5 to 2), ``noise_px`` Gaussian noise, ``outliers`` with 30 px errors."""
    rng = np.random.default_rng(seed)
    R = np.asarray(so3_exp(jnp.asarray(rng.normal(0.0, 0.1, 3))), np.float64)
    t = rng.normal(0.0, 1.0, 3)
    t[2] = 0.3 * abs(t[2])
    t *= 0.5 / np.linalg.norm(t)
    pixels_r = np.c_[rng.uniform(0, 640, count), rng.uniform(0, 480, count)]
    rays = np.c_[pixels_r, np.ones(count)] @ np.linalg.inv(K).T
    depth = PLANE_DISTANCE / (rays @ PLANE_NORMAL)
    moved = rng.uniform(size=count) < off_plane
    depth = np.where(moved, depth * rng.uniform(0.5, 2.0, count), depth)
    points_s = (rays * depth[:, None]) @ R.T + t
    pixels_s = points_s[:, :2] / points_s[:, 2:3] * K[0, 0] + K[:2, 2] + rng.normal(0.0, noise_px, (count, 2))
    wrong = rng.uniform(size=count) < outliers
    pixels_s = np.where(wrong[:, None], pixels_s + rng.uniform(-30, 30, (count, 2)), pixels_s)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return pixels_r, pixels_s, T, ~moved & ~wrong


def _angle_deg(a, b):
    cosine = abs(float(np.dot(a, b))) / (np.linalg.norm(a) * np.linalg.norm(b))
    return np.degrees(np.arccos(min(1.0, cosine)))


def test_plane_homography_epipole_and_essential_are_exact_without_noise(x64):
    pixels_r, pixels_s, T, on_plane = planar_scene(0, noise_px=0.0, outliers=0.0)
    x_r, x_s = normalise_pixels(jnp.asarray(K), jnp.asarray(pixels_r)), normalise_pixels(jnp.asarray(K),
                                                                                        jnp.asarray(pixels_s))
    R, t = T[:3, :3], T[:3, 3]
    H = np.asarray(four_point_homography(x_r[np.flatnonzero(on_plane)[:4]], x_s[np.flatnonzero(on_plane)[:4]]))
    H_true = R + np.outer(t, PLANE_NORMAL) / PLANE_DISTANCE
    np.testing.assert_allclose(H / H[2, 2], H_true / H_true[2, 2], atol=1e-9)
    e = epipole_from_parallax(jnp.asarray(H), x_r, x_s, jnp.ones(len(x_r)), 3.0 / K[0, 0], jax.random.key(0))
    assert _angle_deg(np.asarray(e), t) < 1e-4
    E, E_true = np.asarray(essential_from_plane(jnp.asarray(H), e)), np.asarray(essential_from_pose(R, t))
    E_true = E_true * np.sqrt(2.0) / np.linalg.norm(E_true)
    assert min(np.abs(E - E_true).max(), np.abs(E + E_true).max()) < 1e-6


def test_refined_homography_finds_the_epipole_among_outliers():
    """A noisy minimal-set H, refined on its inliers, then the epipole: within 3 deg of t although
    the wrong correspondences (5%) outnumber the points off the plane (3%)."""
    pixels_r, pixels_s, T, on_plane = planar_scene(0)
    x_r = normalise_pixels(jnp.asarray(K, jnp.float32), jnp.asarray(pixels_r, jnp.float32))
    x_s = normalise_pixels(jnp.asarray(K, jnp.float32), jnp.asarray(pixels_s, jnp.float32))
    weights = jnp.ones(len(x_r))
    four = np.flatnonzero(on_plane)[:4]
    H = four_point_homography(x_r[four], x_s[four])
    unrefined = epipole_from_parallax(H, x_r, x_s, weights, 3.0 / K[0, 0], jax.random.key(0))
    refined_H = refine_homography(H, x_r, x_s, weights, 2.0 / K[0, 0])
    e = epipole_from_parallax(refined_H, x_r, x_s, weights, 3.0 / K[0, 0], jax.random.key(0))
    assert _angle_deg(np.asarray(e), T[:3, 3]) < 3.0
    assert _angle_deg(np.asarray(unrefined), T[:3, 3]) > 30.0  # why the refinement is there


def test_ransac_with_plane_hypotheses_recovers_a_pose_the_eight_point_solver_misses():
    """Seed 1: the 8-point hypotheses alone end 80 deg off in translation; with the plane's, within 0.2 deg."""
    pixels_r, pixels_s, T, _ = planar_scene(1)
    arguments = (jnp.asarray(pixels_r, jnp.float32), jnp.asarray(pixels_s, jnp.float32),
                 jnp.asarray(K, jnp.float32), jnp.asarray(K, jnp.float32), jax.random.key(1))
    errors = {}
    for planes in (0, 128):
        result = estimate_essential_ransac(*arguments, config=RansacConfig(num_hypotheses=1024,
                                                                           num_plane_hypotheses=planes))
        assert bool(result.success)
        errors[planes] = pose_error(np.asarray(result.T_0to1, np.float64), T)
    assert errors[0].translation > 20.0, errors
    assert errors[128].rotation < 0.2 and errors[128].translation < 0.2, errors


def test_pipeline_config_sets_the_plane_hypotheses_of_the_jax_ransac():
    assert JAX_RANSAC.num_plane_hypotheses == 0
    config = replace_fields(PipelineConfig(ransac=JAX_RANSAC), {"ransac.num_plane_hypotheses": 128})
    assert config.ransac.num_plane_hypotheses == 128 and config.ransac.num_hypotheses == JAX_RANSAC.num_hypotheses
    with pytest.raises(InputError, match="num_plane_hypotheses"):
        RansacConfig(num_plane_hypotheses=-1)
