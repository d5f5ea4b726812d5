"""A structured least-squares problem: a few globals plus one scalar local per residual site.

Objective (site groups ``g`` with a local parameter, groups ``h`` without, sites ``i`` of
a group, weights ``w_i >= 0``)::

    f(x) = 1/2 sum_g sum_i w_i |r_g(G, d_i, s_i, c_g)|^2 + 1/2 sum_h sum_i w_i |q_h(G, s_i, c_h)|^2
           + 1/2 |r_prior(G, c_prior)|^2

* ``G`` the globals, a :class:`solvers.Manifold` (:class:`solvers.PoseAndExtras`, say),
  tangent ``dp`` ``(P,)``.
* ``d_i`` the scalar local parameter of site ``i`` of a group ``g`` (a depth), ``s_i`` the
  site's data (a pytree of arrays whose leading axis runs over the group's sites), ``c``
  data shared by every site of the group (intrinsics, say). ``r_g`` and ``q_h`` return an
  ``(m,)`` residual.
* The groups ``h`` observe the globals only (correspondences that constrain a pose, say):
  they add to ``H_pp`` and ``g_p`` and have no local block.
* ``r_prior`` (optional) depends on the globals only, so the Hessian stays an arrowhead
  (:mod:`solvers.arrowhead`); it is where a gauge is fixed.

Variables ``x = Variables(G, d)`` are updated by the retraction ``x (+) (dp, dd) =
(G.retract(dp), max(d + dd, local_lower_bound))``.

Linearisations (all in tangent coordinates at ``x``, ``F(dp, dd) = f(x (+) (dp, dd))``):

* :func:`gauss_newton_system`: ``J`` by forward-mode autodiff of the residuals;
  ``H_pp = sum w J_p^T J_p + J_prior^T J_prior`` (over every group),
  ``H_pd[:, i] = w_i J_p^T J_d``, ``H_dd[i] = w_i J_d^T J_d``, ``g = sum w J^T r``.
* :func:`exact_system`: the exact Hessian of ``F`` at 0, including the second-order terms
  ``sum w r . d^2 r``. Each site still couples only the globals and its own local, so it
  is an arrowhead too. At a minimum with nonzero residuals only this one gives exact
  implicit gradients; the Gauss-Newton matrix suffices where the residuals vanish at the
  solution (or where only ``J^T r``-first-order accuracy is wanted).

What the solver asks of a problem (:class:`solvers.LevenbergMarquardt`; ``lambda`` the
damping of :mod:`solvers.arrowhead`):

* :meth:`StructuredProblem.global_step`: the globals' part ``dp`` of the damped step at
  ``x``, from the Schur-reduced system (the locals' part is left to the next call);
* :meth:`StructuredProblem.trial`: given ``dp`` (computed at ``x`` with ``lambda``), the
  back-substituted ``dd``, the trial point ``x' = x (+) (dp, dd)``, ``f(x')``, and the
  next global step at ``x'`` for ``lambda'`` (used if ``x'`` is accepted). A fused
  implementation does all of it in one pass over the sites.

The implementations here, from :func:`gauss_newton_system`, are the reference; a problem
may supply ``linearize_fn`` / ``cost_fn`` / ``global_step_fn`` / ``trial_fn``
(closed-form, faster) that must return the same Gauss-Newton system, cost, step and
trial for the same arguments.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp

from solvers.arrowhead import ArrowheadSystem, back_substitute, damp, schur_complement, solve_reduced
from solvers.manifold import Manifold


class Variables(NamedTuple):
    """The unknowns: ``globals`` (a :class:`Manifold`), ``locals`` (one ``(N_g,)`` per group with locals)."""

    globals: Manifold
    locals: tuple[jax.Array, ...]

    @property
    def dtype(self) -> jnp.dtype:
        """The working dtype, that of the globals."""
        return jnp.result_type(*jax.tree_util.tree_leaves(self.globals))


class ProblemData(NamedTuple):
    """Everything the objective depends on besides the variables (all float arrays).

    ``sites``, ``weights`` and ``shared`` are tuples with one entry per site group: those
    of :attr:`StructuredProblem.residual_fns` first, then those of
    :attr:`StructuredProblem.global_residual_fns`; ``prior`` is passed to ``prior_fn``.
    """

    sites: tuple[Any, ...]  # per group: a pytree of arrays with leading axis N_g
    weights: tuple[jax.Array, ...]  # per group: (N_g,)
    shared: tuple[Any, ...]  # per group: a pytree of arrays
    prior: Any = None


class Trial(NamedTuple):
    """What :meth:`StructuredProblem.trial` returns.

    ``x`` the trial point ``x (+) (dp, dd)``; ``cost`` ``f`` there (a scalar);
    ``local_step`` ``max_i |d'_i - d_i| / (1 + |d_i|)`` over every group (a scalar, 0
    without locals; the step actually taken, after the lower clamp); ``next_step`` the globals' part ``dp'`` ``(P,)`` of the damped step at the trial point.
    """

    x: Variables
    cost: jax.Array
    local_step: jax.Array
    next_step: jax.Array


@dataclasses.dataclass(frozen=True)
class StructuredProblem:
    """The residual functions (static); see the module docstring.

    The solver asks a problem for :meth:`cost`, :meth:`global_step` and :meth:`trial`
    (module docstring).

    Attributes:
      residual_fns: one ``r(globals, local, site_data, shared) -> (m,)`` per site group
        with a local parameter, written for one site (they are vmapped).
      global_residual_fns: one ``q(globals, site_data, shared) -> (m,)`` per site group
        without a local parameter, written for one site.
      prior_fn: optional ``r_prior(globals, prior_data) -> (q,)``.
      local_lower_bound: lower clamp applied to the locals after each update (a minimum
        depth), or None.
      linearize_fn: optional replacement of :func:`gauss_newton_system`,
        ``(x, data) -> (ArrowheadSystem, cost)``.
      cost_fn: optional replacement of the cost from the residual functions,
        ``(x, data) -> f(x)``; differentiable twice (the exact Hessian and the implicit
        adjoint differentiate it, through :func:`tangent_cost`).
      global_step_fn: optional ``(x, data, damping) -> dp`` (:meth:`global_step`).
      trial_fn: optional ``(x, data, dp, damping, next_damping) -> Trial`` (:meth:`trial`).
    """

    residual_fns: tuple[Callable, ...]
    global_residual_fns: tuple[Callable, ...] = ()
    prior_fn: Callable | None = None
    local_lower_bound: float | None = None
    linearize_fn: Callable | None = None
    cost_fn: Callable | None = None
    global_step_fn: Callable | None = None
    trial_fn: Callable | None = None

    def retract(self, x: Variables, dp: jax.Array, dd: tuple[jax.Array, ...]) -> Variables:
        """``x (+) (dp, dd)`` for ``dp`` ``(P,)`` and ``dd`` a tuple of ``(N_g,)``."""
        locals_ = tuple(d + delta for d, delta in zip(x.locals, dd))
        if self.local_lower_bound is not None:
            locals_ = tuple(jnp.maximum(d, jnp.asarray(self.local_lower_bound, d.dtype)) for d in locals_)
        return Variables(x.globals.retract(dp), locals_)

    def cost(self, x: Variables, data: ProblemData) -> jax.Array:
        """``f(x)`` (a scalar), by ``cost_fn`` where the problem supplies one."""
        if self.cost_fn is not None:
            return self.cost_fn(x, data)
        return _reference_cost(self, x, data)

    def global_step(self, x: Variables, data: ProblemData, damping: jax.Array) -> jax.Array:
        """``dp`` ``(P,)``, the globals' part of the damped Gauss-Newton step at ``x``."""
        if self.global_step_fn is not None:
            return self.global_step_fn(x, data, damping)
        system, _ = gauss_newton_system(self, x, data)
        return _reduced_step(system, damping)

    def trial(self, x: Variables, data: ProblemData, dp: jax.Array, damping: jax.Array,
              next_damping: jax.Array) -> Trial:
        """The trial point of the step ``dp`` (from :meth:`global_step` with ``damping``) and what follows there.

        ``dd = (-g_d - H_pd^T dp) / H_dd~`` (damped with ``damping``), ``x' = x (+) (dp, dd)``,
        ``f(x')`` and the next ``dp'`` at ``x'`` with ``next_damping``.
        """
        if self.trial_fn is not None:
            return self.trial_fn(x, data, dp, damping, next_damping)
        dd = ()
        if self.residual_fns:
            system, _ = gauss_newton_system(self, x, data)
            dd = back_substitute(damp(system, damping), dp, tuple(-g for g in system.g_d))
        moved = self.retract(x, dp, dd)
        system, cost = gauss_newton_system(self, moved, data)
        local_step = jnp.zeros((), x.dtype)
        for new, old in zip(moved.locals, x.locals):
            local_step = jnp.maximum(local_step, jnp.max(jnp.abs(new - old) / (1.0 + jnp.abs(old)), initial=0.0))
        return Trial(moved, cost, local_step, _reduced_step(system, next_damping))


