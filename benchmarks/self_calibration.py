"""Self-calibration: the pipeline with the intrinsics withheld (one focal length estimated) against known K.

``python benchmarks/self_calibration.py --json PATH [--quick] [--scannet DIR] [--synthetic-pairs N]
[--only synthetic|scannet] [--seed S] [--no-photometric-change]``

Every pair runs in this process in three modes:

- ``known``: its known intrinsics (``calibration="known"``), with the flow the pipeline
  computes itself: on the classical flow its epipolar geometry is then the essential
  matrix of those intrinsics (``calibrated_flow``);
- ``shared_focal``: the intrinsics withheld (``calibration="shared_focal"``: the principal
  point at the image centre, the focal length started by the focal search of
  :mod:`dtvsfm_jax.pipeline.initial_pose`, whose candidates include Bougnoux's focal
  lengths of the RANSAC's fundamental matrix, or the size prior 1.2 max(W, H) where the
  search brackets no minimum, and refined by the bundle adjustment), with the flow the
  pipeline computes itself: on the classical flow its epipolar geometry is then that of a
  shared focal length (``calibrated_flow``, :func:`dtvsfm_jax.pipeline.initial_pose.flow_epipolar_fit`);
- ``shared_focal_free_fundamental``: withheld as well, on a flow computed once per pair
  without an epipolar fit (a free fundamental matrix; what ``--no-calibrated-flow``
  gives).

Where the flow is given rather than computed (the synthetic true flow plus noise) every
mode runs on that flow, and the two withheld modes agree. Reported per dataset and mode:
AUC@5/10/20 (percent, SuperGlue's ``pose_auc``, failures at 180 degrees), failures, the
median time after the flow (the RANSAC, with the focal search where the focal is unknown,
the WBA and the refinement; each mode runs the first pair once untimed first, so
compilation is not timed) and, where the mode computed its flow, the median flow time; for
the withheld modes the median relative error of the final focal length (over the pairs
that did not fail, ``n_focal_error``) and of its start against the true focal length (the
mean of the true ``fx`` and ``fy`` of the evaluated images), how many starts came from the
size prior, the pairs whose focal the flag ``focal_observed`` says the data did not
decide, and the number of matched pairs whose focal search's profile did not determine the
focal (``focal_profile_determined`` false) with the median final focal error of those and
of the others.

Datasets: (a) the ScanNet sample (``--scannet``, default ``../shared/data/scannet_sample``
beside the repository, skipped with a message where absent; 15 pairs at 640x480, the
classical flow; its ``flow_on_true_epipolar_lines`` part runs every mode on the free-``F``
classical flow with each target moved onto its true epipolar line plus independent noise,
:func:`on_true_epipolar_lines`, an oracle of the ground-truth pose: what the pipeline
would reach if the flow's errors across the lines were independent), and (b) synthetic pairs at 192x144
(:func:`dtvsfm_jax.data.synthetic.render_pair`, seeds from :data:`SYNTHETIC_SEED0`) with
three flows: the true flow plus Gaussian noise of :data:`INDEPENDENT_NOISE_PX` (confidence 1
where the pixel is seen by the other view), DIS started at the true flow
(:func:`dis_from_true_flow`, the same confidence: a floor for the classical flow, whose
dense flow DIS refines) and the classical flow. ``--no-photometric-change`` renders them
without the source's contrast, brightness and gain change and without image noise
(``SceneConfig.photometric_change``). ``--quick``: 3
synthetic pairs and the first 2 ScanNet pairs. ``--seed``: the pipeline's seed
(``PipelineConfig.seed``: OpenCV's generator before each RANSAC, and the random subsets of
the shared-focal fit of :mod:`dtvsfm_jax.pose.calibrated_fundamental`), so that runs with
different seeds show how far the figures move with the sample alone.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from dtvsfm_jax.data.pairs_file import read_pairs
from dtvsfm_jax.data.synthetic import SceneConfig, render_pair
from dtvsfm_jax.evaluation.pair_samples import PairSample, iter_pair_samples
from dtvsfm_jax.flow import photometric
from dtvsfm_jax.flow.base import FlowPrediction, make_flow_backend
from dtvsfm_jax.flow.prewarp_refinement import PrewarpRefinementConfig
from dtvsfm_jax.flow.sparse_matching import epipolar_lines
from dtvsfm_jax.metrics.pose import FAILED_ERROR_DEG, pose_auc, pose_error
from dtvsfm_jax.pipeline import PipelineConfig, TwoViewSfM
from dtvsfm_jax.pipeline.config import replace_fields
from dtvsfm_jax.pose.calibrated_fundamental import fundamental_from_pose

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_SCANNET = REPO_ROOT.parent / "shared" / "data" / "scannet_sample"
#: Seeds of the synthetic pairs (disjoint from the other benchmarks' and the networks' training seeds).
SYNTHETIC_SEED0 = 6_000_000
SYNTHETIC_SIZE = (192, 144)
#: Standard deviation (pixels) of the independent noise of the flows that model it: the synthetic true flow
#: plus noise and the ScanNet flow moved onto the true epipolar lines.
INDEPENDENT_NOISE_PX = 0.5
MODES = ("known", "shared_focal", "shared_focal_free_fundamental")
#: Each mode's ``wba.calibration``.
CALIBRATION = {"known": "known", "shared_focal": "shared_focal", "shared_focal_free_fundamental": "shared_focal"}


def true_flow_with_noise(pair, seed: int) -> FlowPrediction:
    """The rendered pair's true flow plus ``N(0, INDEPENDENT_NOISE_PX^2)``, confidence its visibility."""
    rng = np.random.default_rng(seed)
    noisy = lambda flow: (flow + INDEPENDENT_NOISE_PX * rng.normal(size=flow.shape)).astype(np.float32)  # noqa: E731
    return FlowPrediction(noisy(pair.flow_r2s), noisy(pair.flow_s2r), pair.valid_r.astype(np.float32),
                          pair.valid_s.astype(np.float32))


