"""The rotation group SO(3) and the rigid-motion group SE(3), on matrices.

Elements are plain matrices: rotations ``(..., 3, 3)``, rigid motions ``(..., 4, 4)``
with last row ``[0, 0, 0, 1]``. Leading axes are batch axes and broadcast.

Tangent vectors
---------------
* so(3): ``w`` (3,), the rotation vector; ``hat(w) = W`` with ``W x = w x x``.
* se(3): ``xi = (v, w)`` (6,), **translation part first, rotation part second**. This
  order is used everywhere in the project (solver blocks, Jacobians, tests).

Formulas (``theta = |w|``, ``W = hat(w)``)::

    exp(w)    = I + A W + B W^2                      A = sin(theta)/theta
    J_l(w)    = I + B W + C W^2                      B = (1 - cos(theta))/theta^2
    J_l(w)^-1 = I - W/2 + D W^2                      C = (theta - sin(theta))/theta^3
                                                     D = (1 - (theta/2) cot(theta/2))/theta^2
    exp(v, w) = [[exp(w), J_l(w) v], [0, 1]]
    log(T)    = (J_l(w)^-1 t, w),   w = log(R)

and the 6x6 left Jacobian of SE(3), ``[[J_l(w), Q(v, w)], [0, J_l(w)]]``, with ``Q`` in
Barfoot's closed form. ``J_l`` is the left Jacobian: ``exp(xi + d) ~ exp(J_l(xi) d) exp(xi)``.

Updates in the solvers are left-multiplied, ``T <- exp(d) @ T`` (the paper's Eq. 7).

Numerical safety
----------------
Each coefficient is evaluated by its Taylor series below a dtype-dependent threshold on
``theta^2`` and by the closed form above it. The closed form only ever sees a "safe"
``theta^2`` (the "double where" trick), so values *and* gradients are finite at the
identity. ``1 - cos`` is written ``2 sin^2(theta/2)`` to avoid cancellation. The
logarithm of a rotation goes through a unit quaternion chosen by Shepperd's rule (the
largest of ``1 + trace``, ``1 + 2 R_ii - trace``), so it is accurate near the identity
*and* near ``theta = pi``, where ``arccos((trace - 1)/2)`` loses half its digits.
Everything is jit, vmap and grad safe, in float32 and float64.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def _taylor_threshold(dtype) -> float:
    """theta^2 below which the series (kept to theta^6) is used instead of the closed form.

    The truncation error is ~theta^8 / 9!; the closed form loses ~eps / theta^2 digits to
    cancellation. 0.1 balances both in float32, 1e-3 in float64.
    """
    return 0.1 if jnp.finfo(dtype).bits <= 32 else 1e-3


def _coefficients(theta2: jax.Array):
    """``(A, B, C, D)`` of the module docstring as functions of ``theta^2``, NaN-safe."""
    small = theta2 < _taylor_threshold(theta2.dtype)
    t2 = jnp.where(small, jnp.ones_like(theta2), theta2)  # safe theta^2 for the closed form
    theta = jnp.sqrt(t2)
    half_sin = jnp.sin(0.5 * theta)
    sin = jnp.sin(theta)
    closed_a = sin / theta
    closed_b = 2.0 * half_sin**2 / t2
    closed_c = (theta - sin) / (t2 * theta)
    closed_d = (1.0 - 0.5 * theta * jnp.cos(0.5 * theta) / half_sin) / t2
    x = theta2
    series_a = 1.0 - x / 6.0 + x**2 / 120.0 - x**3 / 5040.0
    series_b = 0.5 - x / 24.0 + x**2 / 720.0 - x**3 / 40320.0
    series_c = 1.0 / 6.0 - x / 120.0 + x**2 / 5040.0 - x**3 / 362880.0
    series_d = 1.0 / 12.0 + x / 720.0 + x**2 / 30240.0 + x**3 / 1209600.0
    pick = lambda series, closed: jnp.where(small, series, closed)  # noqa: E731
    return pick(series_a, closed_a), pick(series_b, closed_b), pick(series_c, closed_c), pick(series_d, closed_d)


def _se3_q_coefficients(theta2: jax.Array):
    """Coefficients of Barfoot's ``Q(v, w)`` block, NaN-safe.

    ``c1 = (theta - sin)/theta^3``, ``c2 = (theta^2/2 + cos - 1)/theta^4``,
    ``c3 = (2 theta - 3 sin + theta cos)/(2 theta^5)``. Their closed forms cancel more
    digits than ``A..D`` do, so the series is used up to a larger ``theta^2``.
    """
    small = theta2 < (1.0 if jnp.finfo(theta2.dtype).bits <= 32 else 0.01)
    t2 = jnp.where(small, jnp.ones_like(theta2), theta2)
    theta = jnp.sqrt(t2)
    sin, cos = jnp.sin(theta), jnp.cos(theta)
    closed_c1 = (theta - sin) / (t2 * theta)
    closed_c2 = (0.5 * t2 - 2.0 * jnp.sin(0.5 * theta) ** 2) / (t2 * t2)
    closed_c3 = (2.0 * theta - 3.0 * sin + theta * cos) / (2.0 * t2 * t2 * theta)
    x = theta2
    series_c1 = 1.0 / 6.0 - x / 120.0 + x**2 / 5040.0 - x**3 / 362880.0
    series_c2 = 1.0 / 24.0 - x / 720.0 + x**2 / 40320.0 - x**3 / 3628800.0
    series_c3 = 1.0 / 120.0 - x / 2520.0 + x**2 / 120960.0 - x**3 / 9979200.0
    pick = lambda series, closed: jnp.where(small, series, closed)  # noqa: E731
    return pick(series_c1, closed_c1), pick(series_c2, closed_c2), pick(series_c3, closed_c3)


# ----------------------------------------------------------------------------- SO(3)


def so3_hat(w: jax.Array) -> jax.Array:
    """Skew-symmetric matrix ``(..., 3, 3)`` of ``w`` ``(..., 3)``: ``hat(w) x = w x x``."""
    wx, wy, wz = w[..., 0], w[..., 1], w[..., 2]
    zero = jnp.zeros_like(wx)
    return jnp.stack(
        [
            jnp.stack([zero, -wz, wy], axis=-1),
            jnp.stack([wz, zero, -wx], axis=-1),
            jnp.stack([-wy, wx, zero], axis=-1),
        ],
        axis=-2,
    )


def so3_vee(W: jax.Array) -> jax.Array:
    """Inverse of :func:`so3_hat` (uses the antisymmetric part of ``W``)."""
    return 0.5 * jnp.stack([W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]],
                           axis=-1)


def _theta2(w: jax.Array) -> jax.Array:
    """``|w|^2`` as ``(..., 1, 1)``, to scale ``(..., 3, 3)`` matrices."""
    return jnp.sum(w * w, axis=-1)[..., None, None]


def so3_exp(w: jax.Array) -> jax.Array:
    """Rotation matrix ``exp(hat(w)) = I + A W + B W^2`` (Rodrigues)."""
    a, b, _, _ = _coefficients(_theta2(w))
    W = so3_hat(w)
    return jnp.eye(3, dtype=w.dtype) + a * W + b * (W @ W)


def so3_left_jacobian(w: jax.Array) -> jax.Array:
    """Left Jacobian ``J_l(w) = I + B W + C W^2`` of SO(3)."""
    _, b, c, _ = _coefficients(_theta2(w))
    W = so3_hat(w)
    return jnp.eye(3, dtype=w.dtype) + b * W + c * (W @ W)


def so3_left_jacobian_inverse(w: jax.Array) -> jax.Array:
    """Inverse left Jacobian ``J_l(w)^{-1} = I - W/2 + D W^2`` (valid for ``|w| < 2 pi``)."""
    _, _, _, d = _coefficients(_theta2(w))
    W = so3_hat(w)
    return jnp.eye(3, dtype=w.dtype) - 0.5 * W + d * (W @ W)


def rotation_to_quaternion(R: jax.Array) -> jax.Array:
    """Unit quaternion ``(qw, qx, qy, qz)`` of a rotation matrix, by Shepperd's rule.

    Of the four algebraically equivalent extractions, the one whose square root has the
    largest argument (at least 1/4 of the maximum) is selected; the others are evaluated
    on a clamped argument so that their values and gradients stay finite.
    """
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    trace = r00 + r11 + r22
    d21, d02, d10 = R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]
    s01, s02, s12 = R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1]
    tiny = jnp.finfo(R.dtype).tiny ** 0.5

    def branch(arg):
        s = 2.0 * jnp.sqrt(jnp.maximum(1.0 + arg, tiny))  # s = 4 * (the selected component)
        return s

    s0, s1, s2, s3 = branch(trace), branch(2 * r00 - trace), branch(2 * r11 - trace), branch(2 * r22 - trace)
    candidates = jnp.stack(
        [
            jnp.stack([0.25 * s0, d21 / s0, d02 / s0, d10 / s0], axis=-1),
            jnp.stack([d21 / s1, 0.25 * s1, s01 / s1, s02 / s1], axis=-1),
            jnp.stack([d02 / s2, s01 / s2, 0.25 * s2, s12 / s2], axis=-1),
            jnp.stack([d10 / s3, s02 / s3, s12 / s3, 0.25 * s3], axis=-1),
        ],
        axis=-2,
    )
    choice = jnp.argmax(jnp.stack([trace, r00, r11, r22], axis=-1), axis=-1)
    one_hot = (jnp.arange(4) == choice[..., None])[..., None]
    return jnp.sum(jnp.where(one_hot, candidates, 0.0), axis=-2)


def so3_log(R: jax.Array) -> jax.Array:
    """Rotation vector ``w`` with ``exp(hat(w)) = R`` and ``|w| <= pi``.

    Through the quaternion ``q = (c, s u)`` with ``c >= 0``: ``theta = 2 atan2(|s u|, c)``,
    ``w = (theta / |s u|) s u``; the ratio uses its series ``2/c - 2 n^2/(3 c^3) + 2 n^4/(5 c^5)``
    for small ``n = |s u|``.
    """
    q = rotation_to_quaternion(R)
    q = jnp.where(q[..., :1] < 0, -q, q)
    c, vec = q[..., 0], q[..., 1:]
    n2 = jnp.sum(vec * vec, axis=-1)
    small = n2 < 0.25 * _taylor_threshold(R.dtype)
    n = jnp.sqrt(jnp.where(small, jnp.ones_like(n2), n2))
    ratio_closed = 2.0 * jnp.arctan2(n, c) / n
    c_safe = jnp.where(small, c, jnp.ones_like(c))
    ratio_series = 2.0 / c_safe - 2.0 * n2 / (3.0 * c_safe**3) + 2.0 * n2**2 / (5.0 * c_safe**5)
    return jnp.where(small, ratio_series, ratio_closed)[..., None] * vec


# ----------------------------------------------------------------------------- SE(3)


def se3_from_rotation_translation(R: jax.Array, t: jax.Array) -> jax.Array:
    """The 4x4 matrix ``[[R, t], [0, 1]]``."""
    top = jnp.concatenate([R, t[..., :, None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.asarray([0, 0, 0, 1], dtype=R.dtype), top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def se3_exp(xi: jax.Array) -> jax.Array:
    """``exp`` of ``xi = (v, w)``: ``[[exp(w), J_l(w) v], [0, 1]]``."""
    v, w = xi[..., :3], xi[..., 3:]
    a, b, c, _ = _coefficients(_theta2(w))
    W = so3_hat(w)
    W2 = W @ W
    eye = jnp.eye(3, dtype=xi.dtype)
    R = eye + a * W + b * W2
    t = ((eye + b * W + c * W2) @ v[..., None])[..., 0]
    return se3_from_rotation_translation(R, t)


def se3_log(T: jax.Array) -> jax.Array:
    """``xi = (v, w)`` with ``se3_exp(xi) = T``: ``w = log(R)``, ``v = J_l(w)^{-1} t``."""
    w = so3_log(T[..., :3, :3])
    v = (so3_left_jacobian_inverse(w) @ T[..., :3, 3:4])[..., 0]
    return jnp.concatenate([v, w], axis=-1)


def se3_compose(A: jax.Array, B: jax.Array) -> jax.Array:
    """``A B``: first apply ``B``, then ``A``."""
    return A @ B


def se3_inverse(T: jax.Array) -> jax.Array:
    """``T^{-1} = [[R^T, -R^T t], [0, 1]]`` (exact, no matrix inversion)."""
    Rt = jnp.swapaxes(T[..., :3, :3], -1, -2)
    return se3_from_rotation_translation(Rt, -(Rt @ T[..., :3, 3:4])[..., 0])


def se3_act(T: jax.Array, points: jax.Array) -> jax.Array:
    """``R X + t`` for points ``(..., 3)``; ``T`` broadcasts against the points' batch axes."""
    return (T[..., :3, :3] @ points[..., :, None])[..., 0] + T[..., :3, 3]


