"""Essential-matrix geometry of calibrated two-view correspondences, in pure JAX.

Conventions (the project's): ``T = [R | t]`` maps reference-camera points to
source-camera points, ``X_s = R X_r + t`` (``T_0to1``, the convention of
``cv2.recoverPose``). A pixel ``p = (x, y)`` (OpenCV's pixel-centre convention) has the
normalised homogeneous coordinates ``x = K^{-1} [p; 1]``. The essential matrix is

    E = [t]_x R,        x_s^T E x_r = 0 for every correct correspondence,

defined up to scale; every ``E`` returned here is on the essential manifold
(singular values ``(1, 1, 0)``, so ``||E||_F = sqrt(2)``).

Pieces:

* :func:`essential_from_pose`: ``E = [t]_x R``.
* :func:`normalise_pixels`: ``x = K^{-1} [p; 1]``.
* :func:`weighted_eight_point`: the normalised 8-point algorithm with per-point weights.
  Each correspondence gives one row ``a_i = sqrt(w_i) (x_s ⊗ x_r)`` of ``A e = 0`` with
  ``e = vec(E)`` row-major; the points are first moved by the weighted Hartley transform
  ``N`` (weighted centroid to the origin, weighted mean distance ``sqrt(2)``), ``e`` is
  the eigenvector of the smallest eigenvalue of ``A^T A`` (for fewer than nine points a
  null vector of ``A``, from the complete QR of ``A^T``), ``E = N_s^T E~ N_r``, and
  :func:`project_to_essential` replaces the singular values by ``(1, 1, 0)``. With eight
  unit weights it is the minimal solver; with all inliers weighted by the inverse Sampson
  denominator of the previous estimate it is one step of the iteratively reweighted
  refinement that minimises the Sampson error.
* :func:`sampson_error_px`: the squared Sampson distance in pixels, the first-order
  approximation of the squared geometric (reprojection) error. With ``F = K_s^{-T} E
  K_r^{-1}`` it is ``(p_s^T F p_r)^2 / (|(F p_r)_{1,2}|^2 + |(F^T p_s)_{1,2}|^2)``; the
  numerator equals ``(x_s^T E x_r)^2`` and the lines are mapped to pixels by ``K^{-T}``,
  so a threshold in pixels is exact for each camera (no mean-focal conversion).
* :func:`decompose_essential`: the four ``(R, t)`` with ``[t]_x R ~ E`` and ``||t|| = 1``:
  with ``E = U diag(1, 1, 0) V^T`` (``det U = det V = +1``) and ``W`` the rotation by
  90 degrees about ``z``, ``R in {U W V^T, U W^T V^T}``, ``t = ±U e_3``.
* :func:`triangulate_depths` and :func:`select_pose_by_cheirality`: the depths
  ``(z_r, z_s)`` that solve ``z_s x_s = z_r R x_r + t`` in least squares, and the
  candidate with the largest (weighted) number of points in front of both cameras
  (``0 < z < 50 ||t||``, the bound of ``cv2.recoverPose``).

Every function is jit, vmap and grad safe, keeps the input dtype (float32 by default,
float64 when enabled) and returns finite values for degenerate input (zero weights,
coincident points): divisions are guarded by the "double where" pattern.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from solvers.lie import so3_hat

#: Largest depth (in units of the baseline ``||t||``) at which a triangulated point counts
#: in the cheirality test; ``cv2.recoverPose`` uses the same bound.
MAX_CHEIRALITY_DEPTH = 50.0

#: The rotation by +90 degrees about z used in the decomposition of E.
_W = ((0.0, -1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0))


def _tiny(dtype) -> float:
    """A positive floor for divisors: the square root of the smallest normal number of
    ``dtype`` (so that the square of a value above it is still a normal number)."""
    return float(jnp.finfo(dtype).tiny) ** 0.5


def _safe_divide(numerator, denominator, floor):
    """``numerator / denominator`` where ``|denominator| > floor``, else 0 (finite, no NaN gradient)."""
    ok = jnp.abs(denominator) > floor
    return jnp.where(ok, numerator / jnp.where(ok, denominator, 1.0), 0.0)


def essential_from_pose(R: jnp.ndarray, t: jnp.ndarray) -> jnp.ndarray:
    """``E = [t]_x R`` of the pose ``X_s = R X_r + t``."""
    return so3_hat(t) @ R


def normalise_pixels(K: jnp.ndarray, pixels: jnp.ndarray) -> jnp.ndarray:
    """Normalised homogeneous coordinates ``K^{-1} [p; 1]`` ``(..., 3)`` of pixels ``(..., 2)``."""
    homogeneous = jnp.concatenate([pixels, jnp.ones_like(pixels[..., :1])], axis=-1)
    return homogeneous @ jnp.linalg.inv(K).T.astype(pixels.dtype)


def _hartley_transform(points: jnp.ndarray, weights: jnp.ndarray) -> jnp.ndarray:
    """The 3x3 similarity ``N`` moving the weighted centroid of ``points`` ``(N, 3)``
    (homogeneous, last coordinate 1) to the origin and the weighted mean distance to ``sqrt(2)``."""
    dtype = points.dtype
    floor = _tiny(dtype)
    total = jnp.sum(weights)
    centroid = _safe_divide(jnp.sum(weights[:, None] * points[:, :2], axis=0), total, floor)
    distance = jnp.linalg.norm(points[:, :2] - centroid, axis=-1)
    mean_distance = _safe_divide(jnp.sum(weights * distance), total, floor)
    spread = mean_distance > floor
    scale = jnp.where(spread, jnp.sqrt(2.0).astype(dtype) / jnp.where(spread, mean_distance, 1.0), 1.0)
    zero, one = jnp.zeros((), dtype), jnp.ones((), dtype)
    return jnp.stack([
        jnp.stack([scale, zero, -scale * centroid[0]]),
        jnp.stack([zero, scale, -scale * centroid[1]]),
        jnp.stack([zero, zero, one]),
    ])


def project_to_essential(M: jnp.ndarray) -> jnp.ndarray:
    """The essential matrix nearest (Frobenius) to ``M`` up to scale: ``U diag(1, 1, 0) V^T``."""
    U, _, Vt = jnp.linalg.svd(M)
    return (U[:, :2] @ Vt[:2, :]).astype(M.dtype)


def weighted_eight_point(x_r: jnp.ndarray, x_s: jnp.ndarray, weights: jnp.ndarray) -> jnp.ndarray:
    """Essential matrix from normalised correspondences ``(N, 3)`` with weights ``(N,)``.

    Minimises ``sum_i w_i (x_s,i^T E x_r,i)^2`` over ``||E~||_F = 1`` in Hartley-normalised
    coordinates, then projects onto the essential manifold. Needs at least eight points of
    positive weight in general position; fewer give a finite but meaningless ``E``.
    """
    N_r = _hartley_transform(x_r, weights)
    N_s = _hartley_transform(x_s, weights)
    y_r = x_r @ N_r.T
    y_s = x_s @ N_s.T
    positive = weights > 0
    root_w = jnp.where(positive, jnp.sqrt(jnp.where(positive, weights, 1.0)), 0.0)
    rows = (y_s[:, :, None] * y_r[:, None, :]).reshape(-1, 9) * root_w[:, None]
    if rows.shape[0] < 9:
        # Static branch for minimal sets: the last column of the complete QR of A^T is
        # orthogonal to every row of A (a null vector); about 5x cheaper than the SVD.
        Q, _ = jnp.linalg.qr(rows.T, mode="complete")
        e = Q[:, -1]
    else:
        # The eigenvector of the smallest eigenvalue of the 9x9 Gram matrix A^T A. Its error
        # grows like eps * (sigma_1 / sigma_8)^2 instead of the SVD's eps * sigma_1 / sigma_8,
        # but unlike the SVD of the tall (N, 9) matrix it stays fast when vmapped over
        # hypotheses or pairs, which XLA's CPU SVD does not (measured here: 1.35 s for 16
        # matrices of 4096 x 9, against 4 ms). The RANSAC refines the pose on the Sampson
        # error afterwards, which removes that loss.
        e = jnp.linalg.eigh(rows.T @ rows)[1][:, 0]
    E_normalised = e.reshape(3, 3)
    return project_to_essential(N_s.T @ E_normalised @ N_r)


def _row_dot(M: jnp.ndarray, row: int, x: jnp.ndarray) -> jnp.ndarray:
    """``M[row] . x_i`` for every point ``x`` ``(N, 3)``, written as three fused
    multiply-adds over the coordinate columns: per-point ``3x3`` products as batched
    matmuls are many times slower on CPU once vmapped over hypotheses."""
    return M[row, 0] * x[:, 0] + M[row, 1] * x[:, 1] + M[row, 2] * x[:, 2]


def sampson_terms(E: jnp.ndarray, x_r: jnp.ndarray, x_s: jnp.ndarray, K_r: jnp.ndarray, K_s: jnp.ndarray):
    """The algebraic residual ``x_s^T E x_r`` ``(N,)`` and the squared norm of its pixel
    gradient ``|(K_s^{-T} E x_r)_{1,2}|^2 + |(K_r^{-T} E^T x_s)_{1,2}|^2`` ``(N,)``."""
    G_s = jnp.linalg.inv(K_s).T.astype(E.dtype) @ E      # rows 1, 2: pixel gradient w.r.t. p_s
    G_r = jnp.linalg.inv(K_r).T.astype(E.dtype) @ E.T    # rows 1, 2: pixel gradient w.r.t. p_r
    line_s = [_row_dot(E, row, x_r) for row in range(3)]  # E x_r, epipolar line in image s
    residual = x_s[:, 0] * line_s[0] + x_s[:, 1] * line_s[1] + x_s[:, 2] * line_s[2]
    gradient_sq = (_row_dot(G_s, 0, x_r) ** 2 + _row_dot(G_s, 1, x_r) ** 2
                   + _row_dot(G_r, 0, x_s) ** 2 + _row_dot(G_r, 1, x_s) ** 2)
    return residual, gradient_sq


def sampson_error_px(E: jnp.ndarray, x_r: jnp.ndarray, x_s: jnp.ndarray, K_r: jnp.ndarray, K_s: jnp.ndarray) -> jnp.ndarray:
    """Squared Sampson distance in pixels^2 ``(N,)`` of normalised correspondences under ``E``.

    Where the gradient vanishes (a point at both epipoles) the error is 0 if the residual
    is 0 too, else a large finite value, never NaN or inf.
    """
    residual, gradient_sq = sampson_terms(E, x_r, x_s, K_r, K_s)
    floor = _tiny(E.dtype)
    ok = gradient_sq > floor
    return jnp.where(ok, residual**2 / jnp.where(ok, gradient_sq, 1.0), jnp.where(residual == 0, 0.0, 1.0 / floor))


def decompose_essential(E: jnp.ndarray):
    """The four pose candidates of ``E``: rotations ``(4, 3, 3)`` and unit translations ``(4, 3)``,
    in the order ``(R_1, t), (R_1, -t), (R_2, t), (R_2, -t)``."""
    U, _, Vt = jnp.linalg.svd(E)
    U = U * jnp.sign(jnp.linalg.det(U))
    Vt = Vt * jnp.sign(jnp.linalg.det(Vt))
    W = jnp.asarray(_W, E.dtype)
    R_1 = U @ W @ Vt
    R_2 = U @ W.T @ Vt
    t = U[:, 2]
    return jnp.stack([R_1, R_1, R_2, R_2]), jnp.stack([t, -t, t, -t])


def triangulate_depths(R: jnp.ndarray, t: jnp.ndarray, x_r: jnp.ndarray, x_s: jnp.ndarray):
    """Depths ``(z_r, z_s)`` ``(N,)`` minimising ``|z_r R x_r + t - z_s x_s|^2`` (midpoint triangulation).

    Rays that are parallel (no parallax) get depth 0 in both views.
    """
    a = x_r @ R.T
    b = x_s
    aa = jnp.sum(a * a, axis=-1)
    bb = jnp.sum(b * b, axis=-1)
    ab = jnp.sum(a * b, axis=-1)
    at = a @ t
    bt = b @ t
    det = aa * bb - ab**2
    floor = jnp.finfo(x_r.dtype).eps * aa * bb
    ok = det > floor
    det_safe = jnp.where(ok, det, 1.0)
    z_r = jnp.where(ok, (ab * bt - bb * at) / det_safe, 0.0)
    z_s = jnp.where(ok, (aa * bt - ab * at) / det_safe, 0.0)
    return z_r, z_s


def in_front_of_both(R: jnp.ndarray, t: jnp.ndarray, x_r: jnp.ndarray, x_s: jnp.ndarray,
                     max_depth: float = MAX_CHEIRALITY_DEPTH) -> jnp.ndarray:
    """``(N,)`` bool: the triangulated point has ``0 < z < max_depth`` in both cameras
    (``max_depth`` in units of ``||t||``; farther points have too little parallax for
    their side to be trusted, as in ``cv2.recoverPose``)."""
    z_r, z_s = triangulate_depths(R, t, x_r, x_s)
    return (z_r > 0) & (z_s > 0) & (z_r < max_depth) & (z_s < max_depth)


def select_pose_by_cheirality(E: jnp.ndarray, x_r: jnp.ndarray, x_s: jnp.ndarray, weights: jnp.ndarray):
    """The candidate ``(R, t)`` of ``E`` with the largest weighted count of points in front of
    both cameras (:func:`in_front_of_both`); returns ``(R (3, 3), t (3,), in_front (N,) bool)``."""
    rotations, translations = decompose_essential(E)

    def count_in_front(R, t):
        in_front = in_front_of_both(R, t, x_r, x_s)
        return jnp.sum(jnp.where(in_front, weights, 0.0)), in_front

    counts, in_front = jax.vmap(count_in_front)(rotations, translations)
    best = jnp.argmax(counts)
    return rotations[best], translations[best], in_front[best]
