"""RANSAC for the essential matrix in pure JAX: jit- and vmap-compatible, static shapes.

The estimator behind the pipeline's RANSAC stage when it has to run inside one jitted
(batched, sharded) function. Given ``N`` pixel correspondences ``p_r <-> p_s`` with
weights ``w`` (a fixed-size array of flow samples in which some entries are invalid:
weight 0, or NaN/inf coordinates, which are turned into weight 0), it returns the
relative pose ``T_0to1`` (``X_s = R X_r + t``, ``||t|| = 1``) and the inlier mask.

Algorithm (the geometry is in :mod:`dtvsfm_jax.pose.essential`):

1. **Hypotheses.** ``num_hypotheses`` minimal sets of 8 distinct valid correspondences,
   drawn uniformly without replacement with :func:`jax.random` from ``key`` (a partial
   Fisher-Yates shuffle of the valid indices, so the cost does not grow with ``N``);
   each gives ``E`` by the normalised 8-point algorithm projected onto the essential
   manifold.
   Besides, plane-and-parallax hypotheses (:mod:`dtvsfm_jax.pose.plane_parallax`):
   ``num_plane_hypotheses`` homographies from 4 distinct valid correspondences are scored
   by the MSAC cost of their transfer error, and each of the ``PLANE_MODELS`` cheapest is
   refined on its inliers and completed by the epipole from the parallax of the points
   off its plane. On a scene dominated by one plane (a floor or a wall filling an
   indoor view) every 8-point minimal set drawn from the plane is degenerate and explains
   the plane with a wrong pose; these hypotheses are not. Off by default (0): on the
   ScanNet sample they change no pose, and under vmap they cost more than the rest of
   the RANSAC; 128 is a good value for scenes dominated by a plane.
2. **Scoring.** The squared Sampson distance ``d_i^2`` in pixels (exact for each camera's
   ``K``) and the MSAC cost ``sum_i w_i min(d_i^2, tau^2)`` with the threshold ``tau``
   in pixels; the hypothesis of least cost wins. Its inliers are ``d_i < tau``.
3. **Local refinement** (LO-RANSAC) of the ``num_refined_hypotheses`` cheapest
   hypotheses: ``refinement_iterations`` steps of iteratively reweighted 8-point on the
   current inliers with weights ``w_i / |grad_i|^2`` (the Sampson denominator of the
   current ``E``), which turns the algebraic least squares into the Sampson error; a step
   is kept only if it lowers the MSAC cost, and the refined model of least cost wins.
   Refining several hypotheses matters for the 8-point solver: a noisy all-inlier
   minimal set often explains only part of the inliers until it is refined.
4. **Pose.** The four ``(R, t)`` of ``E`` and the cheirality test on the inliers (the
   candidate with the most points in front of both cameras), then ``polish_iterations``
   Levenberg-Marquardt steps on the Sampson error over ``(R, t)`` with ``||t|| = 1``
   (:mod:`dtvsfm_jax.pose.polish`); the final inliers are those of the
   refined pose.

The hypothesis budget is fixed (a static shape), so RANSAC's adaptive stopping is
replaced by a report: ``achieved_confidence = 1 - (1 - eps^8)^H`` for the final inlier
ratio ``eps``, and the flag ``confidence_reached`` compares it with ``config.confidence``.
It is the textbook bound, optimistic for the 8-point solver: with pixel noise only a
fraction of the all-inlier minimal sets gives a model close enough to refine (on the
synthetic 50%-outlier scenes of ``benchmarks/ransac_compare.py``, 2048 hypotheses
missed 1 scene in 30, hence the default of 4096).
Failure is data, never an exception: ``success`` is False when fewer than
``config.min_points`` correspondences are valid, or fewer than that many inliers lie in
front of both cameras (no parallax: ``E`` is undefined), or a value is not finite (then
``T_0to1`` is the identity).

Batches: ``jax.vmap(estimate_essential_ransac, in_axes=(0, 0, 0, 0, 0, 0, None))`` over
per-pair keys. float32 by default; float64 inputs stay float64 when x64 is enabled.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from dtvsfm_jax.errors import InputError
from dtvsfm_jax.pose.essential import (
    essential_from_pose,
    in_front_of_both,
    normalise_pixels,
    sampson_error_px,
    sampson_terms,
    select_pose_by_cheirality,
    weighted_eight_point,
)
from dtvsfm_jax.pose.plane_parallax import (
    HOMOGRAPHY_SET_SIZE,
    epipole_from_parallax,
    essential_from_plane,
    four_point_homography,
    refine_homography,
    transfer_error,
)
from dtvsfm_jax.pose.polish import refine_pose_sampson

#: Size of a minimal set of the 8-point solver.
MINIMAL_SET_SIZE = 8
#: Homographies (the cheapest of the ``num_plane_hypotheses``) turned into
#: plane-and-parallax essential matrices.
PLANE_MODELS = 8


@dataclass(frozen=True)
class RansacConfig:
    """Configuration of :func:`estimate_essential_ransac`.

    ``num_hypotheses`` (8-point minimal sets), ``num_plane_hypotheses``
    (plane-and-parallax hypotheses), ``refinement_iterations`` (8-point reweighting steps
    per refined hypothesis), ``num_refined_hypotheses``, ``polish_iterations``
    (Levenberg-Marquardt steps on the final pose), ``min_points`` and
    ``hypotheses_per_batch`` are static
    (they fix shapes and loop lengths);
    ``threshold_px`` and ``confidence`` are array leaves (they can change without
    recompiling). ``hypotheses_per_batch`` bounds the memory of scoring to
    ``hypotheses_per_batch x N`` errors at a time.
    """

    num_hypotheses: int = 4096
    threshold_px: float = 1.0
    confidence: float = 0.99
    refinement_iterations: int = 4
    num_refined_hypotheses: int = 16
    polish_iterations: int = 10
    min_points: int = MINIMAL_SET_SIZE
    hypotheses_per_batch: int = 256
    num_plane_hypotheses: int = 0

    def __post_init__(self):
        # Only the static fields are checked: the array leaves may be tracers when a
        # transformation rebuilds the config from its leaves.
        counts = {"num_hypotheses": (self.num_hypotheses, 1), "refinement_iterations": (self.refinement_iterations, 0),
                  "num_refined_hypotheses": (self.num_refined_hypotheses, 1),
                  "polish_iterations": (self.polish_iterations, 0), "min_points": (self.min_points, MINIMAL_SET_SIZE),
                  "hypotheses_per_batch": (self.hypotheses_per_batch, 1),
                  "num_plane_hypotheses": (self.num_plane_hypotheses, 0)}
        for name, (value, least) in counts.items():
            if value < least:
                raise InputError(f"RansacConfig.{name} must be at least {least}, got {value}")


jax.tree_util.register_dataclass(
    RansacConfig,
    data_fields=["threshold_px", "confidence"],
    meta_fields=["num_hypotheses", "refinement_iterations", "num_refined_hypotheses", "polish_iterations",
                 "min_points", "hypotheses_per_batch", "num_plane_hypotheses"],
)


@dataclass(frozen=True)
class EssentialRansacResult:
    """Output of :func:`estimate_essential_ransac` (a pytree; batched under vmap).

    Attributes:
      T_0to1: ``(4, 4)`` reference-to-source pose, ``||t|| = 1`` (identity on failure).
      E: ``(3, 3)`` essential matrix, ``||E||_F = sqrt(2)``.
      inlier_mask: ``(N,)`` bool, valid correspondences with Sampson distance < threshold.
      num_valid, num_inliers, num_in_front: int32 counts (``num_in_front``: inliers in
        front of both cameras under ``T_0to1``).
      cost: the MSAC cost ``sum_i w_i min(d_i^2, tau^2)`` of ``E`` in pixels^2.
      achieved_confidence: ``1 - (1 - eps^8)^H`` for the inlier ratio ``eps``.
      enough_points, finite, confidence_reached, success: bool flags; ``success`` is
        ``enough_points & finite & num_in_front >= min_points``.
    """

    T_0to1: jnp.ndarray
    E: jnp.ndarray
    inlier_mask: jnp.ndarray
    num_valid: jnp.ndarray
    num_inliers: jnp.ndarray
    num_in_front: jnp.ndarray
    cost: jnp.ndarray
    achieved_confidence: jnp.ndarray
    enough_points: jnp.ndarray
    finite: jnp.ndarray
    confidence_reached: jnp.ndarray
    success: jnp.ndarray


jax.tree_util.register_dataclass(
    EssentialRansacResult, data_fields=[f.name for f in dataclasses.fields(EssentialRansacResult)], meta_fields=[]
)


def sample_minimal_sets(key: jnp.ndarray, valid: jnp.ndarray, num_sets: int,
                        set_size: int = MINIMAL_SET_SIZE) -> jnp.ndarray:
    """``(num_sets, set_size)`` indices of distinct valid entries, uniform without replacement.

    A partial Fisher-Yates shuffle of the virtual array of valid indices: step ``j`` swaps
    position ``j`` with a uniform position ``r_j`` in ``[j, n_valid)`` and emits the entry
    now at ``j``; only the ``set_size`` positions written so far are tracked, so a draw costs
    ``O(set_size^2)`` whatever ``N``. With fewer than ``set_size`` valid entries the sets
    repeat or include invalid entries (the caller flags that case).
    """
    valid_first = jnp.argsort(~valid, stable=True)
    num_valid = jnp.sum(valid).astype(jnp.int32)

    def draw(subkey):
        uniforms = jax.random.uniform(subkey, (set_size,))
        written_positions, written_values, chosen = [], [], []

        def lookup(position):
            value = position
            for written_position, written_value in zip(written_positions, written_values):
                value = jnp.where(written_position == position, written_value, value)
            return value

        for j in range(set_size):
            span = jnp.maximum(num_valid - j, 1)
            r = jnp.minimum(j + jnp.floor(uniforms[j] * span).astype(jnp.int32), jnp.maximum(num_valid - 1, j))
            value_at_j, value_at_r = lookup(jnp.int32(j)), lookup(r)
            chosen.append(value_at_r)
            written_positions.append(r)
            written_values.append(value_at_j)
        return valid_first[jnp.stack(chosen)]

    return jax.vmap(draw)(jax.random.split(key, num_sets))


class Correspondences(NamedTuple):
    """The cleaned correspondences every stage of :func:`estimate_essential_ransac` reads.

    ``x_r``, ``x_s``: ``(N, 3)`` normalised homogeneous coordinates; ``K_r``, ``K_s``:
    ``(3, 3)`` intrinsics; ``weights``: ``(N,)``, zero where not ``valid``; ``valid``:
    ``(N,)`` bool; ``threshold_sq``: ``tau^2`` in pixels^2.
    """

    x_r: jnp.ndarray
    x_s: jnp.ndarray
    K_r: jnp.ndarray
    K_s: jnp.ndarray
    weights: jnp.ndarray
    valid: jnp.ndarray
    threshold_sq: jnp.ndarray


class Hypotheses(NamedTuple):
    """Essential matrices ``E`` ``(..., 3, 3)`` and their MSAC costs ``(...)``."""

    E: jnp.ndarray
    cost: jnp.ndarray


class PolishedPose(NamedTuple):
    """``R`` ``(3, 3)``, unit ``t`` ``(3,)`` and the MSAC cost of ``E = [t]_x R`` after the polish."""

    R: jnp.ndarray
    t: jnp.ndarray
    cost: jnp.ndarray


def _msac_cost(error_sq: jnp.ndarray, weights: jnp.ndarray, threshold_sq) -> jnp.ndarray:
    """``sum_i w_i min(d_i^2, tau^2)`` (entries of zero weight contribute nothing)."""
    return jnp.sum(jnp.where(weights > 0, weights * jnp.minimum(error_sq, threshold_sq), 0.0))


def _correspondences(points_r, points_s, K_r, K_s, weights, threshold_px) -> Correspondences:
    """Inputs cast to a float dtype; non-finite or non-positive entries get weight 0 and zero coordinates."""
    dtype = jnp.promote_types(jnp.result_type(points_r, points_s), jnp.float32)
    points_r = jnp.asarray(points_r, dtype)
    points_s = jnp.asarray(points_s, dtype)
    K_r = jnp.asarray(K_r, dtype)
    K_s = jnp.asarray(K_s, dtype)
    weights = jnp.ones(points_r.shape[:1], dtype) if weights is None else jnp.asarray(weights, dtype)
    finite_input = (jnp.all(jnp.isfinite(points_r), axis=-1) & jnp.all(jnp.isfinite(points_s), axis=-1)
                    & jnp.isfinite(weights))
    valid = finite_input & (weights > 0)
    weights = jnp.where(valid, weights, 0.0)
    points_r = jnp.where(valid[:, None], points_r, 0.0)
    points_s = jnp.where(valid[:, None], points_s, 0.0)
    return Correspondences(normalise_pixels(K_r, points_r), normalise_pixels(K_s, points_s), K_r, K_s, weights,
                           valid, jnp.asarray(threshold_px, dtype) ** 2)


def _essential_cost(data: Correspondences, E):
    """Scoring: the MSAC cost of ``E`` on the squared Sampson distances in pixels (inf if not finite)."""
    cost = _msac_cost(sampson_error_px(E, data.x_r, data.x_s, data.K_r, data.K_s), data.weights, data.threshold_sq)
    return jnp.where(jnp.isfinite(cost) & jnp.all(jnp.isfinite(E)), cost, jnp.inf)


def _inliers(data: Correspondences, E):
    """Valid correspondences with Sampson distance ``d_i < tau``."""
    return data.valid & (sampson_error_px(E, data.x_r, data.x_s, data.K_r, data.K_s) < data.threshold_sq)


def _eight_point_hypothesis(data: Correspondences, indices) -> Hypotheses:
    """``E`` of the unweighted 8-point algorithm on one minimal set, and its cost."""
    E = weighted_eight_point(data.x_r[indices], data.x_s[indices], jnp.ones((MINIMAL_SET_SIZE,), data.x_r.dtype))
    return Hypotheses(E, _essential_cost(data, E))


def _homography_hypothesis(data: Correspondences, focal, indices):
    """``H`` of 4 correspondences and the MSAC cost of its transfer error in pixels (``focal`` times it)."""
    H = four_point_homography(data.x_r[indices], data.x_s[indices])
    cost = _msac_cost((focal * transfer_error(H, data.x_r, data.x_s)) ** 2, data.weights, data.threshold_sq)
    return H, jnp.where(jnp.isfinite(cost), cost, jnp.inf)


def _plane_hypothesis(data: Correspondences, threshold_normalised, H, key) -> Hypotheses:
    """``H`` refined on its inliers and completed by the epipole of the off-plane parallax; ``E`` and its cost."""
    H = refine_homography(H, data.x_r, data.x_s, data.weights, 2.0 * threshold_normalised)
    E = essential_from_plane(H, epipole_from_parallax(H, data.x_r, data.x_s, data.weights,
                                                      3.0 * threshold_normalised, key))
    return Hypotheses(E, _essential_cost(data, E))


def _plane_hypotheses(data: Correspondences, key, config: RansacConfig) -> Hypotheses:
    """Step 1, plane and parallax: the ``PLANE_MODELS`` cheapest homographies turned into essential matrices.

    The homographies of ``fold_in(key, 1)``'s 4-point sets are scored in batches by their
    transfer error (one pass each); the epipoles draw from ``fold_in(key, 2)``.
    """
    plane_sets = sample_minimal_sets(jax.random.fold_in(key, 1), data.valid, config.num_plane_hypotheses,
                                     HOMOGRAPHY_SET_SIZE)
    focal = 0.5 * (data.K_s[0, 0] + data.K_s[1, 1])
    batch_size = min(config.hypotheses_per_batch, config.num_hypotheses, config.num_plane_hypotheses)
    homographies, homography_costs = jax.lax.map(functools.partial(_homography_hypothesis, data, focal), plane_sets,
                                                 batch_size=batch_size)
    num_planes = min(PLANE_MODELS, config.num_plane_hypotheses)
    _, best_planes = jax.lax.top_k(-homography_costs, num_planes)
    return jax.vmap(functools.partial(_plane_hypothesis, data, config.threshold_px / focal))(
        homographies[best_planes], jax.random.split(jax.random.fold_in(key, 2), num_planes))


def _hypotheses(data: Correspondences, key, config: RansacConfig) -> Hypotheses:
    """Steps 1-2: the scored 8-point hypotheses of ``key``'s minimal sets (in batches), then the plane ones."""
    minimal_sets = sample_minimal_sets(key, data.valid, config.num_hypotheses)
    hypotheses = jax.lax.map(functools.partial(_eight_point_hypothesis, data), minimal_sets,
                             batch_size=min(config.hypotheses_per_batch, config.num_hypotheses))
    if config.num_plane_hypotheses == 0:
        return hypotheses
    return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), hypotheses,
                                  _plane_hypotheses(data, key, config))


