"""Entry point: solve a :class:`StructuredProblem` and differentiate it as asked.

``solve(problem, x0, data, solver, adjoint)`` returns ``adjoint.apply(solver, problem, x0,
data)``: the adjoint (:mod:`solvers.adjoints`) runs ``solver``'s loop and decides how
``solution.x`` is differentiated, through the loop (:class:`Unrolled`) or by the implicit
function theorem at the solution (:class:`Implicit`). Cost, history and status are data.
"""

from __future__ import annotations

from solvers.adjoints import AbstractAdjoint, Implicit
from solvers.levenberg_marquardt import LevenbergMarquardt, Solution
from solvers.structured_problem import ProblemData, StructuredProblem, Variables


def solve(problem: StructuredProblem, x0: Variables, data: ProblemData,
          solver: LevenbergMarquardt = LevenbergMarquardt(), adjoint: AbstractAdjoint = Implicit()) -> Solution:
    """Minimise ``problem`` from ``x0`` (see the module docstring)."""
    return adjoint.apply(solver, problem, x0, data)
