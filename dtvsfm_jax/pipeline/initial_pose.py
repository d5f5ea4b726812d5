"""The initial pose of the two RANSAC backends: all they add to the one post-flow path.

Both draw the grid sample of confident correspondences (both directions unless
``use_backward_flow`` is off; :mod:`.correspondences`), append the flow backend's sparse
matches (unless ``use_sparse_matches`` is off), estimate the relative pose on them and
polish it on their MSAC cost. They return an :class:`InitialPose`: the pose, whether it
succeeded, the sample's size, the inlier count, the inlier flags of the sparse matches
(which :func:`.post_flow.refine_initial_pose` keeps as extra WBA sites).

* :func:`host_initial_pose`: numpy on the host; OpenCV's or poselib's estimator
  (:mod:`dtvsfm_jax.pose.host_estimator`), then :func:`dtvsfm_jax.pose.polish.polish_relative_pose`;
  the poses of the sample's dominant homography compete with the estimator's after their
  own polish (:mod:`dtvsfm_jax.pose.homography_hypotheses`; the flag ``pose_hypothesis``
  says which won, and ``pose_ambiguous`` whether a distinct one fits the sample nearly
  as well, :func:`pose_ambiguity_flags`). The sample is drawn with
  ``numpy.random.default_rng(config.seed)``.
* :func:`jax_initial_pose`: pure JAX with static shapes; the RANSAC of
  :mod:`dtvsfm_jax.pose.ransac`, whose last stage is the same polish. The sample is drawn
  with a JAX key.

Unknown focal lengths (``config.wba.calibration`` "shared_focal" or "two_focals") and no
focal length given (neither ``K`` nor ``config.focal_prior``): the host backend runs the
RANSAC on the fundamental matrix (:mod:`dtvsfm_jax.pose.fundamental_estimator`, seeded
with ``config.seed``), takes Bougnoux's focal lengths from it
(:mod:`dtvsfm_jax.pose.focal_from_fundamental`) as candidates beside a geometric grid,
and starts from the candidate whose essential-matrix RANSAC and MSAC polish fit the
correspondences best (:mod:`dtvsfm_jax.pose.focal_search`), with that pose, or from the
size prior where the search brackets no minimum (:func:`starting_intrinsics`); the
mask is that pose's at that focal length. With a focal length given it runs as with
known intrinsics, at that focal length. The JAX backend has no focal search: its
starting focal length is the given one or the size prior 1.2 max(W, H), where it runs its
essential-matrix RANSAC and polish. The bundle adjustment then refines the focal lengths
(:mod:`dtvsfm_jax.wba.calibration`). With the host backend the classical flow's own
epipolar geometry already has the cameras' degrees of freedom (:func:`flow_epipolar_fit`),
so the correspondences the search sees do not carry the focal length of a free
fundamental matrix.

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
from dtvsfm_jax.pose.focal_from_fundamental import bougnoux_focals, image_centre, size_prior_focal
from dtvsfm_jax.pose.calibrated_fundamental import essential_fundamental, shared_focal_fundamental
from dtvsfm_jax.pose.focal_search import search_focal
from dtvsfm_jax.pose.fundamental_estimator import estimate_fundamental_opencv
from dtvsfm_jax.pose.host_estimator import estimate_and_polish
from dtvsfm_jax.pose.ransac import RansacConfig, estimate_essential_ransac
from dtvsfm_jax.wba.calibration import with_focal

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


def starting_intrinsics(K_r, K_s, image_size: tuple[int, int], config: PipelineConfig,
                        searched_focal: float | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """``(K_r, K_s, flags)``: the intrinsics a run starts from (module docstring).

    Known calibration: ``K_r``, ``K_s`` as given. Otherwise the focal length(s) are
    ``config.focal_prior`` where set, else the given ``K``'s, else ``searched_focal``
    (:func:`dtvsfm_jax.pose.focal_search.search_focal`), else the size prior; the principal
    point, aspect ratio and skew are the given ``K``'s, or the image centre, 1 and 0.
    ``flags`` say where the focal lengths came from (``focal_source_r``, ``focal_source_s``:
    "known", "focal_prior", "given", "search" or "size_prior") and give them
    (``focal_start_r``, ``focal_start_s``, pixels).
    """
    if config.wba.calibration == "known":
        sources = ("known", "known")
    else:
        width, height = image_size
        if config.focal_prior is not None:
            focals, source = (config.focal_prior,) * 2, "focal_prior"
        elif K_r is not None:
            focals, source = (K_r[0, 0], K_s[0, 0]), "given"
        elif searched_focal is not None:
            focals, source = (searched_focal,) * 2, "search"
        else:
            focals, source = (size_prior_focal(width, height),) * 2, "size_prior"
        sources = (source, source)
        centre = image_centre(width, height)
        unit = np.array([[1.0, 0.0, centre[0]], [0.0, 1.0, centre[1]], [0.0, 0.0, 1.0]])  # the image centre's K, f = 1
        K_r, K_s = (with_focal(unit if K is None else np.asarray(K, np.float64), float(f))
                    for K, f in ((K_r, focals[0]), (K_s, focals[1])))
    flags = {"focal_source_r": sources[0], "focal_source_s": sources[1], "focal_start_r": float(K_r[0, 0]),
             "focal_start_s": float(K_s[0, 0])}
    return np.asarray(K_r, np.float64), np.asarray(K_s, np.float64), flags


def _focal_is_given(K_r, config: PipelineConfig) -> bool:
    """Whether the run's starting focal length is fixed by the caller (known K, a given K or ``focal_prior``)."""
    return config.wba.calibration == "known" or K_r is not None or config.focal_prior is not None


