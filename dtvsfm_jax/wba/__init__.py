"""The paper's weighted bundle adjustment of two views (its Eqs. 4 to 7), on :mod:`solvers`.

* :mod:`.bundle_adjustment`: the residuals of both directions, the gauge prior, the
  problem on :mod:`solvers` and :func:`solve_wba` / :func:`solve_wba_dense`;
* :mod:`.closed_form`: the same Gauss-Newton blocks in closed form, structure of arrays
  (the fast path; the tests compare it with the autodiff reference);
* :mod:`.config`: :class:`WBAConfig` and the WBA's solver settings :data:`WBA_SOLVER`;
* :mod:`.covariance`: the pose covariance at the solution (:class:`PoseUncertainty`);
* :mod:`.calibration`: unknown focal lengths as globals (the modes, ``K(f)``, the prior).
"""

from dtvsfm_jax.wba.bundle_adjustment import (WBAPrior, WBAResult, gauge_strength, solve_wba, solve_wba_dense, wba_prior,
                                              wba_problem)
from dtvsfm_jax.wba.config import WBA_SOLVER, WBAConfig
from dtvsfm_jax.wba.covariance import PoseUncertainty

__all__ = ["WBA_SOLVER", "PoseUncertainty", "WBAConfig", "WBAPrior", "WBAResult", "gauge_strength", "solve_wba",
           "solve_wba_dense", "wba_prior", "wba_problem"]
