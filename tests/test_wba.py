"""The two-view weighted bundle adjustment: accuracy, structure, gradients, robustness."""

import dataclasses
import functools
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

from dtvsfm_jax.geometry import induced_flow, pixel_grid
from dtvsfm_jax.wba import WBA_SOLVER, WBAConfig, WBAPrior, solve_wba, solve_wba_dense, wba_prior, wba_problem
from dtvsfm_jax.wba.calibration import CALIBRATIONS, initial_log_focals
from dtvsfm_jax.wba.closed_form import Direction, depth_determined, translational_parallax
from solvers import (LoopMode, PoseAndExtras, ProblemData, Status, Unrolled, Variables, damp, gauss_newton_system,
                     newton_step)
from solvers.compilation import jit as solver_jit
from solvers.lie import se3_exp, se3_inverse, so3_log


def smooth_depth(height, width, seed, dtype):
    """A random smooth positive depth map: a few low-frequency cosines around 3."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:height, 0:width] / np.array([height, width])[:, None, None]
    depth = 3.0 + sum(rng.uniform(-0.3, 0.3) * np.cos(2 * np.pi * (rng.uniform(0, 1.5) * x + rng.uniform(0, 1.5) * y)
                                                      + rng.uniform(0, 2 * np.pi)) for _ in range(4))
    return jnp.asarray(depth, dtype)


def scene(height=24, width=32, translation=(0.5, -0.15, 0.08), noise=0.0, seed=0, dtype=jnp.float64,
          rotation=(0.04, -0.06, 0.02), focal_ratio=1.0):
    """Ground truth pose and depths, their induced flows (plus noise), weights, K, a start pose.

    ``K`` belongs to the reference view; the source view's ``K_s`` has ``focal_ratio`` times its focal length.
    """
    rng = np.random.default_rng(seed + 100)
    K = jnp.asarray([[0.9 * width, 0, width / 2 - 0.5], [0, 0.9 * width, height / 2 - 0.5], [0, 0, 1]], dtype)
    K_s = K.at[0, 0].multiply(focal_ratio).at[1, 1].multiply(focal_ratio)
    T = se3_exp(jnp.asarray([*translation, *rotation], dtype))
    if np.linalg.norm(translation) > 0:
        T = T.at[:3, 3].divide(jnp.linalg.norm(T[:3, 3]))
    depth_r, depth_s = smooth_depth(height, width, seed, dtype), smooth_depth(height, width, seed + 1, dtype)
    flow_r, _ = induced_flow(T, K, K_s, depth_r)
    flow_s, _ = induced_flow(se3_inverse(T), K_s, K, depth_s)
    flow_r = flow_r + noise * jnp.asarray(rng.normal(size=flow_r.shape), dtype)
    flow_s = flow_s + noise * jnp.asarray(rng.normal(size=flow_s.shape), dtype)
    weight_r = jnp.asarray(rng.uniform(0.3, 1.0, (height, width)), dtype)
    weight_s = jnp.asarray(rng.uniform(0.3, 1.0, (height, width)), dtype)
    T_init = se3_exp(jnp.asarray([0.05, 0.04, -0.03, 0.01, 0.015, -0.01], dtype)) @ T
    return dict(T=T, depth_r=depth_r, depth_s=depth_s, flow_r=flow_r, flow_s=flow_s, weight_r=weight_r,
                weight_s=weight_s, K=K, K_s=K_s, T_init=T_init)


@functools.partial(jax.jit, static_argnames="config")
def dense_solve(T_init, flow_r, flow_s, weight_r, weight_s, K, config):
    return solve_wba_dense(T_init, flow_r, flow_s, weight_r, weight_s, K, K, config=config)


def run(s, config, **overrides):
    args = {**s, **overrides}
    return dense_solve(args["T_init"], args["flow_r"], args["flow_s"], args["weight_r"], args["weight_s"], args["K"],
                       config)


def rotation_error(T, T_true):
    return float(jnp.linalg.norm(so3_log(T[:3, :3] @ T_true[:3, :3].T)))


def direction_error(T, T_true):
    a, b = T[:3, 3] / jnp.linalg.norm(T[:3, 3]), T_true[:3, 3] / jnp.linalg.norm(T_true[:3, 3])
    return float(jnp.arccos(jnp.clip(a @ b, -1.0, 1.0)))


SMALL = dict(height=12, width=16)
CONVERGE = WBAConfig(solver=dataclasses.replace(WBA_SOLVER, max_iterations=40, mode=LoopMode.TOLERANCE, rtol=0.0))
UNROLLED = WBAConfig(solver=dataclasses.replace(WBA_SOLVER, max_iterations=20, adaptive_damping=False),
                     adjoint=Unrolled())


def test_noise_free_recovery(x64):
    s = scene(**SMALL)
    result = run(s, CONVERGE)
    assert int(result.status) == Status.CONVERGED and bool(result.parallax_ok)
    assert rotation_error(result.T, s["T"]) < 1e-4
    assert direction_error(result.T, s["T"]) < 1e-3
    np.testing.assert_allclose(jnp.linalg.norm(result.T[:3, 3]), 1.0, rtol=1e-12)
    # depth in the |t| = 1 scale, which is the ground truth's scale here
    np.testing.assert_allclose(result.depth_r, s["depth_r"], rtol=1e-6)
    np.testing.assert_allclose(result.depth_s, s["depth_s"], rtol=1e-6)
    assert float(result.cost) < 1e-12 * float(result.cost_history[0])


def linear_problem(s, T, depth_r, depth_s, jacobian, calibration="known", K_s=None):
    """The WBA problem, variables and data at a given point (the internals of solve_wba).

    With unknown focal lengths the point's focal lengths are 1.1 times those of ``s["K"]``
    and ``K_s`` (default ``s["K"]``), the focal prior's centre 0.9 times.
    """
    dtype = s["K"].dtype
    K_r, K_s = s["K"], s["K"] if K_s is None else K_s
    config = WBAConfig(jacobian=jacobian, calibration=calibration)
    grid = pixel_grid(*s["flow_r"].shape[:2], dtype).reshape(-1, 2)
    sites = lambda flow: (grid[:, 0], grid[:, 1], grid[:, 0] + flow.reshape(-1, 2)[:, 0],  # noqa: E731
                          grid[:, 1] + flow.reshape(-1, 2)[:, 1])
    weights = (s["weight_r"].ravel(), s["weight_s"].ravel())
    log_focals = initial_log_focals(K_r, K_s, calibration)
    prior = WBAPrior(jnp.asarray(30.0, dtype), jnp.asarray(3.0, dtype), log_focals + np.log(0.9))
    data = ProblemData(sites=(sites(s["flow_r"]), sites(s["flow_s"])), weights=weights, shared=((K_r, K_s), (K_s, K_r)),
                       prior=prior)
    x = Variables(PoseAndExtras(T, log_focals + np.log(1.1)), (depth_r.ravel(), depth_s.ravel()))
    return wba_problem(config), x, data


def dense_matrix(system):
    H_pd = jnp.concatenate(system.H_pd, axis=1)
    H = jnp.block([[system.H_pp, H_pd], [H_pd.T, jnp.diag(jnp.concatenate(system.H_dd))]])
    return H, jnp.concatenate([system.g_p, *system.g_d])


@pytest.mark.parametrize("calibration", CALIBRATIONS)
def test_closed_form_equals_autodiff_and_schur_equals_dense(x64, calibration):
    s = scene(noise=0.5)
    point = (s["T_init"], 0.8 * s["depth_r"] + 0.5, 1.1 * s["depth_s"])
    K_s = s["K"].at[0, 0].multiply(1.2).at[1, 1].multiply(1.15).at[0, 1].set(0.3)  # another camera, skewed
    closed, x, data = linear_problem(s, *point, "closed_form", calibration, K_s)
    autodiff, _, _ = linear_problem(s, *point, "autodiff", calibration, K_s)
    P = x.globals.tangent_dim
    ref, ref_cost = jax.jit(lambda x, d: gauss_newton_system(autodiff, x, d))(x, data)
    fast, fast_cost = jax.jit(lambda x, d: gauss_newton_system(closed, x, d))(x, data)
    for a, b in zip(jax.tree_util.tree_leaves(fast), jax.tree_util.tree_leaves(ref)):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-9 * float(jnp.max(jnp.abs(b))))
    np.testing.assert_allclose(fast_cost, ref_cost, rtol=1e-12)
    np.testing.assert_allclose(jax.jit(closed.cost_fn)(x, data), ref_cost, rtol=1e-12)
    global_step = jax.jit(closed.global_step_fn)
    closed_trial, reference_trial = jax.jit(closed.trial_fn), jax.jit(autodiff.trial)
    for damping in (0.0, 1e-5, 1e-2, 1.0, 1e2):
        H, g = dense_matrix(damp(ref, damping))
        dense_step = jnp.linalg.solve(H, -g)
        scale = float(jnp.max(jnp.abs(dense_step)))
        dp, dd = jax.jit(newton_step)(ref, damping)
        np.testing.assert_allclose(jnp.concatenate([dp, *dd]), dense_step, rtol=1e-7, atol=1e-9 * scale)
        dp = global_step(x, data, damping)
        np.testing.assert_allclose(dp, dense_step[:P], rtol=1e-7, atol=1e-9 * scale)
        # the trial moves the depths by the dense step's dd (clamped) and matches the reference trial
        fast, reference = (trial(x, data, dp, damping, 0.5 * damping)
                           for trial in (closed_trial, reference_trial))
        moved = jnp.maximum(jnp.concatenate(x.locals) + dense_step[P:], WBAConfig().min_depth)
        np.testing.assert_allclose(jnp.concatenate(fast.x.locals), moved, rtol=1e-9, atol=1e-9 * scale)
        for a, b in zip(jax.tree_util.tree_leaves(fast), jax.tree_util.tree_leaves(reference)):
            np.testing.assert_allclose(a, b, rtol=1e-8, atol=1e-10)


def test_converged_solution_equals_optimistix(x64):
    s = scene(**SMALL, noise=0.3)
    ours = run(s, CONVERGE)
    assert int(ours.status) == Status.CONVERGED
    problem, _, data = linear_problem(s, ours.T, ours.depth_r, ours.depth_s, "autodiff")
    data = data._replace(prior=wba_prior(s["weight_r"], s["weight_s"], s["K"], s["K"], CONVERGE))
    T0 = s["T_init"].at[:3, 3].divide(jnp.linalg.norm(s["T_init"][:3, 3]))

    def residuals(y, args):
        xi, depth_r, depth_s = y
        g = PoseAndExtras(se3_exp(xi) @ T0, jnp.zeros((0,), T0.dtype))
        out = []
        for fn, d, site, w, c in zip(problem.residual_fns, (depth_r, depth_s), data.sites, data.weights,
                                     data.shared):
            r = jax.vmap(fn, in_axes=(None, 0, 0, None))(g, d, site, c)
            out.append((jnp.sqrt(w)[:, None] * r).ravel())
        return jnp.concatenate(out + [problem.prior_fn(g, data.prior)])

    y0 = (jnp.zeros(6), jnp.ones(12 * 16), jnp.ones(12 * 16))
    solver = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-10)
    theirs = jax.jit(lambda y: optx.least_squares(residuals, solver, y, max_steps=200).value)(y0)
    T_theirs = se3_exp(theirs[0]) @ T0
    np.testing.assert_allclose(ours.T, T_theirs, atol=1e-6)
    np.testing.assert_allclose(ours.depth_r.ravel(), theirs[1], atol=1e-6)
    np.testing.assert_allclose(ours.depth_s.ravel(), theirs[2], atol=1e-6)


def gradient_loss(result):
    """A scalar of the solution touching rotation, translation and both depths."""
    return (jnp.sum(jnp.asarray([1.0, -2.0, 0.5]) * so3_log(result.T[:3, :3])) + jnp.sum(result.T[:3, 3] ** 3)
            + jnp.mean(jnp.sin(result.depth_r)) + 0.1 * jnp.mean(result.depth_s ** 2))


def test_gradients_match_finite_differences_and_each_other(x64):
    # small noise: residuals stay nonzero at the solution, Gauss-Newton still contracts fast
    s = scene(**SMALL, noise=0.05)
    rng = np.random.default_rng(3)
    flow_dir = jnp.asarray(rng.normal(size=s["flow_r"].shape))
    weight_dir = jnp.asarray(rng.uniform(-0.2, 0.2, (12, 16)))
    xi = jnp.asarray(rng.normal(size=6) * 0.1)

    def loss(eps, config):
        moved = dict(flow_r=s["flow_r"] + eps[0] * flow_dir, weight_s=s["weight_s"] + eps[1] * weight_dir,
                     T_init=se3_exp(eps[2] * xi) @ s["T_init"])
        return gradient_loss(run(s, config, **moved))

    h = 1e-6
    # one compiled program gives the loss for the differences and the implicit gradient at 0
    value_and_implicit = jax.jit(jax.value_and_grad(loss), static_argnums=1)
    fd = np.array([(value_and_implicit(h * e, CONVERGE)[0] - value_and_implicit(-h * e, CONVERGE)[0]) / (2 * h)
                   for e in np.eye(3)])
    implicit = value_and_implicit(jnp.zeros(3), CONVERGE)[1]
    unrolled = jax.grad(loss)(jnp.zeros(3), UNROLLED)
    np.testing.assert_allclose(implicit, fd, rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(unrolled, fd, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(unrolled[:2], implicit[:2], rtol=1e-4)  # agree at convergence
    # a minimiser does not depend on the start: the implicit adjoint says 0, unrolled ~0
    assert float(implicit[2]) == 0.0 and abs(float(unrolled[2])) < 1e-6
    assert abs(float(fd[0])) > 1e-4 and abs(float(fd[1])) > 1e-4  # the check is not vacuous


def test_vmap_equals_loop(x64):
    scenes = [scene(**SMALL, noise=0.2, seed=seed) for seed in range(3)]
    config = WBAConfig(solver=dataclasses.replace(WBA_SOLVER, max_iterations=6))
    batch = {k: jnp.stack([sc[k] for sc in scenes]) for k in scenes[0]}
    batched = jax.jit(jax.vmap(lambda T0, fr, fs, wr, ws, K: solve_wba_dense(T0, fr, fs, wr, ws, K, K, config=config)))(
        batch["T_init"], batch["flow_r"], batch["flow_s"], batch["weight_r"], batch["weight_s"], batch["K"])
    for i, sc in enumerate(scenes):
        single = run(sc, config)
        for a, b in zip(jax.tree_util.tree_leaves(batched), jax.tree_util.tree_leaves(single)):
            np.testing.assert_allclose(a[i], b, rtol=1e-9, atol=1e-12)


DEFAULT = WBAConfig()


def finite(result):
    return all(bool(jnp.all(jnp.isfinite(leaf))) for leaf in jax.tree_util.tree_leaves(result)
               if jnp.issubdtype(leaf.dtype, jnp.floating))


def test_float32_stays_float32_and_solves():
    s = scene(**SMALL, dtype=jnp.float32)
    result = run(s, DEFAULT)
    assert all(leaf.dtype == jnp.float32 for leaf in (result.T, result.depth_r, result.depth_s, result.cost))
    assert rotation_error(result.T, s["T"]) < 1e-3 and direction_error(result.T, s["T"]) < 1e-2


def test_all_zero_weights_return_initial_pose_and_flag():
    s = scene(**SMALL, dtype=jnp.float32)
    zeros = jnp.zeros_like(s["weight_r"])
    result = run(s, DEFAULT, weight_r=zeros, weight_s=zeros)
    assert finite(result)
    assert int(result.status) == Status.NO_DATA and not bool(result.parallax_ok)
    T0 = s["T_init"].at[:3, 3].divide(jnp.linalg.norm(s["T_init"][:3, 3]))
    np.testing.assert_allclose(result.T, T0, atol=1e-6)
    np.testing.assert_array_equal(result.depth_r, 1.0)


def test_nonfinite_inputs_act_as_zero_weight():
    s = scene(**SMALL, dtype=jnp.float32, noise=0.1)
    bad = np.zeros(s["flow_r"].shape[:2], bool)
    bad[3:9, 5:12] = True
    flow_r = jnp.where(jnp.asarray(bad)[..., None], jnp.nan, s["flow_r"])
    weight_s = s["weight_s"].at[0, :10].set(jnp.inf).at[1, :10].set(-1.0)
    with_nan = run(s, DEFAULT, flow_r=flow_r, weight_s=weight_s)
    zeroed = run(s, DEFAULT, weight_r=jnp.where(jnp.asarray(bad), 0.0, s["weight_r"]),
                 weight_s=s["weight_s"].at[:2, :10].set(0.0))
    assert finite(with_nan)
    np.testing.assert_allclose(with_nan.T, zeroed.T, atol=1e-6)
    np.testing.assert_allclose(with_nan.depth_r, zeroed.depth_r, rtol=1e-5)
    grad = jax.grad(lambda f: gradient_loss(run(s, DEFAULT, flow_r=f, weight_s=weight_s)))(flow_r)
    assert bool(jnp.all(jnp.isfinite(grad))) and bool(jnp.all(grad[jnp.asarray(bad)] == 0.0))


def test_pure_rotation_gives_finite_correct_rotation():
    s = scene(**SMALL, translation=(0.0, 0.0, 0.0), dtype=jnp.float32)
    result = run(s, DEFAULT)
    assert finite(result)
    assert rotation_error(result.T, s["T"]) < 1e-3
    assert not bool(result.parallax_ok)


def test_depths_the_flow_cannot_tell_from_infinity_are_not_determined(x64):
    """Flow of points at infinity (rotation only) on a block of reference pixels: their depths
    run off and are flagged; every other site has parallax of several pixels and is determined."""
    s = scene(**SMALL, noise=0.05)
    at_infinity, _ = induced_flow(s["T"], s["K"], s["K"], jnp.full_like(s["depth_r"], 1e12))
    block = np.zeros(s["flow_r"].shape[:2], bool)
    block[2:6, 3:9] = True
    flow_r = jnp.where(jnp.asarray(block)[..., None], at_infinity, s["flow_r"])
    result = run(s, CONVERGE, flow_r=flow_r)
    determined_r = np.asarray(result.depth_determined_r).reshape(block.shape)
    assert not determined_r[block].any()
    assert determined_r[~block].all() and bool(np.asarray(result.depth_determined_s).all())
    assert np.median(np.asarray(result.depth_r)[block]) > 30 * float(s["depth_r"].max())
    np.testing.assert_allclose(np.asarray(result.depth_r)[~block], np.asarray(s["depth_r"])[~block], rtol=0.05)


def test_depth_determined_is_the_parallax_test_and_excludes_clamped_depths(x64):
    """Three sites straight ahead of the reference camera, a baseline of 1 along x, f = 100: the
    parallax is f / Z (100, 10, 0.5 px at Z = 1, 10, 200); the first is held at the lower clamp,
    the fourth an ulp above it in float32 (as a rescaling to |t| = 1 leaves a clamped depth)."""
    K = jnp.asarray([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    T = jnp.eye(4).at[0, 3].set(1.0)
    sites = tuple(jnp.full(4, 50.0) for _ in range(4))
    above_clamp = float(np.nextafter(np.float32(DEFAULT.min_depth), np.float32(1.0)))
    depth = jnp.asarray([DEFAULT.min_depth, 10.0, 200.0, above_clamp])
    direction = Direction(T, K, K, sites, jnp.ones(4), depth, False, DEFAULT.min_depth)
    np.testing.assert_allclose(translational_parallax(direction)[1:3], [10.0, 0.5], rtol=1e-12)
    np.testing.assert_array_equal(depth_determined(direction, 1.0), [False, True, False, False])
    np.testing.assert_array_equal(depth_determined(direction, 0.4), [False, True, True, False])
    # a depth 1% above the clamp is the solve's
    direction = Direction(T, K, K, sites, jnp.ones(4), depth.at[3].set(1.01 * DEFAULT.min_depth), False,
                          DEFAULT.min_depth)
    assert bool(depth_determined(direction, 1.0)[3])


def test_pure_rotation_determines_no_depth():
    result = run(scene(**SMALL, translation=(0.0, 0.0, 0.0), dtype=jnp.float32), DEFAULT)
    assert not bool(result.depth_determined_r.any()) and not bool(result.depth_determined_s.any())


def test_points_behind_the_camera_are_masked():
    s = scene(**SMALL, dtype=jnp.float32, noise=0.1)
    # a start far behind: the initial translation pushes many points behind the source camera
    T_init = s["T"].at[:3, 3].set(jnp.asarray([0.0, 0.0, -3.0]))
    result = run(s, DEFAULT, T_init=T_init)
    assert finite(result)
    assert float(jnp.min(result.depth_r)) >= DEFAULT.min_depth


def test_flat_sites_with_sparse_matches_equal_dense():
    s = scene(**SMALL, dtype=jnp.float32, noise=0.1)
    h, w = s["flow_r"].shape[:2]
    grid = pixel_grid(h, w, jnp.float32).reshape(-1, 2)
    dense = run(s, DEFAULT)
    # an extra sparse match with zero weight changes nothing
    pixels_r = jnp.concatenate([grid, jnp.asarray([[3.5, 4.25]])])
    targets_r = jnp.concatenate([grid + s["flow_r"].reshape(-1, 2), jnp.asarray([[50.0, 7.0]])])
    weights_r = jnp.concatenate([s["weight_r"].ravel(), jnp.zeros(1)])
    flat = jax.jit(lambda *a: solve_wba(*a, config=DEFAULT))(
        s["T_init"], pixels_r, targets_r, weights_r, grid, grid + s["flow_s"].reshape(-1, 2), s["weight_s"].ravel(),
        s["K"], s["K"])
    np.testing.assert_allclose(flat.T, dense.T, atol=1e-6)
    np.testing.assert_allclose(flat.depth_r[:-1], dense.depth_r.ravel(), rtol=1e-5)


def test_cpu_compiler_options_keep_results_and_robustness():
    """``solvers.compilation.jit`` (reassociation on, NaN / inf semantics kept) changes only rounding."""
    fast_solve = solver_jit(lambda T_init, flow_r, flow_s, weight_r, weight_s, K: solve_wba_dense(
        T_init, flow_r, flow_s, weight_r, weight_s, K, K, config=DEFAULT))
    s = scene(**SMALL, dtype=jnp.float32, noise=0.1)
    plain, fast = run(s, DEFAULT), fast_solve(s["T_init"], s["flow_r"], s["flow_s"], s["weight_r"], s["weight_s"],
                                              s["K"])
    np.testing.assert_allclose(fast.T, plain.T, atol=1e-5)
    np.testing.assert_allclose(fast.depth_r, plain.depth_r, rtol=1e-4)
    np.testing.assert_allclose(fast.cost, plain.cost, rtol=1e-4)
    bad = np.zeros(s["flow_r"].shape[:2], bool)
    bad[3:9, 5:12] = True
    flow_r = jnp.where(jnp.asarray(bad)[..., None], jnp.nan, s["flow_r"])
    weight_s = s["weight_s"].at[0, :10].set(jnp.inf)
    with_nan = fast_solve(s["T_init"], flow_r, s["flow_s"], s["weight_r"], weight_s, s["K"])
    zeroed = fast_solve(s["T_init"], s["flow_r"], s["flow_s"], jnp.where(jnp.asarray(bad), 0.0, s["weight_r"]),
                        s["weight_s"].at[0, :10].set(0.0), s["K"])
    assert finite(with_nan)
    np.testing.assert_allclose(with_nan.T, zeroed.T, atol=1e-6)
    zeros = jnp.zeros_like(s["weight_r"])
    empty = fast_solve(s["T_init"], s["flow_r"], s["flow_s"], zeros, zeros, s["K"])
    assert finite(empty) and int(empty.status) == Status.NO_DATA
    nested = jax.jit(fast_solve)(s["T_init"], s["flow_r"], s["flow_s"], s["weight_r"], s["weight_s"], s["K"])
    np.testing.assert_allclose(nested.T, plain.T, atol=1e-6)  # inside jit: compiled without the options


def test_importing_the_pipeline_initialises_no_backend():
    """Decorating with ``solvers.compilation.jit`` at import time must leave the backend alone."""
    code = ("import dtvsfm_jax.pipeline.batched, dtvsfm_jax.pipeline.two_view, dtvsfm_jax.reweighting.training\n"
            "from jax._src import xla_bridge\n"
            "print(bool(xla_bridge._backends))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
