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

Focal columns (unknown intrinsics, :mod:`dtvsfm_jax.wba.calibration`), one per log focal
length ``e`` after the six pose columns, ``P = 6 + k``: scaling camera ``b``'s focal
moves the projection about the principal point, ``(du, dv)/de_b = (u - cx, v - cy)``;
scaling camera ``a``'s moves the ray, ``d rho / de_a = -(rho_x, rho_y, 0)``, so
``dX/de_a = -Z A (rho_x, rho_y, 0)`` and the column is ``g . dX/de_a``. A shared focal
(both cameras) is the sum of the two. Every pass below is written for any ``P``.

Fused Schur reduction. With ``J`` the site's 2x6 pose Jacobian, ``j`` its depth column
(2,), ``H_dd = w |j|^2`` and ``H_dd~`` its damped value (:func:`solvers.damp_local`), the site's share of the reduced system is::

    S_i = J^T M J,   b_i = -J^T M e,   M = w I - (w^2 / H_dd~) j j^T        (2x2)

and ``M = w n n^T + w (1 - c) u u^T`` with ``u = j / |j|``, ``n`` its normal and
``c = w |j|^2 / H_dd~`` (``u = (1, 0)`` where ``j = 0``). So with the feature rows
``f = sqrt(w) n^T [J | e]`` and ``h = sqrt(w (1 - c)) u^T [J | e]`` (7 entries each)::

    sum_i [f; h]^T [f; h] = [[S_schur, -b], [-b^T, .]]

the sums of their products (one fused pass over the sites) give the reduced matrix and
right-hand side; ``diag(H_pp) = sum w (J_u^2 + J_v^2)`` for the Marquardt damping is
``diag(S_schur) + sum c w (u^T J)^2``. The depth step is back-substituted per site,
``dd = -w j^T (e + J dp) / H_dd~``.

