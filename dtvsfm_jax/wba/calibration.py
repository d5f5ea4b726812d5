"""Unknown focal lengths as globals of the bundle adjustment: the modes, the intrinsics, the prior.

Modes (``WBAConfig.calibration``, :data:`CALIBRATIONS`):

* ``"known"``: ``K_r`` and ``K_s`` are given and fixed; the globals are the pose (``P = 6``).
* ``"shared_focal"``: one unknown focal length ``f`` for both views (``P = 7``).
* ``"two_focals"``: ``f_r`` and ``f_s`` (``P = 8``).

Parameterisation. The extras of :class:`solvers.PoseAndExtras` are log focal lengths,
``e = log f`` with ``f = K[0, 0]`` in pixels. ``K(f)`` keeps the principal point and the
other entries' ratios to ``fx`` (the aspect ratio ``fy / fx`` and the skew)::

    K(f) = [[f, f s_0, c_x], [0, f a_0, c_y], [0, 0, 1]],   s_0 = K[0, 1] / K[0, 0],  a_0 = K[1, 1] / K[0, 0]

(where K is unknown the pipeline builds ``K`` with the principal point at the image
centre and ``a_0 = 1``, ``s_0 = 0``). In log coordinates the Jacobian column of a residual
is ``dr / de = f dr / df``, in pixels like the rotation's columns (pixels per radian), so
the Jacobi-scaled reduced system stays as well conditioned as the pose's, and ``f`` stays
positive whatever the step. Derivatives (used by :mod:`dtvsfm_jax.wba.closed_form`): for
the destination camera ``b`` of a direction ``du/de_b = u - c_x``, ``dv/de_b = v - c_y``;
for the sites' camera ``a``, ``rho = K_a^{-1} [p; 1]`` gives ``d rho / de_a = -(rho_x,
rho_y, 0)``.

Focal prior. A weak Gaussian prior keeps the focal lengths defined where the data do not
determine them (near-degenerate motion: little rotation, or optical axes that meet): per
unknown focal the residual ``sqrt(mu_f) (e - log f_prior)`` with ``mu_f =
focal_prior_weight * sum(w)``. The data determine ``log f`` only through the
rotational flow and the ratio of the rotation to the translation (a focal change is
otherwise absorbed by the depths, the rotation and the translation direction): on
synthetic 96x72 pairs (60 degrees field of view, 3 to 9 degrees of rotation) their
marginal information on ``log f`` was 0.05 to 1.2 per unit of weight (in units of
``1 / sigma^2``), so the default ``focal_prior_weight = 1e-4`` moves a focal by at most
0.2% of its start's error there, while a pair whose data say nothing keeps its focal
near the prior. ``f_prior`` is the start's focal length unless given
(:func:`dtvsfm_jax.wba.solve_wba`). Where the prior carries more than
:data:`PRIOR_DOMINATES` of a focal's marginal information at the solution (``mu_f
[S^{-1}]_kk``, :mod:`dtvsfm_jax.wba.covariance`), the result flags that focal as not
observed (``WBAResult.focal_observed``).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

#: The calibration modes of the bundle adjustment.
CALIBRATIONS = ("known", "shared_focal", "two_focals")
#: A focal length is "not observed" when the prior's share of its marginal information exceeds this.
PRIOR_DOMINATES = 0.5


def num_focals(calibration: str) -> int:
    """The number ``k`` of unknown focal lengths (the extras of the globals)."""
    return CALIBRATIONS.index(calibration)


def focal_indices(calibration: str) -> tuple[int, int] | None:
    """``(index of f_r, index of f_s)`` among the extras, or None where K is known."""
    return {"known": None, "shared_focal": (0, 0), "two_focals": (0, 1)}[calibration]


def focal_columns(calibration: str, backward: bool) -> tuple[tuple[bool, bool], ...]:
    """Per extra, whether it is the log focal of a direction's camera ``a`` and of its camera ``b``.

    The forward direction's ``(a, b)`` is ``(r, s)``, the backward one's ``(s, r)``
    (:class:`dtvsfm_jax.wba.closed_form.Direction`).
    """
    indices = focal_indices(calibration)
    if indices is None:
        return ()
    index_a, index_b = indices[::-1] if backward else indices
    return tuple((index_a == k, index_b == k) for k in range(num_focals(calibration)))


#: The entries of ``K`` that scale with the focal length: ``fx``, the skew and ``fy``.
_FOCAL_ENTRIES = np.array([[1.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]])


def with_focal(K, focal):
    """``K(f)`` of the module docstring: ``K`` ``(3, 3)`` with ``fx = focal``, the other ratios kept.

    Works on numpy or JAX arrays and returns the same kind.
    """
    entries = _FOCAL_ENTRIES.astype(K.dtype)
    return K * (1.0 + entries * (focal / K[0, 0] - 1.0))


def initial_log_focals(K_r: jnp.ndarray, K_s: jnp.ndarray, calibration: str) -> jnp.ndarray:
    """The extras ``(k,)`` at the start: ``log fx`` of each unknown focal (shared: of the mean of both)."""
    if calibration == "known":
        return jnp.zeros((0,), K_r.dtype)
    if calibration == "shared_focal":
        return jnp.log(0.5 * (K_r[0, 0] + K_s[0, 0]))[None]
    return jnp.log(jnp.stack([K_r[0, 0], K_s[0, 0]]))


def intrinsics(log_focals: jnp.ndarray, K_r: jnp.ndarray, K_s: jnp.ndarray,
               calibration: str) -> tuple[jnp.ndarray, jnp.ndarray]:
    """``(K_r(e), K_s(e))``: the given ``K`` where it is known, ``K(exp(e))`` otherwise."""
    indices = focal_indices(calibration)
    if indices is None:
        return K_r, K_s
    focals = jnp.exp(log_focals)
    return with_focal(K_r, focals[indices[0]]), with_focal(K_s, focals[indices[1]])
