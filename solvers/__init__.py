"""Differentiable least squares for dense bundle adjustment, in JAX.

Imports only JAX (and optimistix / lineax); nothing from :mod:`dtvsfm_jax`.

* :mod:`solvers.lie`: SO(3), SE(3).
* :mod:`solvers.global_params`: pose on SE(3) plus extra globals, left retraction.
* :mod:`solvers.structured_problem`: "few globals + one scalar local per site" objectives,
  their arrowhead linearisations by autodiff (Gauss-Newton and exact Hessian).
* :mod:`solvers.arrowhead`: the arrowhead normal equations, damping, Schur reduction.
* :mod:`solvers.levenberg_marquardt`: the iteration (fixed or tolerance mode).
* :mod:`solvers.adjoints`: ``Unrolled()`` and ``Implicit()`` differentiation.
* :mod:`solvers.least_squares`: ``solve(problem, x0, data, solver, adjoint)``.
* :mod:`solvers.status`: termination codes.
* :mod:`solvers.compilation`: XLA compiler options for programs containing the solver, ``jit``.
"""
