"""The initial pose of the two RANSAC backends: all they add to the one post-flow path.

Both draw the grid sample of confident correspondences (both directions unless
``use_backward_flow`` is off; :mod:`.correspondences`), append the flow backend's sparse
matches (unless ``use_sparse_matches`` is off), estimate the relative pose on them and
polish it on their MSAC cost. They return an :class:`InitialPose`: the pose, whether it
succeeded, the sample's size, the inlier count and the inlier flags of the sparse matches
(which :func:`.post_flow.refine_initial_pose` keeps as extra WBA sites).

* :func:`host_initial_pose`: numpy on the host; OpenCV's or poselib's estimator
  (:mod:`dtvsfm_jax.pose.host_estimator`), then :func:`dtvsfm_jax.pose.polish.polish_relative_pose`.
  The sample is drawn with ``numpy.random.default_rng(config.seed)``.
* :func:`jax_initial_pose`: pure JAX with static shapes; the RANSAC of
  :mod:`dtvsfm_jax.pose.ransac`, whose last stage is the same polish. The sample is drawn
  with a JAX key.

Sparse matches travel as :class:`SparseMatches` padded with zero-weight entries to a
multiple of :data:`SPARSE_BUCKET` (:func:`padded_sparse_matches`), so that pairs with
different numbers of matches reuse one compiled program; without them ``M = 0``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dtvsfm_jax.buckets import round_up
from dtvsfm_jax.flow.base import FlowPrediction, SparseCorrespondences
from dtvsfm_jax.pipeline.config import HostRansacConfig, PipelineConfig
from dtvsfm_jax.pipeline.correspondences import sample_grid_correspondences, sample_grid_jax
from dtvsfm_jax.pose.host_estimator import estimate_relative_pose_opencv
from dtvsfm_jax.pose.polish import polish_relative_pose
from dtvsfm_jax.pose.ransac import RansacConfig, estimate_essential_ransac

#: Sparse matches are padded with zero-weight entries to a multiple of this many.
SPARSE_BUCKET = 512


class DenseFlow(NamedTuple):
    """The flow of both directions ``(H, W, 2)`` and their confidences ``(H, W)``, as JAX arrays."""

    flow_r2s: jax.Array
    flow_s2r: jax.Array
    confidence_r: jax.Array
    confidence_s: jax.Array

    @classmethod
    def of(cls, prediction: FlowPrediction) -> "DenseFlow":
        """The float32 arrays of a flow backend's prediction."""
        return cls(*(jnp.asarray(a, jnp.float32) for a in (prediction.flow_r2s, prediction.flow_s2r,
                                                           prediction.confidence_r, prediction.confidence_s)))


class SparseMatches(NamedTuple):
    """Sparse matches ``points_r (M, 2) <-> points_s (M, 2)`` with ``weights (M,)`` (0 = padding)."""

    points_r: jax.Array
    points_s: jax.Array
    weights: jax.Array


class InitialPose(NamedTuple):
    """The initial pose of a RANSAC backend (module docstring).

    ``T`` (4, 4) with ``||t|| = 1``; ``success`` the estimator's verdict;
    ``num_correspondences`` the usable entries of its sample; ``num_inliers`` its inliers;
    ``sparse_inliers`` ``(M,)`` float, 1 where a sparse match is an inlier of ``T``.
    """

    T: jax.Array
    success: jax.Array
    num_correspondences: jax.Array
    num_inliers: jax.Array
    sparse_inliers: jax.Array


def padded_sparse_matches(sparse: SparseCorrespondences | None) -> SparseMatches:
    """A flow backend's sparse matches as float32 :class:`SparseMatches` padded to :data:`SPARSE_BUCKET`.

    ``None`` (no sparse matches, or ``use_sparse_matches`` off) gives ``M = 0``.
    """
    size = 0 if sparse is None else round_up(len(sparse.weights), SPARSE_BUCKET)
    points_r, points_s = np.zeros((size, 2), np.float32), np.zeros((size, 2), np.float32)
    weights = np.zeros((size,), np.float32)
    if sparse is not None:
        count = len(sparse.weights)
        points_r[:count], points_s[:count], weights[:count] = sparse.points_r, sparse.points_s, sparse.weights
    return SparseMatches(jnp.asarray(points_r), jnp.asarray(points_s), jnp.asarray(weights))


class HostInitialPose(NamedTuple):
    """:func:`host_initial_pose`'s result: the initial pose, the run's flags, and why it failed (or None)."""

    initial: InitialPose
    flags: dict
    failure_reason: str | None