def _refinement_step(data: Correspondences, hypothesis: Hypotheses) -> Hypotheses:
    """One Sampson-reweighted 8-point step on the inliers of ``E``, kept only if it lowers the cost."""
    gradient_floor = jnp.sqrt(jnp.finfo(data.x_r.dtype).tiny)
    _, gradient_sq = sampson_terms(hypothesis.E, data.x_r, data.x_s, data.K_r, data.K_s)
    informative = _inliers(data, hypothesis.E) & (gradient_sq > gradient_floor)
    irls_weights = jnp.where(informative, data.weights / jnp.where(informative, gradient_sq, 1.0), 0.0)
    irls_weights = irls_weights / jnp.maximum(jnp.max(irls_weights), gradient_floor)
    E_new = weighted_eight_point(data.x_r, data.x_s, irls_weights)
    cost_new = _essential_cost(data, E_new)
    better = cost_new < hypothesis.cost
    return Hypotheses(jnp.where(better, E_new, hypothesis.E), jnp.where(better, cost_new, hypothesis.cost))


def _refined(data: Correspondences, iterations: int, hypothesis: Hypotheses) -> Hypotheses:
    """``iterations`` refinement steps from one hypothesis."""
    return jax.lax.fori_loop(0, iterations, lambda _, h: _refinement_step(data, h), hypothesis)


