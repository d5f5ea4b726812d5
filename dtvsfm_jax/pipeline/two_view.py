"""The two-view pipeline: images (and intrinsics, unless they are to be estimated) in, relative pose and dense depth out.

Data flow of one pair (the paper's Fig. 2)::

    images -> flow both ways + confidence                         (flow backend)
           -> grid sample of confident correspondences -> RANSAC  (initial pose,
              polished on the MSAC cost of the sample; host or JAX backend)
           -> mask m = [c >= gamma and epipolar inlier]           (both directions)
           -> WBA with weights w = m * c, depths triangulated and at ones (lower cost wins)
           -> [induced flow (WBA or network depth) -> RBF re-weighting + flow mixing -> WBA] x N
           -> pose (||t|| = 1) and the WBA depth of both views (or the network's)

:class:`TwoViewSfM` composes the stages and times them; each is a function of its own
module. The RANSAC backends differ only in the initial pose (:mod:`.initial_pose`);
everything after it is the one JAX function :func:`.post_flow.refine_initial_pose`, and
the result is built by :func:`.result.build_result`.

Intrinsics: with ``config.wba.calibration == "known"`` (the default) ``K_r`` and ``K_s``
are required; with "shared_focal" or "two_focals" they are optional (the start of the
estimate where given; :func:`.initial_pose.starting_intrinsics`) and the result carries
the estimated ones. The classical flow the pipeline builds fits its epipolar geometry with
the cameras' degrees of freedom: the essential matrix of known intrinsics, or one unknown
shared focal length (``config.calibrated_flow``, :func:`.initial_pose.flow_epipolar_fit`).

Stages timed (``TwoViewResult.timings_ms``): ``flow``; with the host backend ``ransac``
(sample, estimate, polish) and ``wba_and_refinement`` (mask, WBA, refinement); with the
JAX backend ``post_flow`` (all of it, one compiled function); ``depth_network`` where the
network gives the output depth.
"""

from __future__ import annotations

import dataclasses
import time
from contextlib import contextmanager

import jax
import jax.numpy as jnp

from dtvsfm_jax.depth.predict import SHIPPED_DEPTH_MODELS, load_depth_model, predict_depth, predict_source_depth
from dtvsfm_jax.errors import InputError
from dtvsfm_jax.flow.base import FlowBackend, make_flow_backend
from dtvsfm_jax.pipeline.batched import pair_keys
from dtvsfm_jax.pipeline.config import PipelineConfig
from dtvsfm_jax.pipeline.initial_pose import (DenseFlow, flow_epipolar_fit, host_initial_pose, padded_sparse_matches,
                                            starting_intrinsics)
from dtvsfm_jax.pipeline.post_flow import estimate_pose_from_flow, failure_reason, refine_initial_pose_jit
from dtvsfm_jax.pipeline.refinement_depth import DepthNetworkInputs
from dtvsfm_jax.pipeline.result import TwoViewResult, build_result
from dtvsfm_jax.validation import check_image_pair, check_intrinsics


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


