"""A pose on SE(3) and ``k`` Euclidean extras: the globals of a bundle adjustment.

``PoseAndExtras(pose, extra)``: ``pose`` is a ``(4, 4)`` rigid motion, ``extra`` a ``(k,)``
vector (``k = 0`` allowed; a focal length, a scale, ...). It is a :class:`solvers.Manifold`
with tangent vector ``dp = (v, w, de)`` of size ``P = 6 + k``, ``(v, w)`` in the order of
:mod:`solvers.lie` (translation first), and the retraction of the paper's Eq. 7 (a left
update) for the pose and addition for the extras::

    pose <- exp(v, w) @ pose,      extra <- extra + de.
"""

from __future__ import annotations

from typing import NamedTuple

import jax

from solvers.lie import se3_exp

#: Tangent dimension of the pose.
POSE_DIM = 6


class PoseAndExtras(NamedTuple):
    """A pose ``(4, 4)`` on SE(3) and extra Euclidean globals ``(k,)``."""

    pose: jax.Array  # (4, 4)
    extra: jax.Array  # (k,)

    @property
    def tangent_dim(self) -> int:
        """``P = 6 + k``."""
        return POSE_DIM + self.extra.shape[-1]

    def retract(self, dp: jax.Array) -> PoseAndExtras:
        """``(exp(dp[:6]) @ pose, extra + dp[6:])`` for ``dp`` ``(6 + k,)``."""
        return PoseAndExtras(se3_exp(dp[:POSE_DIM]) @ self.pose, self.extra + dp[POSE_DIM:])
