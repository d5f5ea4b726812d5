"""The paper's pose ablation (its Table V): which flow, which mask, how many refinements.

``python benchmarks/pose_ablation.py --json PATH [--quick] [--only synthetic|scannet] [--scannet DIR]
[--synthetic-pairs N]``

On (a) held-out synthetic pairs and (b) the ScanNet sample at 640x480 (when its folder
exists), the flow of every pair is computed once (classical backend by default) and the
post-flow stages are run in every configuration of the table (the classical flow with the
epipolar fit of the pair's known intrinsics, as the pipeline computes it:
:func:`dtvsfm_jax.pipeline.initial_pose.flow_epipolar_fit`; one flow for every row):

* RANSAC on the forward flow with the confidence mask (the initial pose alone);
* WBA on the forward flow with the mask RANSAC / confidence / confidence + RANSAC;
* the same four with forward and backward flow;
* refinement iterations 0 to 4 for the best WBA row (the poses after each round of one run),
  and as their peer the best row without refinement but with the solver budget of all five
  bundle adjustments (``5 x wba_iterations`` iterations in one WBA): a gain of the
  refinement rows over it is the refinement's, not that of a longer solve; and the best
  row with one start of the depths (the paper's ones, or the triangulation) instead of the
  default's two;
* refinement iterations 0 to 4 for the best row in two variants: with the depth network's
  depth as the rounds' induced-flow depth (``refinement_depth="network"``, the paper's),
  and from the paper's start (OpenCV's RANSAC pose unpolished, depths at ones): how much
  the refinement gains depends on how far its start is from where the rounds converge;
* the best row, without and with refinement, under the RANSAC seeds ``RANSAC_SEEDS``
  (``ransac_seed_spread``: mean, min and max over them of the AUCs and mean errors, and
  each seed's change of the mean errors through refinement): the RANSAC sample is
  random, and on the 15 ScanNet pairs the seed alone moves AUC@5 by several points, so a
  difference between rows smaller than this spread is not evidence;
* the best row with the pure-JAX RANSAC (:mod:`dtvsfm_jax.pose.ransac`, the batched path's,
  with 128 plane-and-parallax hypotheses) instead of OpenCV's, without the dominant
  plane's pose hypotheses beside OpenCV's (:mod:`dtvsfm_jax.pose.homography_hypotheses`),
  and with poselib's LO-RANSAC where poselib is installed;
* on synthetic pairs, the ceiling of the refinement's re-weighting: the best row with each
  confidence multiplied by ``exp(-|Y - Y_true|^2 / (2 sigma^2))`` (``rbf_sigma``, and 0
  where the true flow leaves the other view), the weights a perfect induced flow would give
  (the RANSAC sample and the mask see them too: a generous ceiling);

and, in the same run, baselines that need no flow: SIFT (4096, ratio 0.8) and XFeat (4096
keypoints, mutual nearest neighbours; :mod:`dtvsfm_jax.evaluation.xfeat_baseline`, where its
weights are installed), each with OpenCV's essential-matrix RANSAC, with USAC_MAGSAC and
with poselib where it is installed.
Every row reports AUC@5/10/20 (percent, SuperGlue's ``pose_auc``), the mean and median
rotation and translation-direction errors (degrees) and the failures (counted at 180
degrees); the mean is dominated by the few pairs that fail, the median is not. The
WBA rows run without refinement. JSON: ``{"datasets": {NAME: {"rows": [...]}}, ...}``.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import sys
import time
from pathlib import Path

import numpy as np

from dtvsfm_jax.data.pairs_file import read_pairs
from dtvsfm_jax.data.synthetic import SceneConfig, SyntheticPair, render_pair
from dtvsfm_jax.pose.estimator_config import EssentialEstimatorConfig
from dtvsfm_jax.errors import InputError
from dtvsfm_jax.evaluation.pair_samples import PairSample, iter_pair_samples
from dtvsfm_jax.evaluation.sift_baseline import SiftBaselineConfig, SiftEssentialBaseline
from dtvsfm_jax.evaluation.xfeat_baseline import XFeatBaselineConfig, XFeatEssentialBaseline
from dtvsfm_jax.flow.base import FlowPrediction, make_flow_backend
from dtvsfm_jax.flow.classical import ClassicalFlow
from dtvsfm_jax.metrics.pose import FAILED_ERROR_DEG, pose_auc, pose_error
from dtvsfm_jax.pipeline import PipelineConfig, TwoViewSfM
from dtvsfm_jax.pipeline.config import JAX_RANSAC, replace_fields
from dtvsfm_jax.pipeline.initial_pose import flow_epipolar_fit

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_SCANNET = REPO_ROOT.parent / "shared" / "data" / "scannet_sample"
#: Seeds of the held-out synthetic pairs (disjoint from the training seeds of the networks).
SYNTHETIC_SEED0 = 3_000_000
#: Refinement rounds of the refinement rows (the paper's 4).
REFINEMENT_ROUNDS = 4
RANSAC_SEEDS = (0, 1, 2, 3, 4, 5)
MASKS = {"RANSAC": "ransac", "confidence": "confidence", "confidence + RANSAC": "confidence_and_ransac"}


class PrecomputedFlow:
    """A flow backend that returns a flow computed earlier (so every row sees the same flow)."""

    def __init__(self, prediction):
        self.prediction = prediction

    def __call__(self, image_r, image_s):
        return self.prediction


def synthetic_samples(count: int, size: tuple[int, int]) -> tuple[list[PairSample], list[SyntheticPair]]:
    """The held-out pairs as the estimator sees them, and as rendered (with their true flow)."""
    pairs = [render_pair(SYNTHETIC_SEED0 + k, SceneConfig(width=size[0], height=size[1])) for k in range(count)]
    samples = [PairSample(f"synthetic_{k}_0", f"synthetic_{k}_1", pair.image_r, pair.image_s, pair.K, pair.K,
                          pair.T_0to1) for k, pair in enumerate(pairs)]
    return samples, pairs


def oracle_reweighted(flow: FlowPrediction, truth: SyntheticPair, sigma: float) -> FlowPrediction:
    """``flow`` with each confidence times the RBF of its true error (module docstring)."""
    def weight(estimate, true_flow, valid):
        error_sq = np.sum(np.square(estimate - true_flow), axis=-1)
        return valid * np.exp(-error_sq / (2.0 * sigma ** 2))

    return dataclasses.replace(
        flow, confidence_r=flow.confidence_r * weight(flow.flow_r2s, truth.flow_r2s, truth.valid_r),
        confidence_s=flow.confidence_s * weight(flow.flow_s2r, truth.flow_s2r, truth.valid_s))


def scannet_samples(folder: Path, limit: int | None) -> list[PairSample]:
    records = read_pairs(folder / "pairs_with_gt.txt")[:limit]
    return list(iter_pair_samples(records, folder, resize=(640, 480)))


def summarise(name: str, errors: list[tuple[float, float]], failed: int) -> dict:
    rotation = np.array([e[0] for e in errors])
    translation = np.array([e[1] for e in errors])
    auc = 100.0 * pose_auc(np.maximum(rotation, translation))
    return {"method": name, "auc@5": float(auc[0]), "auc@10": float(auc[1]), "auc@20": float(auc[2]),
            "mean_rotation_error_deg": float(rotation.mean()), "mean_translation_error_deg": float(translation.mean()),
            "median_rotation_error_deg": float(np.median(rotation)),
            "median_translation_error_deg": float(np.median(translation)), "n_pairs": len(errors), "n_failed": failed}


def _errors(T, T_gt) -> tuple[float, float]:
    error = pose_error(T, T_gt)
    return float(error.rotation), float(error.translation)


def run_dataset(samples: list[PairSample], backend_name: str, base: PipelineConfig,
                truths: list[SyntheticPair] | None = None) -> dict:
    """Every row on ``samples``; with ``truths`` (the rendered pairs), the oracle row too."""
    backend = make_flow_backend(backend_name)
    flows, flow_ms = [], []
    for sample in samples:
        fit = ({"epipolar_fit": flow_epipolar_fit(sample.K_r, sample.K_s, base)} if isinstance(backend, ClassicalFlow)
               else {})
        start = time.perf_counter()
        flows.append(backend(sample.image_r, sample.image_s, **fit))
        flow_ms.append(1000 * (time.perf_counter() - start))
    failure = (FAILED_ERROR_DEG, FAILED_ERROR_DEG)
    rows = []

    def run_rows(config: PipelineConfig, flows=flows):
        """Per pair: (errors of the RANSAC pose, errors of each round's pose) or None when failed."""
        out = []
        for sample, flow in zip(samples, flows):
            result = TwoViewSfM(config, flow_backend=PrecomputedFlow(flow)).run(
                sample.image_r, sample.image_s, sample.K_r, sample.K_s)
            if result.failed:
                out.append(None)
            else:
                out.append((_errors(result.T_ransac, sample.T_0to1),
                            [_errors(record.T_0to1, sample.T_0to1) for record in result.history]))
        return out

    def add_row(name, per_pair, pick):
        errors = [failure if p is None else pick(p) for p in per_pair]
        rows.append(summarise(name, errors, sum(p is None for p in per_pair)))
        print(f"  {name:<52s} AUC@5/10/20 {rows[-1]['auc@5']:5.1f} {rows[-1]['auc@10']:5.1f} {rows[-1]['auc@20']:5.1f}"
              f"  mean e_R {rows[-1]['mean_rotation_error_deg']:.3f}  e_t {rows[-1]['mean_translation_error_deg']:.3f}"
              f"  median e_R {rows[-1]['median_rotation_error_deg']:.3f}  e_t {rows[-1]['median_translation_error_deg']:.3f}",
              flush=True)

    best = None
    for directions, backward in (("forward flow", False), ("forward-backward flow", True)):
        results = {}
        for label, mode in MASKS.items():
            config = replace_fields(base, {"use_backward_flow": backward, "mask.mode": mode,
                                           "refinement.iterations": 0})
            results[label] = run_rows(config)
        add_row(f"RANSAC, {directions}, confidence mask", results["confidence"], lambda p: p[0])
        for label in MASKS:
            add_row(f"WBA, {directions}, mask {label}", results[label], lambda p: p[1][0])
            if best is None or rows[-1]["auc@20"] > best[0]:
                best = (rows[-1]["auc@20"], backward, MASKS[label], rows[-1]["method"])
    _, backward, mode, best_name = best
    refined_config = replace_fields(base, {"use_backward_flow": backward, "mask.mode": mode,
                                           "refinement.iterations": REFINEMENT_ROUNDS})
    unrefined = replace_fields(refined_config, {"refinement.iterations": 0})
    refined = run_rows(refined_config)
    for k in range(REFINEMENT_ROUNDS + 1):
        add_row(f"{best_name}, {k} refinement iterations", refined, lambda p, k=k: p[1][k])
    for variant, overrides in (("network depth", {"refinement.depth": "network"}),
                               ("the paper's start", {"ransac.polish_iterations": 0, "wba_depth_start": "ones"})):
        per_pair = run_rows(replace_fields(refined_config, overrides))
        for k in range(REFINEMENT_ROUNDS + 1):
            add_row(f"{best_name}, {variant}, {k} refinement iterations", per_pair, lambda p, k=k: p[1][k])
    # The same solver budget without refinement: is a gain the refinement's, or more iterations'?
    budget = (REFINEMENT_ROUNDS + 1) * base.wba.solver.max_iterations
    longer = run_rows(replace_fields(unrefined, {"wba.solver.max_iterations": budget}))
    add_row(f"{best_name}, 0 refinement iterations, {budget} WBA iterations", longer, lambda p: p[1][0])
    # One start of the depths instead of the default's two (the paper's ones, and the triangulation).
    for start in ("ones", "triangulated"):
        single = run_rows(replace_fields(unrefined, {"wba_depth_start": start}))
        add_row(f"{best_name}, 0 refinement iterations, depths started {start}", single, lambda p: p[1][0])
    seed_rows, change = [], {"rotation": [], "translation": []}
    for seed in RANSAC_SEEDS:
        per_pair = refined if seed == base.seed else run_rows(replace_fields(refined_config, {"seed": seed}))
        add_row(f"{best_name}, 0 refinement iterations, RANSAC seed {seed}", per_pair, lambda p: p[1][0])
        seed_rows.append(rows[-1])
        add_row(f"{best_name}, {REFINEMENT_ROUNDS} refinement iterations, RANSAC seed {seed}", per_pair,
                lambda p: p[1][-1])
        for axis in change:
            key = f"mean_{axis}_error_deg"
            change[axis].append(100.0 * (rows[-1][key] / seed_rows[-1][key] - 1.0))
    spread = {key: {"mean": float(np.mean([r[key] for r in seed_rows])), "min": min(r[key] for r in seed_rows),
                    "max": max(r[key] for r in seed_rows)}
              for key in ("auc@5", "auc@10", "auc@20", "mean_rotation_error_deg", "mean_translation_error_deg")}
    spread["refinement_change_pct"] = change
    print("  RANSAC seed spread of the best row: " + ", ".join(
        f"{key} {v['mean']:.3f} ({v['min']:.3f} to {v['max']:.3f})" for key, v in spread.items() if "mean" in v),
          flush=True)
    print(f"  change of the mean errors after {REFINEMENT_ROUNDS} refinement iterations, per seed: rotation "
          + " ".join(f"{c:+.1f}%" for c in change["rotation"]) + ", translation "
          + " ".join(f"{c:+.1f}%" for c in change["translation"]), flush=True)
    add_row(f"{best_name}, 0 refinement iterations, JAX RANSAC backend",
            run_rows(replace_fields(unrefined, {"ransac": dataclasses.replace(JAX_RANSAC, num_plane_hypotheses=128)})),
            lambda p: p[1][0])
    add_row(f"{best_name}, 0 refinement iterations, without the plane hypotheses",
            run_rows(replace_fields(unrefined, {"ransac.estimator.homography_hypotheses": False})), lambda p: p[1][0])
    if importlib.util.find_spec("poselib") is not None:
        add_row(f"{best_name}, 0 refinement iterations, poselib estimator",
                run_rows(replace_fields(unrefined, {"ransac.estimator.method": "poselib"})), lambda p: p[1][0])
    if truths is not None:
        oracle_flows = [oracle_reweighted(flow, truth, base.refinement.rbf_sigma)
                        for flow, truth in zip(flows, truths)]
        add_row(f"{best_name}, 0 refinement iterations, oracle re-weighting", run_rows(unrefined, oracle_flows),
                lambda p: p[1][0])

    baselines = [(f"{features} + {estimator}", features, method)
                 for features in ("SIFT", "XFeat")
                 for estimator, method in (("OpenCV RANSAC", "ransac"), ("OpenCV USAC_MAGSAC", "usac_magsac"),
                                           ("poselib", "poselib"))]
    for label, features, method in baselines:
        if method == "poselib" and importlib.util.find_spec("poselib") is None:
            rows.append({"method": label, "unavailable": "poselib is not installed"})
            print(f"  {label}: unavailable (poselib is not installed)")
            continue
        essential = EssentialEstimatorConfig(method=method)
        try:
            baseline = (SiftEssentialBaseline(SiftBaselineConfig(essential=essential)) if features == "SIFT"
                        else XFeatEssentialBaseline(XFeatBaselineConfig(essential=essential)))
        except InputError as error:  # the XFeat weights are not installed
            rows.append({"method": label, "unavailable": str(error)})
            print(f"  {label}: unavailable ({error})")
            continue
        estimates = [baseline(s.image_r, s.image_s, s.K_r, s.K_s) for s in samples]
        add_row(label, [None if e.failed else _errors(e.T_0to1, s.T_0to1) for e, s in zip(estimates, samples)],
                lambda errors: errors)
    return {"rows": rows, "flow_backend": backend_name, "median_flow_ms": float(np.median(flow_ms)),
            "best_wba_row": best_name, "ransac_seed_spread": {"seeds": list(RANSAC_SEEDS), **spread}}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", required=True, help="output JSON path")
    parser.add_argument("--quick", action="store_true", help="few pairs, for a run under a few minutes")
    parser.add_argument("--synthetic-pairs", type=int, default=50)
    parser.add_argument("--synthetic-size", nargs=2, type=int, default=[192, 144], metavar=("W", "H"))
    parser.add_argument("--scannet", type=Path, default=DEFAULT_SCANNET, help="ScanNet sample folder")
    parser.add_argument("--flow-backend", default="classical")
    parser.add_argument("--only", choices=("synthetic", "scannet"), help="run one of the two datasets")
    args = parser.parse_args(argv)
    count = 6 if args.quick else args.synthetic_pairs
    base = PipelineConfig(flow_backend=args.flow_backend)
    report = {"command": "python benchmarks/pose_ablation.py " + " ".join(sys.argv[1:]),
              "config": dataclasses.asdict(base), "datasets": {}}
    if args.only in (None, "synthetic"):
        print(f"(a) synthetic: {count} pairs at {args.synthetic_size[0]}x{args.synthetic_size[1]}", flush=True)
        samples, truths = synthetic_samples(count, tuple(args.synthetic_size))
        report["datasets"]["synthetic"] = run_dataset(samples, args.flow_backend, base, truths)
    if args.only == "synthetic":
        print("(b) ScanNet sample skipped: --only synthetic", flush=True)
    elif (args.scannet / "pairs_with_gt.txt").exists():
        limit = 3 if args.quick else None
        print(f"(b) ScanNet sample at 640x480 ({args.scannet})", flush=True)
        report["datasets"]["scannet_sample"] = run_dataset(scannet_samples(args.scannet, limit), args.flow_backend,
                                                           base)
    else:
        print(f"(b) ScanNet sample skipped: {args.scannet} not found", flush=True)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
