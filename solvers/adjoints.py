"""How a solve is differentiated, chosen separately from how it is solved.

An adjoint is an :class:`AbstractAdjoint`; its ``apply(solver, problem, x0, data)`` runs
the solver's loop in the way its derivatives need and returns the :class:`Solution`
whose ``x`` carries them (optimistix's ``adjoint.apply``). :func:`solvers.solve` only
dispatches to it. The two adjoints:

* :class:`Unrolled`: reverse-mode differentiation through every iteration of the loop
  (the derivative of what was computed, converged or not; also with respect to the
  initial point). Iterating past convergence makes it tend to the implicit derivative
  only while steps keep being taken: a Levenberg-Marquardt step rejected at round-off
  level passes the previous derivative through unchanged, so for "unrolled at
  convergence" use Gauss-Newton steps (``adaptive_damping=False``).
* :class:`Implicit`: the implicit function theorem at the returned solution ``x*``. With
  ``F(x, theta) = grad_x f(x (+) 0; theta)`` (tangent coordinates, so the globals stay on
  their manifold) and ``F(x*, theta) = 0``, a perturbation ``x* (+) eps(theta)`` satisfies
  ``d eps / d theta = -H^{-1} dF/d theta`` with ``H = d^2 f / d eps^2`` at ``x*``. (The
  second-order difference between ``(x (+) eps) (+) delta`` and ``x (+) (eps + delta)`` is
  multiplied by the gradient, which vanishes at ``x*``.) The vector-Jacobian product is
  therefore::

      eps_bar   = cotangent of the output pulled back to tangent coordinates at x*
      H y       = eps_bar                 (one arrowhead solve, Schur-reduced)
      theta_bar = -(dF/d theta)^T y       (a VJP of the gradient with respect to the data)

  ``theta`` is the problem data (site data, weights, shared and prior data); the initial
  point gets a zero gradient (a minimiser does not depend on where the search started).
  It is exact only at a minimum: use ``LoopMode.TOLERANCE`` or enough iterations. ``H`` is
  the exact Hessian by default (``Hessian.EXACT``), which gives exact gradients also
  when residuals do not vanish at the solution; ``Hessian.GAUSS_NEWTON`` drops the
  ``sum w r d^2 r`` terms and is exact only for zero-residual solutions. ``H`` must be
  non-singular: any gauge freedom of the objective has to be fixed by the prior
  (:mod:`solvers.structured_problem`); locals without data (zero weight) get the damping
  ridge of :mod:`solvers.arrowhead` and a zero adjoint.
"""

from __future__ import annotations

import abc
import dataclasses
import enum
import functools

import jax
import jax.numpy as jnp

from solvers.arrowhead import damp, solve_arrowhead
from solvers.levenberg_marquardt import LevenbergMarquardt, Solution
from solvers.structured_problem import (ProblemData, StructuredProblem, Variables, exact_system,
                                        gauss_newton_system, tangent_gradient)


class AbstractAdjoint(abc.ABC):
    """How :func:`solvers.solve` runs a solver and differentiates ``solution.x``."""

    @abc.abstractmethod
    def apply(self, solver: LevenbergMarquardt, problem: StructuredProblem, x0: Variables,
              data: ProblemData) -> Solution:
        """Minimise ``problem`` from ``x0`` with ``solver``; ``solution.x`` has this adjoint's derivatives."""


@dataclasses.dataclass(frozen=True)
class Unrolled(AbstractAdjoint):
    """Backpropagate through the iterations."""

    def apply(self, solver: LevenbergMarquardt, problem: StructuredProblem, x0: Variables,
              data: ProblemData) -> Solution:
        """The solver's loop as a reverse-differentiable scan."""
        return solver.run(problem, x0, data, differentiable=True)


class Hessian(str, enum.Enum):
    """The Hessian of the implicit adjoint: exact, or Gauss-Newton (module docstring)."""

    EXACT = "exact"
    GAUSS_NEWTON = "gauss_newton"


@dataclasses.dataclass(frozen=True)
class Implicit(AbstractAdjoint):
    """Implicit function theorem at the solution; ``hessian`` a :class:`Hessian`."""

    hessian: Hessian = Hessian.EXACT

    def __post_init__(self):
        if not isinstance(self.hessian, Hessian):
            raise TypeError(f"hessian must be a Hessian (EXACT or GAUSS_NEWTON), got {self.hessian!r}")

    def apply(self, solver: LevenbergMarquardt, problem: StructuredProblem, x0: Variables,
              data: ProblemData) -> Solution:
        """The loop without derivatives, then the identity on ``x*`` whose VJP is the implicit one."""
        solution = solver.run(problem, jax.lax.stop_gradient(x0), jax.lax.stop_gradient(data))
        solution = jax.tree_util.tree_map(jax.lax.stop_gradient, solution)
        return solution._replace(x=_implicit_solution(problem, self, solution.x, data))


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _implicit_solution(problem: StructuredProblem, adjoint: Implicit, x_star: Variables,
                       data: ProblemData) -> Variables:
    """Identity on ``x_star`` whose VJP with respect to ``data`` is the implicit one above."""
    return x_star


def _implicit_fwd(problem: StructuredProblem, adjoint: Implicit, x_star: Variables, data: ProblemData):
    return x_star, (x_star, data)


def _implicit_bwd(problem: StructuredProblem, adjoint: Implicit, residuals: tuple[Variables, ProblemData],
                  x_bar: Variables) -> tuple[Variables, ProblemData]:
    x_star, data = residuals
    dtype = x_star.dtype
    dp0 = jnp.zeros(x_star.globals.tangent_dim, dtype)
    _, pull_globals = jax.vjp(x_star.globals.retract, dp0)
    (eps_bar_p,) = pull_globals(x_bar.globals)
    eps_bar_d = tuple(x_bar.locals)
    if adjoint.hessian is Hessian.EXACT:
        system = exact_system(problem, x_star, data)
    else:
        system, _ = gauss_newton_system(problem, x_star, data)
    y_p, y_d = solve_arrowhead(damp(system, jnp.zeros((), dtype)), eps_bar_p, eps_bar_d)
    _, pull_data = jax.vjp(lambda theta: tangent_gradient(problem, x_star, theta), data)
    (data_bar,) = pull_data((-y_p, tuple(-y for y in y_d)))
    return jax.tree_util.tree_map(jnp.zeros_like, x_star), data_bar


_implicit_solution.defvjp(_implicit_fwd, _implicit_bwd)
