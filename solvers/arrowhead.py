"""Arrowhead normal equations and their explicit Schur reduction.

The unknowns of a structured least-squares step are ``P`` global parameters ``dp`` and one
scalar local parameter ``dd_i`` per residual site ``i``. Sites come in groups (for example
the two directions of a two-view bundle adjustment), group ``g`` holding ``N_g`` sites;
every per-site array is stored as a flat ``(N_g,)`` array ("structure of arrays") and the
global-by-local block as ``(P, N_g)``, one contiguous row per global parameter. (Sites
that observe only the globals add to ``H_pp`` and have no local block.)

Because site ``i`` couples only to the globals and to its own local parameter, the
(symmetric) Hessian is an arrowhead::

    [ H_pp   H_pd ] [dp]   [x_p]            H_pp  (P, P)
    [ H_dp   H_dd ] [dd] = [x_d]            H_pd  (P, N) = H_dp^T,  H_dd (N,) diagonal

(a Newton / Gauss-Newton step has right-hand side ``x = -g``). Eliminating ``dd``
explicitly (the Schur complement of the diagonal block) gives the small reduced system::

    S  = H_pp - sum_i H_pd[:, i] H_pd[:, i]^T / H_dd[i]          (P, P)
    b  = x_p  - sum_i H_pd[:, i] x_d[i] / H_dd[i]                 (P,)
    S dp = b
    dd_i = (x_d[i] - H_pd[:, i]^T dp) / H_dd[i]                   (back-substitution)

Memory stays linear in the number of sites: the full ``(P + N)``-square matrix is never
formed.

Damping (Levenberg-Marquardt, Marquardt's diagonal scaling) replaces the diagonals by::

    H_pp~ = H_pp + lambda * diag(max(diag(H_pp), floor_p))
    H_dd~ = H_dd + (lambda + rho) * max(H_dd, 0) + tiny

with ``rho = 1e2 * eps`` and ``tiny`` the smallest normal number of the dtype and
``floor_p = rho * max(mean(diag(H_pp)), tiny)``. The local ridge is per site, so damping a
site needs nothing from the others (no pass over the sites for a maximum): ``rho`` keeps
the Schur complement of a site strictly positive also at ``lambda = 0``, and ``tiny``
keeps the division defined where ``H_dd = 0`` (a site with zero weight has ``H_dd = 0``,
``H_pd = 0``, ``x_d = 0`` and gets ``dd = 0``).

The reduced system is solved after symmetric diagonal (Jacobi) scaling,
``(D S D + rho I) y = D b``, ``dp = D y`` with ``D = diag(S)^{-1/2}`` (entries of ``diag(S)``
floored at ``rho * max diag(S)``): the pose block mixes translations (pixels per unit
length) and rotations (pixels per radian), whose scales differ by orders of magnitude,
and in float32 the unscaled matrix loses most of its digits. The ridge ``rho I`` keeps a
system with no data at all (every weight zero) solvable: it then returns ``dp = 0``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class ArrowheadSystem(NamedTuple):
    """Blocks of the arrowhead Hessian and the gradient (see the module docstring).

    ``H_pd``, ``H_dd`` and ``g_d`` are tuples with one entry per site group with a local
    parameter (empty where no group has one: then the system is ``H_pp dp = x_p``).
    """

    H_pp: jax.Array  # (P, P)
    H_pd: tuple[jax.Array, ...]  # of (P, N_g)
    H_dd: tuple[jax.Array, ...]  # of (N_g,)
    g_p: jax.Array  # (P,)
    g_d: tuple[jax.Array, ...]  # of (N_g,)


def _relative_floor(dtype) -> float:
    """Relative floor ``rho`` of the local ridge, the global damping floor and the reduced-system ridge."""
    return 1e2 * float(jnp.finfo(dtype).eps)


def global_damping(diag_pp: jax.Array, damping: jax.Array) -> jax.Array:
    """``lambda * max(diag(H_pp), floor_p)`` ``(P,)``, the diagonal added to ``H_pp``, from ``diag(H_pp)`` ``(P,)``."""
    floor_p = _relative_floor(diag_pp.dtype) * jnp.maximum(jnp.mean(diag_pp), jnp.finfo(diag_pp.dtype).tiny)
    return damping * jnp.maximum(diag_pp, floor_p)


def damp_local(H_dd: jax.Array, damping: jax.Array) -> jax.Array:
    """``H_dd~ = H_dd + (lambda + rho) * max(H_dd, 0) + tiny``, ``(N_g,)``."""
    finfo = jnp.finfo(H_dd.dtype)
    return H_dd + (damping + _relative_floor(H_dd.dtype)) * jnp.maximum(H_dd, 0.0) + finfo.tiny


def damp(system: ArrowheadSystem, damping: jax.Array) -> ArrowheadSystem:
    """The damped system ``(H_pp~, H_pd, H_dd~)`` of the module docstring (same gradient)."""
    H_pp = system.H_pp + jnp.diag(global_damping(jnp.diagonal(system.H_pp), damping))
    return system._replace(H_pp=H_pp, H_dd=tuple(damp_local(h, damping) for h in system.H_dd))


def schur_complement(system: ArrowheadSystem, x_p: jax.Array,
                     x_d: tuple[jax.Array, ...]) -> tuple[jax.Array, jax.Array]:
    """``(S (P, P), b (P,))`` of the module docstring for the right-hand side ``(x_p, x_d)``."""
    S = system.H_pp
    b = x_p
    for H_pd, H_dd, x in zip(system.H_pd, system.H_dd, x_d):
        H_pd_over_dd = H_pd / H_dd
        S = S - H_pd_over_dd @ H_pd.T
        b = b - H_pd_over_dd @ x
    return S, b


def solve_reduced(S: jax.Array, b: jax.Array) -> jax.Array:
    """``dp`` ``(P,)`` with ``S dp = b`` (``S`` ``(P, P)``), solved after diagonal scaling (module docstring)."""
    rho = _relative_floor(S.dtype)
    diag = jnp.diagonal(S)
    diag = jnp.maximum(diag, rho * jnp.maximum(jnp.max(diag), jnp.finfo(S.dtype).tiny))
    D = jax.lax.rsqrt(diag)
    S_scaled = D[:, None] * S * D[None, :] + rho * jnp.eye(S.shape[0], dtype=S.dtype)
    return D * jnp.linalg.solve(S_scaled, D * b)


def back_substitute(system: ArrowheadSystem, dp: jax.Array, x_d: tuple[jax.Array, ...]) -> tuple[jax.Array, ...]:
    """``dd_i = (x_d[i] - H_pd[:, i]^T dp) / H_dd[i]`` for every group."""
    return tuple((x - dp @ H_pd) / H_dd for H_pd, H_dd, x in zip(system.H_pd, system.H_dd, x_d))


def solve_arrowhead(system: ArrowheadSystem, x_p: jax.Array,
                    x_d: tuple[jax.Array, ...]) -> tuple[jax.Array, tuple[jax.Array, ...]]:
    """Solve the arrowhead system for the right-hand side ``(x_p (P,), x_d tuple of (N_g,))`` by Schur reduction.

    ``system`` is used as given (damp it first with :func:`damp` where needed).
    Returns ``(dp (P,), dd tuple of (N_g,))``.
    """
    S, b = schur_complement(system, x_p, x_d)
    dp = solve_reduced(S, b)
    return dp, back_substitute(system, dp, x_d)


def newton_step(system: ArrowheadSystem, damping: jax.Array) -> tuple[jax.Array, tuple[jax.Array, ...]]:
    """The damped (Gauss-)Newton step ``(dp (P,), dd tuple of (N_g,))``: ``H~ [dp; dd] = -[g_p; g_d]``."""
    damped = damp(system, damping)
    return solve_arrowhead(damped, -system.g_p, tuple(-g for g in system.g_d))
