"""Closed-form Gauss-Newton blocks of the weighted bundle adjustment, structure of arrays.

The same objective as the autodiff reference in :mod:`dtvsfm_jax.wba` (the tests compare
them), written so that every per-pixel quantity is a flat ``(N,)`` array: XLA then fuses
the whole linearisation into a few passes over memory instead of materialising
``(N, 2, 6)`` Jacobians.

One direction, source camera ``a`` (the pixels' camera, intrinsics ``K_a``) to camera
``b`` (``K_b``), site ``p`` with depth ``Z`` and target ``q``::

    rho = K_a^{-1} [p; 1],   Y = Z rho  (the point in camera a)
    X   = A Y + c            forward (a = r, b = s): A = R,   c = t
                             backward (a = s, b = r): A = R^T, c = -R^T t
    e   = pi_b(X) - q        (the residual with the sign flipped; same cost and step)

Projection rows, ``iz = 1 / X_z``, ``(u, v) = pi_b(X)``::

    g_u = du/dX = iz (fx, skew, -(u - cx)),    g_v = dv/dX = iz (0, fy, -(v - cy))

Pose derivatives for the left update ``T <- exp(v, w) T`` (``(v, w)`` order):

* forward, ``X <- exp(d) X``: ``dX/dv = I``, ``dX/dw = -[X]_x``, so for a row ``g``:
  ``J_v = g``, ``J_w = X x g``;
* backward, ``T^{-1} <- T^{-1} exp(-d)``: ``dX/dv = -R^T``, ``dX/dw = R^T [Y]_x``, so with
  ``h = R g``: ``J_v = -h``, ``J_w = h x Y``.

Depth derivative: ``dX/dZ = A rho``, ``J_Z = g . (A rho)``. Points with ``X_z <= min_depth``
get zero weight (as in the reference, whose residual is zero there).

Fused Schur reduction. With ``J`` the site's 2x6 pose Jacobian, ``j`` its depth column
(2,), ``H_dd~ = w |j|^2 (1 + lambda) + floor_d`` (the damping of
:func:`solvers.arrowhead.damp`), the site's share of the reduced system is::

    S_i = J^T M J,   b_i = -J^T M e,   M = w I - (w^2 / H_dd~) j j^T        (2x2)

and ``M = w n n^T + w (1 - c) u u^T`` with ``u = j / |j|``, ``n`` its normal and
``c = w |j|^2 / H_dd~`` (``u = (1, 0)`` where ``j = 0``). So with the feature rows
``f = sqrt(w) n^T [J | e]`` and ``h = sqrt(w (1 - c)) u^T [J | e]`` (7 entries each)::

    sum_i [f; h]^T [f; h] = [[S_schur, -b], [-b^T, .]]

the sums of their products (one fused pass over the sites) give the reduced matrix and
right-hand side; ``diag(H_pp) = sum w (J_u^2 + J_v^2)`` for the Marquardt damping is
``diag(S_schur) + sum c w (u^T J)^2``. The depth step is back-substituted per site,
``dd = -w j^T (e + J dp) / H_dd~``. Sites enter as flat arrays ``(px, py, qx, qy)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _own_pass(*operands):
    """The operands behind an optimisation barrier, so that this pass shares nothing with others.

    Every pass over the sites (depth floor, reduction, depth step, cost) recomputes the
    projection and the Jacobian rows from ``(T, depth, sites, weights)``. Without the
    barrier XLA's common-subexpression elimination merges those computations across the
    passes of an iteration and then materialises dozens of ``(N,)`` intermediates in
    memory; with it each pass compiles to one fused loop that reads only its inputs. Each
    pass passes all its operands, its own ones included (``dp``, ``damping``), so that no
    two barriers are identical (XLA would merge those too).
    """
    return jax.lax.optimization_barrier(operands)


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _camera_points(T, K_a, sites, depth, backward: bool):
    """``(R, rho, m = A rho, X = Z m + c)`` as tuples of flat arrays."""
    px, py = sites[0], sites[1]
    R, t = T[:3, :3], T[:3, 3]
    A, c = (R.T, -(R.T @ t)) if backward else (R, t)
    rho_y = (py - K_a[1, 2]) / K_a[1, 1]
    rho_x = (px - K_a[0, 2] - K_a[0, 1] * rho_y) / K_a[0, 0]
    m = tuple(A[k, 0] * rho_x + A[k, 1] * rho_y + A[k, 2] for k in range(3))
    X = tuple(depth * m[k] + c[k] for k in range(3))
    return R, (rho_x, rho_y), m, X


def _projection(K_b, X, min_depth):
    """``(u, v, iz, in_front)``; ``iz = 1 / X_z`` with the divisor guarded behind the camera."""
    in_front = X[2] > min_depth
    iz = 1.0 / jnp.where(in_front, X[2], jnp.ones_like(X[2]))
    u = (K_b[0, 0] * X[0] + K_b[0, 1] * X[1]) * iz + K_b[0, 2]
    v = K_b[1, 1] * X[1] * iz + K_b[1, 2]
    return u, v, iz, in_front


def direction_terms(T, K_a, K_b, sites, weights, depth, min_depth, backward: bool):
    """Per-pixel Jacobian rows and residuals of one direction (module docstring).

    Returns ``(J_u, J_v, J_u_Z, J_v_Z, e_u, e_v, w)``: ``J_u``, ``J_v`` tuples of six
    ``(N,)`` arrays (d/d(v, w)), the rest ``(N,)``; ``w`` is the weight, zeroed for
    points behind camera ``b``.
    """
    R, (rho_x, rho_y), m, X = _camera_points(T, K_a, sites, depth, backward)
    u, v, iz, in_front = _projection(K_b, X, min_depth)
    fx, skew, cx, fy, cy = K_b[0, 0], K_b[0, 1], K_b[0, 2], K_b[1, 1], K_b[1, 2]
    g_u = (fx * iz, skew * iz, -(u - cx) * iz)
    g_v = (jnp.zeros_like(iz), fy * iz, -(v - cy) * iz)

    def pose_row(g):
        if backward:
            h = tuple(R[k, 0] * g[0] + R[k, 1] * g[1] + R[k, 2] * g[2] for k in range(3))
            Y = (depth * rho_x, depth * rho_y, depth)
            return (-h[0], -h[1], -h[2]) + _cross(h, Y)
        return g + _cross(X, g)

    def depth_entry(g):
        return g[0] * m[0] + g[1] * m[1] + g[2] * m[2]

    w = jnp.where(in_front, weights, jnp.zeros_like(weights))
    return pose_row(g_u), pose_row(g_v), depth_entry(g_u), depth_entry(g_v), u - sites[2], v - sites[3], w


def direction_cost(T, K_a, K_b, sites, weights, depth, min_depth, backward: bool):
    """``1/2 sum w |pi_b(X) - q|^2`` of one direction (no Jacobians)."""
    T, K_a, K_b, sites, weights, depth = _own_pass(T, K_a, K_b, sites, weights, depth)
    _, _, _, X = _camera_points(T, K_a, sites, depth, backward)
    u, v, _, in_front = _projection(K_b, X, min_depth)
    e_u, e_v = u - sites[2], v - sites[3]
    return 0.5 * jnp.sum(jnp.where(in_front, weights, jnp.zeros_like(weights)) * (e_u * e_u + e_v * e_v))


def translational_parallax(T, K_a, K_b, sites, depth, min_depth):
    """Per site ``|pi_b(R Y + t) - pi_b(R Y)|``: the pixel motion due to the translation."""
    _, _, m, X = _camera_points(T, K_a, sites, depth, False)
    u, v, _, _ = _projection(K_b, X, min_depth)
    u_rot, v_rot, _, _ = _projection(K_b, tuple(depth * m_k for m_k in m), min_depth)
    return jnp.sqrt((u - u_rot) ** 2 + (v - v_rot) ** 2)


def direction_blocks(T, K_a, K_b, sites, weights, depth, min_depth, backward: bool):
    """``(H_pp (6, 6), H_pd (6, N), H_dd (N,), g_p (6,), g_d (N,), cost)`` of one direction."""
    J_u, J_v, J_u_Z, J_v_Z, e_u, e_v, w = direction_terms(T, K_a, K_b, sites, weights, depth, min_depth, backward)
    J_u, J_v = jnp.stack(J_u), jnp.stack(J_v)
    wJ_u, wJ_v = w * J_u, w * J_v
    H_pp = wJ_u @ J_u.T + wJ_v @ J_v.T
    g_p = wJ_u @ e_u + wJ_v @ e_v
    H_pd = wJ_u * J_u_Z + wJ_v * J_v_Z
    H_dd = w * (J_u_Z * J_u_Z + J_v_Z * J_v_Z)
    g_d = w * (J_u_Z * e_u + J_v_Z * e_v)
    cost = 0.5 * jnp.sum(w * (e_u * e_u + e_v * e_v))
    return H_pp, H_pd, H_dd, g_p, g_d, cost


def direction_max_H_dd(T, K_a, K_b, sites, weights, depth, min_depth, backward: bool):
    """``max_i H_dd[i]`` of one direction (the scale of the depth damping floor)."""
    T, K_a, K_b, sites, weights, depth = _own_pass(T, K_a, K_b, sites, weights, depth)
    _, _, J_u_Z, J_v_Z, _, _, w = direction_terms(T, K_a, K_b, sites, weights, depth, min_depth, backward)
    return jnp.max(w * (J_u_Z * J_u_Z + J_v_Z * J_v_Z), initial=0.0)


@jax.custom_jvp
def _fused_sums(arrays):
    """``[sum(a) for a in arrays]`` as one variadic reduction.

    XLA evaluates the producers of every operand once per site in a single loop; separate
    ``jnp.sum`` calls would each re-read (or recompute) the per-site terms. The derivative
    is the plain sum of the tangents (which JAX can also transpose for reverse mode).
    """
    zeros = tuple(jnp.zeros((), a.dtype) for a in arrays)
    return jax.lax.reduce(tuple(arrays), zeros, lambda x, y: tuple(u + v for u, v in zip(x, y)), (0,))


@_fused_sums.defjvp
def _fused_sums_jvp(primals, tangents):
    (arrays,), (arrays_dot,) = primals, tangents
    return _fused_sums(arrays), tuple(jnp.sum(t) for t in arrays_dot)


def direction_reduced(T, K_a, K_b, sites, weights, depth, min_depth, backward: bool, damping, floor_d):
    """This direction's ``(S_schur (6, 6), b (6,), diag(H_pp) (6,))`` (module docstring).

    The 21 entries of ``S_schur``, the 6 of ``b`` and the 6 of the extra diagonal term
    are sums over sites of products of the feature rows, taken in one fused pass.
    """
    T, K_a, K_b, sites, weights, depth, damping, floor_d = _own_pass(T, K_a, K_b, sites, weights, depth, damping,
                                                                     floor_d)
    J_u, J_v, J_u_Z, J_v_Z, e_u, e_v, w = direction_terms(T, K_a, K_b, sites, weights, depth, min_depth, backward)
    j2 = J_u_Z * J_u_Z + J_v_Z * J_v_Z
    c = w * j2 / (w * j2 * (1.0 + damping) + floor_d)
    has_j = j2 > 0
    inv_norm = jax.lax.rsqrt(jnp.where(has_j, j2, jnp.ones_like(j2)))
    unit_u = jnp.where(has_j, J_u_Z * inv_norm, jnp.ones_like(j2))
    unit_v = jnp.where(has_j, J_v_Z * inv_norm, jnp.zeros_like(j2))
    rows_u, rows_v = J_u + (e_u,), J_v + (e_v,)
    along = [unit_u * a + unit_v * b for a, b in zip(rows_u, rows_v)]  # u^T [J | e]
    normal = [unit_u * b - unit_v * a for a, b in zip(rows_u, rows_v)]  # n^T [J | e], n = (-u_v, u_u)
    w_rest = w * jnp.maximum(1.0 - c, 0.0)
    pairs = [(k, l) for k in range(7) for l in range(k, 7) if k < 6]
    products = [w * normal[k] * normal[l] + w_rest * along[k] * along[l] for k, l in pairs]
    products += [c * w * along[k] * along[k] for k in range(6)]
    sums = _fused_sums(tuple(products))
    gram = dict(zip(pairs, sums[:len(pairs)]))
    S = jnp.stack([jnp.stack([gram[min(k, l), max(k, l)] for l in range(6)]) for k in range(6)])
    b = -jnp.stack([gram[k, 6] for k in range(6)])
    return S, b, jnp.diagonal(S) + jnp.stack(sums[len(pairs):])


def direction_depth_step(T, K_a, K_b, sites, weights, depth, min_depth, backward: bool, damping, floor_d, dp):
    """Back-substituted depth step ``dd = -w j^T (e + J dp) / H_dd~`` of one direction."""
    T, K_a, K_b, sites, weights, depth, damping, floor_d, dp = _own_pass(T, K_a, K_b, sites, weights, depth,
                                                                         damping, floor_d, dp)
    J_u, J_v, J_u_Z, J_v_Z, e_u, e_v, w = direction_terms(T, K_a, K_b, sites, weights, depth, min_depth, backward)
    j2 = J_u_Z * J_u_Z + J_v_Z * J_v_Z
    H_dd = w * j2 * (1.0 + damping) + floor_d
    lin_u = e_u + sum(dp[k] * J_u[k] for k in range(6))
    lin_v = e_v + sum(dp[k] * J_v[k] for k in range(6))
    return -w * (J_u_Z * lin_u + J_v_Z * lin_v) / H_dd