def _reduced_step(system: ArrowheadSystem, damping: jax.Array) -> jax.Array:
    """``dp`` of the damped step ``H~ [dp; dd] = -g`` (Schur-reduced, without the back-substitution)."""
    S, b = schur_complement(damp(system, damping), -system.g_p, tuple(-g for g in system.g_d))
    return solve_reduced(S, b)


def _local_groups(problem: StructuredProblem, x: Variables, data: ProblemData):
    """``(r_g, d, sites, weights, shared)`` of every group with a local parameter."""
    return zip(problem.residual_fns, x.locals, data.sites, data.weights, data.shared)


def _global_groups(problem: StructuredProblem, data: ProblemData):
    """``(q_h, sites, weights, shared)`` of every group without a local parameter."""
    n = len(problem.residual_fns)
    return zip(problem.global_residual_fns, data.sites[n:], data.weights[n:], data.shared[n:])


def _group_residuals(fn: Callable, globals_: Manifold, locals_: jax.Array, sites, shared) -> jax.Array:
    """The residuals ``(N_g, m)`` of a group with locals, ``fn`` vmapped over its sites."""
    return jax.vmap(fn, in_axes=(None, 0, 0, None))(globals_, locals_, sites, shared)


def _global_group_residuals(fn: Callable, globals_: Manifold, sites, shared) -> jax.Array:
    """The residuals ``(N_h, m)`` of a group without locals, ``fn`` vmapped over its sites."""
    return jax.vmap(fn, in_axes=(None, 0, None))(globals_, sites, shared)