class TwoViewSfM:
    """Dense two-view structure from motion (see the module docstring).

    ``TwoViewSfM(PipelineConfig()).run(image_r, image_s, K_r, K_s)``; pass ``flow_backend``
    to use an already-built backend instead of the one the config names, and
    ``on_stage`` (a callable taking the stage name) for a progress display.
    """

    def __init__(self, config: PipelineConfig = PipelineConfig(), flow_backend: FlowBackend | None = None,
                 on_stage=None):
        self.config = config
        self._classical_flow_built = False  # a classical flow of its own takes the run's epipolar fit
        if flow_backend is None and config.flow_backend == "classical":
            # imported on use: the configuration imports neither OpenCV nor a flow backend
            from dtvsfm_jax.flow.classical import ClassicalFlow, ClassicalFlowConfig

            flow_backend = make_flow_backend("classical", config=ClassicalFlowConfig(learned_seeds=config.learned_seeds))
            self._classical_flow_built = isinstance(flow_backend, ClassicalFlow)
        elif flow_backend is None:
            flow_backend = make_flow_backend(config.flow_backend)
        self.flow_backend = flow_backend
        self.on_stage = on_stage
        self._depth_models = {}

    def run(self, image_r, image_s, K_r=None, K_s=None) -> TwoViewResult:
        """Estimate ``T_0to1`` and the depth of both views; see :class:`TwoViewResult`.

        ``K_r``, ``K_s`` ``(3, 3)``: required where the calibration is known, else optional
        (``K_s`` defaults to ``K_r``).
        """
        config = self.config
        calibration = config.wba.calibration
        image_r, image_s = check_image_pair(image_r, image_s)
        if K_r is None and K_s is not None:
            raise InputError("K_s is given without K_r")
        if K_r is None and calibration == "known":
            raise InputError("the intrinsics are needed with calibration 'known' (or estimate the focal length: "
                             "calibration 'shared_focal' or 'two_focals')")
        K_s = K_r if K_s is None else K_s
        if K_r is not None:
            K_r, K_s = check_intrinsics(K_r, "K_r"), check_intrinsics(K_s, "K_s")
        timer = _StageTimer(self.on_stage)

        fit = {"epipolar_fit": flow_epipolar_fit(K_r, K_s, config)} if self._classical_flow_built else {}
        with timer.stage("flow"):
            prediction = self.flow_backend(image_r, image_s, **fit)
        flow = DenseFlow.of(prediction)
        sparse_matches = prediction.sparse if config.use_sparse_matches else None
        sparse = padded_sparse_matches(sparse_matches)
        depth_network = None
        if config.refinement.depth != "wba":
            model = self._depth_model(config.refinement.depth)
            depth_network = DepthNetworkInputs(model.config, model.params, jnp.asarray(image_r, jnp.float32),
                                               jnp.asarray(image_s, jnp.float32))
        if config.ransac_backend == "opencv":
            with timer.stage("ransac"):
                host = host_initial_pose(flow, sparse_matches, K_r, K_s, config)
            flags, K_r, K_s = host.flags, host.K_r, host.K_s
            if host.failure_reason is not None:
                return self._finish(build_result(prediction, flags, timer.timings_ms, K_r, K_s, calibration,
                                                 failure_reason=host.failure_reason))
            with timer.stage("wba_and_refinement"):
                estimate = jax.device_get(refine_initial_pose_jit(
                    flow, host.initial, jnp.asarray(K_r, jnp.float32), jnp.asarray(K_s, jnp.float32), sparse,
                    config=config, depth_network=depth_network))
        else:
            K_r, K_s, focal_flags = starting_intrinsics(K_r, K_s, (image_r.shape[1], image_r.shape[0]), config)
            with timer.stage("post_flow"):
                estimate = jax.device_get(estimate_pose_from_flow(
                    flow, jnp.asarray(K_r, jnp.float32), jnp.asarray(K_s, jnp.float32), sparse,
                    pair_keys(jax.random.key(config.seed), 1)[0], config=config, depth_network=depth_network))
            flags = {"num_correspondences": int(estimate.num_correspondences), "ransac_method": "jax",
                     "ransac_fallback": False, **focal_flags}
        result = build_result(prediction, flags, timer.timings_ms, K_r, K_s, calibration, estimate,
                              failure_reason(estimate, config))
        if config.depth_source != "wba" and not result.failed:
            with timer.stage("depth_network"):
                model = self._depth_model(config.depth_source)
                completed = config.depth_source == "completed"
                wba_r = (result.depth_r, result.mask_r * result.confidence_r) if completed else ()
                wba_s = (result.depth_s, result.mask_s * result.confidence_s) if completed else ()
                arguments = (model, image_r, image_s, result.K_r, result.K_s, result.T_0to1)
                result = dataclasses.replace(result, depth_r=predict_depth(*arguments, *wba_r),
                                             depth_s=predict_source_depth(*arguments, *wba_s),
                                             timings_ms=timer.timings_ms)
        return self._finish(result)

    def _finish(self, result: TwoViewResult) -> TwoViewResult:
        result.flags["depth_source"] = self.config.depth_source
        return result

    def _depth_model(self, source: str):
        """The shipped depth network of ``source`` ("network" or "completed"), loaded on first use."""
        if source not in self._depth_models:
            self._depth_models[source] = load_depth_model(SHIPPED_DEPTH_MODELS[source])
        return self._depth_models[source]
