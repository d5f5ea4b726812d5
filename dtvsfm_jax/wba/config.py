"""Settings of the two-view weighted bundle adjustment (:func:`dtvsfm_jax.wba.solve_wba`)."""

from __future__ import annotations

import dataclasses

from dtvsfm_jax.geometry import MIN_DEPTH
from dtvsfm_jax.wba.calibration import CALIBRATIONS
from solvers import AbstractAdjoint, Implicit, LevenbergMarquardt, LoopMode

#: The WBA's Levenberg-Marquardt: 10 iterations of ``lax.scan``, damping from ``1e-4``,
#: doubled after a rejected step and halved after an accepted one. The classic x10 / x0.1
#: swings made the solve alternate rejected and accepted steps from a triangulated start
#: and crawl (pose errors still falling after 40 iterations on synthetic pairs); on the
#: benchmark problems of ``benchmarks/solver_speed.py`` both schedules reach the same cost
#: in 10 iterations. Variants: ``dataclasses.replace(WBA_SOLVER, max_iterations=5)``.
WBA_SOLVER = LevenbergMarquardt(max_iterations=10, mode=LoopMode.FIXED, initial_damping=1e-4, damping_increase=2.0,
                                damping_decrease=0.5, rtol=1e-10, atol=0.0)


@dataclasses.dataclass(frozen=True)
class WBAConfig:
    """Settings of :func:`solve_wba` (static, hashable).

    Attributes:
      solver: the :class:`solvers.LevenbergMarquardt` (iterations, fixed or tolerance
        mode, damping schedule, convergence test); :data:`WBA_SOLVER` by default.
      adjoint: how the solution is differentiated, :class:`solvers.Implicit` (default) or
        :class:`solvers.Unrolled`.
      gauge_weight: relative stiffness of the gauge prior (:mod:`.bundle_adjustment`).
      min_depth: lower clamp of the depths and the in-front test.
      jacobian: "closed_form" or "autodiff" (reference).
      min_parallax_px: threshold of the ``parallax_ok`` flag (pixels).
      min_site_parallax_px: a site's depth counts as determined by its flow where its
        translational parallax is at least this (pixels;
        :func:`dtvsfm_jax.wba.closed_form.depth_determined`).
      calibration: "known" (``K_r``, ``K_s`` fixed), "shared_focal" or "two_focals"
        (:mod:`dtvsfm_jax.wba.calibration`).
      focal_prior_weight: strength of the weak focal prior, per unit of total weight
        (:mod:`dtvsfm_jax.wba.calibration`); unused where K is known.
      correlation_radius_px: the largest lag (pixels, each axis) over which the
        residuals' correlation area is summed where the sites are a pixel grid
        (:mod:`dtvsfm_jax.wba.residual_correlation`); 0 keeps the covariance of
        independent residuals.
    """

    solver: LevenbergMarquardt = WBA_SOLVER
    adjoint: AbstractAdjoint = Implicit()
    gauge_weight: float = 1.0
    min_depth: float = MIN_DEPTH
    jacobian: str = "closed_form"
    min_parallax_px: float = 0.5
    min_site_parallax_px: float = 1.0
    calibration: str = "known"
    focal_prior_weight: float = 1e-4
    correlation_radius_px: int = 16

    def __post_init__(self):
        if self.jacobian not in ("closed_form", "autodiff"):
            raise ValueError(f"WBAConfig.jacobian must be 'closed_form' or 'autodiff', got {self.jacobian!r}")
        if self.calibration not in CALIBRATIONS:
            raise ValueError(f"WBAConfig.calibration must be one of {CALIBRATIONS}, got {self.calibration!r}")
        if not self.min_site_parallax_px >= 0:
            raise ValueError(f"WBAConfig.min_site_parallax_px must be non-negative, got {self.min_site_parallax_px}")
        if not self.focal_prior_weight > 0:
            raise ValueError(f"WBAConfig.focal_prior_weight must be positive, got {self.focal_prior_weight}")
        if not (isinstance(self.correlation_radius_px, int) and self.correlation_radius_px >= 0):
            raise ValueError(f"WBAConfig.correlation_radius_px must be a non-negative integer, "
                             f"got {self.correlation_radius_px!r}")
