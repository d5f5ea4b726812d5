"""``dtvsfm eval pairs | demon | kitti | tum``: the pipeline scored on benchmark data.

* ``dtvsfm eval pairs --pairs FILE --images DIR [--gt-depth DIR] [--resize W H] [--json PATH]
  [--plot PATH] [--limit N]``: every pair of a SuperGlue pairs file (ScanNet-1500, YFCC100M
  layout; names relative to ``--images``), pose AUC / mAP at 5, 10, 20 degrees (failed pairs
  at 180 degrees), median-scaled reference-depth errors with ``--gt-depth`` (the depth of
  image ``NAME`` is ``DIR/NAME`` with a ``.png`` suffix, 16-bit millimetres), and the
  cumulative pose-error curve with ``--plot`` (:mod:`dtvsfm_jax.evaluation.pairs`).
* ``dtvsfm eval demon --root DIR``: the DeMoN test sets (every ``*.h5`` in ``DIR``, or one
  file), DeMoN's depth and motion errors per file (:mod:`dtvsfm_jax.evaluation.demon`).
* ``dtvsfm eval kitti --root DIR --seq 09`` and ``dtvsfm eval tum --root DIR --intrinsics FX
  FY CX CY``: consecutive frames chained into a trajectory, the scale between pairs from
  their depth maps (:mod:`dtvsfm_jax.evaluation.sequences`), written in the dataset's
  layout to ``--out`` (KITTI: ``OUT/XX.txt``; TUM: ``OUT/<sequence folder>.txt``), with the
  ATE after Sim(3) alignment when the ground truth is on disk. TUM's folders hold no
  intrinsics, so ``--intrinsics`` is required there.

Every sub-command prints a table, takes the pipeline's options, and writes ``--json`` with
its results, the command line and the configuration. With ``--calibration shared_focal``
or ``two_focals``, ``eval pairs`` and ``eval demon`` withhold the dataset's intrinsics from
the pipeline (the focal lengths are estimated, the principal point at the image centre)
and each pair's row gives the estimated ``focal_r``, ``focal_s``; the sequences keep
their intrinsics as the start. Bad input (a missing file, a malformed line) is one error
line and exit status 2.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from dtvsfm_jax.cli.pipeline_options import add_pipeline_arguments, config_from_args
from dtvsfm_jax.cli.run import MIN_IMAGE_SIDE, intrinsics_matrix
from dtvsfm_jax.data.demon import demon_sample_names, iter_demon_samples
from dtvsfm_jax.data.kitti import read_kitti_sequence, write_kitti_poses
from dtvsfm_jax.data.pairs_file import read_pairs
from dtvsfm_jax.data.tum import DEFAULT_MAX_DIFFERENCE, read_tum_sequence, write_tum_trajectory
from dtvsfm_jax.errors import InputError
from dtvsfm_jax.evaluation.demon import DemonEvaluation, evaluate_demon
from dtvsfm_jax.evaluation.pair_samples import depth_file, iter_pair_samples
from dtvsfm_jax.evaluation.pairs import PairsEvaluation, evaluate_pairs
from dtvsfm_jax.evaluation.plots import plot_cumulative_pose_error
from dtvsfm_jax.evaluation.sequences import SequenceEvaluation, evaluate_sequence
from dtvsfm_jax.pipeline import TwoViewSfM

#: Method name in tables and plots.
METHOD_NAME = "dtvsfm"


def _directory(path, option: str) -> Path:
    path = Path(path)
    if not path.is_dir():
        raise InputError(f"{option} {path}: not a directory")
    return path


def _checked_resize(size) -> tuple[int, int] | None:
    if size is None:
        return None
    if min(size) < MIN_IMAGE_SIDE:
        raise InputError(f"--resize: {size[0]}x{size[1]} is smaller than {MIN_IMAGE_SIDE} px")
    return int(size[0]), int(size[1])


def _checked_limit(limit) -> int | None:
    if limit is not None and limit < 1:
        raise InputError(f"--limit must be at least 1, got {limit}")
    return limit


def _write_json(path, payload: dict, args) -> None:
    payload = {**payload, "command": "dtvsfm " + " ".join(sys.argv[1:]),
               "config": dataclasses.asdict(config_from_args(args))}
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(payload, indent=2, allow_nan=False))
    except OSError as error:
        raise InputError(f"cannot write {path}: {error.strerror}") from None
    print(f"results written to {path}")


def _time_line(times_ms: np.ndarray) -> str:
    return f"time per pair: mean {np.mean(times_ms):.0f} ms, median {np.median(times_ms):.0f} ms (first includes jit)"


def _value(x, digits: int) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def format_pairs_table(evaluation: PairsEvaluation, name: str = METHOD_NAME) -> str:
    """The AUC / mAP table (percent), failures, times and the depth errors, as printed."""
    taus = evaluation.thresholds
    header = ["method"] + [f"AUC@{t:g}" for t in taus] + [f"mAP@{t:g}" for t in taus] + ["failed"]
    row = [name] + [f"{v:.1f}" for v in evaluation.auc] + [f"{v:.1f}" for v in evaluation.map]
    row.append(f"{evaluation.n_failed}/{evaluation.n_pairs}")
    widths = [max(len(h), len(r)) for h, r in zip(header, row)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(header, widths)), "  ".join(r.rjust(w) for r, w in zip(row, widths)),
             _time_line(evaluation.times_ms)]
    if evaluation.n_ambiguous:
        lines.append(f"ambiguous poses (another solution fits nearly as well; counted as successes above): "
                     f"{evaluation.n_ambiguous}/{evaluation.n_pairs}")
    if evaluation.depth is not None:
        d = evaluation.depth
        lines.append(f"depth (reference view, median-scaled, {d.n_pairs} pairs, {d.n_skipped} without depth): "
                     f"L1-inv {_value(d.l1_inv, 4)}  sc-inv {_value(d.sc_inv, 4)}  L1-rel {_value(d.l1_rel, 4)}")
    return "\n".join(lines)


def _check_pair_files(records, images: Path, depth_dir: Path | None) -> None:
    """Refuse a missing image or depth file before any pair is run."""
    for record in records:
        for name in (record.name0, record.name1):
            if not (images / name).is_file():
                raise InputError(f"image not found: {images / name} (pair {record.name0} {record.name1})")
        if depth_dir is not None and not depth_file(depth_dir, record.name0).is_file():
            raise InputError(f"depth map not found: {depth_file(depth_dir, record.name0)} (pair {record.name0} "
                             f"{record.name1})")


def _estimator(args):
    """The pipeline's ``run``; under an unknown-focal calibration one that withholds the intrinsics."""
    pipeline = TwoViewSfM(config_from_args(args))
    if pipeline.config.wba.calibration == "known":
        return pipeline.run

    def without_intrinsics(image_r, image_s, K_r, K_s):
        return pipeline.run(image_r, image_s)

    return without_intrinsics