Site blocks. A pass over the sites (:func:`direction_trial`, :func:`direction_reduced`,
:func:`direction_cost`) runs on :data:`SITE_BLOCKS` contiguous blocks of the sites at once
(``vmap`` over a ``(blocks, N / blocks)`` view, then the blocks' sums added): XLA:CPU
runs the rows of such a reduction on separate threads, where it runs one flat reduction
on one. The sums are the same up to the order of the additions.

A direction enters as one :class:`Direction` (its pose, cameras, sites, weights and depths;
sites as flat arrays ``(px, py, qx, qy)``); the results are named tuples
(:class:`DirectionTerms`, :class:`DirectionBlocks`, :class:`ReducedShare`).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from solvers import damp_local


@dataclasses.dataclass(frozen=True)
class Direction:
    """One direction of the two-view objective: the sites of camera ``a`` seen in camera ``b``.

    A pytree whose leaves are the arrays; ``backward`` and ``min_depth`` are static
    (pytree metadata), so a :class:`Direction` can pass an optimisation barrier, ``jit``
    or ``vmap`` boundary and still select its branch in Python.

    Attributes:
      T: ``(4, 4)`` relative pose, reference to source (``X_s = R X_r + t``).
      K_a, K_b: ``(3, 3)`` intrinsics of the sites' camera and of the destination camera.
      sites: ``(px, py, qx, qy)``, flat ``(N,)`` arrays: pixel ``p`` and target ``q``.
      weights: ``(N,)`` weights ``w``.
      depth: ``(N,)`` depths ``Z``.
      backward: False for ``a = r, b = s`` (``A = R, c = t``), True for ``a = s, b = r``
        (``A = R^T, c = -R^T t``).
      min_depth: points with ``X_z <= min_depth`` count as behind camera ``b``.
      focal_columns: per log-focal column after the pose's six, whether it scales the
        focal of camera ``a`` and of camera ``b`` (:func:`dtvsfm_jax.wba.calibration.focal_columns`);
        empty where K is known.
    """

    T: jnp.ndarray
    K_a: jnp.ndarray
    K_b: jnp.ndarray
    sites: tuple
    weights: jnp.ndarray
    depth: jnp.ndarray
    backward: bool
    min_depth: float
    focal_columns: tuple = ()


jax.tree_util.register_dataclass(Direction, data_fields=["T", "K_a", "K_b", "sites", "weights", "depth"],
                                 meta_fields=["backward", "min_depth", "focal_columns"])


class DirectionTerms(NamedTuple):
    """Per-pixel Jacobian rows and residuals of one direction (module docstring).

    ``J_u``, ``J_v``: tuples of ``P`` ``(N,)`` arrays, ``d/d(v, w[, e])`` of ``u`` and ``v``;
    ``J_u_Z``, ``J_v_Z``: ``(N,)``, the depth column ``j``; ``e_u``, ``e_v``: ``(N,)``
    residual ``e``; ``w``: ``(N,)`` weight, zeroed for points behind camera ``b``.
    """

    J_u: tuple
    J_v: tuple
    J_u_Z: jnp.ndarray
    J_v_Z: jnp.ndarray
    e_u: jnp.ndarray
    e_v: jnp.ndarray
    w: jnp.ndarray


class DirectionBlocks(NamedTuple):
    """One direction's Gauss-Newton blocks and cost (see :mod:`solvers.arrowhead`).

    ``H_pp`` (P, P), ``H_pd`` (P, N), ``H_dd`` (N,), ``g_p`` (P,), ``g_d`` (N,),
    ``cost = 1/2 sum w |e|^2``.
    """

    H_pp: jnp.ndarray
    H_pd: jnp.ndarray
    H_dd: jnp.ndarray
    g_p: jnp.ndarray
    g_d: jnp.ndarray
    cost: jnp.ndarray


class ReducedShare(NamedTuple):
    """One direction's share of the damped Schur-reduced system (module docstring).

    ``S`` (P, P) the reduced matrix ``sum_i S_i``, ``b`` (P,) its right-hand side
    ``sum_i b_i``, ``diag_pp`` (P,) ``diag(H_pp)`` for the Marquardt damping.
    """

    S: jnp.ndarray
    b: jnp.ndarray
    diag_pp: jnp.ndarray


#: Contiguous blocks of the sites per pass (module docstring). One direction's trial pass at
#: 640x480 took 1.38 to 1.42 ms flat and 0.95 to 1.02 ms in 2 blocks on a 2-core CPU
#: (4 and 8 blocks: no faster). A direction whose site count is not a multiple runs flat.
SITE_BLOCKS = 2


def _per_block(pass_fn, direction: Direction, *args):
    """``pass_fn(block, *args)`` on each of the direction's site blocks, stacked on a leading axis."""
    n = direction.depth.shape[0]
    blocks = SITE_BLOCKS if n % SITE_BLOCKS == 0 else 1

    def split(a):
        return a.reshape(blocks, n // blocks)

    blocked = dataclasses.replace(direction, sites=tuple(split(a) for a in direction.sites),
                                  weights=split(direction.weights), depth=split(direction.depth))
    axes = dataclasses.replace(direction, T=None, K_a=None, K_b=None, sites=(0,) * len(direction.sites), weights=0,
                               depth=0)
    return jax.vmap(pass_fn, in_axes=(axes,) + (None,) * len(args))(blocked, *args)


def _summed(share: ReducedShare) -> ReducedShare:
    return ReducedShare(*(jnp.sum(a, axis=0) for a in share))


def _own_pass(*operands):
    """The operands behind an optimisation barrier, so that this pass shares nothing with others.

    Every pass over the sites (reduction, trial, cost) recomputes the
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


def _camera_points(direction: Direction):
    """``(R, rho, m = A rho, X = Z m + c)`` as tuples of flat arrays."""
    px, py = direction.sites[0], direction.sites[1]
    K_a, depth = direction.K_a, direction.depth
    R, t = direction.T[:3, :3], direction.T[:3, 3]
    A, c = (R.T, -(R.T @ t)) if direction.backward else (R, t)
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


def direction_terms(direction: Direction) -> DirectionTerms:
    """Per-pixel Jacobian rows and residuals of one direction (module docstring)."""
    R, (rho_x, rho_y), m, X = _camera_points(direction)
    K_b, depth, sites, weights = direction.K_b, direction.depth, direction.sites, direction.weights
    u, v, iz, in_front = _projection(K_b, X, direction.min_depth)
    fx, skew, cx, fy, cy = K_b[0, 0], K_b[0, 1], K_b[0, 2], K_b[1, 1], K_b[1, 2]
    g_u = (fx * iz, skew * iz, -(u - cx) * iz)
    g_v = (jnp.zeros_like(iz), fy * iz, -(v - cy) * iz)

    def pose_row(g):
        if direction.backward:
            h = tuple(R[k, 0] * g[0] + R[k, 1] * g[1] + R[k, 2] * g[2] for k in range(3))
            Y = (depth * rho_x, depth * rho_y, depth)
            return (-h[0], -h[1], -h[2]) + _cross(h, Y)
        return g + _cross(X, g)

    def depth_entry(g):
        return g[0] * m[0] + g[1] * m[1] + g[2] * m[2]

    A = R.T if direction.backward else R
    dX_de_a = tuple(-depth * (A[k, 0] * rho_x + A[k, 1] * rho_y) for k in range(3))  # -Z A (rho_x, rho_y, 0)

    def focal_row(g, offset):
        """The focal columns of one residual row; ``offset`` ``= u - cx`` or ``v - cy`` (camera ``b``)."""
        columns = []
        for scales_a, scales_b in direction.focal_columns:
            column = jnp.zeros_like(iz)
            if scales_a:
                column = column + g[0] * dX_de_a[0] + g[1] * dX_de_a[1] + g[2] * dX_de_a[2]
            if scales_b:
                column = column + offset
            columns.append(column)
        return tuple(columns)

    w = jnp.where(in_front, weights, jnp.zeros_like(weights))
    return DirectionTerms(pose_row(g_u) + focal_row(g_u, u - cx), pose_row(g_v) + focal_row(g_v, v - cy),
                          depth_entry(g_u), depth_entry(g_v), u - sites[2], v - sites[3], w)


def direction_cost(direction: Direction):
    """``1/2 sum w |pi_b(X) - q|^2`` of one direction (no Jacobians)."""
    (direction,) = _own_pass(direction)
    return jnp.sum(_per_block(_block_cost, direction))


def _block_cost(direction: Direction):
    _, _, _, X = _camera_points(direction)
    u, v, _, in_front = _projection(direction.K_b, X, direction.min_depth)
    e_u, e_v = u - direction.sites[2], v - direction.sites[3]
    weights = direction.weights
    return 0.5 * jnp.sum(jnp.where(in_front, weights, jnp.zeros_like(weights)) * (e_u * e_u + e_v * e_v))


def translational_parallax(direction: Direction):
    """Per site ``|pi_b(A Y + c) - pi_b(A Y)|``: the pixel motion due to the translation (no weights)."""
    _, _, m, X = _camera_points(direction)
    u, v, _, _ = _projection(direction.K_b, X, direction.min_depth)
    u_rot, v_rot, _, _ = _projection(direction.K_b, tuple(direction.depth * m_k for m_k in m), direction.min_depth)
    return jnp.sqrt((u - u_rot) ** 2 + (v - v_rot) ** 2)


#: Relative distance from ``min_depth`` within which a depth counts as held at the clamp (:func:`depth_determined`).
CLAMP_TOLERANCE = 1e-3


def depth_determined(direction: Direction, min_site_parallax_px):
    """Per site, whether the flow determines its depth: ``|pi(A Z m + c) - pi(A Z m)| >= min_site_parallax_px``.

    The translational parallax of a site is how far its depth moves its projection from
    where the point at infinity in the same direction projects. Moving the inverse depth
    ``1 / Z`` by ``delta`` moves the projection by about ``parallax * delta * Z``, so a flow
    error of ``sigma`` pixels is a relative depth error of about ``sigma / parallax``: below
    a pixel of parallax, flow with pixel-sized errors cannot tell the depth from infinity.
    Such sites are where the solve lets depths run off (their cost falls as ``Z -> inf``
    when the flow points slightly "beyond infinity"); their depth is reported as unknown.
    Nor is a site behind camera ``b``, one whose depth is not finite, or one held at the
    lower clamp ``min_depth`` (a bound the solve ran into, not a minimum of the cost): a
    depth within a relative :data:`CLAMP_TOLERANCE` of it, as the rescalings to ``|t| = 1``
    between refinement rounds move a clamped depth by an ulp or two (on a synthetic pair
    at 192x144, three pixels next to the epipole came out at ``1.0000001e-4`` and counted
    as known).
    """
    _, _, _, X = _camera_points(direction)
    in_front = X[2] > direction.min_depth
    free = jnp.isfinite(direction.depth) & (direction.depth > direction.min_depth * (1.0 + CLAMP_TOLERANCE))
    return (translational_parallax(direction) >= min_site_parallax_px) & in_front & free


def direction_blocks(direction: Direction) -> DirectionBlocks:
    """The Gauss-Newton blocks ``(H_pp, H_pd, H_dd, g_p, g_d)`` and the cost of one direction."""
    J_u, J_v, J_u_Z, J_v_Z, e_u, e_v, w = direction_terms(direction)
    J_u, J_v = jnp.stack(J_u), jnp.stack(J_v)
    wJ_u, wJ_v = w * J_u, w * J_v
    H_pp = wJ_u @ J_u.T + wJ_v @ J_v.T
    g_p = wJ_u @ e_u + wJ_v @ e_v
    H_pd = wJ_u * J_u_Z + wJ_v * J_v_Z
    H_dd = w * (J_u_Z * J_u_Z + J_v_Z * J_v_Z)
    g_d = w * (J_u_Z * e_u + J_v_Z * e_v)
    cost = 0.5 * jnp.sum(w * (e_u * e_u + e_v * e_v))
    return DirectionBlocks(H_pp, H_pd, H_dd, g_p, g_d, cost)


@jax.custom_jvp
def _fused_reduction(sums, maxima):
    """``([sum(a) for a in sums], [max(a) for a in maxima])`` as one variadic reduction.

    XLA evaluates the producers of every operand once per site in a single loop; separate
    ``jnp.sum`` / ``jnp.max`` calls would each re-read (or recompute) the per-site terms.
    The derivative of a sum is the sum of the tangents (which JAX can also transpose for
    reverse mode); the maxima (step sizes for a convergence test) have none.
    """
    operands = tuple(sums) + tuple(maxima)
    n = len(sums)
    inits = tuple(jnp.zeros((), a.dtype) for a in sums) + tuple(jnp.full((), -jnp.inf, a.dtype) for a in maxima)

    def combine(x, y):
        return tuple(u + v for u, v in zip(x[:n], y[:n])) + tuple(jnp.maximum(u, v) for u, v in zip(x[n:], y[n:]))

    out = jax.lax.reduce(operands, inits, combine, (0,))
    return out[:n], out[n:]


@_fused_reduction.defjvp
def _fused_reduction_jvp(primals, tangents):
    (sums, maxima), (sums_dot, _) = primals, tangents
    out = _fused_reduction(sums, maxima)
    return out, (tuple(jnp.sum(t) for t in sums_dot), tuple(jnp.zeros_like(m) for m in out[1]))


def _reduction_terms(terms: DirectionTerms, damping):
    """The per-site products whose sums are ``S_schur``, ``-b`` and the extra diagonal (module docstring).

    Returns ``(pairs, products)``: ``pairs`` the ``(k, l)`` index of each Gram entry
    (``k <= l``, ``l = P`` for the right-hand side), then ``P`` diagonal extras.
    """
    J_u, J_v, J_u_Z, J_v_Z, e_u, e_v, w = terms
    P = len(J_u)
    j2 = J_u_Z * J_u_Z + J_v_Z * J_v_Z
    c = w * j2 / damp_local(w * j2, damping)
    has_j = j2 > 0
    inv_norm = jax.lax.rsqrt(jnp.where(has_j, j2, jnp.ones_like(j2)))
    unit_u = jnp.where(has_j, J_u_Z * inv_norm, jnp.ones_like(j2))
    unit_v = jnp.where(has_j, J_v_Z * inv_norm, jnp.zeros_like(j2))
    rows_u, rows_v = tuple(J_u) + (e_u,), tuple(J_v) + (e_v,)
    along = [unit_u * a + unit_v * b for a, b in zip(rows_u, rows_v)]  # u^T [J | e]
    normal = [unit_u * b - unit_v * a for a, b in zip(rows_u, rows_v)]  # n^T [J | e], n = (-u_v, u_u)
    w_rest = w * jnp.maximum(1.0 - c, 0.0)
    pairs = [(k, l) for k in range(P) for l in range(k, P + 1)]
    products = [w * normal[k] * normal[l] + w_rest * along[k] * along[l] for k, l in pairs]
    products += [c * w * along[k] * along[k] for k in range(P)]
    return pairs, products


def _reduced_share(pairs, sums, P) -> ReducedShare:
    """The :class:`ReducedShare` from the sums of :func:`_reduction_terms`' products."""
    gram = dict(zip(pairs, sums[:len(pairs)]))
    S = jnp.stack([jnp.stack([gram[min(k, l), max(k, l)] for l in range(P)]) for k in range(P)])
    b = -jnp.stack([gram[k, P] for k in range(P)])
    return ReducedShare(S, b, jnp.diagonal(S) + jnp.stack(sums[len(pairs):]))


def direction_reduced(direction: Direction, damping) -> ReducedShare:
    """This direction's share ``(S_schur, b, diag(H_pp))`` of the reduced system (module docstring).

    The entries of ``S_schur``, of ``b`` and of the extra diagonal term are sums over
    sites of products of the feature rows, taken in one fused pass.
    """
    direction, damping = _own_pass(direction, damping)
    return _summed(_per_block(_block_reduced, direction, damping))


def _block_reduced(direction: Direction, damping) -> ReducedShare:
    terms = direction_terms(direction)
    pairs, products = _reduction_terms(terms, damping)
    sums, _ = _fused_reduction(tuple(products), ())
    return _reduced_share(pairs, sums, len(terms.J_u))


def _depth_step(terms: DirectionTerms, damping, dp):
    """``dd = -w j^T (e + J dp) / H_dd~`` from one direction's terms."""
    J_u, J_v, J_u_Z, J_v_Z, e_u, e_v, w = terms
    H_dd = damp_local(w * (J_u_Z * J_u_Z + J_v_Z * J_v_Z), damping)
    lin_u = e_u + sum(dp[k] * J_u[k] for k in range(len(J_u)))
    lin_v = e_v + sum(dp[k] * J_v[k] for k in range(len(J_v)))
    return -w * (J_u_Z * lin_u + J_v_Z * lin_v) / H_dd


class DirectionTrial(NamedTuple):
    """One direction's part of a Levenberg-Marquardt trial (:func:`direction_trial`).

    ``depth`` (N,) the trial depths; ``cost`` ``1/2 sum w |e|^2`` there; ``share`` the
    :class:`ReducedShare` there (damped with the next damping); ``local_step``
    ``max_i |d'_i - d_i| / (1 + |d_i|)``.
    """

    depth: jnp.ndarray
    cost: jnp.ndarray
    share: ReducedShare
    local_step: jnp.ndarray


def direction_trial(direction: Direction, dp, cameras_trial, damping, next_damping) -> DirectionTrial:
    """Depth step at ``direction``, trial point, cost and reduced share there, in one pass.

    ``dp`` is the global step computed at ``direction`` with ``damping``; the depths move
    by the back-substituted ``dd`` (clamped at ``min_depth``) and the globals to
    ``cameras_trial = (T, K_a, K_b)`` at the retracted globals (``exp(dp) T``, and the
    intrinsics of the moved focal lengths); the trial's share of the next reduced system
    is damped with ``next_damping``.
    """
    direction, dp, cameras_trial, damping, next_damping = _own_pass(direction, dp, cameras_trial, damping,
                                                                    next_damping)
    blocks = _per_block(_block_trial, direction, dp, cameras_trial, damping, next_damping)
    return DirectionTrial(blocks.depth.reshape(-1), jnp.sum(blocks.cost), _summed(blocks.share),
                          jnp.max(blocks.local_step))


def _block_trial(direction: Direction, dp, cameras_trial, damping, next_damping) -> DirectionTrial:
    dd = _depth_step(direction_terms(direction), damping, dp)
    depth = jnp.maximum(direction.depth + dd, direction.min_depth)
    T_trial, K_a_trial, K_b_trial = cameras_trial
    moved = dataclasses.replace(direction, T=T_trial, K_a=K_a_trial, K_b=K_b_trial, depth=depth)
    terms = direction_terms(moved)
    pairs, products = _reduction_terms(terms, next_damping)
    residual = terms.w * (terms.e_u * terms.e_u + terms.e_v * terms.e_v)
    relative_step = jnp.abs(depth - direction.depth) / (1.0 + jnp.abs(direction.depth))
    sums, (local_step,) = _fused_reduction(tuple(products) + (residual,), (relative_step,))
    return DirectionTrial(depth, 0.5 * sums[-1], _reduced_share(pairs, sums[:-1], len(terms.J_u)),
                          jnp.maximum(local_step, 0.0))
