"""The Levenberg-Marquardt iteration and its two adjoints on a small structured problem."""

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import structured_toy
from solvers import Hessian, Implicit, LevenbergMarquardt, LoopMode, Status, Unrolled, solve, tangent_gradient
from solvers.lie import se3_log

TIGHT = LevenbergMarquardt(max_iterations=60, mode=LoopMode.TOLERANCE, rtol=0.0, xtol=1e-13)
UNROLLED = LevenbergMarquardt(max_iterations=40, mode=LoopMode.FIXED, adaptive_damping=False)


@functools.partial(jax.jit, static_argnums=(2, 3))
def run(x0, data, solver, adjoint):
    return solve(structured_toy.PROBLEM, x0, data, solver, adjoint)


def summary(x):
    """A scalar of the solution touching the pose, the extra and every depth."""
    weights = jnp.arange(1.0, 7.0, dtype=x.globals.pose.dtype)
    return (jnp.sum(weights * se3_log(x.globals.pose)) + 3.0 * x.globals.extra[0]
            + jnp.sum(jnp.sin(jnp.arange(x.locals[0].shape[0])) * x.locals[0]) + jnp.mean(x.locals[1] ** 2))


def perturbed(data, s):
    """Move targets and weights of both groups along fixed directions by ``s``."""
    rng = np.random.default_rng(7)
    sites = tuple(site.at[:, 3:].add(s * jnp.asarray(rng.normal(size=site[:, 3:].shape))) for site in data.sites)
    weights = tuple(w * (1.0 + s * jnp.asarray(rng.uniform(-1, 1, w.shape))) for w in data.weights)
    return data._replace(sites=sites, weights=weights)


def test_converges_to_a_stationary_point(x64):
    x_true, x0, data = structured_toy.make()
    solution = run(x0, data, TIGHT, Implicit())
    assert int(solution.status) == Status.CONVERGED
    g_p, g_d = tangent_gradient(structured_toy.PROBLEM, solution.x, data)
    scale = float(jnp.max(jnp.abs(tangent_gradient(structured_toy.PROBLEM, x0, data)[0])))
    assert float(jnp.max(jnp.abs(g_p))) < 1e-9 * scale
    assert all(float(jnp.max(jnp.abs(g))) < 1e-9 * scale for g in g_d)
    history = np.asarray(solution.cost_history)
    assert np.all(np.diff(history) <= 1e-12 * history[0])  # LM never increases the cost
    np.testing.assert_allclose(jnp.linalg.norm(solution.x.globals.pose[:3, 3]), 1.0, atol=1e-9)  # gauge


def test_fixed_iterations_after_convergence_change_nothing_but_the_count(x64):
    # A fixed budget larger than needed: the steps after convergence are frozen (a lax.cond
    # skips their trial), so the solution is the tolerance loop's, its history flat after it.
    x_true, x0, data = structured_toy.make()
    tolerance = LevenbergMarquardt(max_iterations=60, mode=LoopMode.TOLERANCE, rtol=1e-8)
    fixed = LevenbergMarquardt(max_iterations=60, mode=LoopMode.FIXED, rtol=1e-8)
    stopped, frozen = run(x0, data, tolerance, Implicit()), run(x0, data, fixed, Implicit())
    assert int(stopped.status) == int(frozen.status) == Status.CONVERGED
    steps = int(stopped.iterations)
    assert steps < 60 and int(frozen.iterations) == 60
    np.testing.assert_array_equal(frozen.x.globals.pose, stopped.x.globals.pose)
    np.testing.assert_array_equal(frozen.x.locals[0], stopped.x.locals[0])
    np.testing.assert_array_equal(frozen.cost_history[:steps + 1], stopped.cost_history[:steps + 1])
    np.testing.assert_array_equal(frozen.cost_history[steps:], np.full(61 - steps, float(stopped.cost)))
    state = fixed.init(structured_toy.PROBLEM, frozen.x, data)._replace(status=jnp.int32(Status.CONVERGED))
    after = fixed.step(structured_toy.PROBLEM, state, data)
    for name in ("cost", "damping", "step", "status"):
        np.testing.assert_array_equal(getattr(after, name), getattr(state, name))
    assert int(after.iteration) == 1 and float(after.cost_history[1]) == float(state.cost)


def test_gradient_implicit_exact_hessian_matches_finite_differences(x64):
    _, x0, data = structured_toy.make(noise=0.5)
    loss = lambda s, adjoint: summary(run(x0, perturbed(data, s), TIGHT, adjoint).x)  # noqa: E731
    h = 1e-5
    fd = (loss(h, Implicit()) - loss(-h, Implicit())) / (2 * h)
    implicit = jax.grad(loss)(0.0, Implicit())
    np.testing.assert_allclose(implicit, fd, rtol=1e-4)


def test_gradient_unrolled_matches_finite_differences_and_implicit(x64):
    # small noise: residuals stay nonzero, and Gauss-Newton contracts fast enough that the
    # unrolled derivative has converged after UNROLLED's iterations
    _, x0, data = structured_toy.make(noise=0.1)
    loss = lambda s: summary(run(x0, perturbed(data, s), UNROLLED, Unrolled()).x)  # noqa: E731
    h = 1e-5
    fd = (loss(h) - loss(-h)) / (2 * h)
    unrolled = jax.grad(loss)(0.0)
    np.testing.assert_allclose(unrolled, fd, rtol=1e-4)
    implicit = jax.grad(lambda s: summary(run(x0, perturbed(data, s), TIGHT, Implicit()).x))(0.0)
    np.testing.assert_allclose(implicit, unrolled, rtol=1e-4)


