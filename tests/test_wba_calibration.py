"""The WBA with unknown focal lengths: recovery from a start 30% off, two focals, gradients, the prior's flag."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from test_wba import gradient_loss, scene
from dtvsfm_jax.geometry import pixel_grid, triangulate_depth
from dtvsfm_jax.pose.host_estimator import estimate_relative_pose_opencv
from dtvsfm_jax.wba import WBA_SOLVER, WBAConfig, solve_wba_dense
from solvers import LoopMode, Status, Unrolled
from solvers.lie import se3_exp, se3_inverse, so3_log

SIZE = dict(height=48, width=64)
ROTATION = (0.06, -0.12, 0.04)  # about 8 degrees
SOLVER = dataclasses.replace(WBA_SOLVER, max_iterations=60, mode=LoopMode.TOLERANCE, rtol=1e-14)


def with_focal_times(K, factor):
    return K.at[0, 0].multiply(factor).at[1, 1].multiply(factor)


@functools.partial(jax.jit, static_argnames="config")
def solve_from(T_init, flow_r, flow_s, weight_r, weight_s, K_r, K_s, config):
    """The WBA with depths triangulated at the start, as the pipeline starts it."""
    height, width = weight_r.shape
    grid = pixel_grid(height, width, flow_r.dtype).reshape(-1, 2)
    depth_r = triangulate_depth(T_init, K_r, K_s, grid, grid + flow_r.reshape(-1, 2)).reshape(height, width)
    depth_s = triangulate_depth(se3_inverse(T_init), K_s, K_r, grid, grid + flow_s.reshape(-1, 2)).reshape(height,
                                                                                                             width)
    return solve_wba_dense(T_init, flow_r, flow_s, weight_r, weight_s, K_r, K_s, depth_r, depth_s, config=config)


def essential_start(s, K_r, K_s):
    """The pose OpenCV's essential-matrix RANSAC gives on every 5th reference pixel under ``(K_r, K_s)``."""
    grid = np.asarray(pixel_grid(*s["weight_r"].shape)).reshape(-1, 2)[::5]
    targets = grid + np.asarray(s["flow_r"]).reshape(-1, 2)[::5]
    estimate = estimate_relative_pose_opencv(grid, targets, np.asarray(K_r), np.asarray(K_s))
    assert estimate.success
    return jnp.asarray(estimate.T_0to1, s["K"].dtype)


def angles_deg(T, T_ref):
    rotation = float(jnp.rad2deg(jnp.linalg.norm(so3_log(T[:3, :3] @ T_ref[:3, :3].T))))
    t, t_ref = T[:3, 3] / jnp.linalg.norm(T[:3, 3]), T_ref[:3, 3] / jnp.linalg.norm(T_ref[:3, 3])
    return rotation, float(jnp.rad2deg(jnp.arccos(jnp.clip(t @ t_ref, -1.0, 1.0))))


def solve_scene(s, K_r, K_s, calibration):
    config = WBAConfig(solver=SOLVER, calibration=calibration)
    return solve_from(essential_start(s, K_r, K_s), s["flow_r"], s["flow_s"], s["weight_r"], s["weight_s"], K_r, K_s,
                      config)


@pytest.mark.parametrize("factor", [1.3, 0.7])
def test_shared_focal_from_30_percent_off_matches_the_known_K_solution(x64, factor):
    s = scene(**SIZE, rotation=ROTATION, noise=0.2)
    known = solve_scene(s, s["K"], s["K"], "known")
    K_start = with_focal_times(s["K"], factor)
    shared = solve_scene(s, K_start, K_start, "shared_focal")
    assert int(shared.status) == Status.CONVERGED and bool(shared.focal_observed[0])
    focal = float(shared.K_r[0, 0])
    assert abs(focal / float(s["K"][0, 0]) - 1.0) < 0.01
    np.testing.assert_allclose(shared.K_s, shared.K_r)  # one focal for both, principal point kept
    np.testing.assert_allclose(shared.K_r[:2, 2], s["K"][:2, 2])
    rotation, translation = angles_deg(shared.T, known.T)
    assert rotation < 0.2 and translation < 0.2
    assert angles_deg(known.T, s["T"])[0] < 0.2  # and the known-K solution is the truth's, up to the noise
    # the covariance now has a focal row; its standard deviation covers the error
    assert shared.uncertainty.covariance.shape == (7, 7) and bool(shared.uncertainty.ok)
    assert abs(np.log(focal / float(s["K"][0, 0]))) < 4.0 * float(shared.uncertainty.log_focal_std[0])


def test_two_focals_recovers_two_different_focals(x64):
    s = scene(**SIZE, rotation=ROTATION, noise=0.05, focal_ratio=1.25)
    K_r, K_s = with_focal_times(s["K"], 1.2), with_focal_times(s["K_s"], 0.85)
    result = solve_scene(s, K_r, K_s, "two_focals")
    assert int(result.status) == Status.CONVERGED and bool(jnp.all(result.focal_observed))
    np.testing.assert_allclose(result.K_r[0, 0], s["K"][0, 0], rtol=0.01)
    np.testing.assert_allclose(result.K_s[0, 0], s["K_s"][0, 0], rtol=0.01)
    assert angles_deg(result.T, s["T"])[0] < 0.2
    assert result.uncertainty.covariance.shape == (8, 8)