def _group_cost(w: jax.Array, r: jax.Array) -> jax.Array:
    """``1/2 sum_i w_i |r_i|^2`` for ``w`` ``(N,)``, ``r`` ``(N, m)``."""
    return 0.5 * jnp.sum(w * jnp.sum(r * r, axis=-1))


def _reference_cost(problem: StructuredProblem, x: Variables, data: ProblemData) -> jax.Array:
    """``f(x)`` from the residual functions."""
    total = jnp.zeros((), x.dtype)
    for fn, d, s, w, c in _local_groups(problem, x, data):
        total = total + _group_cost(w, _group_residuals(fn, x.globals, d, s, c))
    for fn, s, w, c in _global_groups(problem, data):
        total = total + _group_cost(w, _global_group_residuals(fn, x.globals, s, c))
    if problem.prior_fn is not None:
        r = problem.prior_fn(x.globals, data.prior)
        total = total + 0.5 * jnp.sum(r * r)
    return total


def tangent_cost(problem: StructuredProblem, x: Variables, data: ProblemData, dp: jax.Array,
                 dd: tuple[jax.Array, ...]) -> jax.Array:
    """``F(dp, dd) = f(x (+) (dp, dd))`` without the lower clamp (a smooth chart), by :meth:`StructuredProblem.cost`.

    ``dp`` ``(P,)``, ``dd`` a tuple of ``(N_g,)``.
    """
    moved = Variables(x.globals.retract(dp), tuple(d + delta for d, delta in zip(x.locals, dd)))
    return problem.cost(moved, data)


def tangent_gradient(problem: StructuredProblem, x: Variables,
                     data: ProblemData) -> tuple[jax.Array, tuple[jax.Array, ...]]:
    """``(g_p (P,), g_d tuple of (N_g,)) = grad F(0, 0)``: the Riemannian gradient of ``f`` at ``x``."""
    dp0 = jnp.zeros(x.globals.tangent_dim, x.dtype)
    dd0 = tuple(jnp.zeros_like(d) for d in x.locals)
    return jax.grad(lambda dp, dd: tangent_cost(problem, x, data, dp, dd), argnums=(0, 1))(dp0, dd0)


