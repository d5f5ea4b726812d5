"""Non-linear refinement of a relative pose on the Sampson error, in pure JAX.

The last stage of the JAX essential-matrix RANSAC (:mod:`dtvsfm_jax.pose.ransac`): the
linear 8-point estimate, even from all inliers, is not the minimiser of the geometric
error once it is projected onto the essential manifold, so the pose is polished by
Levenberg-Marquardt directly on the manifold of relative poses with unit translation.
:func:`polish_relative_pose` applies the same polish to a host estimate (OpenCV's
RANSAC keeps the best minimal-sample pose without any local optimisation).

Parameters: ``R in SO(3)`` and ``t in S^2`` (``||t|| = 1``), five degrees of freedom.
The tangent vector is ``delta = (v, w)``, translation part first as in :mod:`solvers.lie`:
``v in R^2`` moves ``t`` in the plane orthogonal to it, ``w in R^3`` rotates ``R``,

    R <- exp(w) R,            t <- (t + B(t) v) / ||t + B(t) v||,

with ``B(t)`` a 3x2 orthonormal basis of ``t``'s tangent plane. The residual of
correspondence ``i`` is its signed Sampson distance in pixels,
``r_i = sqrt(w_i) (x_s^T E x_r) / |grad_i|`` with ``E = [t]_x R`` and ``|grad_i|^2`` the
pixel-gradient norm of :func:`dtvsfm_jax.pose.essential.sampson_terms`, so that
``r_i^2`` is the squared Sampson distance of :func:`sampson_error_px`.

Each iteration takes the current inliers (Sampson distance below the threshold),
linearises ``r`` at ``delta = 0`` by forward-mode autodiff (an ``(N, 5)`` Jacobian ``J``),
solves ``(J^T J + lambda diag(J^T J)) delta = -J^T r`` and keeps the step only if it
lowers the MSAC cost ``sum_i w_i min(d_i^2, tau^2)`` over all correspondences; ``lambda``
falls by :data:`DAMPING_DECREASE` after an accepted step and rises by
:data:`DAMPING_INCREASE` after a rejected one. The cost therefore never increases.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dtvsfm_jax.buckets import round_up
from dtvsfm_jax.pose.essential import essential_from_pose, normalise_pixels, sampson_error_px, sampson_terms
from solvers.lie import so3_exp

#: Host correspondences are padded (with weight 0) to a multiple of this, so that
#: :func:`polish_relative_pose` compiles once per size bucket, not once per count.
POLISH_BUCKET = 1024
#: Initial Levenberg-Marquardt damping (relative to the diagonal of ``J^T J``).
INITIAL_DAMPING = 1e-3
#: Factor applied to the damping after an accepted step.
DAMPING_DECREASE = 0.1
#: Factor applied to the damping after a rejected step.
DAMPING_INCREASE = 10.0


def tangent_basis(t: jnp.ndarray) -> jnp.ndarray:
    """A ``(3, 2)`` orthonormal basis of the plane orthogonal to the unit vector ``t``.

    Built from the coordinate axis least aligned with ``t`` (never parallel to it).
    """
    axis = jnp.eye(3, dtype=t.dtype)[jnp.argmin(jnp.abs(t))]
    b_1 = axis - jnp.dot(axis, t) * t
    b_1 = b_1 / jnp.linalg.norm(b_1)
    b_2 = jnp.cross(t, b_1)
    return jnp.stack([b_1, b_2], axis=-1)


def retract(R: jnp.ndarray, t: jnp.ndarray, delta: jnp.ndarray):
    """Apply the tangent vector ``delta = (v (2,), w (3,))`` to ``(R, t)``."""
    t_new = t + tangent_basis(t) @ delta[:2]
    return so3_exp(delta[2:]) @ R, t_new / jnp.linalg.norm(t_new)


def refine_pose_sampson(R, t, x_r, x_s, K_r, K_s, weights, threshold_px, iterations: int):
    """Levenberg-Marquardt on the Sampson error of the inliers; returns ``(R, t, cost)``.

    Args:
      R, t: initial rotation ``(3, 3)`` and unit translation ``(3,)``.
      x_r, x_s: ``(N, 3)`` normalised homogeneous coordinates.
      K_r, K_s: ``(3, 3)`` intrinsics (the residuals are in pixels).
      weights: ``(N,)`` non-negative; zero ignores a correspondence.
      threshold_px: inlier threshold ``tau`` of the truncated (MSAC) cost.
      iterations: static number of iterations.
    """
    dtype = x_r.dtype
    threshold_sq = jnp.asarray(threshold_px, dtype) ** 2
    floor = jnp.sqrt(jnp.finfo(dtype).tiny)

    def msac_cost(R, t):
        error_sq = sampson_error_px(essential_from_pose(R, t), x_r, x_s, K_r, K_s)
        cost = jnp.sum(jnp.where(weights > 0, weights * jnp.minimum(error_sq, threshold_sq), 0.0))
        return jnp.where(jnp.isfinite(cost), cost, jnp.inf)

    def step(_, state):
        R, t, cost, damping = state
        inliers = (weights > 0) & (sampson_error_px(essential_from_pose(R, t), x_r, x_s, K_r, K_s) < threshold_sq)
        root_w = jnp.where(inliers, jnp.sqrt(jnp.where(inliers, weights, 1.0)), 0.0)

        def residuals(delta):
            R_d, t_d = retract(R, t, delta)
            residual, gradient_sq = sampson_terms(essential_from_pose(R_d, t_d), x_r, x_s, K_r, K_s)
            informative = gradient_sq > floor
            return jnp.where(informative, root_w * residual / jnp.sqrt(jnp.where(informative, gradient_sq, 1.0)), 0.0)

        zero = jnp.zeros((5,), dtype)
        r = residuals(zero)
        J = jax.jacfwd(residuals)(zero)
        JtJ = J.T @ J
        Jtr = J.T @ r
        damped = JtJ + damping * jnp.diag(jnp.maximum(jnp.diag(JtJ), floor))
        delta = -jnp.linalg.solve(damped, Jtr)
        delta = jnp.where(jnp.all(jnp.isfinite(delta)), delta, zero)
        R_new, t_new = retract(R, t, delta)
        cost_new = msac_cost(R_new, t_new)
        better = cost_new < cost
        return (
            jnp.where(better, R_new, R),
            jnp.where(better, t_new, t),
            jnp.where(better, cost_new, cost),
            jnp.where(better, damping * DAMPING_DECREASE, damping * DAMPING_INCREASE),
        )

    state = (R, t, msac_cost(R, t), jnp.asarray(INITIAL_DAMPING, dtype))
    R, t, cost, _ = jax.lax.fori_loop(0, iterations, step, state)
    return R, t, cost


_refine_jit = jax.jit(refine_pose_sampson, static_argnames="iterations")


def polish_relative_pose(T_0to1, points_r, points_s, K_r, K_s, threshold_px: float, iterations: int):
    """:func:`refine_pose_sampson` of a host pose on pixel correspondences (equal weights).

    Args:
      T_0to1: ``(4, 4)`` initial pose with ``||t|| = 1`` (an OpenCV RANSAC estimate).
      points_r, points_s: ``(N, 2)`` pixels ``(x, y)`` of the correspondences.
      K_r, K_s: ``(3, 3)`` intrinsics.
      threshold_px: inlier threshold of the truncated (MSAC) cost, pixels.
      iterations: Levenberg-Marquardt iterations (0 returns the pose unchanged).

    Returns:
      ``(T (4, 4) float64, inliers (N,) bool)``: the polished pose, whose MSAC cost is
      never higher than the start's, and the correspondences within ``threshold_px`` of it.
    """
    points_r, points_s = np.asarray(points_r, np.float32), np.asarray(points_s, np.float32)
    count = len(points_r)
    size = round_up(count, POLISH_BUCKET)
    pad = lambda points: np.concatenate([points, np.zeros((size - count, 2), np.float32)])  # noqa: E731
    weights = np.zeros(size, np.float32)
    weights[:count] = 1.0
    K_r, K_s = jnp.asarray(K_r, jnp.float32), jnp.asarray(K_s, jnp.float32)
    x_r, x_s = normalise_pixels(K_r, jnp.asarray(pad(points_r))), normalise_pixels(K_s, jnp.asarray(pad(points_s)))
    T = np.array(T_0to1, np.float64)
    R, t = jnp.asarray(T[:3, :3], jnp.float32), jnp.asarray(T[:3, 3], jnp.float32)
    if iterations > 0:
        R, t, _ = _refine_jit(R, t, x_r, x_s, K_r, K_s, jnp.asarray(weights), threshold_px, iterations=iterations)
        T[:3, :3], T[:3, 3] = np.asarray(R, np.float64), np.asarray(t, np.float64)
    error_sq = np.asarray(sampson_error_px(essential_from_pose(R, t), x_r, x_s, K_r, K_s))[:count]
    return T, error_sq < threshold_px ** 2