def flow_epipolar_fit(K_r, K_s, config: PipelineConfig):
    """The classical flow's ``epipolar_fit`` for this run (:mod:`dtvsfm_jax.pose.calibrated_fundamental`), or None.

    With ``config.calibrated_flow`` on and the host RANSAC backend, the flow's epipolar
    geometry has the cameras' degrees of freedom:

    - ``wba.calibration`` "known": the essential matrix at ``K_r``, ``K_s`` with the
      RANSAC's estimator (its plane hypotheses included), polish and seed, named "essential";
    - "shared_focal" with neither ``K_r`` nor ``config.focal_prior`` given: the shared-focal
      search, named "shared_focal";
    - otherwise None, the flow's own free ``F``: with two unknown focal lengths the cameras
      have a free ``F``'s seven degrees of freedom, and a given starting focal length is
      one the bundle adjustment is to move.

    The name is the flow's flag ``epipolar_fit``.
    """
    if not config.calibrated_flow or config.ransac_backend != "opencv":
        return None
    ransac: HostRansacConfig = config.ransac
    if config.wba.calibration == "known":
        K_r, K_s = np.asarray(K_r, np.float64), np.asarray(K_s, np.float64)

        def essential(points_r, points_s, image_size):
            return essential_fundamental(points_r, points_s, K_r, K_s, ransac.estimator, ransac.polish_iterations,
                                         config.seed)

        return essential
    if config.wba.calibration != "shared_focal" or _focal_is_given(K_r, config):
        return None

    def shared_focal(points_r, points_s, image_size):
        return shared_focal_fundamental(points_r, points_s, image_size, ransac.estimator, ransac.polish_iterations,
                                        config.seed)

    return shared_focal


class HostInitialPose(NamedTuple):
    """:func:`host_initial_pose`'s result: the initial pose, the starting intrinsics, the run's flags, and why it
    failed (or None)."""

    initial: InitialPose
    K_r: np.ndarray
    K_s: np.ndarray
    flags: dict
    failure_reason: str | None


