"""Every knob of the two-view pipeline, in one frozen dataclass.

Defaults follow the paper where it states them: confidence threshold ``gamma = 0.1``;
RANSAC on the essential matrix with a 1.0 px threshold and confidence 0.99; a 4x4 grid of
cells from which confident correspondences are drawn (a confidence quantile per cell, so
that the RANSAC sample covers the image instead of one textured corner); a bundle
adjustment of ``wba_iterations`` Levenberg-Marquardt steps; ``refinement_iterations``
rounds of induced-flow refinement with an RBF kernel of width ``rbf_sigma`` pixels.
Where the paper gives no number (quantile, samples per cell, sigma), the default is the
project's and is marked so below.
"""

from __future__ import annotations

import dataclasses
import importlib.util

from dtvsfm_jax.errors import InputError
from dtvsfm_jax.pose.host_estimator import OPENCV_METHODS
from dtvsfm_jax.pipeline.bundle_refinement import DEPTH_STARTS
from dtvsfm_jax.pipeline.correspondences import MASK_MODES
from dtvsfm_jax.pipeline.refinement_depth import REFINEMENT_DEPTHS

#: Estimators of the host ("opencv") RANSAC backend.
ESTIMATOR_METHODS = (*OPENCV_METHODS, "poselib")


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Configuration of :class:`dtvsfm_jax.pipeline.TwoViewSfM`.

    Attributes:
      flow_backend: name for :func:`dtvsfm_jax.flow.base.make_flow_backend`.
      ransac_backend: "opencv" (``cv2.findEssentialMat`` on the host, with its USAC
        fallback) or "jax" (:mod:`dtvsfm_jax.pose.ransac`, the same code path as the batched
        :func:`dtvsfm_jax.pipeline.batched.estimate_poses`).
      ransac_method: estimator of the "opencv" backend: a key of
        :data:`dtvsfm_jax.pose.host_estimator.OPENCV_METHODS` ("ransac", the paper's, with
        its USAC_MAGSAC fallback; "usac_magsac", ...) or "poselib" (poselib's LO-RANSAC,
        the optional extra ``pip install -e ".[poselib]"``).
      ransac_hypotheses: hypotheses of the JAX RANSAC (static: it fixes shapes).
      ransac_plane_hypotheses: homographies of the JAX RANSAC's plane-and-parallax
        hypotheses (:mod:`dtvsfm_jax.pose.plane_parallax`; 0, the default, turns them off;
        128 for scenes dominated by one plane, where the 8-point solver is degenerate).
      ransac_polish_iterations: Levenberg-Marquardt iterations that polish the "opencv"
        backend's pose on the MSAC cost of its correspondences
        (:func:`dtvsfm_jax.pose.polish.polish_relative_pose`) before the mask
        and the WBA use it; 0 keeps the estimator's pose (the paper's). Project default:
        OpenCV's RANSAC stops after a few hypotheses at high inlier ratios and keeps the
        best minimal-sample pose, so which pose a pair gets turns on the sample drawn.
        The JAX backend always polishes.
      depth_source: "wba" (the bundle adjustment's depth, 0 where no pixel weight observed
        it) or "network" (the pose-conditioned depth network of :mod:`dtvsfm_jax.depth`,
        fed the final pose; dense). ``refinement_depth`` chooses the refinement's depth.
      gamma: confidence threshold of the mask ``m = [c >= gamma and RANSAC inlier]``.
      mask_mode: "confidence_and_ransac" (the paper's mask), or one condition alone,
        "confidence" or "ransac" (the ablation's variants).
      ransac_threshold_px: inlier threshold of the essential-matrix RANSAC (Sampson, px).
      ransac_confidence: RANSAC success probability.
      grid_cells: ``(rows, cols)`` of the local grid the RANSAC sample is drawn from.
      cell_quantile: per cell, only pixels with confidence at least this quantile of the
        cell's confident pixels are sampled (project default).
      samples_per_cell: at most this many correspondences per cell (project default).
      min_correspondences: fewer confident correspondences than this is a failure.
      use_backward_flow: also use the source-to-reference flow in RANSAC and the WBA.
      use_sparse_matches: add the flow backend's sparse matches as extra WBA sites.
      wba_iterations: Levenberg-Marquardt iterations of each bundle adjustment.
      wba_depth_start: depths of the first bundle adjustment: "both" (project default:
        run it from "triangulated" and from "ones" and keep the lower final cost),
        "triangulated" (every site triangulated at the RANSAC pose) or "ones" (the
        paper's start); see :mod:`dtvsfm_jax.pipeline.bundle_refinement`.
      refinement_iterations: rounds of induced-flow refinement after the first WBA.
      refinement_depth: the depth each refinement round computes the induced flow from:
        "wba" (project default: the previous round's WBA depth) or "network" (the
        paper's: the shipped depth network at the previous round's pose); see
        :mod:`dtvsfm_jax.pipeline.refinement_depth`. "network" needs the "opencv"
        RANSAC backend.
      rbf_sigma: width (px) of the RBF re-weighting ``exp(-|y - y_ind|^2 / (2 sigma^2))``
        (project default: on 50 held-out synthetic tuning pairs, 4 rounds of the WBA-depth
        refinement lower the mean errors more at 1 px than at 2 or 3, and on the ScanNet
        sample 0.5 to 2 px give the same AUC@20).
      flow_mix: weight of the induced flow when mixing it into the flow (0.5: half and half).
      seed: seed of the RANSAC sampling, for reproducible runs.
    """

    flow_backend: str = "classical"
    ransac_backend: str = "opencv"
    ransac_method: str = "ransac"
    ransac_hypotheses: int = 1024
    ransac_plane_hypotheses: int = 0
    ransac_polish_iterations: int = 30
    depth_source: str = "wba"
    gamma: float = 0.1
    mask_mode: str = "confidence_and_ransac"
    ransac_threshold_px: float = 1.0
    ransac_confidence: float = 0.99
    grid_cells: tuple[int, int] = (4, 4)
    cell_quantile: float = 0.5
    samples_per_cell: int = 256
    min_correspondences: int = 30
    use_backward_flow: bool = True
    use_sparse_matches: bool = True
    wba_iterations: int = 10
    wba_depth_start: str = "both"
    refinement_iterations: int = 4
    refinement_depth: str = "wba"
    rbf_sigma: float = 1.0
    flow_mix: float = 0.5
    seed: int = 0

    def __post_init__(self):
        checks = [
            (self.ransac_backend in ("opencv", "jax"), "ransac_backend must be 'opencv' or 'jax'"),
            (self.ransac_method in ESTIMATOR_METHODS,
             f"ransac_method must be one of {ESTIMATOR_METHODS}, got {self.ransac_method!r}"),
            (self.ransac_method != "poselib" or importlib.util.find_spec("poselib") is not None,
             'ransac_method "poselib" needs the optional package poselib (pip install -e ".[poselib]")'),
            (self.ransac_backend == "opencv" or self.ransac_method == "ransac",
             "ransac_method chooses the estimator of the opencv backend; the jax backend has its own"),
            (self.ransac_hypotheses >= 1, "ransac_hypotheses must be at least 1"),
            (self.ransac_plane_hypotheses >= 0, "ransac_plane_hypotheses must be non-negative"),
            (self.ransac_polish_iterations >= 0, "ransac_polish_iterations must be non-negative"),
            (self.depth_source in ("wba", "network"), "depth_source must be 'wba' or 'network'"),
            (0.0 <= self.gamma <= 1.0, "gamma must lie in [0, 1]"),
            (self.mask_mode in MASK_MODES, f"mask_mode must be one of {MASK_MODES}"),
            (self.ransac_threshold_px > 0, "ransac_threshold_px must be positive"),
            (0.0 < self.ransac_confidence < 1.0, "ransac_confidence must lie in (0, 1)"),
            (min(self.grid_cells) >= 1, "grid_cells must be positive"),
            (0.0 <= self.cell_quantile < 1.0, "cell_quantile must lie in [0, 1)"),
            (self.samples_per_cell >= 1, "samples_per_cell must be at least 1"),
            (self.min_correspondences >= 8, "min_correspondences must be at least 8"),
            (self.wba_iterations >= 1, "wba_iterations must be at least 1"),
            (self.wba_depth_start in DEPTH_STARTS, f"wba_depth_start must be one of {DEPTH_STARTS}"),
            (self.refinement_iterations >= 0, "refinement_iterations must be non-negative"),
            (self.refinement_depth in REFINEMENT_DEPTHS,
             f"refinement_depth must be one of {REFINEMENT_DEPTHS}, got {self.refinement_depth!r}"),
            (self.refinement_depth == "wba" or self.ransac_backend == "opencv",
             'refinement_depth "network" needs ransac_backend "opencv"'),
            (self.rbf_sigma > 0, "rbf_sigma must be positive"),
            (0.0 <= self.flow_mix <= 1.0, "flow_mix must lie in [0, 1]"),
        ]
        for ok, message in checks:
            if not ok:
                raise InputError(message)