def _refine_locally(data: Correspondences, hypotheses: Hypotheses, config: RansacConfig):
    """Step 3: ``refinement_iterations`` steps on each of the cheapest hypotheses; the cheapest refined ``E``."""
    num_refined = min(config.num_refined_hypotheses, config.num_hypotheses, hypotheses.cost.shape[0])
    _, top = jax.lax.top_k(-hypotheses.cost, num_refined)
    refined = jax.vmap(functools.partial(_refined, data, config.refinement_iterations))(
        Hypotheses(hypotheses.E[top], hypotheses.cost[top]))
    return refined.E[jnp.argmin(refined.cost)]


def _pose_by_cheirality(data: Correspondences, E):
    """Step 4: the ``(R, t)`` of ``E`` with the most inliers in front of both cameras."""
    R, t, _ = select_pose_by_cheirality(E, data.x_r, data.x_s, _inliers(data, E).astype(data.x_r.dtype))
    return R, t


def _polish(data: Correspondences, R, t, config: RansacConfig) -> PolishedPose:
    """Step 4, polish: ``polish_iterations`` Levenberg-Marquardt steps on the Sampson error over ``(R, t)``."""
    return PolishedPose(*refine_pose_sampson(R, t, data.x_r, data.x_s, data.K_r, data.K_s, data.weights,
                                             config.threshold_px, config.polish_iterations))


