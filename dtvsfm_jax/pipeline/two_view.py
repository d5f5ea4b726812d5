"""The two-view pipeline: images and intrinsics in, relative pose and dense depth out.

Data flow of one pair (the paper's Fig. 2)::

    images -> flow both ways + confidence                         (flow backend)
           -> grid sample of confident correspondences -> RANSAC  (initial pose,
              polished on the MSAC cost of the sample)
           -> mask m = [c >= gamma and epipolar inlier]           (both directions)
           -> WBA with weights w = m * c, depths triangulated and at ones (lower cost wins)
           -> [induced flow (WBA or network depth) -> RBF re-weighting + flow mixing -> WBA] x N
           -> pose (||t|| = 1) and the WBA depth of both views

Every stage is a function of its own module; :class:`TwoViewSfM` only composes them and
times them. Everything after the flow and the RANSAC is JAX.
"""

from __future__ import annotations

import dataclasses
import time
from contextlib import contextmanager

import jax
import jax.numpy as jnp
import numpy as np

from dtvsfm_jax.buckets import round_up
from dtvsfm_jax.depth.predict import load_depth_model, predict_depth, predict_source_depth
from dtvsfm_jax.errors import InputError
from dtvsfm_jax.pose.host_estimator import EssentialEstimatorConfig, estimate_relative_pose_opencv
from dtvsfm_jax.flow.base import FlowBackend, check_image_pair, make_flow_backend
from dtvsfm_jax.pipeline.config import PipelineConfig
from dtvsfm_jax.pipeline.post_flow import estimate_pose_from_flow
from dtvsfm_jax.pipeline.correspondences import confident_inlier_mask, epipolar_inliers, sample_grid_correspondences
from dtvsfm_jax.pipeline.batched import pair_keys
from dtvsfm_jax.pipeline.bundle_refinement import bundle_adjust_and_refine
from dtvsfm_jax.pipeline.refinement_depth import DepthNetworkInputs
from dtvsfm_jax.pipeline.result import IterationRecord, TwoViewResult
from dtvsfm_jax.pose.polish import polish_relative_pose
from dtvsfm_jax.wba import WBAConfig
from solvers import status as solver_status
from solvers.lie import se3_inverse


