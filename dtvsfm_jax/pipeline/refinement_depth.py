"""The depth from which a refinement round computes its induced flow.

A refinement round (:mod:`.refinement`) compares the predicted flow ``Y`` with the flow
``Y_ind = induced_flow(T, D)`` of the previous round's pose ``T`` and a depth ``D`` of
each view. That depth comes from one of three sources (``RefinementConfig.depth``):

- ``"wba"``: the previous round's WBA depth. Every WBA pixel has a depth of its own, so
  ``Y_ind`` reproduces the flow's component along the epipolar line exactly, and
  ``|Y - Y_ind|`` is the pixel's distance from its epipolar line under ``T``.
- ``"network"`` (the paper's Sec. III-C): the pose-conditioned depth network of
  :mod:`dtvsfm_jax.depth`, fed both images and ``T``. Its depth owes nothing to the
  pixel's own flow, so ``|Y - Y_ind|`` also measures the flow's error along the
  epipolar line.
- ``"completed"``: the completion network (``use_wba_depth``), fed ``T`` and the previous
  round's WBA depth with the round-0 weights: the WBA's own depth where the gate trusts
  it, the network's elsewhere.

Scale: ``T``'s translation is normalised to ``||t|| = 1`` and the network returns depth
in that unit, the unit of the WBA depth; the source view's depth comes from the swapped
call (images and intrinsics swapped, ``T^{-1}``), as
:func:`dtvsfm_jax.depth.predict.predict_source_depth` computes it. A completion network
(``use_wba_depth``) is fed the previous round's WBA depth and the round-0 weight of each
pixel (0, "unknown", where that weight is 0). Pure JAX; jit, vmap and grad safe.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from dtvsfm_jax.depth.network import DepthNetConfig, DepthNetwork
from solvers.lie import se3_inverse


@dataclasses.dataclass(frozen=True)
class DepthNetworkInputs:
    """What the depth network needs besides the pose (a pytree; ``config`` is static).

    ``config`` the network's configuration, ``params`` its parameters, ``image_r`` and
    ``image_s`` the two images ``(H, W, 3)``.
    """

    config: DepthNetConfig
    params: Any
    image_r: jnp.ndarray
    image_s: jnp.ndarray


jax.tree_util.register_dataclass(DepthNetworkInputs, data_fields=["params", "image_r", "image_s"],
                                 meta_fields=["config"])


def network_depths(inputs: DepthNetworkInputs, T: jnp.ndarray, K_r: jnp.ndarray, K_s: jnp.ndarray,
                   wba_r: tuple[jnp.ndarray, jnp.ndarray] | None = None,
                   wba_s: tuple[jnp.ndarray, jnp.ndarray] | None = None) -> tuple[jnp.ndarray, jnp.ndarray]:
    """The network's depth ``(H, W)`` of the reference and the source view at pose ``T``.

    ``T`` maps the reference camera to the source camera; any non-zero ``||t||`` (it is
    normalised, and the depths are in units of ``||t|| = 1``). ``wba_*`` are each view's
    ``(WBA depth in the unit of T's t, WBA weight)`` (0 = unknown), used only by a
    completion network (``use_wba_depth``); the depth is divided by ``||t||`` here.
    """
    network = DepthNetwork(inputs.config)
    norm = jnp.linalg.norm(T[:3, 3])
    T_unit = T.at[:3, 3].divide(jnp.maximum(norm, jnp.finfo(T.dtype).tiny))
    use_wba = inputs.config.use_wba_depth

    def depth(image_a, image_b, K_a, K_b, T_ab, wba):
        batched = (wba[0][None] / norm, wba[1][None]) if use_wba else (None, None)
        return network.apply(inputs.params, image_a[None], image_b[None], K_a[None], K_b[None], T_ab[None],
                             *batched)[0]

    depth_r = depth(inputs.image_r, inputs.image_s, K_r, K_s, T_unit, wba_r)
    depth_s = depth(inputs.image_s, inputs.image_r, K_s, K_r, se3_inverse(T_unit), wba_s)
    return depth_r, depth_s