def _eval_pairs(args) -> int:
    records = read_pairs(args.pairs)
    if not records:
        raise InputError(f"{args.pairs}: no pairs")
    images = _directory(args.images, "--images")
    depth_dir = _directory(args.gt_depth, "--gt-depth") if args.gt_depth else None
    resize = _checked_resize(args.resize)
    limit = _checked_limit(args.limit)
    if args.plot is not None and Path(args.plot).suffix.lower() != ".png":
        raise InputError(f"--plot must name a .png file, got {args.plot}")
    records = records[:limit] if limit else records
    _check_pair_files(records, images, depth_dir)
    evaluation = evaluate_pairs(iter_pair_samples(records, images, depth_dir, resize), _estimator(args),
                                total=len(records), description="eval pairs")
    print(format_pairs_table(evaluation))
    if args.json:
        _write_json(args.json, evaluation.to_json(), args)
    if args.plot:
        plot_cumulative_pose_error({METHOD_NAME: evaluation.pose_errors}, args.plot, title=Path(args.pairs).name)
        print(f"pose-error curve written to {args.plot}")
    return 0


def format_demon_table(evaluations: dict[str, DemonEvaluation]) -> str:
    """One row per DeMoN test file: depth errors, motion errors (degrees), failures."""
    header = f"{'dataset':>12}  {'L1-inv':>7}  {'sc-inv':>7}  {'L1-rel':>7}  {'rot':>6}  {'tran':>6}  failed"
    lines = [header]
    for name, evaluation in evaluations.items():
        d = evaluation.depth
        l1_inv, sc_inv, l1_rel = (None, None, None) if d is None else (d.l1_inv, d.sc_inv, d.l1_rel)
        lines.append(f"{name:>12}  {_value(l1_inv, 4):>7}  {_value(sc_inv, 4):>7}  {_value(l1_rel, 4):>7}  "
                     f"{evaluation.rotation_error:6.2f}  {evaluation.translation_error:6.2f}  "
                     f"{evaluation.n_failed}/{len(evaluation.samples)}")
    return "\n".join(lines)


