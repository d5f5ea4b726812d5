"""Everything after the initial pose, for one pair, as one pure JAX function: the one post-flow path.

Both RANSAC backends end here. The host backend (:func:`.initial_pose.host_initial_pose`)
and the JAX backend (:func:`.initial_pose.jax_initial_pose`) only supply the initial pose
and the RANSAC inlier flags of the sparse matches (an :class:`~.initial_pose.InitialPose`);
:func:`refine_initial_pose` then runs, with static shapes (jit, vmap, sharding, grad):

1. the mask ``m = [c >= gamma and epipolar inlier of the initial pose]`` of both views
   (:mod:`.correspondences`; at the starting intrinsics where the focal lengths are
   unknown) and the weights ``w = m c`` (zero backwards when ``use_backward_flow`` is off);
2. the sparse matches that are RANSAC inliers as extra WBA sites of both directions,
   with their weights (zero when ``use_sparse_matches`` is off); steps 1 and 2 are
   :func:`weighted_evidence`;
3. the WBA from both depth starts and the refinement rounds
   (:func:`.bundle_refinement.bundle_adjust_and_refine`).

:func:`estimate_pose_from_flow` is the JAX backend's whole post-flow pipeline (the
initial pose, then this function) as one jit-compiled function, vmapped by the batched
:func:`dtvsfm_jax.pipeline.batched.estimate_poses`. A pair fails (``success`` False, the
identity pose and zero depth) when its RANSAC sample has fewer than
``min_correspondences`` usable entries, the RANSAC fails, fewer than
``min_correspondences`` pixels keep a positive weight, or the pose is not finite;
:func:`failure_reason` says which, in words.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dtvsfm_jax.pipeline.bundle_refinement import (DirectionSites, ExtraSites, RefinementHistory,
                                                   bundle_adjust_and_refine)
from dtvsfm_jax.pipeline.config import PipelineConfig
from dtvsfm_jax.pipeline.correspondences import confident_inlier_mask, epipolar_inliers
from dtvsfm_jax.pipeline.initial_pose import DenseFlow, InitialPose, SparseMatches, jax_initial_pose
from dtvsfm_jax.pipeline.refinement_depth import DepthNetworkInputs
from dtvsfm_jax.program_cache import CachedProgram
from dtvsfm_jax.wba import PoseUncertainty
from solvers.compilation import jit as solver_jit
from solvers.lie import se3_inverse


class PoseEstimate(NamedTuple):
    """Output of :func:`refine_initial_pose` (batched under vmap).

    ``T`` (4, 4) with ``||t|| = 1`` and depths ``(H, W)`` in that unit (the identity and
    zeros where ``success`` is False); ``T_ransac`` the initial pose; ``mask_r``,
    ``mask_s`` the confident-inlier masks; ``num_correspondences`` the usable entries of
    the RANSAC sample, ``num_inliers`` the RANSAC's inliers among them, ``num_weighted``
    the pixels with a positive WBA weight; ``ransac_success`` the initial pose's own
    verdict; ``uncertainty`` the pose covariance of the last bundle adjustment
    (:mod:`dtvsfm_jax.wba.covariance`); ``K_r``, ``K_s`` its intrinsics (estimated where the
    focal lengths are unknown) and ``focal_observed`` ``(k,)`` whether the data, not the
    focal prior, decided each focal length; ``history`` one entry per bundle adjustment.
    """

    T: jax.Array
    depth_r: jax.Array
    depth_s: jax.Array
    T_ransac: jax.Array
    mask_r: jax.Array
    mask_s: jax.Array
    num_correspondences: jax.Array
    num_inliers: jax.Array
    num_weighted: jax.Array
    parallax_ok: jax.Array
    ransac_success: jax.Array
    success: jax.Array
    uncertainty: PoseUncertainty
    K_r: jax.Array
    K_s: jax.Array
    focal_observed: jax.Array
    history: RefinementHistory


def confident_inlier_masks(flow: DenseFlow, T: jax.Array, K_r: jax.Array, K_s: jax.Array,
                           config: PipelineConfig) -> tuple[jax.Array, jax.Array]:
    """The masks ``m`` of both views ``(H, W)`` under the initial pose ``T`` (the backward one 0 if unused)."""
    threshold = config.ransac.threshold_px
    inliers_r = epipolar_inliers(flow.flow_r2s, T, K_r, K_s, threshold)
    inliers_s = epipolar_inliers(flow.flow_s2r, se3_inverse(T), K_s, K_r, threshold)
    mask_r = confident_inlier_mask(flow.confidence_r, inliers_r, config.mask.gamma, config.mask.mode)
    mask_s = confident_inlier_mask(flow.confidence_s, inliers_s, config.mask.gamma, config.mask.mode)
    return mask_r, mask_s * float(config.use_backward_flow)


class WeightedEvidence(NamedTuple):
    """Output of :func:`weighted_evidence`: the masks ``m`` of both views ``(H, W)`` and the WBA's evidence.

    ``forward`` / ``backward`` hold each direction's flow, its weights ``w = m c`` and
    the sparse matches as extra sites (weighted by RANSAC inlier flag).
    """

    mask_r: jax.Array
    mask_s: jax.Array
    forward: DirectionSites
    backward: DirectionSites


def weighted_evidence(flow: DenseFlow, initial: InitialPose, K_r: jax.Array, K_s: jax.Array, sparse: SparseMatches,
                      config: PipelineConfig) -> WeightedEvidence:
    """Steps 1 and 2 of the module docstring: the masks, the weights and the extra sites of both directions."""
    dtype = flow.flow_r2s.dtype
    K_r, K_s = K_r.astype(dtype), K_s.astype(dtype)
    mask_r, mask_s = confident_inlier_masks(flow, initial.T.astype(dtype), K_r, K_s, config)
    weight_r, weight_s = mask_r * flow.confidence_r, mask_s * flow.confidence_s
    extra_weights = sparse.weights * initial.sparse_inliers * float(config.use_sparse_matches)
    forward = DirectionSites(flow.flow_r2s, weight_r, ExtraSites(sparse.points_r, sparse.points_s, extra_weights))
    backward = DirectionSites(flow.flow_s2r, weight_s, ExtraSites(sparse.points_s, sparse.points_r, extra_weights))
    return WeightedEvidence(mask_r, mask_s, forward, backward)


def refine_initial_pose(flow: DenseFlow, initial: InitialPose, K_r: jax.Array, K_s: jax.Array,
                        sparse: SparseMatches, config: PipelineConfig,
                        depth_network: DepthNetworkInputs | None = None) -> PoseEstimate:
    """Mask, WBA from both depth starts and refinement from ``initial`` (module docstring).

    :func:`weighted_evidence`, then :func:`.bundle_refinement.bundle_adjust_and_refine`,
    then the verdict.

    Args:
      flow: both flows ``(H, W, 2)`` and confidences ``(H, W)``.
      initial: the initial pose and the RANSAC inlier flags of ``sparse``.
      K_r, K_s: ``(3, 3)`` intrinsics (the start where the focal lengths are unknown).
      sparse: ``(M,)`` sparse matches (zero-weight padding allowed; ``M`` may be 0).
      config: the pipeline configuration (static).
      depth_network: the depth network and the images, when ``config.refinement.depth``
        is "network" or "completed".
    """
    dtype = flow.flow_r2s.dtype
    K_r, K_s = K_r.astype(dtype), K_s.astype(dtype)
    T0 = initial.T.astype(dtype)
    evidence = weighted_evidence(flow, initial, K_r, K_s, sparse, config)
    geometry = bundle_adjust_and_refine(T0, evidence.forward, evidence.backward, K_r, K_s,
                                        refinement=config.refinement, wba=config.wba,
                                        depth_start=config.wba_depth_start, depth_network=depth_network)
    num_weighted = jnp.sum(evidence.forward.weight > 0) + jnp.sum(evidence.backward.weight > 0)
    success = (initial.success & (initial.num_correspondences >= config.min_correspondences)
               & (num_weighted >= config.min_correspondences) & jnp.all(jnp.isfinite(geometry.T)))
    return PoseEstimate(
        T=jnp.where(success, geometry.T, jnp.eye(4, dtype=dtype)),
        depth_r=jnp.where(success, geometry.depth_r, 0.0), depth_s=jnp.where(success, geometry.depth_s, 0.0),
        T_ransac=T0, mask_r=evidence.mask_r, mask_s=evidence.mask_s, num_correspondences=initial.num_correspondences,
        num_inliers=initial.num_inliers, num_weighted=num_weighted, parallax_ok=geometry.parallax_ok & success,
        ransac_success=initial.success, success=success,
        uncertainty=geometry.uncertainty._replace(ok=geometry.uncertainty.ok & success), K_r=geometry.K_r,
        K_s=geometry.K_s, focal_observed=geometry.focal_observed & success, history=geometry.history)


#: :func:`refine_initial_pose` compiled (the host backend's post-RANSAC stage), its lowered program kept across
#: processes where the command line turns that on (:mod:`dtvsfm_jax.program_cache`).
refine_initial_pose_jit = CachedProgram(refine_initial_pose, "refine_initial_pose", static_argnames=("config",),
                                        jit=solver_jit)


def pose_from_flow(flow: DenseFlow, K_r: jax.Array, K_s: jax.Array, sparse: SparseMatches, key: jax.Array,
                   config: PipelineConfig = PipelineConfig(),
                   depth_network: DepthNetworkInputs | None = None) -> PoseEstimate:
    """The JAX backend's post-flow pipeline: :func:`jax_initial_pose`, then :func:`refine_initial_pose`.

    ``config.ransac`` must be a :class:`~dtvsfm_jax.pose.ransac.RansacConfig`; ``key``
    seeds the grid sample and the RANSAC hypotheses. Compiled as :data:`estimate_pose_from_flow`.
    """
    initial = jax_initial_pose(flow, K_r, K_s, sparse, key, config)
    return refine_initial_pose(flow, initial, K_r, K_s, sparse, config, depth_network)


#: :func:`pose_from_flow` compiled (``config`` static), its lowered program kept across processes where the
#: command line turns that on (:mod:`dtvsfm_jax.program_cache`).
estimate_pose_from_flow = CachedProgram(pose_from_flow, "estimate_pose_from_flow", static_argnames=("config",),
                                        jit=solver_jit)


def failure_reason(estimate: PoseEstimate, config: PipelineConfig) -> str | None:
    """Why a (host-side, unbatched) estimate failed, in words; None when it succeeded."""
    if bool(estimate.success):
        return None
    if int(estimate.num_correspondences) < config.min_correspondences:
        return (f"too few confident correspondences ({int(estimate.num_correspondences)} < "
                f"{config.min_correspondences})")
    if not bool(estimate.ransac_success):
        return "RANSAC failed (JAX RANSAC: too few valid correspondences or inliers in front of both cameras)"
    if int(estimate.num_weighted) < config.min_correspondences:
        return "too few confident RANSAC inliers for the bundle adjustment"
    return "the bundle adjustment returned a non-finite pose"