def test_a_pair_without_rotation_says_its_focal_came_from_the_prior(x64):
    # pure translation with a free depth per pixel: any focal fits the flow (the epipole is all it fixes)
    s = scene(**SIZE, rotation=(0.0, 0.0, 0.0), noise=0.05)
    K_start = with_focal_times(s["K"], 1.2)
    config = WBAConfig(solver=SOLVER, calibration="shared_focal")
    result = solve_from(s["T_init"], s["flow_r"], s["flow_s"], s["weight_r"], s["weight_s"], K_start, K_start, config)
    assert bool(jnp.all(jnp.isfinite(result.K_r))) and not bool(result.focal_observed[0])
    np.testing.assert_allclose(result.K_r[0, 0], K_start[0, 0], rtol=0.02)  # the prior's centre, the start


def test_gradients_through_the_focal_match_central_differences(x64):
    """d loss / d f of the known focal (implicit adjoint), and d loss(T, Z, f_hat) / d (flow, prior focal) with
    the focal unknown (both adjoints; the unrolled one through the closed-form passes with their focal columns)."""
    s = scene(height=12, width=16, rotation=ROTATION, noise=0.05)
    rng = np.random.default_rng(5)
    flow_dir = jnp.asarray(rng.normal(size=s["flow_r"].shape))
    converge = dataclasses.replace(SOLVER, max_iterations=40)
    unrolled_solver = dataclasses.replace(SOLVER, max_iterations=25, mode=LoopMode.FIXED, adaptive_damping=False)
    f0 = float(s["K"][0, 0])

    def known_loss(eps, adjoint_config):
        K = with_focal_times(s["K"], 1.0 + eps[0])
        result = solve_wba_dense(s["T_init"], s["flow_r"] + eps[1] * flow_dir, s["flow_s"], s["weight_r"],
                                 s["weight_s"], K, K, config=adjoint_config)
        return gradient_loss(result)

    def shared_loss(eps, adjoint_config):
        result = solve_wba_dense(s["T_init"], s["flow_r"] + eps[1] * flow_dir, s["flow_s"], s["weight_r"],
                                 s["weight_s"], s["K"], s["K"], focal_prior=f0 * (1.1 + eps[0]),
                                 config=adjoint_config)
        return gradient_loss(result) + jnp.log(result.K_r[0, 0]) ** 2

    h = 1e-6
    for loss, calibration, adjoints in ((known_loss, "known", ("implicit",)),
                                        (shared_loss, "shared_focal", ("implicit", "unrolled"))):
        implicit_config = WBAConfig(solver=converge, calibration=calibration, focal_prior_weight=1e-2)
        # one compiled program gives the loss for the differences and the implicit gradient at 0
        value_and_implicit = jax.jit(jax.value_and_grad(loss), static_argnums=1)
        value = lambda eps: value_and_implicit(eps, implicit_config)[0]  # noqa: E731
        fd = np.array([(value(h * e) - value(-h * e)) / (2 * h) for e in np.eye(2)])
        assert np.all(np.abs(fd) > 1e-4)  # the check is not vacuous
        implicit = value_and_implicit(jnp.zeros(2), implicit_config)[1]
        np.testing.assert_allclose(implicit, fd, rtol=1e-4, atol=1e-7)
        if "unrolled" in adjoints:
            unrolled_config = WBAConfig(solver=unrolled_solver, calibration=calibration, focal_prior_weight=1e-2,
                                        adjoint=Unrolled())
            unrolled = jax.jit(jax.grad(loss), static_argnums=1)(jnp.zeros(2), unrolled_config)
            np.testing.assert_allclose(unrolled, fd, rtol=1e-4, atol=1e-6)


def test_float32_shared_focal_stays_float32_and_the_start_pose_only_needs_a_nearby_focal():
    s = scene(**SIZE, rotation=ROTATION, dtype=jnp.float32)
    T_init = se3_exp(jnp.asarray([0.01, -0.01, 0.01, 0.002, 0.002, -0.002], jnp.float32)) @ s["T"]
    K_start = with_focal_times(s["K"], 1.05)
    result = solve_from(T_init, s["flow_r"], s["flow_s"], s["weight_r"], s["weight_s"], K_start, K_start,
                        WBAConfig(calibration="shared_focal", solver=dataclasses.replace(WBA_SOLVER, max_iterations=30)))
    assert result.K_r.dtype == jnp.float32 and result.uncertainty.covariance.dtype == jnp.float32
    np.testing.assert_allclose(result.K_r[0, 0], s["K"][0, 0], rtol=2e-3)
