"""The covariance of the globals (pose, focal lengths) at a bundle adjustment's solution.

Model. The weighted residuals are independent and Gaussian up to one common scale: site
``i``'s residual ``r_i`` (2 pixels) is ``N(0, sigma^2 / w_i I)``. The WBA weights
``w = m c`` are a mask times a flow confidence, not inverse variances; the assumption is
only that they are proportional to them, and ``sigma^2`` (the variance of a residual of
weight one, px^2) absorbs the unknown factor. Rescaling every weight by ``a`` rescales
``sigma^2`` by ``a`` and the data's information by ``1 / a``, so the covariance below
does not depend on the weights' overall scale (only the priors, which are not rescaled,
weigh a little more or less; both are weak or removed below).

Estimate. With ``n`` observed sites (positive weight, point in front of the destination
camera), each gives two residuals and has one depth; the globals have ``P`` tangent
directions of which one, the gauge (the shared scale of ``t`` and the depths), the data
do not determine. The degrees of freedom are ``2n - n - (P - 1) = n - P + 1`` and::

    sigma^2 = 2 E_data / (n - P + 1),         E_data = 1/2 sum_i w_i |r_i|^2 at the solution.

Information. At the solution the undamped Gauss-Newton reduced system of the globals,
``S = H_pp - H_pd H_dd^{-1} H_dp`` (the depths eliminated by the Schur complement,
:func:`solvers.reduced_matrix`, including the priors' ``J^T J``), is the information
matrix of the globals with the depths marginalised out, in units of ``1 / sigma^2``
(Laplace approximation; exact to first order in the residual noise). Hence::

    Cov(dp) = sigma^2 S^{-1}         (P, P), tangent dp = (v, w[, log f ...]) at the solution

(:mod:`solvers.pose_and_extras`; the inverse taken after Jacobi scaling, ``S^{-1} =
D (D S D)^{-1} D``, ``D = diag(S)^{-1/2}``, which is what keeps float32 usable).

Gauge. The data term is flat along ``g = (t, 0)`` (``t <- (1 + eps) t`` with every depth
scaled alike); the gauge prior ``1/2 mu ((|t|^2 - 1) / 2)^2`` adds ``mu g g^T``. With
``S_d g = 0`` for the rest of ``S``, ``S^{-1} = S_d^+ + g g^T / (mu |g|^4)``: the prior only
adds variance along ``g``, that is along ``t`` itself and not to the rotation or the focal
lengths. The translation-direction covariance is therefore taken in the tangent plane of
the unit sphere at ``t``, where ``mu`` drops out: for the left update
``dt = v + w x t = A dp`` with ``A = [I, -[t]_x, 0]``, and::

    Cov_t   = A Cov A^T,    Cov_dir = P_t Cov_t P_t / |t|^2,    P_t = I - u u^T,  u = t / |t|.

Reported standard deviations (degrees): ``rotation_std_deg = sqrt(trace Cov_w)`` with
``Cov_w = Cov[3:6, 3:6]``, the covariance of the rotation vector ``log(R R_true^T)`` of the
left update (its square is the expected squared rotation error), and
``translation_direction_std_deg = sqrt(trace Cov_dir)`` (likewise for the angle between
the estimated and the true direction); ``direction_covariance`` is ``Cov_dir`` itself,
``log_focal_std`` ``(k,)`` the std of each ``log f`` (the relative std of the focal
length). ``ok`` is False where there are no more sites than parameters, or ``S`` is not
positive definite (Cholesky not finite), or the cost is not finite; the arrays are then
zero. Nothing here carries a gradient.

Correlated residuals. Where the sites are a pixel grid, :func:`dtvsfm_jax.wba.solve_wba`
(``grid_shapes``) and :func:`~dtvsfm_jax.wba.solve_wba_dense` scale this covariance by
the residuals' correlation area (:mod:`dtvsfm_jax.wba.residual_correlation`), which the
independence model takes for 1; ``correlation_area`` records the factor.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from solvers.lie import so3_hat
from solvers.pose_and_extras import POSE_DIM


class PoseUncertainty(NamedTuple):
    """The covariance of the globals at a solution and its summaries (module docstring; batched under vmap)."""

    covariance: jax.Array  # (P, P), tangent (v, w[, log f ...])
    residual_variance: jax.Array  # sigma^2, px^2 at weight one
    rotation_std_deg: jax.Array
    translation_direction_std_deg: jax.Array
    direction_covariance: jax.Array  # (3, 3) Cov_dir, rank 2 (the tangent plane of the unit sphere at t)
    log_focal_std: jax.Array  # (k,)
    ok: jax.Array  # bool
    #: The residuals' correlation area the covariance was inflated by (1: independent; dtvsfm_jax.wba.residual_correlation).
    correlation_area: jax.Array


def _inverse_spd(S: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(S^{-1}, finite)`` by Cholesky after Jacobi scaling; ``finite`` False when ``S`` is not positive definite."""
    diag = jnp.diagonal(S)
    positive = jnp.all(diag > 0)
    D = jax.lax.rsqrt(jnp.where(diag > 0, diag, 1.0))
    factor = jax.scipy.linalg.cho_factor(D[:, None] * S * D[None, :], lower=True)
    inverse = D[:, None] * jax.scipy.linalg.cho_solve(factor, jnp.eye(S.shape[0], dtype=S.dtype)) * D[None, :]
    return inverse, positive & jnp.all(jnp.isfinite(inverse))


