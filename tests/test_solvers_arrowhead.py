"""The arrowhead blocks and the Schur-reduced step against dense linear algebra."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import structured_toy
from solvers import (damp, exact_system, gauss_newton_system, newton_step, num_global, retract_globals,
                     solve_arrowhead, tangent_cost)


gauss_newton = jax.jit(lambda x, data: gauss_newton_system(structured_toy.PROBLEM, x, data))
exact = jax.jit(lambda x, data: exact_system(structured_toy.PROBLEM, x, data))
step = jax.jit(newton_step)


def dense(system):
    """The full ``(P + N)``-square matrix and gradient of an arrowhead system."""
    H_pd = jnp.concatenate(system.H_pd, axis=1)
    H_dd = jnp.concatenate(system.H_dd)
    top = jnp.concatenate([system.H_pp, H_pd], axis=1)
    bottom = jnp.concatenate([H_pd.T, jnp.diag(H_dd)], axis=1)
    return jnp.concatenate([top, bottom], axis=0), jnp.concatenate([system.g_p, *system.g_d])


def flat_tangent_cost(x, data):
    P = num_global(x.globals)
    sizes = [d.shape[0] for d in x.locals]

    def F(delta):
        dd = tuple(jnp.split(delta[P:], np.cumsum(sizes)[:-1]))
        return tangent_cost(structured_toy.PROBLEM, x, data, delta[:P], dd)

    return F, P + sum(sizes)


@pytest.mark.parametrize("damping", [0.0, 1e-6, 1e-3, 1.0, 1e3])
def test_schur_step_equals_dense_step(x64, damping):
    _, x0, data = structured_toy.make()
    system, _ = gauss_newton(x0, data)
    H, g = dense(damp(system, damping))
    expected = jnp.linalg.solve(H, -g)
    dp, dd = step(system, damping)
    got = jnp.concatenate([dp, *dd])
    np.testing.assert_allclose(got, expected, rtol=1e-8, atol=1e-10 * float(jnp.max(jnp.abs(expected))))


def test_arrowhead_solve_any_right_hand_side(x64):
    _, x0, data = structured_toy.make(seed=3)
    system = damp(exact(x0, data), 0.1)
    H, _ = dense(system)
    rhs = jnp.asarray(np.random.default_rng(1).normal(size=H.shape[0]))
    P = num_global(x0.globals)
    y_p, y_d = jax.jit(solve_arrowhead)(system, rhs[:P], tuple(jnp.split(rhs[P:], 2)))
    np.testing.assert_allclose(H @ jnp.concatenate([y_p, *y_d]), rhs, rtol=1e-8, atol=1e-8)


def test_gauss_newton_blocks_equal_dense_jacobian(x64):
    _, x0, data = structured_toy.make()
    system, total = gauss_newton(x0, data)
    F, n = flat_tangent_cost(x0, data)
    # Residual vector whose squared norm / 2 is F: weighted sites and the prior.
    P = num_global(x0.globals)

    def residuals(delta):
        g = retract_globals(x0.globals, delta[:P])
        dd = jnp.split(delta[P:], 2)
        out = []
        for fn, d, delta_d, s, w, c in zip(structured_toy.PROBLEM.residual_fns, x0.locals, dd, data.sites,
                                           data.weights, data.shared):
            r = jax.vmap(fn, in_axes=(None, 0, 0, None))(g, d + delta_d, s, c)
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


def test_exact_blocks_equal_dense_hessian(x64):
    _, x0, data = structured_toy.make(noise=1.0)
    system = exact(x0, data)
    F, n = flat_tangent_cost(x0, data)
    zero = jnp.zeros(n)
    H, g = dense(system)
    expected = jax.jit(jax.hessian(F))(zero)
    np.testing.assert_allclose(H, expected, rtol=1e-9, atol=1e-8 * float(jnp.max(jnp.abs(expected))))
    np.testing.assert_allclose(g, jax.jit(jax.grad(F))(zero), rtol=1e-10, atol=1e-9)
    # the exact Hessian differs from Gauss-Newton where residuals are nonzero
    gn, _ = gauss_newton(x0, data)
    assert float(jnp.max(jnp.abs(dense(gn)[0] - H))) > 1e-3


def test_zero_weight_sites_get_zero_step(x64):
    _, x0, data = structured_toy.make()
    weights = (data.weights[0].at[:5].set(0.0), data.weights[1])
    system, _ = gauss_newton(x0, data._replace(weights=weights))
    for damping in (0.0, 1.0):
        dp, dd = step(system, damping)
        assert bool(jnp.all(jnp.isfinite(dp)))
        np.testing.assert_array_equal(dd[0][:5], 0.0)
        assert float(jnp.max(jnp.abs(dd[0][5:]))) > 0