def dis_from_true_flow(gray_a: np.ndarray, gray_b: np.ndarray, flow_ab: np.ndarray) -> np.ndarray:
    """DIS started at the exact flow: ``u + Y(p + u)``, ``u`` the DIS flow from ``a`` to ``b(p + Y(p))``.

    The source is pre-warped by the true flow ``Y`` (bilinear), DIS (the classical flow's
    preset) measures what is left, and the two compose. On images that agree exactly with
    their geometry ``u`` would be zero; what it is instead is the error a DIS refinement
    makes from the best possible start, a floor for every flow that DIS refines.
    """
    grid = photometric.pixel_grid(*gray_a.shape)
    prewarped = photometric.sample(gray_b, grid + flow_ab)
    residual = cv2.DISOpticalFlow_create(PrewarpRefinementConfig().dis_preset).calc(gray_a, prewarped, None)
    return (residual + photometric.sample(flow_ab, grid + residual)).astype(np.float32)


def dis_from_true_flow_prediction(pair) -> FlowPrediction:
    """:func:`dis_from_true_flow` both ways, confidence the visibility in the other view."""
    gray_r, gray_s = photometric.to_gray_uint8(pair.image_r), photometric.to_gray_uint8(pair.image_s)
    return FlowPrediction(dis_from_true_flow(gray_r, gray_s, pair.flow_r2s),
                          dis_from_true_flow(gray_s, gray_r, pair.flow_s2r),
                          pair.valid_r.astype(np.float32), pair.valid_s.astype(np.float32))


