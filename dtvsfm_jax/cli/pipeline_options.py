"""Command-line options shared by every sub-command that runs the pipeline (run, demo, eval)."""

from __future__ import annotations

import argparse
import sys

from dtvsfm_jax.pipeline.bundle_refinement import DEPTH_STARTS
from dtvsfm_jax.pipeline.config import ESTIMATOR_METHODS, PipelineConfig
from dtvsfm_jax.pipeline.refinement_depth import REFINEMENT_DEPTHS


def add_pipeline_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the pipeline's knobs; defaults are :class:`PipelineConfig`'s."""
    defaults = PipelineConfig()
    group = parser.add_argument_group("pipeline")
    group.add_argument("--flow-backend", default=defaults.flow_backend, choices=["classical", "learned"],
                       help="flow source (default: %(default)s)")
    group.add_argument("--depth-source", default=defaults.depth_source, choices=["wba", "network"],
                       help="depth of the outputs: the bundle adjustment's or the depth network's "
                            "(default: %(default)s)")
    group.add_argument("--ransac-backend", default=defaults.ransac_backend, choices=["opencv", "jax"],
                       help="essential-matrix RANSAC implementation (default: %(default)s)")
    group.add_argument("--ransac-method", default=defaults.ransac_method, choices=list(ESTIMATOR_METHODS),
                       help="estimator of the opencv RANSAC backend; poselib needs the optional package "
                            "(default: %(default)s)")
    group.add_argument("--ransac-polish-iterations", type=int, default=defaults.ransac_polish_iterations,
                       help="Levenberg-Marquardt iterations polishing the opencv backend's pose on the MSAC cost; "
                            "0 keeps the estimator's pose, as in the paper (default: %(default)s)")
    group.add_argument("--gamma", type=float, default=defaults.gamma, help="confidence threshold (default: %(default)s)")
    group.add_argument("--wba-iterations", type=int, default=defaults.wba_iterations,
                       help="iterations of each bundle adjustment (default: %(default)s)")
    group.add_argument("--wba-depth-start", default=defaults.wba_depth_start, choices=list(DEPTH_STARTS),
                       help="depths of the first bundle adjustment: both starts (lower cost wins), triangulated "
                            "at the RANSAC pose, or ones as in the paper (default: %(default)s)")
    group.add_argument("--refinement-iterations", type=int, default=defaults.refinement_iterations,
                       help="induced-flow refinement rounds (default: %(default)s)")
    group.add_argument("--refinement-depth", default=defaults.refinement_depth, choices=list(REFINEMENT_DEPTHS),
                       help="depth of the refinement's induced flow: the previous WBA's, or the depth network's at "
                            "the previous pose, as in the paper (default: %(default)s)")
    group.add_argument("--rbf-sigma", type=float, default=defaults.rbf_sigma,
                       help="RBF width in pixels (default: %(default)s)")
    group.add_argument("--forward-only", action="store_true", help="use only the reference-to-source flow")
    group.add_argument("--ransac-seed", type=int, default=defaults.seed,
                       help="seed of the RANSAC sampling (default: %(default)s)")


def config_from_args(args: argparse.Namespace) -> PipelineConfig:
    """The :class:`PipelineConfig` the parsed options describe."""
    return PipelineConfig(flow_backend=args.flow_backend, depth_source=args.depth_source,
                          ransac_backend=args.ransac_backend, ransac_method=args.ransac_method,
                          ransac_polish_iterations=args.ransac_polish_iterations, gamma=args.gamma,
                          wba_iterations=args.wba_iterations, wba_depth_start=args.wba_depth_start,
                          refinement_iterations=args.refinement_iterations,
                          refinement_depth=args.refinement_depth, rbf_sigma=args.rbf_sigma,
                          use_backward_flow=not args.forward_only, seed=args.ransac_seed)


def print_stage(name: str) -> None:
    """Progress display: the stage being run, on standard error."""
    print(f"dtvsfm: {name} ...", file=sys.stderr, flush=True)
