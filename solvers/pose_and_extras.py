"""Global parameters of a structured least-squares problem: a pose on SE(3) and ``k`` extras.

``GlobalParams(pose, extra)``: ``pose`` is a ``(4, 4)`` rigid motion, ``extra`` a ``(k,)``
vector (``k = 0`` allowed; a focal length, a scale, ...). The tangent vector is
``dp = (v, w, de)`` of size ``P = 6 + k``, with ``(v, w)`` in the order of
:mod:`solvers.lie` (translation first). The retraction is the left update of the
paper's Eq. 7 for the pose and addition for the extras::

    pose <- exp(v, w) @ pose,      extra <- extra + de.
"""

from __future__ import annotations

from typing import NamedTuple

import jax

from solvers.lie import se3_exp

POSE_DIM = 6


class GlobalParams(NamedTuple):
    """A pose ``(4, 4)`` on SE(3) and extra Euclidean globals ``(k,)``."""

    pose: jax.Array  # (4, 4)
    extra: jax.Array  # (k,)


def num_global(params: GlobalParams) -> int:
    """``P = 6 + k``, the size of the global tangent vector."""
    return POSE_DIM + params.extra.shape[-1]


def retract_globals(params: GlobalParams, dp: jax.Array) -> GlobalParams:
    """``(exp(dp[:6]) @ pose, extra + dp[6:])``."""
    return GlobalParams(se3_exp(dp[:POSE_DIM]) @ params.pose, params.extra + dp[POSE_DIM:])
