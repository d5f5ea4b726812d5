"""The bundle adjustment and its refinement rounds, as one jit-compiled JAX function.

Round 0 is the weighted bundle adjustment of the predicted flow with weights
``w = m * c``, its depths started by triangulating every site at the RANSAC pose
(``depth_start="triangulated"``, :func:`dtvsfm_jax.geometry.triangulate_depth`) or at
ones (``"ones"``, the paper's start); rounds ``1..N`` first refine both directions through the induced flow of
the previous round's ``(T, Z_r, Z_s)`` (:mod:`.refinement`) and then run the bundle
adjustment again, warm-started from the previous solution. The rounds are a
``lax.scan``, so the solver is compiled once whatever ``N`` is.

Sites are the ``H * W`` pixels of each image, followed by optional extra sites (sparse
matches) with their own weights; the extra sites keep their targets and weights in every
round (they carry no dense flow to refine).

A pixel's depth is observed only where its weight is positive in at least one round;
elsewhere the bundle adjustment never moves it from its initial value, and the output
reports it as 0 ("unknown", the convention of the depth files).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dtvsfm_jax.geometry import pixel_grid, triangulate_depth
from dtvsfm_jax.pipeline.refinement import refine_direction
from dtvsfm_jax.wba import WBAConfig, solve_wba
from solvers.compilation import jit as solver_jit
from solvers.lie import se3_inverse


class RefinementHistory(NamedTuple):
    """Per round (``N + 1`` entries): the pose, the final cost, converged, solver status."""

    T: jnp.ndarray
    cost: jnp.ndarray
    converged: jnp.ndarray
    status: jnp.ndarray


class RefinedGeometry(NamedTuple):
    """Output of :func:`bundle_adjust_and_refine`."""

    T: jnp.ndarray
    depth_r: jnp.ndarray  # (H, W), unit of t (||t|| = 1); 0 where no round observed the pixel
    depth_s: jnp.ndarray
    parallax_ok: jnp.ndarray
    history: RefinementHistory


def _sites(flow, weight, extra_pixels, extra_targets, extra_weights):
    height, width = weight.shape
    pixels = pixel_grid(height, width, flow.dtype).reshape(-1, 2)
    return (jnp.concatenate([pixels, extra_pixels]), jnp.concatenate([pixels + flow.reshape(-1, 2), extra_targets]),
            jnp.concatenate([weight.reshape(-1), extra_weights]))


#: Starts of the first bundle adjustment's depths.
DEPTH_STARTS = ("triangulated", "ones")


@partial(solver_jit,
         static_argnames=("refinement_iterations", "rbf_sigma", "flow_mix", "wba_config", "depth_start"))
def bundle_adjust_and_refine(T_init, flow_r2s, flow_s2r, weight_r, weight_s, K_r, K_s, extra_r, extra_s,
                             refinement_iterations: int, rbf_sigma: float, flow_mix: float,
                             wba_config: WBAConfig, depth_start: str = "triangulated") -> RefinedGeometry:
    """WBA, then ``refinement_iterations`` rounds of induced-flow refinement and WBA.

    Args:
      T_init: ``(4, 4)`` initial pose (RANSAC).
      flow_r2s, flow_s2r: ``(H, W, 2)`` predicted flows.
      weight_r, weight_s: ``(H, W)`` initial weights ``m * c``.
      extra_r, extra_s: ``(pixels (M, 2), targets (M, 2), weights (M,))`` extra sites of
        each direction (``M`` may be 0).
      depth_start: "triangulated" or "ones" (module docstring).
    """
    if depth_start not in DEPTH_STARTS:
        raise ValueError(f"depth_start must be one of {DEPTH_STARTS}, got {depth_start!r}")
    height, width = weight_r.shape
    n_dense = height * width
    dtype = flow_r2s.dtype
    n_r, n_s = n_dense + extra_r[0].shape[0], n_dense + extra_s[0].shape[0]

    def one_round(carry, round_index):
        T, site_depth_r, site_depth_s = carry
        depth_r = site_depth_r[:n_dense].reshape(height, width)
        depth_s = site_depth_s[:n_dense].reshape(height, width)
        mixed_r, reweighted_r = refine_direction(T, K_r, K_s, depth_r, flow_r2s, weight_r, rbf_sigma, flow_mix)
        mixed_s, reweighted_s = refine_direction(se3_inverse(T), K_s, K_r, depth_s, flow_s2r, weight_s, rbf_sigma,
                                                 flow_mix)
        first = round_index == 0
        sites_r = _sites(jnp.where(first, flow_r2s, mixed_r), jnp.where(first, weight_r, reweighted_r), *extra_r)
        sites_s = _sites(jnp.where(first, flow_s2r, mixed_s), jnp.where(first, weight_s, reweighted_s), *extra_s)
        solution = solve_wba(T, *sites_r, *sites_s, K_r, K_s, site_depth_r, site_depth_s, config=wba_config)
        record = RefinementHistory(solution.T, solution.cost_history[-1], solution.converged, solution.status)
        observed = (sites_r[2][:n_dense] > 0, sites_s[2][:n_dense] > 0)
        return (solution.T, solution.depth_r, solution.depth_s), (record, solution.parallax_ok, observed)

    T_init = T_init.astype(dtype)
    if depth_start == "triangulated":  # at |t| = 1, the scale the bundle adjustment works in
        T_unit = T_init.at[:3, 3].divide(jnp.maximum(jnp.linalg.norm(T_init[:3, 3]), jnp.finfo(dtype).tiny))
        start_r = _sites(flow_r2s, weight_r, *extra_r)
        start_s = _sites(flow_s2r, weight_s, *extra_s)
        depth_r0 = triangulate_depth(T_unit, K_r, K_s, start_r[0], start_r[1])
        depth_s0 = triangulate_depth(se3_inverse(T_unit), K_s, K_r, start_s[0], start_s[1])
    else:
        depth_r0, depth_s0 = jnp.ones((n_r,), dtype), jnp.ones((n_s,), dtype)
    carry0 = (T_init, depth_r0, depth_s0)
    (T, site_depth_r, site_depth_s), (history, parallax, (observed_r, observed_s)) = jax.lax.scan(
        one_round, carry0, jnp.arange(refinement_iterations + 1))
    depth_r = jnp.where(jnp.any(observed_r, axis=0), site_depth_r[:n_dense], 0.0).reshape(height, width)
    depth_s = jnp.where(jnp.any(observed_s, axis=0), site_depth_s[:n_dense], 0.0).reshape(height, width)
    return RefinedGeometry(T, depth_r, depth_s, parallax[-1], history)
