"""Command-line options of the pipeline (run, demo, eval), derived from :class:`PipelineConfig`.

Each option names a field of the configuration tree by its dotted path
(:func:`dtvsfm_jax.pipeline.config.replace_fields`); its type and default are read from
the default configuration, so the command line cannot drift from the config. Two options
are not plain fields: ``--ransac-backend`` chooses the *type* of ``config.ransac``
(:class:`HostRansacConfig` for "opencv", :data:`JAX_RANSAC` for "jax"), and an option whose
field exists in one backend's config only (``--ransac-method``) is refused with the other.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import sys
from typing import Any

from dtvsfm_jax.errors import InputError
from dtvsfm_jax.pipeline.config import (DEPTH_SOURCES, DEPTH_STARTS, FLOW_BACKENDS, JAX_RANSAC, REFINEMENT_DEPTHS,
                                        PipelineConfig, replace_fields)
from dtvsfm_jax.pose.estimator_config import ESTIMATOR_METHODS
from dtvsfm_jax.wba.calibration import CALIBRATIONS

#: The RANSAC backends by name, and the default ``config.ransac`` of each.
RANSAC_BACKENDS = {"opencv": PipelineConfig().ransac, "jax": JAX_RANSAC}


@dataclasses.dataclass(frozen=True)
class PipelineOption:
    """One command-line option: its flag, the config field it sets per RANSAC backend, its help.

    ``paths`` maps a backend name to the field's dotted path, or a single path shared by
    both; ``value`` is what a bare flag (no argument) stores, None for an option with an
    argument; ``type`` the argument's type where the field's default (None) does not say it.
    """

    flag: str
    paths: str | dict[str, str]
    help: str
    choices: tuple[str, ...] | None = None
    value: Any = None
    type: type | None = None

    def path(self, backend: str) -> str | None:
        return self.paths if isinstance(self.paths, str) else self.paths.get(backend)

    @property
    def dest(self) -> str:
        return self.flag.lstrip("-").replace("-", "_")


PIPELINE_OPTIONS = (
    PipelineOption("--flow-backend", "flow_backend", "flow source", FLOW_BACKENDS),
    PipelineOption("--no-learned-seeds", "learned_seeds",
                   "classical flow: seeds from ASIFT matches alone, without the ALIKED + LightGlue matches",
                   value=False),
    PipelineOption("--no-calibrated-flow", "calibrated_flow",
                   "classical flow: a free fundamental matrix instead of the cameras' epipolar geometry (the "
                   "essential matrix of the intrinsics, or one unknown shared focal length)", value=False),
    PipelineOption("--depth-source", "depth_source",
                   "depth of the outputs: the bundle adjustment's or the depth network's", DEPTH_SOURCES),
    PipelineOption("--ransac-method", {"opencv": "ransac.estimator.method"},
                   "estimator of the opencv RANSAC backend; poselib needs the optional package", ESTIMATOR_METHODS),
    PipelineOption("--ransac-polish-iterations", {"opencv": "ransac.polish_iterations", "jax": "ransac.polish_iterations"},
                   "Levenberg-Marquardt iterations polishing the RANSAC pose on the MSAC cost; 0 keeps the "
                   "estimator's pose, as in the paper"),
    PipelineOption("--no-plane-hypotheses", {"opencv": "ransac.estimator.homography_hypotheses"},
                   "do not let the poses of the dominant plane's homography compete with the opencv RANSAC "
                   "backend's essential-matrix pose", value=False),
    PipelineOption("--gamma", "mask.gamma", "confidence threshold"),
    PipelineOption("--wba-iterations", "wba.solver.max_iterations", "iterations of each bundle adjustment"),
    PipelineOption("--wba-depth-start", "wba_depth_start",
                   "depths of the first bundle adjustment: both starts (lower cost wins), triangulated at the "
                   "RANSAC pose, or ones as in the paper", DEPTH_STARTS),
    PipelineOption("--refinement-iterations", "refinement.iterations", "induced-flow refinement rounds"),
    PipelineOption("--refinement-depth", "refinement.depth",
                   "depth of the refinement's induced flow: the previous WBA's, or the depth network's at the "
                   "previous pose, as in the paper", REFINEMENT_DEPTHS),
    PipelineOption("--rbf-sigma", "refinement.rbf_sigma", "RBF width in pixels"),
    PipelineOption("--forward-only", "use_backward_flow", "use only the reference-to-source flow", value=False),
    PipelineOption("--ransac-seed", "seed", "seed of the RANSAC sampling"),
    PipelineOption("--calibration", "wba.calibration",
                   "intrinsics: known, or the focal length estimated (one for both images, or one each; the principal "
                   "point at the image centre where no intrinsics are given)", CALIBRATIONS),
    PipelineOption("--focal-prior", "focal_prior",
                   "with an unknown focal length: the focal length (pixels) to start from and centre the weak prior on, "
                   "instead of the given intrinsics' or the estimate from the fundamental matrix", type=float),
)


def _field_value(config: Any, path: str) -> Any:
    return functools.reduce(getattr, path.split("."), config)


def add_pipeline_arguments(parser: argparse.ArgumentParser) -> None:
    """Add :data:`PIPELINE_OPTIONS` and ``--ransac-backend``; defaults are :class:`PipelineConfig`'s."""
    group = parser.add_argument_group("pipeline")
    group.add_argument("--ransac-backend", default="opencv", choices=list(RANSAC_BACKENDS),
                       help="RANSAC implementation: OpenCV / poselib on the host, or the JAX RANSAC of the batched "
                            "path (default: %(default)s)")
    for option in PIPELINE_OPTIONS:
        if option.value is not None:
            group.add_argument(option.flag, dest=option.dest, action="store_const", const=option.value,
                               default=None, help=option.help)
            continue
        backend = "opencv" if option.path("opencv") is not None else "jax"
        default = _field_value(PipelineConfig(ransac=RANSAC_BACKENDS[backend]), option.path(backend))
        group.add_argument(option.flag, dest=option.dest, type=option.type or type(default), default=None,
                           choices=list(option.choices) if option.choices else None,
                           help=f"{option.help} (default: {default})")


def config_from_args(args: argparse.Namespace) -> PipelineConfig:
    """The :class:`PipelineConfig` the parsed options describe; InputError for an option of the other backend."""
    backend = args.ransac_backend
    changes = {}
    for option in PIPELINE_OPTIONS:
        value = getattr(args, option.dest)
        if value is None:
            continue
        path = option.path(backend)
        if path is None:
            raise InputError(f"{option.flag} applies to the {' and '.join(option.paths)} RANSAC backend, "
                             f"not to --ransac-backend {backend}")
        changes[path] = value
    focal_prior = changes.get("focal_prior")
    if focal_prior is not None and not (math.isfinite(focal_prior) and focal_prior > 0):
        raise InputError(f"--focal-prior must be a positive focal length in pixels, got {focal_prior}")
    if focal_prior is not None and changes.get("wba.calibration", "known") == "known":
        raise InputError("--focal-prior applies only to --calibration shared_focal or two_focals")
    return replace_fields(PipelineConfig(ransac=RANSAC_BACKENDS[backend]), changes)


def print_stage(name: str) -> None:
    """Progress display: the stage being run, on standard error."""
    print(f"dtvsfm: {name} ...", file=sys.stderr, flush=True)