def _achieved_confidence(num_inliers, num_valid, num_hypotheses: int, dtype):
    """``1 - (1 - eps^8)^H`` for the inlier ratio ``eps = num_inliers / num_valid``."""
    inlier_ratio = jnp.where(num_valid > 0, num_inliers / jnp.maximum(num_valid, 1), 0.0).astype(dtype)
    all_inlier_probability = jnp.clip(inlier_ratio**MINIMAL_SET_SIZE, 0.0, 1.0 - jnp.finfo(dtype).eps)
    return -jnp.expm1(num_hypotheses * jnp.log1p(-all_inlier_probability))


def _report(data: Correspondences, pose: PolishedPose, config: RansacConfig) -> EssentialRansacResult:
    """The result of the polished pose: inliers, counts, flags, confidence; identity pose if not finite."""
    dtype = data.x_r.dtype
    E = essential_from_pose(pose.R, pose.t)
    inlier_mask = _inliers(data, E)
    in_front = in_front_of_both(pose.R, pose.t, data.x_r, data.x_s)
    T = jnp.eye(4, dtype=dtype).at[:3, :3].set(pose.R).at[:3, 3].set(pose.t)
    num_valid = jnp.sum(data.valid).astype(jnp.int32)
    num_inliers = jnp.sum(inlier_mask).astype(jnp.int32)
    num_in_front = jnp.sum(inlier_mask & in_front).astype(jnp.int32)
    enough_points = num_valid >= config.min_points
    finite = jnp.isfinite(pose.cost) & jnp.all(jnp.isfinite(T)) & jnp.all(jnp.isfinite(E))
    achieved_confidence = _achieved_confidence(num_inliers, num_valid, config.num_hypotheses, dtype)
    return EssentialRansacResult(
        T_0to1=jnp.where(finite, T, jnp.eye(4, dtype=dtype)),
        E=jnp.where(finite, E, jnp.zeros((3, 3), dtype)),
        inlier_mask=inlier_mask,
        num_valid=num_valid,
        num_inliers=num_inliers,
        num_in_front=num_in_front,
        cost=jnp.where(finite, pose.cost, 0.0).astype(dtype),
        achieved_confidence=achieved_confidence,
        enough_points=enough_points,
        finite=finite,
        confidence_reached=achieved_confidence >= config.confidence,
        success=enough_points & finite & (num_in_front >= config.min_points),
    )


