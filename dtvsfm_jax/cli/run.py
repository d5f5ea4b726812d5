"""``dtvsfm run IMG0 IMG1 [--intrinsics FX FY CX CY ...]``: the pipeline on one image pair.

The intrinsics are those of the images as stored; ``--resize W H`` resizes both images
and scales the intrinsics with them (row 0 by ``W'/W``, row 1 by ``H'/H``). When the second
image's size differs from the first's, it is resized to the first's size, its intrinsics
are scaled accordingly, and a note says so. Without ``--intrinsics`` the calibration
defaults to "shared_focal": one focal length for both images is estimated (started from
the focal search over the correspondences, :mod:`dtvsfm_jax.pipeline.initial_pose`, or
from ``--focal-prior``), with the principal point at the image centre, and ``pose.json``
gives the estimated ``K_r`` and ``K_s`` (of the images as processed, after any resizing);
a warning says so where the focal search's profile does not determine the focal length
(:mod:`dtvsfm_jax.pose.focal_search`). Exit status: 0 on success, 1 when the pair yields no pose
(``pose.json`` then carries ``failed`` and ``failure_reason``), 2 on bad input.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from dtvsfm_jax.cli.pipeline_options import add_pipeline_arguments, config_from_args, print_stage
from dtvsfm_jax.data.images import read_image
from dtvsfm_jax.data.pairs_file import resize_with_intrinsics
from dtvsfm_jax.errors import InputError
from dtvsfm_jax.pipeline import TwoViewSfM
from dtvsfm_jax.pose.focal_search import MIN_CONTRAST
from dtvsfm_jax.result_writer import write_result
from dtvsfm_jax.validation import check_intrinsics

#: Images smaller than this (either side, in pixels) are refused.
MIN_IMAGE_SIDE = 32


def intrinsics_matrix(values, name: str) -> np.ndarray:
    """``K`` from ``(fx, fy, cx, cy)``, checked by :func:`dtvsfm_jax.validation.check_intrinsics`."""
    fx, fy, cx, cy = (float(v) for v in values)
    return check_intrinsics([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], name)


def run_pair(args, image_r, image_s, K_r, K_s, notes: list[str], extra_json=None) -> int:
    """Run the pipeline, write the outputs and the JSON; the exit status (``K_r``, ``K_s`` may be None)."""
    pipeline = TwoViewSfM(config_from_args(args), on_stage=print_stage)
    result = pipeline.run(image_r, image_s, K_r, K_s)
    extra = {"notes": notes, "command": "dtvsfm " + " ".join(sys.argv[1:]), **(extra_json or {})}
    out_dir = Path(args.out)
    write_result(out_dir, result, image_r, extra_json=extra)
    summary = json.loads((out_dir / "pose.json").read_text())
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(summary, indent=2, allow_nan=False))
    for note in notes:
        print(f"dtvsfm: note: {note}", file=sys.stderr)
    if result.failed:
        print(f"dtvsfm: failed: {result.failure_reason}", file=sys.stderr)
        return 1
    if result.flags.get("pose_ambiguous"):
        print(f"dtvsfm: warning: ambiguous pose: another solution, "
              f"{result.flags['pose_rival_rotation_deg']:.1f} deg of rotation away, fits the correspondences at "
              f"{result.flags['pose_rival_cost_ratio']:.3f} times this pose's MSAC cost "
              "(pose.json flags: pose_ambiguous)", file=sys.stderr)
    if result.flags.get("focal_profile_determined") is False:
        print(f"dtvsfm: warning: the images do not determine the focal length (focal search profile contrast "
              f"{result.flags['focal_profile_contrast']:.3f}, below {MIN_CONTRAST}, or no minimum in the searched "
              "range): the estimated K is a guess; give --focal-prior or --intrinsics where known "
              "(pose.json flags: focal_profile_determined)", file=sys.stderr)
    np.set_printoptions(precision=5, suppress=True)
    print(f"T_0to1 (||t|| = 1):\n{result.T_0to1}")
    if result.calibration != "known":
        print(f"estimated K_r:\n{result.K_r}\nestimated K_s:\n{result.K_s}")
    if result.rotation_std_deg is not None:
        print(f"standard deviations: rotation {result.rotation_std_deg:.3f} deg, translation direction "
              f"{result.translation_direction_std_deg:.3f} deg")
    print(f"outputs written to {out_dir}")
    return 0


def _run(args) -> int:
    image_r, image_s = read_image(args.image0), read_image(args.image1)
    notes = []
    if args.intrinsics is None:
        if args.intrinsics1:
            raise InputError("--intrinsics1 needs --intrinsics")
        if args.calibration == "known":
            raise InputError("--calibration known needs --intrinsics FX FY CX CY")
        if args.calibration is None:
            args.calibration = "shared_focal"
            notes.append("no --intrinsics: one focal length for both images is estimated (--calibration shared_focal), "
                         "the principal point at the image centre")
        K_r = K_s = None
    else:
        K_r = intrinsics_matrix(args.intrinsics, "--intrinsics")
        K_s = intrinsics_matrix(args.intrinsics1, "--intrinsics1") if args.intrinsics1 else K_r.copy()
    for path, image in ((args.image0, image_r), (args.image1, image_s)):
        if min(image.shape[:2]) < MIN_IMAGE_SIDE:
            raise InputError(f"{path}: image is {image.shape[1]}x{image.shape[0]}, smaller than {MIN_IMAGE_SIDE} px")
    if args.resize:
        if min(args.resize) < MIN_IMAGE_SIDE:
            raise InputError(f"--resize: {args.resize[0]}x{args.resize[1]} is smaller than {MIN_IMAGE_SIDE} px")
        image_r, K_r = resize_with_intrinsics(image_r, K_r, tuple(args.resize))
        image_s, K_s = resize_with_intrinsics(image_s, K_s, tuple(args.resize))
    if image_s.shape != image_r.shape:
        notes.append(f"{args.image1} ({image_s.shape[1]}x{image_s.shape[0]}) resized to "
                     f"{image_r.shape[1]}x{image_r.shape[0]}" + (", its intrinsics scaled to match" if K_s is not None
                                                                 else ""))
        image_s, K_s = resize_with_intrinsics(image_s, K_s, (image_r.shape[1], image_r.shape[0]))
    return run_pair(args, image_r, image_s, K_r, K_s, notes)


def register(subparsers) -> None:
    parser = subparsers.add_parser("run", help="relative pose and dense depth of one image pair",
                                   description=__doc__.split("\n\n")[0])
    parser.add_argument("image0", help="reference image")
    parser.add_argument("image1", help="source image")
    parser.add_argument("--intrinsics", nargs=4, type=float, metavar=("FX", "FY", "CX", "CY"),
                        help="intrinsics of image0 as stored (also of image1 unless --intrinsics1); without them the "
                             "focal length is estimated (--calibration shared_focal)")
    parser.add_argument("--intrinsics1", nargs=4, type=float, metavar=("FX", "FY", "CX", "CY"),
                        help="intrinsics of image1 as stored")
    parser.add_argument("--resize", nargs=2, type=int, metavar=("W", "H"), help="resize both images first")
    parser.add_argument("--out", default="out/run", help="output folder (default: %(default)s)")
    parser.add_argument("--json", help="also write the pose summary to this JSON file")
    add_pipeline_arguments(parser)
    parser.set_defaults(func=_run)
