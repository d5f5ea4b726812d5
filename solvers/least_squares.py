"""Entry point: solve a :class:`StructuredProblem` and differentiate it as asked.

``solve(problem, x0, data, solver, adjoint)`` runs ``solver.run``
and returns its :class:`Solution`. Only ``solution.x`` carries derivatives:
with :class:`Unrolled` through the loop, with :class:`Implicit` by the implicit function
theorem at the solution (:mod:`solvers.adjoints`); cost, history and status are data.
"""

from __future__ import annotations

import jax

from solvers.adjoints import Implicit, Unrolled, _implicit_solution
from solvers.levenberg_marquardt import LevenbergMarquardt, Solution
from solvers.structured_problem import ProblemData, StructuredProblem, Variables


def solve(problem: StructuredProblem, x0: Variables, data: ProblemData,
          solver: LevenbergMarquardt = LevenbergMarquardt(), adjoint=Implicit()) -> Solution:
    """Minimise ``problem`` from ``x0``; see the module docstring."""
    if isinstance(adjoint, Unrolled):
        return solver.run(problem, x0, data, differentiable=True)
    if not isinstance(adjoint, Implicit):
        raise TypeError(f"adjoint must be Unrolled() or Implicit(), got {adjoint!r}")
    solution = solver.run(problem, jax.lax.stop_gradient(x0), jax.lax.stop_gradient(data))
    solution = jax.tree_util.tree_map(jax.lax.stop_gradient, solution)
    return solution._replace(x=_implicit_solution(problem, adjoint, solution.x, data))