def se3_adjoint(T: jax.Array) -> jax.Array:
    """6x6 adjoint for the ``(v, w)`` order: ``[[R, hat(t) R], [0, R]]``.

    It satisfies ``T exp(xi) T^{-1} = exp(Ad(T) xi)``.
    """
    R, t = T[..., :3, :3], T[..., :3, 3]
    top = jnp.concatenate([R, so3_hat(t) @ R], axis=-1)
    bottom = jnp.concatenate([jnp.zeros_like(R), R], axis=-1)
    return jnp.concatenate([top, bottom], axis=-2)


def se3_left_jacobian(xi: jax.Array) -> jax.Array:
    """6x6 left Jacobian of SE(3) for ``xi = (v, w)``: ``[[J_l(w), Q(v, w)], [0, J_l(w)]]``.

    ``Q = V/2 + c1 (W V + V W + W V W) + c2 (W^2 V + V W^2 - 3 W V W)
    + c3 (W V W^2 + W^2 V W)`` with ``V = hat(v)`` (Barfoot, *State Estimation for
    Robotics*, Eq. 7.86; coefficients in :func:`_se3_q_coefficients`).
    """
    v, w = xi[..., :3], xi[..., 3:]
    theta2 = _theta2(w)
    c1, c2, c3 = _se3_q_coefficients(theta2)
    W, V = so3_hat(w), so3_hat(v)
    WV, VW, W2 = W @ V, V @ W, W @ W
    WVW = WV @ W
    Q = 0.5 * V + c1 * (WV + VW + WVW) + c2 * (W2 @ V + V @ W2 - 3.0 * WVW) + c3 * (WVW @ W + W @ WVW)
    J = so3_left_jacobian(w)
    top = jnp.concatenate([J, Q], axis=-1)
    bottom = jnp.concatenate([jnp.zeros_like(J), J], axis=-1)
    return jnp.concatenate([top, bottom], axis=-2)
