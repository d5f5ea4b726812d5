"""The arrowhead blocks and the Schur-reduced step against dense linear algebra.

Each property runs on three problems: sites with locals only, sites with locals and
sites without (known points), and sites without locals only (no local block at all).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import structured_toy
from solvers import damp, exact_system, gauss_newton_system, newton_step, solve_arrowhead, tangent_cost


gauss_newton = jax.jit(gauss_newton_system, static_argnums=0)
exact = jax.jit(exact_system, static_argnums=0)
step = jax.jit(newton_step)


def case(name, noise=0.3):
    """``(problem, x0, data)`` of one of the three problems."""
    if name == "locals":
        return (structured_toy.PROBLEM, *structured_toy.make(noise=noise)[1:])
    _, x0, data = structured_toy.make(noise=noise, known_points=12)
    if name == "locals_and_known_points":
        return structured_toy.PROBLEM_WITH_GLOBAL_SITES, x0, data
    return (structured_toy.GLOBAL_ONLY, *structured_toy.globals_only(x0, data))


CASES = ["locals", "locals_and_known_points", "known_points_only"]


def dense(system):
    """The full ``(P + N)``-square matrix and gradient of an arrowhead system."""
    if not system.H_dd:
        return system.H_pp, system.g_p
    H_pd = jnp.concatenate(system.H_pd, axis=1)
    H_dd = jnp.concatenate(system.H_dd)
    top = jnp.concatenate([system.H_pp, H_pd], axis=1)
    bottom = jnp.concatenate([H_pd.T, jnp.diag(H_dd)], axis=1)
    return jnp.concatenate([top, bottom], axis=0), jnp.concatenate([system.g_p, *system.g_d])


def split_locals(x, delta):
    """``delta (P + N,)`` as ``(dp (P,), dd tuple of (N_g,))``."""
    P = x.globals.tangent_dim
    sizes = [d.shape[0] for d in x.locals]
    return delta[:P], tuple(jnp.split(delta[P:], np.cumsum(sizes)[:-1])) if sizes else ()


def flat_tangent_cost(problem, x, data):
    F = lambda delta: tangent_cost(problem, x, data, *split_locals(x, delta))  # noqa: E731
    return F, x.globals.tangent_dim + sum(d.shape[0] for d in x.locals)


@pytest.mark.parametrize("name", CASES)
@pytest.mark.parametrize("damping", [0.0, 1e-6, 1e-3, 1.0, 1e3])
def test_schur_step_equals_dense_step(x64, damping, name):
    problem, x0, data = case(name)
    system, _ = gauss_newton(problem, x0, data)
    H, g = dense(damp(system, damping))
    expected = jnp.linalg.solve(H, -g)
    dp, dd = step(system, damping)
    got = jnp.concatenate([dp, *dd])
    np.testing.assert_allclose(got, expected, rtol=1e-8, atol=1e-10 * float(jnp.max(jnp.abs(expected))))


def test_arrowhead_solve_any_right_hand_side(x64):
    _, x0, data = structured_toy.make(seed=3)
    system = damp(exact(structured_toy.PROBLEM, x0, data), 0.1)
    H, _ = dense(system)
    rhs = jnp.asarray(np.random.default_rng(1).normal(size=H.shape[0]))
    P = x0.globals.tangent_dim
    y_p, y_d = jax.jit(solve_arrowhead)(system, rhs[:P], tuple(jnp.split(rhs[P:], 2)))
    np.testing.assert_allclose(H @ jnp.concatenate([y_p, *y_d]), rhs, rtol=1e-8, atol=1e-8)


@pytest.mark.parametrize("name", CASES)
def test_gauss_newton_blocks_equal_dense_jacobian(x64, name):
    problem, x0, data = case(name)
    system, total = gauss_newton(problem, x0, data)
    F, n = flat_tangent_cost(problem, x0, data)

    def residuals(delta):
        """The residual vector whose squared norm / 2 is F: weighted sites and the prior."""
        dp, dd = split_locals(x0, delta)
        g = x0.globals.retract(dp)
        n_local = len(problem.residual_fns)
        out = []
        for fn, d, delta_d, s, w, c in zip(problem.residual_fns, x0.locals, dd, data.sites, data.weights,
                                           data.shared):
            r = jax.vmap(fn, in_axes=(None, 0, 0, None))(g, d + delta_d, s, c)
            out.append((jnp.sqrt(w)[:, None] * r).ravel())
        for fn, s, w, c in zip(problem.global_residual_fns, data.sites[n_local:], data.weights[n_local:],
                               data.shared[n_local:]):
            r = jax.vmap(fn, in_axes=(None, 0, None))(g, s, c)
            out.append((jnp.sqrt(w)[:, None] * r).ravel())
        out.append(structured_toy.prior(g, data.prior))
        return jnp.concatenate(out)

    zero = jnp.zeros(n)
    J = jax.jit(jax.jacfwd(residuals))(zero)
    r = jax.jit(residuals)(zero)
    H, g = dense(system)
    np.testing.assert_allclose(H, J.T @ J, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(g, J.T @ r, rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(total, 0.5 * r @ r, rtol=1e-12)
    np.testing.assert_allclose(total, jax.jit(F)(zero), rtol=1e-12)


@pytest.mark.parametrize("name", CASES)
def test_exact_blocks_equal_dense_hessian(x64, name):
    problem, x0, data = case(name, noise=1.0)
    system = exact(problem, x0, data)
    F, n = flat_tangent_cost(problem, x0, data)
    zero = jnp.zeros(n)
    H, g = dense(system)
    expected = jax.jit(jax.hessian(F))(zero)
    np.testing.assert_allclose(H, expected, rtol=1e-9, atol=1e-8 * float(jnp.max(jnp.abs(expected))))
    np.testing.assert_allclose(g, jax.jit(jax.grad(F))(zero), rtol=1e-10, atol=1e-9)
    # the exact Hessian differs from Gauss-Newton where residuals are nonzero
    gn, _ = gauss_newton(problem, x0, data)
    assert float(jnp.max(jnp.abs(dense(gn)[0] - H))) > 1e-3


def test_zero_weight_sites_get_zero_step(x64):
    _, x0, data = structured_toy.make()
    weights = (data.weights[0].at[:5].set(0.0), data.weights[1])
    system, _ = gauss_newton(structured_toy.PROBLEM, x0, data._replace(weights=weights))
    for damping in (0.0, 1.0):
        dp, dd = step(system, damping)
        assert bool(jnp.all(jnp.isfinite(dp)))
        np.testing.assert_array_equal(dd[0][:5], 0.0)
        assert float(jnp.max(jnp.abs(dd[0][5:]))) > 0
