"""Polish of a relative pose on the MSAC cost of its correspondences, by the solvers' Levenberg-Marquardt.

The last stage of the JAX essential-matrix RANSAC (:mod:`dtvsfm_jax.pose.ransac`): the
linear 8-point estimate, even from all inliers, is not the minimiser of the geometric
error once it is projected onto the essential manifold, so the pose is polished directly
on the manifold of relative poses with unit translation. :func:`polish_relative_pose`
applies the same polish to a host estimate (OpenCV's RANSAC keeps the best minimal-sample
pose without any local optimisation).

Parameters: :class:`RotationAndDirection`, ``R in SO(3)`` and ``t in S^2``
(``||t|| = 1``), a :class:`solvers.Manifold` of five dimensions. The tangent vector is
``delta = (v, w)``, translation part first as in :mod:`solvers.lie`: ``v in R^2`` moves
``t`` in the plane orthogonal to it, ``w in R^3`` rotates ``R``::

    R <- exp(w) R,            t <- (t + B(t) v) / ||t + B(t) v||,

with ``B(t)`` a 3x2 orthonormal basis of ``t``'s tangent plane (:func:`tangent_basis`).

Cost. Correspondence ``i`` has the signed Sampson distance in pixels
``d_i = (x_s^T E x_r) / |grad_i|`` with ``E = [t]_x R`` and ``|grad_i|^2`` the
pixel-gradient norm of :func:`dtvsfm_jax.pose.essential.sampson_terms` (``d_i^2`` is the
squared Sampson distance of :func:`sampson_error_px`). The MSAC cost with threshold
``tau`` is exactly twice a least-squares cost::

    sum_i w_i min(d_i^2, tau^2) = 2 * 1/2 sum_i w_i r_i^2,      r_i = clip(d_i, -tau, tau).

The clip has derivative 1 for the inliers (``|d_i| < tau``) and 0 beyond, so the
Gauss-Newton linearisation of ``r`` involves only the current inliers, and the solver's
rule of accepting a step only if the cost does not increase keeps the MSAC cost from
ever rising. The correspondences are one site group without a local parameter
(:attr:`solvers.StructuredProblem.global_residual_fns`); the cost is evaluated from the
squared Sampson distance (``cost_fn``: the same number as ``1/2 sum w r^2``, computed as
the MSAC cost elsewhere is). The settings are :data:`POLISH_SOLVER`'s.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dtvsfm_jax.buckets import round_up
from dtvsfm_jax.pose.essential import essential_from_pose, normalise_pixels, sampson_error_px, sampson_terms
from dtvsfm_jax.program_cache import CachedProgram
from solvers import LevenbergMarquardt, ProblemData, StructuredProblem, Unrolled, Variables, solve
from solvers.lie import so3_exp

#: Host correspondences are padded (with weight 0) to a multiple of this, so that
#: :func:`polish_relative_pose` compiles once per size bucket, not once per count.
POLISH_BUCKET = 1024
#: The polish's Levenberg-Marquardt: damping from ``1e-3`` (relative to the diagonal of
#: ``J^T J``), x10 after a rejected step and x0.1 after an accepted one; no tolerance
#: stops it before its iterations are spent, except a step that leaves the cost unchanged
#: (``rtol = 0``). ``max_iterations`` is replaced by the caller's ``iterations``.
POLISH_SOLVER = LevenbergMarquardt(initial_damping=1e-3, damping_increase=10.0, damping_decrease=0.1, rtol=0.0,
                                   xtol=0.0)


def tangent_basis(t: jax.Array) -> jax.Array:
    """A ``(3, 2)`` orthonormal basis of the plane orthogonal to the unit vector ``t`` ``(3,)``.

    Built from the coordinate axis least aligned with ``t`` (never parallel to it).
    """
    axis = jnp.eye(3, dtype=t.dtype)[jnp.argmin(jnp.abs(t))]
    b_1 = axis - jnp.dot(axis, t) * t
    b_1 = b_1 / jnp.linalg.norm(b_1)
    b_2 = jnp.cross(t, b_1)
    return jnp.stack([b_1, b_2], axis=-1)


class RotationAndDirection(NamedTuple):
    """A relative pose with unit translation, on SO(3) x S^2 (module docstring)."""

    R: jax.Array  # (3, 3)
    t: jax.Array  # (3,), ||t|| = 1

    @property
    def tangent_dim(self) -> int:
        """Five: two for the direction, three for the rotation."""
        return 5

    def retract(self, delta: jax.Array) -> RotationAndDirection:
        """Apply the tangent vector ``delta = (v (2,), w (3,))``."""
        t = self.t + tangent_basis(self.t) @ delta[:2]
        return RotationAndDirection(so3_exp(delta[2:]) @ self.R, t / jnp.linalg.norm(t))


def _clipped_distance(pose: RotationAndDirection, site: tuple[jax.Array, jax.Array],
                      shared: tuple[jax.Array, jax.Array, jax.Array]) -> jax.Array:
    """``r = clip(d, -tau, tau)`` ``(1,)`` of one correspondence ``site = (x_r (3,), x_s (3,))``.

    Where the pixel gradient vanishes (below the floor of :func:`sampson_error_px`) the
    distance is ``tau`` (an outlier) unless the algebraic residual is 0 too.
    """
    x_r, x_s = site
    K_r, K_s, threshold = shared
    residual, gradient_sq = sampson_terms(essential_from_pose(pose.R, pose.t), x_r[None], x_s[None], K_r, K_s)
    informative = gradient_sq > jnp.sqrt(jnp.finfo(gradient_sq.dtype).tiny)
    distance = jnp.where(informative, residual / jnp.sqrt(jnp.where(informative, gradient_sq, 1.0)),
                         jnp.sign(residual) * threshold)
    return jnp.clip(distance, -threshold, threshold)


def _half_msac_cost(x: Variables, data: ProblemData) -> jax.Array:
    """``1/2 sum_i w_i min(d_i^2, tau^2)``, from the squared Sampson distance."""
    (x_r, x_s), (weights,), ((K_r, K_s, threshold),) = data.sites[0], data.weights, data.shared
    error_sq = sampson_error_px(essential_from_pose(x.globals.R, x.globals.t), x_r, x_s, K_r, K_s)
    return 0.5 * jnp.sum(weights * jnp.minimum(error_sq, threshold**2))


#: The polish as a structured problem: one group of correspondences, no local parameters.
POLISH_PROBLEM = StructuredProblem(residual_fns=(), global_residual_fns=(_clipped_distance,),
                                   cost_fn=_half_msac_cost)


def refine_pose_sampson(R, t, x_r, x_s, K_r, K_s, weights, threshold_px, iterations: int):
    """Levenberg-Marquardt on the MSAC cost of the Sampson distances; returns ``(R, t, cost)``.

    Args:
      R, t: initial rotation ``(3, 3)`` and unit translation ``(3,)``.
      x_r, x_s: ``(N, 3)`` normalised homogeneous coordinates.
      K_r, K_s: ``(3, 3)`` intrinsics (the residuals are in pixels).
      weights: ``(N,)`` non-negative; zero (or not a number) ignores a correspondence.
      threshold_px: inlier threshold ``tau`` of the truncated (MSAC) cost.
      iterations: static number of iterations (0 returns the start).

    Returns:
      ``R`` ``(3, 3)``, ``t`` ``(3,)`` and the MSAC cost ``sum_i w_i min(d_i^2, tau^2)``
      at them, never above that of the start.
    """
    dtype = x_r.dtype
    valid = weights > 0
    ignored = lambda x: jnp.where(valid[:, None], x, 0.0)  # noqa: E731  (x = 0: no residual, finite)
    data = ProblemData(sites=((ignored(x_r), ignored(x_s)),), weights=(jnp.where(valid, weights, 0.0),),
                       shared=((K_r, K_s, jnp.asarray(threshold_px, dtype)),))
    x0 = Variables(RotationAndDirection(R, t), ())
    if iterations == 0:
        return R, t, 2.0 * POLISH_PROBLEM.cost(x0, data)
    solution = solve(POLISH_PROBLEM, x0, data, dataclasses.replace(POLISH_SOLVER, max_iterations=iterations),
                     Unrolled())
    return solution.x.globals.R, solution.x.globals.t, 2.0 * solution.cost


def _polish_pixels(R, t, pixels_r, pixels_s, K_r, K_s, weights, threshold_px, iterations: int):
    """Normalise, :func:`refine_pose_sampson` (``iterations > 0``), and the squared Sampson errors: one program.

    Returns ``(R, t, error_sq (N,))``. One compiled call, so that the host's polish (run
    dozens of times per pair by the focal search and the flow's epipolar fits) pays one
    dispatch instead of the hundred small ones of the normalisation and the errors.
    """
    x_r, x_s = normalise_pixels(K_r, pixels_r), normalise_pixels(K_s, pixels_s)
    if iterations > 0:
        R, t, _ = refine_pose_sampson(R, t, x_r, x_s, K_r, K_s, weights, threshold_px, iterations)
    return R, t, sampson_error_px(essential_from_pose(R, t), x_r, x_s, K_r, K_s)


_polish_jit = CachedProgram(_polish_pixels, "polish_pixels", static_argnames=("iterations",))


def polish_relative_pose(T_0to1, points_r, points_s, K_r, K_s, threshold_px: float, iterations: int):
    """:func:`refine_pose_sampson` of a host pose on pixel correspondences (equal weights).

    Args:
      T_0to1: ``(4, 4)`` initial pose with ``||t|| = 1`` (an OpenCV RANSAC estimate).
      points_r, points_s: ``(N, 2)`` pixels ``(x, y)`` of the correspondences.
      K_r, K_s: ``(3, 3)`` intrinsics.
      threshold_px: inlier threshold of the truncated (MSAC) cost, pixels.
      iterations: Levenberg-Marquardt iterations (0 returns the pose unchanged).

    Returns:
      ``(T (4, 4) float64, inliers (N,) bool, cost)``: the polished pose, whose MSAC cost
      ``sum_i min(d_i^2, tau^2)`` (``cost``, px^2) is never higher than the start's, and the
      correspondences within ``threshold_px`` of it.
    """
    points_r, points_s = np.asarray(points_r, np.float32), np.asarray(points_s, np.float32)
    count = len(points_r)
    size = round_up(count, POLISH_BUCKET)
    pad = lambda points: np.concatenate([points, np.zeros((size - count, 2), np.float32)])  # noqa: E731
    weights = np.zeros(size, np.float32)
    weights[:count] = 1.0
    T = np.array(T_0to1, np.float64)
    R, t, error_sq = jax.device_get(_polish_jit(
        T[:3, :3].astype(np.float32), T[:3, 3].astype(np.float32), pad(points_r), pad(points_s),
        np.asarray(K_r, np.float32), np.asarray(K_s, np.float32), weights, np.float32(threshold_px),
        iterations=iterations))
    if iterations > 0:
        T[:3, :3], T[:3, 3] = np.asarray(R, np.float64), np.asarray(t, np.float64)
    error_sq = np.asarray(error_sq)[:count]
    return T, error_sq < threshold_px ** 2, float(np.sum(np.minimum(error_sq, threshold_px ** 2)))

