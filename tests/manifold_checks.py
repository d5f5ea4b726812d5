"""One property check of the :class:`solvers.Manifold` interface, run on every implementation.

For a point ``G``, a residual ``r`` of the globals and a constraint ``c`` that is zero on
the manifold (float64):

* ``G.retract(0) = G``;
* ``G.retract(dp)`` stays on the manifold for random and large ``dp``;
* the chart has full rank: the Jacobian of ``G.retract`` at 0 has rank ``G.tangent_dim``;
* the tangent Jacobian ``d r(G.retract(dp)) / d dp`` at 0, by forward mode (as the solver
  linearises), equals central finite differences, and is finite.
"""

import jax
import jax.numpy as jnp
import numpy as np


def check_manifold(point, residual, constraint, seed=0, step=1e-6):
    P = point.tangent_dim
    dtype = jax.tree_util.tree_leaves(point)[0].dtype
    zero = jnp.zeros(P, dtype)
    for a, b in zip(jax.tree_util.tree_leaves(point.retract(zero)), jax.tree_util.tree_leaves(point)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-15)
    rng = np.random.default_rng(seed)
    for scale in (1e-8, 0.1, 1.5):
        moved = point.retract(jnp.asarray(scale * rng.normal(size=P), dtype))
        np.testing.assert_allclose(constraint(moved), 0.0, atol=1e-12)

    def flat(dp):
        return jnp.concatenate([leaf.ravel() for leaf in jax.tree_util.tree_leaves(point.retract(dp))])

    assert int(np.linalg.matrix_rank(np.asarray(jax.jacfwd(flat)(zero)), tol=1e-9)) == P

    tangent_residual = lambda dp: residual(point.retract(dp))  # noqa: E731
    J = np.asarray(jax.jit(jax.jacfwd(tangent_residual))(zero))
    columns = [(tangent_residual(step * e) - tangent_residual(-step * e)) / (2 * step) for e in jnp.eye(P, dtype=dtype)]
    assert np.all(np.isfinite(J)) and np.max(np.abs(J)) > 1e-3
    np.testing.assert_allclose(J, np.stack(columns, axis=-1), rtol=1e-6, atol=1e-8 * np.max(np.abs(J)))