def demon_files(root) -> list[Path]:
    """The DeMoN test files under ``root``: every ``*.h5`` in a folder, or the one file given."""
    root = Path(root)
    if root.is_file():
        return [root]
    files = sorted(_directory(root, "--root").glob("*.h5"))
    if not files:
        raise InputError(f"--root {root}: no .h5 files (expected DeMoN test sets such as sun3d_test.h5)")
    return files


def _eval_demon(args) -> int:
    limit = _checked_limit(args.limit)
    estimator = _estimator(args)
    evaluations = {}
    for path in demon_files(args.root):
        total = len(demon_sample_names(path))
        samples = iter_demon_samples(path)
        if limit:
            samples = (sample for _, sample in zip(range(limit), samples))
            total = min(total, limit)
        name = path.stem.removesuffix("_test")
        evaluations[name] = evaluate_demon(samples, estimator, total=total, description=f"eval {name}")
    print(format_demon_table(evaluations))
    if args.json:
        _write_json(args.json, {name: e.to_json() for name, e in evaluations.items()}, args)
    return 0


def _report_sequence(args, name: str, evaluation: SequenceEvaluation, trajectory_path: Path) -> int:
    ate = evaluation.ate
    ate_text = "no ground truth" if ate is None else f"{ate.rmse:.4f} (Sim(3)-aligned, {ate.n_used} poses)"
    print(f"{'sequence':>10}  {'frames':>6}  {'failed':>6}  {'no scale':>8}  ATE RMSE")
    print(f"{name:>10}  {len(evaluation.trajectory.camera_to_world):>6}  {evaluation.n_failed:>6}  "
          f"{int(np.count_nonzero(~evaluation.trajectory.scale_recovered)):>8}  {ate_text}")
    print(_time_line(evaluation.times_ms))
    print(f"trajectory written to {trajectory_path}")
    if args.json:
        _write_json(args.json, {"sequence": name, "trajectory": str(trajectory_path), **evaluation.to_json()}, args)
    return 0


def _limited(items, limit):
    return items[:limit] if limit else items


def _eval_kitti(args) -> int:
    limit = _checked_limit(args.limit)
    sequence = read_kitti_sequence(args.root, args.seq, camera=args.camera)
    paths = _limited(sequence.image_paths, limit)
    gt = None if sequence.poses is None else _limited(sequence.poses, limit)
    evaluation = evaluate_sequence(paths, sequence.K, TwoViewSfM(config_from_args(args)).run, gt,
                                   resize=_checked_resize(args.resize), description=f"eval kitti {sequence.sequence}")
    trajectory_path = Path(args.out) / f"{sequence.sequence}.txt"
    trajectory_path.parent.mkdir(parents=True, exist_ok=True)
    write_kitti_poses(trajectory_path, evaluation.trajectory.camera_to_world)
    return _report_sequence(args, sequence.sequence, evaluation, trajectory_path)


