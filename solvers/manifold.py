"""The global parameters of a structured problem: a point of a manifold, moved by a retraction.

The solver asks two things of the globals ``G`` (a :class:`Manifold`):

* ``tangent_dim``: the dimension ``P`` of the tangent space, the size of the global step
  ``dp`` (a Python int: it follows from shapes);
* ``retract(dp)``: ``G (+) dp`` for a tangent vector ``dp`` ``(P,)``, with ``G (+) 0 = G``
  and a derivative at ``0`` of rank ``P`` (a chart around ``G``).

Every linearisation is taken in these coordinates, ``J_p = d r(G (+) dp) / d dp`` at
``dp = 0``, and every update is ``G <- G (+) dp``, so an iterate never leaves the manifold
(a rotation is never updated by ``R + dR``). An implementation is a pytree of arrays (a
``NamedTuple`` of them, say) with these two members:
:class:`solvers.PoseAndExtras` (SE(3) times ``R^k``) is the one of the two-view bundle
adjustment; ``dtvsfm_jax.pose.polish.RotationAndDirection`` (SO(3) times S^2) another.
"""

from __future__ import annotations

from typing import Protocol

import jax


class Manifold(Protocol):
    """Global parameters with a retraction (module docstring)."""

    @property
    def tangent_dim(self) -> int:
        """``P``, the dimension of the tangent space."""

    def retract(self, dp: jax.Array) -> Manifold:
        """``G (+) dp`` for ``dp`` ``(P,)``."""