def pose_uncertainty(S: jax.Array, data_cost: jax.Array, num_sites: jax.Array, T: jax.Array) -> PoseUncertainty:
    """:class:`PoseUncertainty` from the undamped reduced system at the solution.

    Args:
      S: ``(P, P)`` the reduced Gauss-Newton matrix of the globals, priors included.
      data_cost: ``E_data = 1/2 sum w |r|^2`` at the solution (without the priors).
      num_sites: ``n``, the observed sites (positive weight, in front).
      T: ``(4, 4)`` the pose at the solution (where the tangent is taken).
    """
    S, data_cost, T = (jax.lax.stop_gradient(a) for a in (S, data_cost, T))
    dtype = S.dtype
    P = S.shape[0]
    dof = jnp.asarray(num_sites, dtype) - (P - 1)
    variance = 2.0 * data_cost / jnp.where(dof > 0, dof, 1.0)
    inverse, finite = _inverse_spd(S)
    ok = finite & (dof > 0) & jnp.isfinite(variance)
    covariance = jnp.where(ok, variance * inverse, 0.0)
    t = T[:3, 3]
    A = jnp.concatenate([jnp.eye(3, dtype=dtype), -so3_hat(t), jnp.zeros((3, P - POSE_DIM), dtype)], axis=1)
    norm_sq = jnp.sum(t * t)
    norm_sq = jnp.where(norm_sq > 0, norm_sq, 1.0)
    P_t = jnp.eye(3, dtype=dtype) - jnp.outer(t, t) / norm_sq
    cov_dir = P_t @ A @ covariance @ A.T @ P_t / norm_sq
    degrees = lambda trace: jnp.rad2deg(jnp.sqrt(jnp.maximum(trace, 0.0)))  # noqa: E731
    return PoseUncertainty(
        covariance=covariance, residual_variance=jnp.where(ok, variance, 0.0),
        rotation_std_deg=degrees(jnp.trace(covariance[3:6, 3:6])),
        translation_direction_std_deg=degrees(jnp.trace(cov_dir)), direction_covariance=cov_dir,
        log_focal_std=jnp.sqrt(jnp.maximum(jnp.diagonal(covariance)[POSE_DIM:], 0.0)), ok=ok,
        correlation_area=jnp.ones((), dtype))