def _eval_tum(args) -> int:
    if args.intrinsics is None:
        raise InputError("eval tum: --intrinsics FX FY CX CY is required (TUM RGB-D folders hold no intrinsics; "
                         "freiburg1 is 517.3 516.5 318.6 255.3, freiburg2 520.9 521.0 325.1 249.7, "
                         "freiburg3 535.4 539.2 320.1 247.6)")
    K = intrinsics_matrix(args.intrinsics, "--intrinsics")
    limit = _checked_limit(args.limit)
    sequence = read_tum_sequence(args.root, max_difference=args.max_difference)
    paths = _limited(sequence.image_paths, limit)
    gt = None if sequence.poses is None else _limited(sequence.poses, limit)
    name = Path(args.root).resolve().name
    evaluation = evaluate_sequence(paths, K, TwoViewSfM(config_from_args(args)).run, gt,
                                   resize=_checked_resize(args.resize), description=f"eval tum {name}")
    trajectory_path = Path(args.out) / f"{name}.txt"
    trajectory_path.parent.mkdir(parents=True, exist_ok=True)
    write_tum_trajectory(trajectory_path, _limited(sequence.timestamps, limit), evaluation.trajectory.camera_to_world)
    return _report_sequence(args, name, evaluation, trajectory_path)


def _common(parser, sequence: bool) -> None:
    parser.add_argument("--json", help="write the results (with the command and configuration) to this JSON file")
    parser.add_argument("--limit", type=int, metavar="N",
                        help="only the first N frames" if sequence else "only the first N pairs")
    add_pipeline_arguments(parser)


def register(subparsers) -> None:
    parser = subparsers.add_parser("eval", help="score the pipeline on benchmark data (pairs files, DeMoN, KITTI, TUM)",
                                   description="Score the pipeline on benchmark data in its published layout.")
    benchmarks = parser.add_subparsers(dest="benchmark", metavar="BENCHMARK", required=True)

    pairs = benchmarks.add_parser("pairs", help="a SuperGlue pairs file: pose AUC / mAP, depth errors")
    pairs.add_argument("--pairs", required=True, help="pairs file (name0 name1 rot0 rot1 K0 K1 T_0to1 a line)")
    pairs.add_argument("--images", required=True, help="folder the image names are relative to")
    pairs.add_argument("--gt-depth", metavar="DIR", help="ground-truth depth folder (16-bit PNG, mm, NAME.png)")
    pairs.add_argument("--resize", nargs=2, type=int, metavar=("W", "H"), help="resize every image (K scaled)")
    pairs.add_argument("--plot", metavar="PNG", help="write the cumulative pose-error curve")
    _common(pairs, sequence=False)
    pairs.set_defaults(func=_eval_pairs)

    demon = benchmarks.add_parser("demon", help="DeMoN test sets: depth and motion errors")
    demon.add_argument("--root", required=True, help="folder of DeMoN test .h5 files, or one such file")
    _common(demon, sequence=False)
    demon.set_defaults(func=_eval_demon)

    kitti = benchmarks.add_parser("kitti", help="a KITTI odometry sequence: chained trajectory and ATE")
    kitti.add_argument("--root", required=True, help="KITTI odometry root (sequences/, poses/)")
    kitti.add_argument("--seq", required=True, help="sequence number, e.g. 09")
    kitti.add_argument("--camera", type=int, default=2, help="camera folder image_N (default: %(default)s)")
    kitti.add_argument("--resize", nargs=2, type=int, metavar=("W", "H"), help="resize every frame (K scaled)")
    kitti.add_argument("--out", default="out/eval/kitti", help="trajectory folder (default: %(default)s)")
    _common(kitti, sequence=True)
    kitti.set_defaults(func=_eval_kitti)

    tum = benchmarks.add_parser("tum", help="a TUM RGB-D sequence: chained trajectory and ATE")
    tum.add_argument("--root", required=True, help="sequence folder (rgb.txt, groundtruth.txt)")
    tum.add_argument("--intrinsics", nargs=4, type=float, metavar=("FX", "FY", "CX", "CY"),
                     help="intrinsics of the colour camera (required: TUM folders hold none)")
    tum.add_argument("--max-difference", type=float, default=DEFAULT_MAX_DIFFERENCE,
                     help="largest frame / ground-truth timestamp difference, s (default: %(default)s)")
    tum.add_argument("--resize", nargs=2, type=int, metavar=("W", "H"), help="resize every frame (K scaled)")
    tum.add_argument("--out", default="out/eval/tum", help="trajectory folder (default: %(default)s)")
    _common(tum, sequence=True)
    tum.set_defaults(func=_eval_tum)