def test_unrolled_gradient_with_respect_to_the_start(x64):
    _, x0, data = structured_toy.make(noise=0.5)
    few = LevenbergMarquardt(max_iterations=2, mode=LoopMode.FIXED, adaptive_damping=False)

    def loss(s):
        start = x0._replace(locals=(x0.locals[0] * (1.0 + s), x0.locals[1]))
        return summary(run(start, data, few, Unrolled()).x)

    h = 1e-5
    np.testing.assert_allclose(jax.grad(loss)(0.0), (loss(h) - loss(-h)) / (2 * h), rtol=1e-4)


def test_vmap_equals_loop(x64):
    problems = [structured_toy.make(seed=seed)[1:] for seed in range(3)]
    stack = lambda trees: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *trees)  # noqa: E731
    x0 = stack([p[0] for p in problems])
    data = stack([p[1] for p in problems])
    solver = LevenbergMarquardt(max_iterations=8, mode=LoopMode.TOLERANCE)
    batched = jax.jit(jax.vmap(lambda x, d: solve(structured_toy.PROBLEM, x, d, solver)))(x0, data)
    for i, (x0_i, data_i) in enumerate(problems):
        single = run(x0_i, data_i, solver, Implicit())
        np.testing.assert_allclose(batched.x.globals.pose[i], single.x.globals.pose, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(batched.x.locals[0][i], single.x.locals[0], rtol=1e-10)
        np.testing.assert_allclose(batched.cost_history[i], single.cost_history, rtol=1e-10)
        assert int(batched.iterations[i]) == int(single.iterations)


solve_problem = jax.jit(solve, static_argnums=(0, 3, 4))


def globals_summary(x):
    """A scalar of the solution touching the pose and the extra."""
    weights = jnp.arange(1.0, 7.0, dtype=x.globals.pose.dtype)
    return jnp.sum(weights * se3_log(x.globals.pose)) + 3.0 * x.globals.extra[0]


def test_sites_without_locals_converge_and_differentiate(x64):
    """Known points alone (no local block at all) and beside the depths: the solve reaches a
    stationary point, and the implicit gradient matches central differences."""
    _, x0, data = structured_toy.make(noise=0.5, known_points=30)
    cases = ((structured_toy.PROBLEM_WITH_GLOBAL_SITES, x0, data),
             (structured_toy.GLOBAL_ONLY, *structured_toy.globals_only(x0, data)))
    for problem, start, problem_data in cases:
        solution = solve_problem(problem, start, problem_data, TIGHT, Implicit())
        assert int(solution.status) == Status.CONVERGED
        g_p, g_d = tangent_gradient(problem, solution.x, problem_data)
        scale = float(jnp.max(jnp.abs(tangent_gradient(problem, start, problem_data)[0])))
        assert float(jnp.max(jnp.abs(g_p))) < 1e-9 * scale
        assert all(float(jnp.max(jnp.abs(g))) < 1e-9 * scale for g in g_d)
        # Gauss-Newton steps: the LM's cost-based acceptance stops within ~1e-9 of the minimum
        # along weak directions, which is noise for central differences of step 1e-5
        loss = lambda s: globals_summary(  # noqa: E731
            solve_problem(problem, start, perturbed(problem_data, s), UNROLLED, Implicit()).x)
        h = 1e-5
        np.testing.assert_allclose(jax.grad(loss)(0.0), (loss(h) - loss(-h)) / (2 * h), rtol=1e-4)


def test_float32_stays_float32():
    _, x0, data = structured_toy.make(dtype=jnp.float32)
    solution = run(x0, data, LevenbergMarquardt(max_iterations=5), Implicit())
    leaves = jax.tree_util.tree_leaves((solution.x, solution.cost, solution.cost_history))
    assert all(leaf.dtype == jnp.float32 for leaf in leaves)
    assert float(solution.cost_history[-1]) < 0.5 * float(solution.cost_history[0])


def test_all_zero_weights_report_no_data(x64):
    _, x0, data = structured_toy.make()
    empty = data._replace(weights=tuple(jnp.zeros_like(w) for w in data.weights))
    solution = run(x0, empty, LevenbergMarquardt(max_iterations=3), Implicit())
    assert int(solution.status) == Status.NO_DATA
    np.testing.assert_array_equal(solution.x.globals.pose, x0.globals.pose)
    np.testing.assert_array_equal(solution.x.locals[0], x0.locals[0])


def test_status_codes_name_the_outcome():
    names = [(int(code), code.name.lower()) for code in Status]
    assert names == [(0, "converged"), (1, "max_iterations"), (2, "nonfinite"), (3, "no_data")]
    assert Status(int(jnp.asarray(Status.NO_DATA, jnp.int32))) is Status.NO_DATA
    assert Status.NONFINITE.message.startswith("the initial cost was not finite")


def test_loop_mode_and_hessian_are_enumerations():
    """Strings are refused (no aliases); the members serialise to JSON as their names' values."""
    with pytest.raises(TypeError, match="LoopMode"):
        LevenbergMarquardt(mode="fixed")
    with pytest.raises(TypeError, match="Hessian"):
        Implicit(hessian="exact")
    assert json.dumps({"mode": LoopMode.TOLERANCE, "hessian": Hessian.GAUSS_NEWTON}) == (
        '{"mode": "tolerance", "hessian": "gauss_newton"}')
