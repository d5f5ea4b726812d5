"""``dtvsfm demo``: the whole pipeline on an embedded synthetic pair with exact ground truth.

The pair is rendered with a fixed seed (:func:`dtvsfm_jax.data.synthetic.render_pair`);
the command prints the rotation and translation-direction errors (degrees) and the
reference-depth errors after median scaling, and writes the same outputs as ``run``. With
``--calibration shared_focal`` or ``two_focals`` the pair's intrinsics are withheld and the
relative error of the estimated focal length(s) is printed too.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from dtvsfm_jax.cli.pipeline_options import add_pipeline_arguments
from dtvsfm_jax.cli.run import MIN_IMAGE_SIDE, run_pair
from dtvsfm_jax.data.synthetic import SceneConfig, render_pair
from dtvsfm_jax.errors import InputError
from dtvsfm_jax.metrics.depth import median_scaled_depth_errors
from dtvsfm_jax.metrics.pose import pose_error

#: The embedded default: seed and size of the demo pair.
DEMO_SEED = 7
DEMO_SIZE = (192, 144)


def _demo(args) -> int:
    width, height = args.size
    if min(width, height) < MIN_IMAGE_SIDE:
        raise InputError(f"--size: {width}x{height} is smaller than {MIN_IMAGE_SIDE} px")
    pair = render_pair(args.seed, SceneConfig(width=width, height=height))
    withheld = args.calibration not in (None, "known")
    K = None if withheld else pair.K
    status = run_pair(args, pair.image_r, pair.image_s, K, K, notes=[],
                      extra_json={"demo": {"seed": args.seed, "size": [width, height]}})
    if status != 0:
        return status
    summary_path = Path(args.out) / "pose.json"
    summary = json.loads(summary_path.read_text())
    errors = pose_error(np.asarray(summary["T_0to1"]), pair.T_0to1, sign_ambiguous=False)
    depth = median_scaled_depth_errors(np.load(Path(args.out) / "depth_r.npy"), pair.depth_r)
    evaluation = {"rotation_error_deg": float(errors.rotation), "translation_error_deg": float(errors.translation),
                  "depth_abs_rel_median_scaled": float(depth.l1_rel), "depth_l1_inv_median_scaled": float(depth.l1_inv)}
    if withheld:
        evaluation["focal_error_rel"] = [abs(summary[key] / pair.K[0, 0] - 1.0) for key in ("focal_r", "focal_s")]
    summary["evaluation"] = evaluation
    summary_path.write_text(json.dumps(summary, indent=2, allow_nan=False))
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2, allow_nan=False))
    print(f"rotation error:              {evaluation['rotation_error_deg']:.3f} deg")
    print(f"translation direction error: {evaluation['translation_error_deg']:.3f} deg")
    print(f"depth abs. rel. error (median-scaled, reference view): {evaluation['depth_abs_rel_median_scaled']:.4f}")
    if withheld:
        print("focal length relative error:  " + ", ".join(f"{e:.4f}" for e in evaluation["focal_error_rel"]))
    print("time per stage (ms): " + ", ".join(f"{k} {v:.0f}" for k, v in summary["timings_ms"].items()),
          file=sys.stderr)
    return 0


def register(subparsers) -> None:
    parser = subparsers.add_parser("demo", help="the pipeline on an embedded synthetic pair, scored against ground truth",
                                   description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="out/demo", help="output folder (default: %(default)s)")
    parser.add_argument("--json", help="also write the summary (with the errors) to this JSON file")
    parser.add_argument("--seed", type=int, default=DEMO_SEED, help="scene seed (default: %(default)s)")
    parser.add_argument("--size", nargs=2, type=int, default=list(DEMO_SIZE), metavar=("W", "H"),
                        help="image size (default: %(default)s)")
    add_pipeline_arguments(parser)
    parser.set_defaults(func=_demo)
