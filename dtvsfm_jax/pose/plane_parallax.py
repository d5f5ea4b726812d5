"""Essential-matrix hypotheses for scenes dominated by one plane: a homography plus parallax.

When most correspondences lie on one world plane, the 8-point solver is degenerate: the
plane's points satisfy ``x_s^T [e]_x H x_r = 0`` for the plane's homography ``H`` and
*every* vector ``e``, so a minimal set drawn from the plane leaves a three-dimensional
family of solutions, and RANSAC keeps an arbitrary member that explains the plane (most
of the correspondences) with a wrong pose. Indoor pairs, a floor or a wall filling the
view, are often like this. The plane-and-parallax hypothesis avoids the degeneracy
(notation of :mod:`dtvsfm_jax.pose.essential`, normalised coordinates ``x = K^{-1} [p; 1]``):

1. ``H`` from four correspondences, the null vector of the 8x9 direct linear transform
   ``x_s × (H x_r) = 0`` (:func:`four_point_homography`), then the weighted DLT on its
   inliers (:func:`refine_homography`): a minimal set's ``H`` is too noisy far from its
   four points to tell the plane from the parallax. For a plane ``n^T X_r = d`` it is
   ``H ~ R + t n^T / d``.
2. The epipole ``e ~ t`` of the source view from all the correspondences: for a point off
   the plane, ``x_s``, ``H x_r`` and ``e`` are collinear, so the line
   ``l_i = x_s,i × H x_r,i`` passes through ``e``; on the plane ``l_i`` is noise. Lines of
   wrong correspondences point anywhere, so ``e`` is found robustly: the best of a few
   intersections of two lines, then a Cauchy-weighted least squares
   (:func:`epipole_from_parallax`).
3. ``E = [e]_x H``, projected onto the essential manifold; with the exact ``H`` and ``e``
   it is ``[t]_x R`` (``[t]_x t = 0`` removes the plane term).

Pure JAX, static shapes; jit, vmap and grad safe (degenerate input gives a finite,
meaningless ``E``, which RANSAC's scoring discards).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dtvsfm_jax.pose.essential import project_to_essential
from solvers.lie import so3_hat

#: Size of a minimal set of the homography.
HOMOGRAPHY_SET_SIZE = 4
#: Scale ``c`` of the Cauchy weight of :func:`epipole_from_parallax` (the sine of the angle
#: by which a line may miss the epipole before it loses half its weight).
EPIPOLE_CAUCHY_SCALE = 0.05


def _dlt_rows(x_r: jnp.ndarray, x_s: jnp.ndarray) -> jnp.ndarray:
    """The two rows per correspondence of ``A h = 0`` for ``x_s × (H x_r) = 0``: ``(2N, 9)``."""
    zero = jnp.zeros_like(x_r)
    x, y, w = x_s[:, 0:1], x_s[:, 1:2], x_s[:, 2:3]
    rows_u = jnp.concatenate([zero, -w * x_r, y * x_r], axis=1)
    rows_v = jnp.concatenate([w * x_r, zero, -x * x_r], axis=1)
    return jnp.concatenate([rows_u, rows_v], axis=0)


def four_point_homography(x_r: jnp.ndarray, x_s: jnp.ndarray) -> jnp.ndarray:
    """``H`` ``(3, 3)`` with ``x_s ~ H x_r`` for four normalised correspondences ``(4, 3)``.

    Each correspondence gives the two rows ``[0, -w_s x_r^T, y_s x_r^T]`` and
    ``[w_s x_r^T, 0, -x_s x_r^T]`` of ``A h = 0`` (``h = vec(H)`` row-major, ``x_s =
    (x_s, y_s, w_s)``); ``h`` is the last column of the complete QR of ``A^T``, a null
    vector of ``A``. ``||H||_F = 1``.
    """
    Q, _ = jnp.linalg.qr(_dlt_rows(x_r, x_s).T, mode="complete")
    return Q[:, -1].reshape(3, 3)


def _transferred(H: jnp.ndarray, x_r: jnp.ndarray) -> jnp.ndarray:
    """``H x_r`` scaled to a last coordinate of 1 ``(N, 3)``, as ``x_s`` is (a vanishing one is floored)."""
    mapped = x_r @ H.T
    third = mapped[:, 2:3]
    floor = jnp.sqrt(jnp.finfo(mapped.dtype).tiny)
    return mapped / jnp.where(jnp.abs(third) > floor, third, floor)


def transfer_error(H: jnp.ndarray, x_r: jnp.ndarray, x_s: jnp.ndarray) -> jnp.ndarray:
    """``|x_s - pi(H x_r)|`` ``(N,)`` of normalised correspondences (last coordinate 1), in
    normalised units (times the focal length: pixels)."""
    return jnp.linalg.norm(x_s[:, :2] - _transferred(H, x_r)[:, :2], axis=-1)


def refine_homography(H: jnp.ndarray, x_r: jnp.ndarray, x_s: jnp.ndarray, weights: jnp.ndarray,
                      threshold: float, iterations: int = 2) -> jnp.ndarray:
    """``iterations`` steps of the weighted DLT on the correspondences within ``threshold`` of ``H``.

    ``h`` is the smallest eigenvector of ``A^T W A`` over the inliers of the current
    ``H``; a step whose inliers are fewer than four keeps the previous ``H``.
    """
    rows = _dlt_rows(x_r, x_s)
    for _ in range(iterations):
        inliers = (transfer_error(H, x_r, x_s) < threshold) & (weights > 0)
        row_weights = jnp.tile(jnp.where(inliers, weights, 0.0), 2)
        refined = jnp.linalg.eigh((rows * row_weights[:, None]).T @ rows)[1][:, 0].reshape(3, 3)
        H = jnp.where(jnp.sum(inliers) >= HOMOGRAPHY_SET_SIZE, refined, H)
    return H


def epipole_from_parallax(H: jnp.ndarray, x_r: jnp.ndarray, x_s: jnp.ndarray, weights: jnp.ndarray,
                          min_parallax: float, key: jnp.ndarray, num_candidates: int = 32,
                          iterations: int = 3) -> jnp.ndarray:
    """Unit epipole ``e`` ``(3,)`` of the source view given the plane's ``H`` (module docstring, step 2).

    ``x_r, x_s`` ``(N, 3)`` normalised correspondences, ``weights`` ``(N,)`` (0 = ignore).
    The lines are those of ``x_s`` and ``H x_r`` scaled to a last coordinate of 1, so
    ``|l_i|`` is about the transfer error. Only lines with ``|l_i| > min_parallax`` count
    (the plane's own points, whose lines are noise, do not), each normalised to unit
    length ``n_i``, so that a wrong correspondence far off the plane weighs no more than a
    right one. ``num_candidates``
    intersections ``n_i × n_j`` of two random usable lines (drawn with ``key``) are scored
    by the soft count ``sum_i w_i rho(n_i · e)``, ``rho(r) = 1 / (1 + (r / c)^2)``; the
    best is re-weighted ``iterations`` times: ``e`` = the smallest eigenvector of
    ``sum_i w_i rho(n_i · e) n_i n_i^T``.
    """
    lines = jnp.cross(x_s, _transferred(H, x_r))
    floor = jnp.sqrt(jnp.finfo(lines.dtype).tiny)
    length = jnp.linalg.norm(lines, axis=-1)
    usable = (length > min_parallax) & (weights > 0)
    unit_lines = jnp.where(usable[:, None], lines / jnp.where(usable, length, 1.0)[:, None], 0.0)
    base = jnp.where(usable, weights, 0.0)
    rho = lambda e: 1.0 / (1.0 + ((unit_lines @ e) / EPIPOLE_CAUCHY_SCALE) ** 2)  # noqa: E731

    usable_first = jnp.argsort(~usable, stable=True)  # uniform draws among the usable lines
    num_usable = jnp.maximum(jnp.sum(usable), 1)
    pairs = usable_first[jnp.floor(jax.random.uniform(key, (num_candidates, 2)) * num_usable).astype(jnp.int32)]
    candidates = jnp.cross(unit_lines[pairs[:, 0]], unit_lines[pairs[:, 1]])
    candidate_norm = jnp.linalg.norm(candidates, axis=-1, keepdims=True)
    candidates = jnp.where(candidate_norm > floor, candidates / jnp.maximum(candidate_norm, floor), 0.0)
    scores = jax.vmap(lambda e: jnp.sum(base * rho(e)))(candidates)
    e = candidates[jnp.argmax(jnp.where(candidate_norm[:, 0] > floor, scores, -jnp.inf))]
    for _ in range(iterations):
        e = jnp.linalg.eigh((unit_lines * (base * rho(e))[:, None]).T @ unit_lines)[1][:, 0]
    return e


def essential_from_plane(H: jnp.ndarray, e: jnp.ndarray) -> jnp.ndarray:
    """``E = [e]_x H`` projected onto the essential manifold (module docstring, step 3)."""
    return project_to_essential(so3_hat(e) @ H)