@jax.jit
def estimate_essential_ransac(points_r, points_s, K_r, K_s, key, weights=None, config: RansacConfig = RansacConfig()):
    """Relative pose from pixel correspondences by RANSAC on the essential matrix.

    The stages of the module docstring in sequence: hypotheses (8-point and, if enabled,
    plane and parallax) with their costs, local refinement of the cheapest, the pose by
    cheirality, its polish, the report.

    Args:
      points_r, points_s: ``(N, 2)`` pixel coordinates ``(x, y)`` in the reference and
        source image (``p_r[i] <-> p_s[i]``).
      K_r, K_s: ``(3, 3)`` intrinsics.
      key: a :func:`jax.random.key` (or legacy ``PRNGKey``); the result is a deterministic
        function of it.
      weights: ``(N,)`` non-negative weights, ``None`` for all ones; zero marks an entry
        to ignore (fixed-size arrays with invalid samples). Non-finite weights or
        coordinates become weight 0.
      config: :class:`RansacConfig`.

    Returns:
      :class:`EssentialRansacResult`.
    """
    data = _correspondences(points_r, points_s, K_r, K_s, weights, config.threshold_px)
    E = _refine_locally(data, _hypotheses(data, key, config), config)
    R, t = _pose_by_cheirality(data, E)
    return _report(data, _polish(data, R, t, config), config)