def host_initial_pose(flow: DenseFlow, sparse: SparseCorrespondences | None, K_r: np.ndarray, K_s: np.ndarray,
                      config: PipelineConfig) -> HostInitialPose:
    """The host backend's initial pose (module docstring); ``config.ransac`` a :class:`HostRansacConfig`.

    ``sparse`` are the flow backend's sparse matches (None where unused); the returned
    ``sparse_inliers`` are padded as :func:`padded_sparse_matches` pads them.
    """
    ransac: HostRansacConfig = config.ransac
    rng = np.random.default_rng(config.seed)
    gamma = config.mask.gamma
    points_r, points_s, _ = sample_grid_correspondences(flow.flow_r2s, flow.confidence_r, gamma, config.sampling, rng)
    if config.use_backward_flow:
        back_s, back_r, _ = sample_grid_correspondences(flow.flow_s2r, flow.confidence_s, gamma, config.sampling, rng)
        points_r, points_s = np.concatenate([points_r, back_r]), np.concatenate([points_s, back_s])
    used_sparse = 0 if sparse is None else len(sparse.weights)
    if used_sparse:
        points_r = np.concatenate([points_r, sparse.points_r])
        points_s = np.concatenate([points_s, sparse.points_s])
    count = len(points_r)
    flags = {"num_correspondences": count}
    sparse_inliers = np.zeros(0 if sparse is None else round_up(used_sparse, SPARSE_BUCKET), np.float32)

    def result(T, success, num_inliers, reason):
        initial = InitialPose(jnp.asarray(T, jnp.float32), jnp.asarray(success), jnp.asarray(count, jnp.int32),
                              jnp.asarray(num_inliers, jnp.int32), jnp.asarray(sparse_inliers))
        return HostInitialPose(initial, flags, reason)

    if count < config.min_correspondences:
        return result(np.eye(4), False, 0, f"too few confident correspondences ({count} < {config.min_correspondences})")
    estimate = estimate_relative_pose_opencv(points_r, points_s, K_r, K_s, config=ransac.estimator)
    T, inliers = estimate.T_0to1, estimate.inlier_mask
    if estimate.success and ransac.polish_iterations > 0:
        T, inliers = polish_relative_pose(T, points_r, points_s, K_r, K_s, ransac.threshold_px,
                                          ransac.polish_iterations)
    flags.update(ransac_method=estimate.method, ransac_fallback=bool(estimate.fallback_used),
                 ransac_message=estimate.message, num_inliers=int(inliers.sum()))
    if not estimate.success:
        return result(np.eye(4), False, 0, f"RANSAC failed: {estimate.message}")
    sparse_inliers[:used_sparse] = inliers[count - used_sparse:]
    return result(T, True, int(inliers.sum()), None)


def jax_initial_pose(flow: DenseFlow, K_r: jax.Array, K_s: jax.Array, sparse: SparseMatches, key: jax.Array,
                     config: PipelineConfig) -> InitialPose:
    """The JAX backend's initial pose (module docstring); ``config.ransac`` a :class:`RansacConfig`.

    ``key`` seeds the grid sample of each direction and the RANSAC hypotheses.
    """
    ransac: RansacConfig = config.ransac
    dtype = flow.flow_r2s.dtype
    key_r, key_s, key_ransac = jax.random.split(key, 3)
    gamma = config.mask.gamma
    points_r, points_s, weights = sample_grid_jax(flow.flow_r2s, flow.confidence_r, gamma, config.sampling, key_r)
    if config.use_backward_flow:
        back_s, back_r, back_weights = sample_grid_jax(flow.flow_s2r, flow.confidence_s, gamma, config.sampling,
                                                       key_s)
        points_r, points_s = jnp.concatenate([points_r, back_r]), jnp.concatenate([points_s, back_s])
        weights = jnp.concatenate([weights, back_weights])
    num_sparse = sparse.weights.shape[0]
    sparse_weights = sparse.weights * float(config.use_sparse_matches)
    points_r = jnp.concatenate([points_r, sparse.points_r.astype(dtype)])
    points_s = jnp.concatenate([points_s, sparse.points_s.astype(dtype)])
    valid = jnp.concatenate([weights, sparse_weights.astype(dtype)]) > 0
    estimate = estimate_essential_ransac(points_r, points_s, K_r.astype(dtype), K_s.astype(dtype), key_ransac,
                                         weights=valid.astype(dtype), config=ransac)
    sparse_inliers = estimate.inlier_mask[points_r.shape[0] - num_sparse:] & (sparse_weights > 0)
    return InitialPose(estimate.T_0to1.astype(dtype), estimate.success, jnp.sum(valid).astype(jnp.int32),
                       jnp.asarray(estimate.num_inliers, jnp.int32), sparse_inliers.astype(dtype))