def _global_blocks(w: jax.Array, J_p: jax.Array, r: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(sum w J_p^T J_p (P, P), sum w J_p^T r (P,))`` for ``J_p`` ``(N, m, P)``, ``r`` ``(N, m)``."""
    return jnp.einsum("n,nmp,nmq->pq", w, J_p, J_p), jnp.einsum("n,nmp,nm->p", w, J_p, r)


def gauss_newton_system(problem: StructuredProblem, x: Variables,
                        data: ProblemData) -> tuple[ArrowheadSystem, jax.Array]:
    """The Gauss-Newton arrowhead system at ``x`` and ``f(x)``, by autodiff (reference)."""
    if problem.linearize_fn is not None:
        return problem.linearize_fn(x, data)
    dtype = x.dtype
    P = x.globals.tangent_dim
    dp0 = jnp.zeros(P, dtype)
    H_pp = jnp.zeros((P, P), dtype)
    g_p = jnp.zeros(P, dtype)
    total = jnp.zeros((), dtype)
    H_pd, H_dd, g_d = [], [], []
    for fn, d, s, w, c in _local_groups(problem, x, data):

        def residuals(dp, locals_, fn=fn, s=s, c=c):
            return _group_residuals(fn, x.globals.retract(dp), locals_, s, c)

        r = residuals(dp0, d)  # (N, m)
        J_p = jax.jacfwd(residuals)(dp0, d)  # (N, m, P)
        _, J_d = jax.jvp(lambda locals_: residuals(dp0, locals_), (d,), (jnp.ones_like(d),))  # (N, m)
        H, g = _global_blocks(w, J_p, r)
        H_pp, g_p = H_pp + H, g_p + g
        H_pd.append(jnp.einsum("n,nmp,nm->pn", w, J_p, J_d))
        H_dd.append(w * jnp.sum(J_d * J_d, axis=-1))
        g_d.append(w * jnp.sum(J_d * r, axis=-1))
        total = total + _group_cost(w, r)
    for fn, s, w, c in _global_groups(problem, data):

        def residuals(dp, fn=fn, s=s, c=c):
            return _global_group_residuals(fn, x.globals.retract(dp), s, c)

        r = residuals(dp0)  # (N, m)
        H, g = _global_blocks(w, jax.jacfwd(residuals)(dp0), r)
        H_pp, g_p = H_pp + H, g_p + g
        total = total + _group_cost(w, r)
    if problem.prior_fn is not None:
        prior = lambda dp: problem.prior_fn(x.globals.retract(dp), data.prior)  # noqa: E731
        r = prior(dp0)
        J = jax.jacfwd(prior)(dp0)
        H_pp = H_pp + J.T @ J
        g_p = g_p + J.T @ r
        total = total + 0.5 * jnp.sum(r * r)
    return ArrowheadSystem(H_pp, tuple(H_pd), tuple(H_dd), g_p, tuple(g_d)), total


def exact_system(problem: StructuredProblem, x: Variables, data: ProblemData) -> ArrowheadSystem:
    """The exact Hessian of ``F`` at 0 as an arrowhead system, and the gradient.

    With ``F`` separable in the locals, ``H_pd = d/d(dp) grad_dd F`` (forward mode over
    the gradient) and ``H_dd[i] = d^2 F / d dd_i^2`` is the directional derivative of
    ``grad_dd F`` along all-ones (the off-diagonal local-local entries are zero).
    """
    dp0 = jnp.zeros(x.globals.tangent_dim, x.dtype)
    dd0 = tuple(jnp.zeros_like(d) for d in x.locals)
    F = lambda dp, dd: tangent_cost(problem, x, data, dp, dd)  # noqa: E731
    grad_p = jax.grad(F, argnums=0)
    grad_d = jax.grad(F, argnums=1)
    H_pp = jax.jacfwd(grad_p)(dp0, dd0)
    g_d, H_dd = jax.jvp(lambda dd: grad_d(dp0, dd), (dd0,), (tuple(jnp.ones_like(d) for d in dd0),))
    H_dp = jax.jacfwd(grad_d, argnums=0)(dp0, dd0)  # tuple of (N_g, P)
    return ArrowheadSystem(H_pp, tuple(h.T for h in H_dp), tuple(H_dd), grad_p(dp0, dd0), tuple(g_d))