def check_intrinsics(K, name: str) -> np.ndarray:
    """``K`` as a float64 3x3 pinhole matrix; InputError for a wrong shape or focal length."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise InputError(f"{name} must be a finite 3x3 matrix, got shape {K.shape}")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(f"{name} must have positive focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}")
    return K


class _StageTimer:
    """Wall time per stage, in milliseconds, and an optional progress callback."""

    def __init__(self, on_stage):
        self.timings_ms: dict[str, float] = {}
        self._on_stage = on_stage

    @contextmanager
    def stage(self, name: str):
        if self._on_stage is not None:
            self._on_stage(name)
        start = time.perf_counter()
        yield
        self.timings_ms[name] = self.timings_ms.get(name, 0.0) + 1000.0 * (time.perf_counter() - start)


#: Extra (sparse) sites are padded with zero-weight entries to a multiple of this many, so
#: that pairs with different numbers of matches reuse one compiled bundle adjustment.
EXTRA_SITE_BUCKET = 512


def padded_extra_sites(pixels=None, targets=None, weights=None):
    """Extra WBA sites as float32 arrays padded to a multiple of :data:`EXTRA_SITE_BUCKET`.

    Padding entries have weight 0, so they change nothing but the array shapes; ``None``
    (no sparse matches) gives one empty bucket.
    """
    count = 0 if pixels is None else len(pixels)
    size = round_up(count, EXTRA_SITE_BUCKET)
    padded_pixels, padded_targets = np.zeros((size, 2), np.float32), np.zeros((size, 2), np.float32)
    padded_weights = np.zeros((size,), np.float32)
    if count:
        padded_pixels[:count], padded_targets[:count], padded_weights[:count] = pixels, targets, weights
    return jnp.asarray(padded_pixels), jnp.asarray(padded_targets), jnp.asarray(padded_weights)


class TwoViewSfM:
    """Dense two-view structure from motion (see the module docstring).

    ``TwoViewSfM(PipelineConfig()).run(image_r, image_s, K_r, K_s)``; pass ``flow_backend``
    to use an already-built backend instead of the one the config names, and
    ``on_stage`` (a callable taking the stage name) for a progress display.
    """

    def __init__(self, config: PipelineConfig = PipelineConfig(), flow_backend: FlowBackend | None = None,
                 on_stage=None):
        self.config = config
        self.flow_backend = flow_backend if flow_backend is not None else make_flow_backend(config.flow_backend)
        self.on_stage = on_stage
        self._depth_model_cache = None
        self.wba_config = WBAConfig(iterations=config.wba_iterations)
        self.ransac_config = EssentialEstimatorConfig(method=config.ransac_method,
                                                      threshold_px=config.ransac_threshold_px,
                                                      confidence=config.ransac_confidence)

    def run(self, image_r, image_s, K_r, K_s) -> TwoViewResult:
        """Estimate ``T_0to1`` and the depth of both views; see :class:`TwoViewResult`."""
        config = self.config
        image_r, image_s = check_image_pair(image_r, image_s)
        K_r, K_s = check_intrinsics(K_r, "K_r"), check_intrinsics(K_s, "K_s")
        timer = _StageTimer(self.on_stage)

        with timer.stage("flow"):
            flow = self.flow_backend(image_r, image_s)
        if config.ransac_backend == "jax":
            result = self._run_jax_post_flow(flow, K_r, K_s, timer)
        else:
            result = self._run_host_post_flow(flow, image_r, image_s, K_r, K_s, timer)
        if config.depth_source == "network" and not result.failed:
            with timer.stage("depth_network"):
                model = self._depth_model()
                result = dataclasses.replace(
                    result, depth_r=predict_depth(model, image_r, image_s, K_r, K_s, result.T_0to1),
                    depth_s=predict_source_depth(model, image_r, image_s, K_r, K_s, result.T_0to1),
                    timings_ms=timer.timings_ms)
        result.flags["depth_source"] = config.depth_source
        return result

    def _depth_model(self):
        """The shipped depth network, loaded on first use."""
        if self._depth_model_cache is None:
            self._depth_model_cache = load_depth_model()
        return self._depth_model_cache

    def _run_host_post_flow(self, flow, image_r, image_s, K_r, K_s, timer) -> TwoViewResult:
        """RANSAC with OpenCV on the host, then the jit-compiled WBA and refinement."""
        config = self.config
        height, width = flow.shape

        with timer.stage("ransac"):
            rng = np.random.default_rng(config.seed)
            sample = lambda f, c: sample_grid_correspondences(  # noqa: E731
                f, c, config.gamma, config.grid_cells, config.cell_quantile, config.samples_per_cell, rng)
            points_r, points_s, _ = sample(flow.flow_r2s, flow.confidence_r)
            if config.use_backward_flow:
                back_s, back_r, _ = sample(flow.flow_s2r, flow.confidence_s)
                points_r, points_s = np.concatenate([points_r, back_r]), np.concatenate([points_s, back_s])
            sparse = flow.sparse if config.use_sparse_matches else None
            if sparse is not None and len(sparse.weights):
                points_r = np.concatenate([points_r, sparse.points_r])
                points_s = np.concatenate([points_s, sparse.points_s])
            flags = {"num_correspondences": int(len(points_r))}
            if len(points_r) < config.min_correspondences:
                return self._failure(flow, timer, flags, f"too few confident correspondences "
                                     f"({len(points_r)} < {config.min_correspondences})")
            initial = estimate_relative_pose_opencv(points_r, points_s, K_r, K_s, config=self.ransac_config)
            if initial.success and config.ransac_polish_iterations > 0:
                T_polished, inliers = polish_relative_pose(initial.T_0to1, points_r, points_s, K_r, K_s,
                                                           config.ransac_threshold_px, config.ransac_polish_iterations)
                initial = dataclasses.replace(initial, T_0to1=T_polished, inlier_mask=inliers,
                                              num_inliers=int(inliers.sum()))
            flags.update(ransac_method=initial.method, ransac_fallback=bool(initial.fallback_used),
                         ransac_message=initial.message, num_inliers=int(initial.num_inliers))
            if not initial.success:
                return self._failure(flow, timer, flags, f"RANSAC failed: {initial.message}")

        with timer.stage("mask"):
            T0 = jnp.asarray(initial.T_0to1, jnp.float32)
            Kr, Ks = jnp.asarray(K_r, jnp.float32), jnp.asarray(K_s, jnp.float32)
            confidence_r, confidence_s = jnp.asarray(flow.confidence_r), jnp.asarray(flow.confidence_s)
            inliers_r = epipolar_inliers(jnp.asarray(flow.flow_r2s), T0, Kr, Ks, config.ransac_threshold_px)
            inliers_s = epipolar_inliers(jnp.asarray(flow.flow_s2r), se3_inverse(T0), Ks, Kr,
                                         config.ransac_threshold_px)
            mask_r = confident_inlier_mask(confidence_r, inliers_r, config.gamma, config.mask_mode)
            mask_s = confident_inlier_mask(confidence_s, inliers_s, config.gamma, config.mask_mode)
            if not config.use_backward_flow:
                mask_s = jnp.zeros_like(mask_s)
            weight_r, weight_s = np.asarray(mask_r * confidence_r), np.asarray(mask_s * confidence_s)
            if int(np.count_nonzero(weight_r) + np.count_nonzero(weight_s)) < config.min_correspondences:
                return self._failure(flow, timer, flags, "too few confident RANSAC inliers for the bundle adjustment")
            extra_r = extra_s = (None, None, None)
            if sparse is not None and len(sparse.weights):
                sparse_inliers = initial.inlier_mask[-len(sparse.weights):]
                w = sparse.weights * sparse_inliers
                extra_r, extra_s = (sparse.points_r, sparse.points_s, w), (sparse.points_s, sparse.points_r, w)

        with timer.stage("wba_and_refinement"):
            as_sites = lambda e: padded_extra_sites(*e)  # noqa: E731
            network, network_config = None, None
            if config.refinement_depth == "network" and config.refinement_iterations > 0:
                model = self._depth_model()
                network = DepthNetworkInputs(model.params, jnp.asarray(image_r, jnp.float32),
                                             jnp.asarray(image_s, jnp.float32))
                network_config = model.config
            geometry = bundle_adjust_and_refine(
                T0, jnp.asarray(flow.flow_r2s), jnp.asarray(flow.flow_s2r), jnp.asarray(weight_r),
                jnp.asarray(weight_s), Kr, Ks, as_sites(extra_r), as_sites(extra_s),
                refinement_iterations=config.refinement_iterations, rbf_sigma=config.rbf_sigma,
                flow_mix=config.flow_mix, wba_config=self.wba_config,
                depth_start=config.wba_depth_start, depth_network=network, depth_network_config=network_config)
            geometry = jax.device_get(geometry)
        history = tuple(
            IterationRecord(k, np.asarray(geometry.history.T[k], np.float64), float(geometry.history.cost[k]),
                            bool(geometry.history.converged[k]))
            for k in range(config.refinement_iterations + 1))
        flags["wba_status"] = solver_status.NAMES[int(geometry.history.status[-1])]
        flags["parallax_ok"] = bool(geometry.parallax_ok)
        T, depth_r, depth_s = geometry.T, geometry.depth_r, geometry.depth_s
        return TwoViewResult(
            T_0to1=np.asarray(T, np.float64), depth_r=np.asarray(depth_r), depth_s=np.asarray(depth_s),
            confidence_r=flow.confidence_r, confidence_s=flow.confidence_s,
            mask_r=np.asarray(mask_r), mask_s=np.asarray(mask_s), flow_r2s=flow.flow_r2s, flow_s2r=flow.flow_s2r,
            T_ransac=np.asarray(initial.T_0to1, np.float64), history=tuple(history),
            timings_ms=timer.timings_ms, flags=flags)

    def _run_jax_post_flow(self, flow, K_r, K_s, timer) -> TwoViewResult:
        """The stages after the flow as the one JAX function the batched path uses."""
        config = self.config
        with timer.stage("post_flow"):
            estimate = jax.device_get(estimate_pose_from_flow(
                jnp.asarray(flow.flow_r2s), jnp.asarray(flow.flow_s2r), jnp.asarray(flow.confidence_r),
                jnp.asarray(flow.confidence_s), jnp.asarray(K_r, jnp.float32), jnp.asarray(K_s, jnp.float32),
                pair_keys(jax.random.key(config.seed), 1)[0], config=config))
        flags = {"ransac_method": "jax", "ransac_fallback": False, "num_inliers": int(estimate.num_inliers),
                 "wba_status": solver_status.NAMES[int(estimate.history.status[-1])],
                 "parallax_ok": bool(estimate.parallax_ok)}
        if not estimate.success:
            return self._failure(flow, timer, flags, "too few confident RANSAC inliers (JAX RANSAC)")
        history = tuple(
            IterationRecord(k, np.asarray(estimate.history.T[k], np.float64), float(estimate.history.cost[k]),
                            bool(estimate.history.converged[k]))
            for k in range(config.refinement_iterations + 1))
        return TwoViewResult(
            T_0to1=np.asarray(estimate.T, np.float64), depth_r=np.asarray(estimate.depth_r),
            depth_s=np.asarray(estimate.depth_s), confidence_r=flow.confidence_r, confidence_s=flow.confidence_s,
            mask_r=np.asarray(estimate.mask_r), mask_s=np.asarray(estimate.mask_s), flow_r2s=flow.flow_r2s,
            flow_s2r=flow.flow_s2r, T_ransac=np.asarray(estimate.T_ransac, np.float64), history=history,
            timings_ms=timer.timings_ms, flags=flags)

    def _failure(self, flow, timer, flags, reason: str) -> TwoViewResult:
        height, width = flow.shape
        zeros = np.zeros((height, width), np.float32)
        return TwoViewResult(
            T_0to1=np.eye(4), depth_r=zeros, depth_s=zeros, confidence_r=flow.confidence_r,
            confidence_s=flow.confidence_s, mask_r=zeros, mask_s=zeros, flow_r2s=flow.flow_r2s,
            flow_s2r=flow.flow_s2r, T_ransac=np.eye(4), history=(), timings_ms=timer.timings_ms, flags=flags,
            failed=True, failure_reason=reason)
