"""Focal lengths from a fundamental matrix (Bougnoux's formula), with a fallback from the image size.

Convention: ``x_s^T F x_r = 0`` for pixel coordinates ``x = (x, y, 1)`` (OpenCV's pixel-centre
convention), ``F = K_s^{-T} E K_r^{-1}``. With ``K = [[f, 0, c_x], [0, f, c_y], [0, 0, 1]]``
(square pixels, no skew, known principal point ``p = (c_x, c_y, 1)``), the epipoles
``e_r`` (``F e_r = 0``) and ``e_s`` (``F^T e_s = 0``) and ``I~ = diag(1, 1, 0)``, Bougnoux's
formula (Hartley and Zisserman, 2nd ed., Sec. 19.6 and Ex. 19.11) gives::

    f_r^2 = -(p_s^T [e_s]_x I~ F p_r p_r^T F^T p_s) / (p_s^T [e_s]_x I~ F I~ F^T p_s)
    f_s^2 = -(p_r^T [e_r]_x I~ F^T p_s p_s^T F p_r) / (p_r^T [e_r]_x I~ F^T I~ F p_r)

exactly for a noise-free ``F`` (the scale and sign of ``F`` and of the epipoles cancel).
It fails (``f^2 <= 0``, or a denominator near zero: NaN here) where the optical axes
nearly meet, for example when the translation is along the axis or the rotation is
small, and it is sensitive to the principal point and to errors in ``F``; the pipeline
therefore uses its estimates only as candidates of the focal search
(:mod:`dtvsfm_jax.pose.focal_search`). Where nothing better is known the focal length is
the size prior ``SIZE_PRIOR_FACTOR * max(W, H)`` (1.2 max(W, H), a field of view of 45
degrees along the longer side, typical of phone and compact cameras).
"""

from __future__ import annotations

import numpy as np

#: The fallback focal length, in units of the longer image side.
SIZE_PRIOR_FACTOR = 1.2
#: A formula's denominator below this fraction of its scale counts as zero.
_DEGENERATE = 1e-12


def image_centre(width: int, height: int) -> np.ndarray:
    """The principal point at the image centre, ``((W - 1) / 2, (H - 1) / 2)`` (pixel-centre convention)."""
    return np.array([(width - 1) / 2.0, (height - 1) / 2.0])


def size_prior_focal(width: int, height: int) -> float:
    """``SIZE_PRIOR_FACTOR * max(W, H)``, pixels."""
    return SIZE_PRIOR_FACTOR * float(max(width, height))


def cross_matrix(v: np.ndarray) -> np.ndarray:
    """``[v]_x``, the ``(3, 3)`` matrix with ``[v]_x w = v x w``."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _squared_focal(F: np.ndarray, e_other: np.ndarray) -> float:
    """``f^2`` of the camera on the right of ``F``, principal points at the origin (``p = (0, 0, 1)``)."""
    I_tilde = np.diag([1.0, 1.0, 0.0])
    p = np.array([0.0, 0.0, 1.0])
    left = p @ cross_matrix(e_other) @ I_tilde
    numerator = -(left @ F @ p) * (p @ F.T @ p)
    denominator = left @ F @ I_tilde @ F.T @ p
    if not np.isfinite(denominator) or abs(denominator) <= _DEGENERATE:
        return float("nan")
    return float(numerator / denominator)


def bougnoux_focals(F, principal_r, principal_s, scale: float) -> tuple[float, float]:
    """``(f_r, f_s)`` in pixels by the module docstring's formula; NaN where ``f^2 <= 0`` or degenerate.

    ``principal_r``, ``principal_s``: the principal points ``(c_x, c_y)``; ``scale``: a length
    of the image's size (pixels). The formula runs in the coordinates ``(x - c) / scale``
    (``F' = N_s^T F N_r``, ``N = [[scale, 0, c_x], [0, scale, c_y], [0, 0, 1]]``, unit norm),
    where every term is of order one, and ``f = scale f'``.
    """
    def normaliser(principal):
        return np.array([[scale, 0.0, principal[0]], [0.0, scale, principal[1]], [0.0, 0.0, 1.0]])

    F = normaliser(principal_s).T @ np.asarray(F, np.float64) @ normaliser(principal_r)
    F = F / np.linalg.norm(F)
    U, _, Vt = np.linalg.svd(F)
    e_r, e_s = Vt[2], U[:, 2]  # F e_r = 0, F^T e_s = 0
    squares = (_squared_focal(F, e_s), _squared_focal(F.T, e_r))
    return tuple(scale * float(np.sqrt(f2)) if np.isfinite(f2) and f2 > 0 else float("nan") for f2 in squares)