def on_true_epipolar_lines(flow_ab: np.ndarray, F_ab: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Each target moved to the nearest point of its pixel's true epipolar line, plus ``N(0, INDEPENDENT_NOISE_PX^2)``.

    ``F_ab`` the ground truth's fundamental matrix (``x_b^T F_ab x_a = 0``). The flow keeps
    its error along the line (which costs the focal length nothing, README) and trades its
    error across the line for independent noise: an oracle of the ground-truth pose.
    """
    grid = photometric.pixel_grid(*flow_ab.shape[:2]).astype(np.float64)
    line = epipolar_lines(F_ab, grid)
    target = grid + flow_ab
    distance = (np.sum(line[..., :2] * target, axis=-1) + line[..., 2]) / np.sum(line[..., :2] ** 2, axis=-1)
    projected = target - distance[..., None] * line[..., :2]
    noise = INDEPENDENT_NOISE_PX * rng.normal(size=flow_ab.shape)
    return (projected + noise - grid).astype(np.float32)


def flow_on_true_epipolar_lines(sample: PairSample, flow: FlowPrediction, seed: int) -> FlowPrediction:
    """:func:`on_true_epipolar_lines` both ways, with the flow's confidences (no sparse matches)."""
    rng = np.random.default_rng(seed)
    F_rs = fundamental_from_pose(sample.K_r, sample.K_s, sample.T_0to1)
    return FlowPrediction(on_true_epipolar_lines(flow.flow_r2s, F_rs, rng),
                          on_true_epipolar_lines(flow.flow_s2r, F_rs.T, rng), flow.confidence_r, flow.confidence_s)


#: The modes that compute their own flow where the benchmark's flow is the classical one (module docstring).
PIPELINE_FLOW_MODES = ("known", "shared_focal")


def run_pairs(samples: list[PairSample], flows: list[FlowPrediction], pipeline_flow: bool, seed: int) -> dict:
    """The three modes on every pair (module docstring); ``pipeline_flow``: the modes of
    :data:`PIPELINE_FLOW_MODES` compute their own classical flow (else they run on ``flows`` too);
    ``seed``: ``PipelineConfig.seed``."""
    configs = {mode: replace_fields(PipelineConfig(seed=seed), {"wba.calibration": CALIBRATION[mode]})
               for mode in MODES}
    own_flow = {mode: TwoViewSfM(configs[mode]) for mode in PIPELINE_FLOW_MODES} if pipeline_flow else {}

    def run(mode, sample, flow):
        K = (sample.K_r, sample.K_s) if mode == "known" else (None, None)
        pipeline = own_flow.get(mode) or TwoViewSfM(configs[mode], flow_backend=lambda image_r, image_s: flow)
        return pipeline.run(sample.image_r, sample.image_s, *K)

    for mode in MODES:  # compilation, untimed
        run(mode, samples[0], flows[0])
    rows = []
    for sample, flow in zip(samples, flows):
        true_focal = 0.5 * (sample.K_r[0, 0] + sample.K_r[1, 1])
        row = {"name0": sample.name0, "name1": sample.name1, "true_focal": float(true_focal)}
        for mode in MODES:
            start = time.perf_counter()
            result = run(mode, sample, flow)
            flow_ms = result.timings_ms.get("flow", 0.0) if mode in own_flow else None
            entry = {"failed": result.failed, "failure_reason": result.failure_reason,
                     "post_flow_ms": 1000.0 * (time.perf_counter() - start) - (flow_ms or 0.0), "flow_ms": flow_ms}
            if result.failed:
                entry.update(rotation_error_deg=FAILED_ERROR_DEG, translation_error_deg=FAILED_ERROR_DEG,
                             pose_error_deg=FAILED_ERROR_DEG)
            else:
                errors = pose_error(result.T_0to1, sample.T_0to1)
                entry.update(rotation_error_deg=float(errors.rotation), translation_error_deg=float(errors.translation),
                             pose_error_deg=float(errors.pose), rotation_std_deg=result.rotation_std_deg,
                             translation_direction_std_deg=result.translation_direction_std_deg)
            if mode != "known" and result.K_r is not None:
                entry.update(focal=float(result.K_r[0, 0]), focal_error_rel=abs(result.K_r[0, 0] / true_focal - 1.0),
                             focal_start=result.flags.get("focal_start_r"), focal_source=result.flags.get("focal_source_r"),
                             focal_start_error_rel=abs(result.flags["focal_start_r"] / true_focal - 1.0)
                             if "focal_start_r" in result.flags else None,
                             focal_observed=result.flags.get("focal_observed"), focal_std_px=result.focal_std_px,
                             focal_profile_contrast=result.flags.get("focal_profile_contrast"),
                             focal_profile_determined=result.flags.get("focal_profile_determined"),
                             epipolar_fit=result.flags.get("epipolar_fit"), flow_focal=result.flags.get("flow_focal"))
            row[mode] = entry
        rows.append(row)
        print(f"{sample.name0}: " + ", ".join(
            f"{mode} e {row[mode]['pose_error_deg']:.2f} deg" for mode in MODES)
              + "".join(f", {mode} focal {row[mode].get('focal', float('nan')):.1f}" for mode in MODES[1:])
              + f" (true {true_focal:.1f})", file=sys.stderr)
    return summarise(rows)


def summarise(rows: list[dict]) -> dict:
    summary = {"n_pairs": len(rows)}
    for mode in MODES:
        errors = [row[mode]["pose_error_deg"] for row in rows]
        auc = 100.0 * pose_auc(errors)
        flow_ms = [row[mode]["flow_ms"] for row in rows if row[mode]["flow_ms"] is not None]
        summary[mode] = {"auc@5": float(auc[0]), "auc@10": float(auc[1]), "auc@20": float(auc[2]),
                         "n_failed": sum(row[mode]["failed"] for row in rows),
                         "median_post_flow_ms": float(np.median([row[mode]["post_flow_ms"] for row in rows])),
                         "median_flow_ms": float(np.median(flow_ms)) if flow_ms else None}
    for mode in MODES[1:]:
        withheld = [row[mode] for row in rows if "focal" in row[mode]]
        final = [entry["focal_error_rel"] for entry in withheld if not entry["failed"]]
        starts = [entry["focal_start_error_rel"] for entry in withheld if entry.get("focal_start_error_rel") is not None]
        matched = [entry for entry in withheld if not entry["failed"]]
        determined = [entry["focal_error_rel"] for entry in matched if entry["focal_profile_determined"]]
        undetermined = [entry["focal_error_rel"] for entry in matched if entry["focal_profile_determined"] is False]
        summary[mode].update(
            median_focal_error_rel=float(np.median(final)) if final else None, n_focal_error=len(final),
            n_focal_profile_undetermined=len(undetermined),
            median_focal_error_rel_profile_determined=float(np.median(determined)) if determined else None,
            median_focal_error_rel_profile_undetermined=float(np.median(undetermined)) if undetermined else None,
            median_focal_start_error_rel=float(np.median(starts)) if starts else None,
            n_focal_from_size_prior=sum(entry.get("focal_source") == "size_prior" for entry in withheld),
            n_focal_not_observed=sum(entry.get("focal_observed") == [False] for entry in withheld))
        summary[f"auc@20_known_minus_{mode}"] = summary["known"]["auc@20"] - summary[mode]["auc@20"]
    summary["per_pair"] = rows
    return summary


def scannet(folder: Path, limit: int | None, seed: int) -> dict:
    records = read_pairs(folder / "pairs_with_gt.txt")[:limit]
    samples = list(iter_pair_samples(records, folder, resize=(640, 480)))
    backend = make_flow_backend("classical")
    flows = [backend(sample.image_r, sample.image_s) for sample in samples]
    report = run_pairs(samples, flows, pipeline_flow=True, seed=seed)
    report["flow_on_true_epipolar_lines"] = run_pairs(
        samples, [flow_on_true_epipolar_lines(sample, flow, seed) for sample, flow in zip(samples, flows)],
        pipeline_flow=False, seed=seed)
    return report


def synthetic(count: int, seed: int, photometric_change: bool = True) -> dict:
    scene = SceneConfig(width=SYNTHETIC_SIZE[0], height=SYNTHETIC_SIZE[1], photometric_change=photometric_change)
    pairs = [render_pair(SYNTHETIC_SEED0 + k, scene) for k in range(count)]
    samples = [PairSample(f"synthetic_{k}_0", f"synthetic_{k}_1", pair.image_r, pair.image_s, pair.K, pair.K,
                          pair.T_0to1) for k, pair in enumerate(pairs)]
    backend = make_flow_backend("classical")
    return {"true_flow_plus_noise": run_pairs(samples, [true_flow_with_noise(pair, SYNTHETIC_SEED0 + k)
                                                        for k, pair in enumerate(pairs)], pipeline_flow=False,
                                               seed=seed),
            "dis_from_true_flow": run_pairs(samples, [dis_from_true_flow_prediction(pair) for pair in pairs],
                                            pipeline_flow=False, seed=seed),
            "classical_flow": run_pairs(samples, [backend(sample.image_r, sample.image_s) for sample in samples],
                                        pipeline_flow=True, seed=seed)}


def _headline(part: dict) -> dict:
    """The summary without the per-pair rows (of its nested summaries too)."""
    return {key: _headline(value) if isinstance(value, dict) and "per_pair" in value else value
            for key, value in part.items() if key != "per_pair"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", required=True, help="output JSON path")
    parser.add_argument("--quick", action="store_true", help="3 synthetic pairs and 2 ScanNet pairs")
    parser.add_argument("--synthetic-pairs", type=int, default=20, help="synthetic pairs without --quick")
    parser.add_argument("--scannet", type=Path, default=DEFAULT_SCANNET, help="ScanNet sample folder")
    parser.add_argument("--only", choices=("synthetic", "scannet"), help="run one of the two datasets")
    parser.add_argument("--seed", type=int, default=PipelineConfig().seed, help="the pipeline's seed")
    parser.add_argument("--no-photometric-change", action="store_true",
                        help="render the synthetic pairs without their photometric change and noise")
    args = parser.parse_args()
    report = {"command": "python " + " ".join(sys.argv)}
    if args.only != "scannet":
        report["synthetic"] = synthetic(3 if args.quick else args.synthetic_pairs, args.seed,
                                        not args.no_photometric_change)
    if args.only != "synthetic":
        if (args.scannet / "pairs_with_gt.txt").is_file():
            report["scannet"] = scannet(args.scannet, 2 if args.quick else None, args.seed)
        else:
            report["scannet"] = {"skipped": f"no ScanNet sample at {args.scannet} (pairs_with_gt.txt)"}
            print(f"dtvsfm self-calibration benchmark: {report['scannet']['skipped']}: skipped", file=sys.stderr)
    headline = {"scannet": _headline(report["scannet"])} if "scannet" in report else {}
    if "synthetic" in report:
        headline["synthetic"] = {name: _headline(part) for name, part in report["synthetic"].items()}
    print(json.dumps(headline, indent=2))
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
