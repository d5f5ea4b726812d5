"""Settings of the two-view weighted bundle adjustment (:func:`dtvsfm_jax.wba.solve_wba`)."""

from __future__ import annotations

import dataclasses

from dtvsfm_jax.geometry import MIN_DEPTH
from solvers import Implicit, LevenbergMarquardt, Unrolled


@dataclasses.dataclass(frozen=True)
class WBAConfig:
    """Settings of :func:`solve_wba` (static).

    Attributes:
      iterations: Gauss-Newton / LM iterations (the bound in tolerance mode).
      mode: "fixed" (``lax.scan``, exactly ``iterations``) or "tolerance" (``while_loop``).
      damping: "levenberg_marquardt" (adaptive, steps accepted only if the cost drops) or
        "gauss_newton" (fixed ``initial_damping``, every finite step taken).
      initial_damping, damping_increase, damping_decrease: the LM schedule. A rejected
        step doubles the damping and an accepted one halves it. The classic x10 / x0.1
        swings made the solve alternate rejected and accepted steps from a triangulated
        start and crawl (pose errors still falling after 40 iterations on synthetic
        pairs); on the benchmark problems of ``benchmarks/solver_speed.py`` both
        schedules reach the same cost in 10 iterations.
      rtol, atol: convergence test on the cost (see :mod:`solvers.levenberg_marquardt`).
      adjoint: "implicit" or "unrolled" (:mod:`solvers.adjoints`).
      implicit_hessian: "exact" or "gauss_newton" Hessian in the implicit adjoint.
      gauge: "unit_translation", the only gauge (module docstring).
      gauge_weight: relative stiffness of the gauge prior.
      min_depth: lower clamp of the depths and the in-front test.
      jacobian: "closed_form" or "autodiff" (reference).
      min_parallax_px: threshold of the ``parallax_ok`` flag (pixels).
    """

    iterations: int = 10
    mode: str = "fixed"
    damping: str = "levenberg_marquardt"
    initial_damping: float = 1e-4
    damping_increase: float = 2.0
    damping_decrease: float = 0.5
    rtol: float = 1e-10
    atol: float = 0.0
    adjoint: str = "implicit"
    implicit_hessian: str = "exact"
    gauge: str = "unit_translation"
    gauge_weight: float = 1.0
    min_depth: float = MIN_DEPTH
    jacobian: str = "closed_form"
    min_parallax_px: float = 0.5

    def __post_init__(self):
        choices = {"damping": ("levenberg_marquardt", "gauss_newton"), "adjoint": ("implicit", "unrolled"),
                   "gauge": ("unit_translation",), "jacobian": ("closed_form", "autodiff")}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"WBAConfig.{name} must be one of {allowed}, got {getattr(self, name)!r}")

    def solver(self) -> LevenbergMarquardt:
        return LevenbergMarquardt(max_iterations=self.iterations, mode=self.mode,
                                  adaptive_damping=self.damping == "levenberg_marquardt",
                                  initial_damping=self.initial_damping, damping_increase=self.damping_increase,
                                  damping_decrease=self.damping_decrease, rtol=self.rtol, atol=self.atol)

    def differentiation(self):
        return Unrolled() if self.adjoint == "unrolled" else Implicit(hessian=self.implicit_hessian)
