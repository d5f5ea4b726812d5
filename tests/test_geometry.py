"""Pinhole camera geometry (dtvsfm_jax.geometry), checked against direct numpy formulas."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dtvsfm_jax import geometry
from solvers import lie

K = np.array([[50.0, 0.0, 31.5], [0.0, 52.0, 23.5], [0.0, 0.0, 1.0]])


def _smooth_depth(height, width, rng):
    ys, xs = np.mgrid[0:height, 0:width]
    return 2.0 + 0.5 * np.sin(xs / 7.0 + rng.uniform()) + 0.3 * np.cos(ys / 5.0)


def test_pixel_grid_follows_opencv_centres():
    grid = geometry.pixel_grid(3, 4)
    assert grid[2, 1].tolist() == [1.0, 2.0]  # pixel (i=2, j=1) has (x, y) = (1, 2)


def test_backproject_then_project_is_identity(x64):
    rng = np.random.default_rng(0)
    pixels = rng.uniform(0, 60, size=(100, 2))
    depth = rng.uniform(0.5, 10.0, size=100)
    points = geometry.backproject(jnp.asarray(K), jnp.asarray(pixels), jnp.asarray(depth))
    np.testing.assert_allclose(points[:, 2], depth, rtol=1e-12)
    back, in_front = geometry.project(jnp.asarray(K), points)
    np.testing.assert_allclose(back, pixels, atol=1e-10)
    assert bool(jnp.all(in_front))


def test_induced_flow_equals_direct_projection(x64):
    rng = np.random.default_rng(1)
    height, width = 48, 64
    depth = _smooth_depth(height, width, rng)
    T = np.asarray(lie.se3_exp(jnp.asarray([0.2, -0.05, 0.1, 0.02, -0.05, 0.03])))
    K_s = K * np.array([[1.1], [1.05], [1.0]])
    flow, valid = geometry.induced_flow(jnp.asarray(T), jnp.asarray(K), jnp.asarray(K_s), jnp.asarray(depth))
    # Direct formula, Eq. 2: p_s ~ K_s (R Z K_r^{-1} [p; 1] + t).
    ys, xs = np.mgrid[0:height, 0:width]
    homogeneous = np.stack([xs, ys, np.ones_like(xs)], axis=-1).reshape(-1, 3).astype(float)
    X_r = (np.linalg.inv(K) @ homogeneous.T).T * depth.reshape(-1, 1)
    X_s = X_r @ T[:3, :3].T + T[:3, 3]
    p_s = (K_s @ X_s.T).T
    p_s = p_s[:, :2] / p_s[:, 2:]
    expected = (p_s - homogeneous[:, :2]).reshape(height, width, 2)
    np.testing.assert_allclose(flow, expected, atol=1e-9)
    inside = (p_s[:, 0] >= -0.5) & (p_s[:, 0] < width - 0.5) & (p_s[:, 1] >= -0.5) & (p_s[:, 1] < height - 0.5)
    np.testing.assert_array_equal(valid, inside.reshape(height, width))


def test_triangulate_depth_inverts_the_induced_flow(x64):
    """Exact induced correspondences give back the depth; noisy ones nearly; a pair that
    disagrees with T (a negative depth) and one without parallax give the fallback."""
    rng = np.random.default_rng(2)
    height, width = 48, 64
    depth = _smooth_depth(height, width, rng)
    T = jnp.asarray(lie.se3_exp(jnp.asarray([0.2, -0.05, 0.1, 0.02, -0.05, 0.03])))
    K_s = jnp.asarray(K * np.array([[1.1], [1.05], [1.0]]))
    flow, _ = geometry.induced_flow(T, jnp.asarray(K), K_s, jnp.asarray(depth))
    grid = geometry.pixel_grid(height, width, jnp.float64)
    np.testing.assert_allclose(geometry.triangulate_depth(T, jnp.asarray(K), K_s, grid, grid + flow), depth,
                               rtol=1e-9)
    noisy = grid + flow + rng.normal(0.0, 0.05, flow.shape)
    relative = np.abs(geometry.triangulate_depth(T, jnp.asarray(K), K_s, grid, noisy) - depth) / depth
    assert np.median(relative) < 0.02
    backwards = grid[:2, 0] - 5.0 * flow[:2, 0]  # against the direction of motion: negative depth
    identity = jnp.eye(4, dtype=jnp.float64)
    np.testing.assert_array_equal(geometry.triangulate_depth(T, jnp.asarray(K), K_s, grid[:2, 0], backwards,
                                                             fallback=7.0), [7.0, 7.0])
    np.testing.assert_array_equal(geometry.triangulate_depth(identity, jnp.asarray(K), jnp.asarray(K), grid[0],
                                                             grid[0], fallback=7.0), np.full(width, 7.0))


def test_induced_flow_marks_points_behind_the_camera():
    depth = jnp.ones((8, 10))
    T = jnp.eye(4).at[2, 3].set(-2.0)  # moves every point behind the source camera
    flow, valid = geometry.induced_flow(T, jnp.asarray(K), jnp.asarray(K), depth)
    assert not bool(jnp.any(valid))
    assert bool(jnp.all(jnp.isfinite(flow)))
    grad = jax.grad(lambda d: jnp.sum(geometry.induced_flow(T, jnp.asarray(K), jnp.asarray(K), d)[0]))(depth)
    assert bool(jnp.all(jnp.isfinite(grad)))
    _, valid_zero_depth = geometry.induced_flow(jnp.eye(4), jnp.asarray(K), jnp.asarray(K), jnp.zeros((8, 10)))
    assert not bool(jnp.any(valid_zero_depth))


def test_identity_pose_gives_zero_flow():
    flow, valid = geometry.induced_flow(jnp.eye(4), jnp.asarray(K), jnp.asarray(K), jnp.full((6, 7), 3.0))
    np.testing.assert_allclose(flow, 0.0, atol=1e-5)
    assert bool(jnp.all(valid))


def test_scale_intrinsics_scales_rows():
    scaled = geometry.scale_intrinsics(K, (64, 48), (32, 12))
    np.testing.assert_allclose(scaled[0], K[0] * 0.5)
    np.testing.assert_allclose(scaled[1], K[1] * 0.25)
    np.testing.assert_allclose(scaled[2], K[2])


def test_warp_with_integer_flow_shifts_the_image():
    rng = np.random.default_rng(2)
    image = jnp.asarray(rng.uniform(size=(12, 16, 3)), dtype=jnp.float32)
    flow = jnp.zeros((12, 16, 2)).at[..., 0].set(2.0).at[..., 1].set(-1.0)
    warped, inside = geometry.warp_image(image, flow)
    np.testing.assert_allclose(warped[1:, :-2], image[:-1, 2:], atol=1e-6)
    assert not bool(inside[0, 0]) and not bool(inside[5, 15]) and bool(inside[5, 5])


def test_bilinear_sample_interpolates_linearly():
    image = jnp.arange(20.0).reshape(4, 5)  # value = 5 y + x
    values, inside = geometry.bilinear_sample(image, jnp.asarray([[1.25, 2.5], [4.0, 3.0]]))
    np.testing.assert_allclose(values, [5 * 2.5 + 1.25, 5 * 3 + 4.0], atol=1e-6)
    assert bool(jnp.all(inside))


@pytest.mark.parametrize("dtype", [jnp.float32])
def test_float32_stays_float32(dtype):
    depth = jnp.ones((4, 5), dtype=dtype)
    flow, _ = geometry.induced_flow(jnp.eye(4, dtype=dtype), jnp.asarray(K, dtype=dtype), jnp.asarray(K, dtype=dtype), depth)
    assert flow.dtype == dtype
