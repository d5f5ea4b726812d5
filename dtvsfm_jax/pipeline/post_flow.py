"""Everything after the flow, for one pair, as one pure JAX function.

``estimate_pose_from_flow`` chains the stages of :class:`~dtvsfm_jax.pipeline.TwoViewSfM`
with static shapes so that it can be jit-compiled, vmapped over a batch, sharded over
devices and differentiated:

1. grid sample of confident correspondences (:func:`.correspondences.sample_grid_top_k`,
   both directions unless ``use_backward_flow`` is off);
2. RANSAC on the essential matrix in JAX (:func:`dtvsfm_jax.pose.ransac.estimate_essential_ransac`);
3. the mask ``m = [c >= gamma and epipolar inlier]`` and the weights ``w = m c``;
4. the WBA and its refinement rounds (:func:`.bundle_refinement.bundle_adjust_and_refine`).

Sparse matches of a flow backend are not used here (their number varies per pair).
A pair whose RANSAC fails, or which keeps fewer than ``min_correspondences`` weighted
pixels, is reported by ``success = False`` with the identity pose and zero depth.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dtvsfm_jax.pipeline.bundle_refinement import RefinementHistory, bundle_adjust_and_refine
from dtvsfm_jax.pipeline.config import PipelineConfig
from dtvsfm_jax.pipeline.correspondences import confident_inlier_mask, epipolar_inliers, sample_grid_top_k
from dtvsfm_jax.pose.ransac import RansacConfig, estimate_essential_ransac
from dtvsfm_jax.wba import WBAConfig
from solvers.compilation import jit as solver_jit
from solvers.lie import se3_inverse


class PoseEstimate(NamedTuple):
    """Output of :func:`estimate_pose_from_flow` (batched under vmap).

    ``T`` (4, 4) with ``||t|| = 1`` and depths ``(H, W)`` in that unit; ``T_ransac`` the
    initial pose; ``mask_r``, ``mask_s`` the confident-inlier masks; ``num_inliers`` of
    the RANSAC; ``history`` one entry per bundle adjustment; ``success`` False when no
    pose could be estimated.
    """

    T: jnp.ndarray
    depth_r: jnp.ndarray
    depth_s: jnp.ndarray
    T_ransac: jnp.ndarray
    mask_r: jnp.ndarray
    mask_s: jnp.ndarray
    num_inliers: jnp.ndarray
    parallax_ok: jnp.ndarray
    success: jnp.ndarray
    history: RefinementHistory


def ransac_config(config: PipelineConfig) -> RansacConfig:
    """The JAX RANSAC settings a pipeline configuration implies."""
    return RansacConfig(num_hypotheses=config.ransac_hypotheses, threshold_px=config.ransac_threshold_px,
                        confidence=config.ransac_confidence, num_plane_hypotheses=config.ransac_plane_hypotheses)


@partial(solver_jit, static_argnames="config")
def estimate_pose_from_flow(flow_r2s, flow_s2r, confidence_r, confidence_s, K_r, K_s, key,
                            config: PipelineConfig = PipelineConfig()) -> PoseEstimate:
    """Pose and depth of one pair from its flows ``(H, W, 2)`` and confidences ``(H, W)``.

    ``key`` seeds the grid sample's tie-breaking and the RANSAC hypotheses.
    """
    dtype = flow_r2s.dtype
    K_r, K_s = K_r.astype(dtype), K_s.astype(dtype)
    key_r, key_s, key_ransac = jax.random.split(key, 3)
    sample = partial(sample_grid_top_k, gamma=config.gamma, grid_cells=config.grid_cells,
                     per_cell=config.samples_per_cell)
    points_r, points_s, weights = sample(flow_r2s, confidence_r, key=key_r)
    if config.use_backward_flow:
        back_s, back_r, back_weights = sample(flow_s2r, confidence_s, key=key_s)
        points_r = jnp.concatenate([points_r, back_r])
        points_s = jnp.concatenate([points_s, back_s])
        weights = jnp.concatenate([weights, back_weights])
    ransac = estimate_essential_ransac(points_r, points_s, K_r, K_s, key_ransac,
                                       weights=(weights > 0).astype(dtype), config=ransac_config(config))
    T0 = ransac.T_0to1.astype(dtype)

    inliers_r = epipolar_inliers(flow_r2s, T0, K_r, K_s, config.ransac_threshold_px)
    inliers_s = epipolar_inliers(flow_s2r, se3_inverse(T0), K_s, K_r, config.ransac_threshold_px)
    mask_r = confident_inlier_mask(confidence_r, inliers_r, config.gamma, config.mask_mode)
    mask_s = confident_inlier_mask(confidence_s, inliers_s, config.gamma, config.mask_mode)
    mask_s = mask_s * float(config.use_backward_flow)
    weight_r, weight_s = mask_r * confidence_r, mask_s * confidence_s

    empty = (jnp.zeros((0, 2), dtype), jnp.zeros((0, 2), dtype), jnp.zeros((0,), dtype))
    geometry = bundle_adjust_and_refine(T0, flow_r2s, flow_s2r, weight_r, weight_s, K_r, K_s, empty, empty,
                                        refinement_iterations=config.refinement_iterations,
                                        rbf_sigma=config.rbf_sigma, flow_mix=config.flow_mix,
                                        wba_config=WBAConfig(iterations=config.wba_iterations),
                                        depth_start=config.wba_depth_start)
    enough = jnp.sum(weight_r > 0) + jnp.sum(weight_s > 0) >= config.min_correspondences
    success = ransac.success & enough & jnp.all(jnp.isfinite(geometry.T))
    eye = jnp.eye(4, dtype=dtype)
    return PoseEstimate(
        T=jnp.where(success, geometry.T, eye), depth_r=jnp.where(success, geometry.depth_r, 0.0),
        depth_s=jnp.where(success, geometry.depth_s, 0.0), T_ransac=T0, mask_r=mask_r, mask_s=mask_s,
        num_inliers=ransac.num_inliers, parallax_ok=geometry.parallax_ok & success, success=success,
        history=geometry.history)
