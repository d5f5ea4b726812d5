"""The two-view WBA objective as a jaxls problem: the jaxls peer of ``solver_speed.py``.

jaxls (sparse nonlinear least squares in JAX) is not a dependency of the project; it is
installed from its snapshot into a benchmark environment with
``pip install ../shared/peers/jaxls``. This module imports it at load time:
``solver_speed.py`` imports the module only once ``jaxls`` is importable.

Variables: the pose, a :class:`jaxls.SE3Var` (a ``jaxlie.SE3``, jaxls' retraction
``T <- T exp(xi)``, a right update where ours is a left one: the same manifold and the
same objective), and one :class:`DepthVar` per site and direction (ids ``0 .. n-1`` for
the reference view's depths, ``n .. 2n-1`` for the source view's), additive and clamped
below at ``min_depth`` as ours are. Costs, batched, each evaluating the residual functions
of :func:`dtvsfm_jax.wba.wba_problem` (so the objective is ours by construction; this
module maps the variables and the data):

* per reference site ``sqrt(w) (q - pi(K (R Z_r K^{-1} p + t)))``, zero for ``z <= min_depth``;
* per source site the same with ``T^{-1}`` and ``Z_s``;
* the gauge prior ``sqrt(mu) (|t|^2 - 1) / 2`` on the pose.

jaxls minimises ``sum r^2``; the objective we report is ``1/2 sum r^2``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jaxlie
import jaxls

from dtvsfm_jax.wba import WBAConfig, WBAPrior
from solvers import PoseAndExtras

#: The lower clamp of the depths (ours: :attr:`WBAConfig.min_depth`).
MIN_DEPTH = WBAConfig().min_depth


def _clamped_add(depth, delta):
    """``max(Z + dZ, min_depth)``: the depth retraction (ours clamps its depths the same way).

    Written as a ``where`` that keeps ``Z + dZ`` at the bound, so that the Jacobian of a
    depth sitting on the bound is 1 (``jnp.maximum`` would halve it there).
    """
    moved = depth + delta[0]
    return jnp.where(moved >= MIN_DEPTH, moved, jnp.asarray(MIN_DEPTH, moved.dtype))


class DepthVar(jaxls.Var[jax.Array], default_factory=lambda: jnp.ones(()), retract_fn=_clamped_add,
               tangent_dim=1):
    """One site's depth, a scalar."""


#: jaxls' autodiff mode of the cost Jacobians: forward (seven JVPs per cost). The default
#: ("auto") picks reverse mode for these costs (2 residuals, 7 tangent dimensions), whose
#: transposed gathers (jaxlie's quaternion products) become scatters, slow on the CPU: the
#: solve takes about twice as long.
JAC_MODE = "forward"


def _pose_of(values, pose_var):
    """Our pose (a 4x4 matrix) of a jaxls SE3 value, assembled without the index updates of
    ``jaxlie.SE3.as_matrix`` (scatters, slow on the CPU, in every cost's Jacobian)."""
    T = values[pose_var]
    top = jnp.concatenate([T.rotation().as_matrix(), T.translation()[:, None]], axis=1)
    return PoseAndExtras(jnp.concatenate([top, jnp.eye(1, 4, 3, dtype=top.dtype)], axis=0), jnp.zeros((0,), top.dtype))


def _costs(problem, sites, weights, K, prior, n):
    """The batched jaxls costs of both directions and the gauge prior (module docstring)."""
    forward_fn, backward_fn = problem.residual_fns

    @jaxls.Cost.factory(jac_mode=JAC_MODE)
    def forward_site(values, pose_var, depth_var, site, sqrt_w, K):
        return sqrt_w * forward_fn(_pose_of(values, pose_var), values[depth_var], tuple(site), (K, K))

    @jaxls.Cost.factory(jac_mode=JAC_MODE)
    def backward_site(values, pose_var, depth_var, site, sqrt_w, K):
        return sqrt_w * backward_fn(_pose_of(values, pose_var), values[depth_var], tuple(site), (K, K))

    @jaxls.Cost.factory(jac_mode=JAC_MODE)
    def gauge_prior(values, pose_var, sqrt_mu):  # known intrinsics: the priors are the gauge's alone
        return problem.prior_fn(_pose_of(values, pose_var),
                                WBAPrior(sqrt_mu, jnp.zeros_like(sqrt_mu), jnp.zeros((0,), sqrt_mu.dtype)))

    pose_var = jaxls.SE3Var(0)
    ids = jnp.arange(2 * n)
    return [forward_site(pose_var, DepthVar(ids[:n]), jnp.stack(sites[0], axis=-1), jnp.sqrt(weights[0]), K[None]),
            backward_site(pose_var, DepthVar(ids[n:]), jnp.stack(sites[1], axis=-1), jnp.sqrt(weights[1]), K[None]),
            gauge_prior(pose_var, prior.sqrt_mu)], [pose_var, DepthVar(ids)]


def jaxls_problem(K, sites, weights, prior, problem):
    """The analyzed jaxls problem of :func:`solver_speed.objective_data`'s pieces.

    The depths are eliminated by the Schur complement (``schur_elimination=(DepthVar,)``,
    what jaxls' ``"auto"`` picks too: every cost touches one depth), leaving the 6x6
    reduced pose system.
    """
    costs, variables = _costs(problem, sites, weights, K, prior, sites[0][0].shape[0])
    return jaxls.LeastSquaresProblem(costs, variables).analyze(schur_elimination=(DepthVar,))


def values_at(T, depth_r, depth_s):
    """jaxls variable values: pose ``T`` (4x4, projected onto SE(3) by jaxlie), the depths of both views."""
    depths = jnp.concatenate([depth_r, depth_s])
    return jaxls.VarValues.make([jaxls.SE3Var(0).with_value(jaxlie.SE3.from_matrix(T)),
                                 DepthVar(jnp.arange(depths.shape[0])).with_value(depths)])


def cost(analyzed, values):
    """``1/2 sum r^2`` of the jaxls residual vector at ``values`` (our objective's scale)."""
    r = analyzed.compute_residual_vector(values)
    return 0.5 * jnp.sum(r * r)


def solve_fn(linear_solver, max_iterations):
    """``(analyzed, initial) -> (values, iterations)``: jaxls' Levenberg-Marquardt (default trust region).

    At most ``max_iterations`` steps (jaxls counts every trial step, rejected ones
    included), its default early termination (relative cost change 1e-5, gradient and
    parameter tolerances), quiet.
    """
    termination = jaxls.TerminationConfig(max_iterations=max_iterations)

    def solve(analyzed, initial):
        values, summary = analyzed.solve(initial, linear_solver=linear_solver, trust_region=jaxls.TrustRegionConfig(),
                                         termination=termination, verbose=False, return_summary=True)
        return values, summary.iterations
    return solve


def quiet():
    """Silence jaxls' log (``analyze`` reports its problem and elimination plan on loguru)."""
    from loguru import logger
    logger.disable("jaxls")
