"""Differentiable structured least squares in JAX (a dense bundle adjustment's solver).

Imports only JAX; nothing from :mod:`dtvsfm_jax`. The public names are re-exported here
(``__all__``); the submodules say how each piece works:

* :mod:`solvers.structured_problem`: "few globals + one scalar local per site" objectives
  (:class:`StructuredProblem`, :class:`ProblemData`, :class:`Variables`; site groups
  without locals too) and their arrowhead linearisations by autodiff (Gauss-Newton and
  exact Hessian).
* :mod:`solvers.manifold`: :class:`Manifold`, what the solver asks of the globals (the
  tangent dimension and a retraction).
* :mod:`solvers.pose_and_extras`: :class:`PoseAndExtras`, a pose on SE(3) plus extra
  Euclidean globals, with the left retraction.
* :mod:`solvers.arrowhead`: :class:`ArrowheadSystem`, its damping and Schur reduction
  (the pieces a problem's closed-form fast path reuses).
* :mod:`solvers.levenberg_marquardt`: :class:`LevenbergMarquardt`, the iteration (fixed or
  tolerance mode), and its :class:`Solution`.
* :mod:`solvers.adjoints`: :class:`Unrolled` and :class:`Implicit` differentiation, each an
  :class:`AbstractAdjoint` that runs the loop the way its derivatives need.
* :mod:`solvers.least_squares`: :func:`solve` ``(problem, x0, data, solver, adjoint)``.
* :mod:`solvers.status`: :class:`Status`, how a solve ended (an ``int32`` code inside ``jit``).

Two modules are used by name rather than re-exported: :mod:`solvers.lie` (SO(3), SE(3))
and :mod:`solvers.compilation` (XLA compiler options for programs containing the solver,
and a ``jit`` that applies them).
"""

from solvers.adjoints import AbstractAdjoint, Hessian, Implicit, Unrolled
from solvers.arrowhead import (ArrowheadSystem, damp, damp_local, global_damping, newton_step, schur_complement,
                               solve_arrowhead, solve_reduced)
from solvers.least_squares import solve
from solvers.levenberg_marquardt import LevenbergMarquardt, LMState, LoopMode, Solution
from solvers.manifold import Manifold
from solvers.pose_and_extras import PoseAndExtras
from solvers.status import Status
from solvers.structured_problem import (ProblemData, StructuredProblem, Trial, Variables, exact_system,
                                        gauss_newton_system, tangent_cost, tangent_gradient)

__all__ = [
    "AbstractAdjoint",
    "ArrowheadSystem",
    "Hessian",
    "Implicit",
    "LMState",
    "LevenbergMarquardt",
    "LoopMode",
    "Manifold",
    "PoseAndExtras",
    "ProblemData",
    "Solution",
    "Status",
    "StructuredProblem",
    "Trial",
    "Unrolled",
    "Variables",
    "damp",
    "damp_local",
    "exact_system",
    "gauss_newton_system",
    "global_damping",
    "newton_step",
    "schur_complement",
    "solve",
    "solve_arrowhead",
    "solve_reduced",
    "tangent_cost",
    "tangent_gradient",
]