def pose_ambiguity_flags(rival_cost_ratio: float, rival_rotation_deg: float, ransac: HostRansacConfig) -> dict:
    """The flags of :attr:`~dtvsfm_jax.pose.host_estimator.PolishedEstimate.rival_cost_ratio` (None where unknown).

    ``pose_ambiguous``: whether a distinct solution costs less than
    ``ambiguous_cost_ratio`` times the initial pose's (None without the plane hypotheses,
    which supply the rivals); ``pose_rival_cost_ratio`` and ``pose_rival_rotation_deg``:
    that solution's cost over the pose's and its rotation from it (None without a rival).
    """
    estimator = ransac.estimator
    has_rival = bool(np.isfinite(rival_cost_ratio))
    return {"pose_ambiguous": bool(rival_cost_ratio < estimator.ambiguous_cost_ratio)
            if estimator.homography_hypotheses else None,
            "pose_rival_cost_ratio": float(rival_cost_ratio) if has_rival else None,
            "pose_rival_rotation_deg": float(rival_rotation_deg) if has_rival else None}


def host_initial_pose(flow: DenseFlow, sparse: SparseCorrespondences | None, K_r: np.ndarray | None,
                      K_s: np.ndarray | None, config: PipelineConfig) -> HostInitialPose:
    """The host backend's initial pose (module docstring); ``config.ransac`` a :class:`HostRansacConfig`.

    ``sparse`` are the flow backend's sparse matches (None where unused); the returned
    ``sparse_inliers`` are padded as :func:`padded_sparse_matches` pads them. ``K_r``,
    ``K_s`` may be None where the focal lengths are unknown (:func:`starting_intrinsics`).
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
    height, width = flow.confidence_r.shape

    def result(T, success, num_inliers, reason, K_start):
        initial = InitialPose(jnp.asarray(T, jnp.float32), jnp.asarray(success), jnp.asarray(count, jnp.int32),
                              jnp.asarray(num_inliers, jnp.int32), jnp.asarray(sparse_inliers))
        return HostInitialPose(initial, *K_start[:2], {**flags, **K_start[2]}, reason)

    if count < config.min_correspondences:
        return result(np.eye(4), False, 0, f"too few confident correspondences ({count} < {config.min_correspondences})",
                      starting_intrinsics(K_r, K_s, (width, height), config))
    if _focal_is_given(K_r, config):
        start = starting_intrinsics(K_r, K_s, (width, height), config)
        polished = estimate_and_polish(points_r, points_s, start[0], start[1], ransac.estimator,
                                       ransac.polish_iterations, config.seed)
        estimate = polished.estimate
        T, inliers, success, message = polished.T, polished.inliers, estimate.success, estimate.message
        method, fallback, hypothesis = estimate.method, bool(estimate.fallback_used), polished.hypothesis
        rival = polished.rival_cost_ratio, polished.rival_rotation_deg
    else:
        # the fundamental matrix's RANSAC gives Bougnoux's candidates; the search picks the focal length
        fundamental = estimate_fundamental_opencv(points_r, points_s, ransac.estimator, seed=config.seed)
        centre = image_centre(width, height)
        bougnoux = (bougnoux_focals(fundamental.F, centre, centre, float(max(width, height))) if fundamental.success
                    else ())
        search = search_focal(points_r, points_s, centre, (width, height), ransac.estimator, ransac.polish_iterations,
                              size_prior_focal(width, height), config.seed, bougnoux)
        start = starting_intrinsics(K_r, K_s, (width, height), config,
                                    search.focal if search.success and search.bracketed else None)
        T, inliers, success, method, fallback = search.T_0to1, search.inlier_mask, search.success, search.method, False
        hypothesis, rival = search.hypothesis, (search.rival_cost_ratio, search.rival_rotation_deg)
        message = "" if success else "no essential matrix at any searched focal length"
        flags.update(bougnoux_focals=[f for f in bougnoux if np.isfinite(f)],
                     fundamental_inliers=int(fundamental.inlier_mask.sum()),
                     focal_profile_contrast=float(search.contrast), focal_profile_determined=bool(search.determined))
    flags.update(ransac_method=method, ransac_fallback=fallback, ransac_message=message,
                 num_inliers=int(inliers.sum()), pose_hypothesis=hypothesis, **pose_ambiguity_flags(*rival, ransac))
    if not success:
        return result(np.eye(4), False, 0, f"RANSAC failed: {message}", start)
    sparse_inliers[:used_sparse] = inliers[count - used_sparse:]
    return result(T, True, int(inliers.sum()), None, start)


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
