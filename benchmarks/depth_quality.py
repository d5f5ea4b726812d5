"""Depth quality of the pose-conditioned network and of the WBA depth on held-out synthetic pairs.

Usage::

    python benchmarks/depth_quality.py --json PATH [--quick] [--checkpoint CKPT] [--pairs N]

For each held-out pair (seeds ``HELD_OUT_SEED_START + i``, disjoint from the depth
training seeds ``0..`` and validation seeds ``1e6..``; scene size as in the checkpoint's
training configuration) the reference-view depth of three methods is compared with the
ground truth:

* ``network_gt_pose``: :func:`dtvsfm_jax.depth.predict.predict_depth` with the
  ground-truth pose;
* ``network_estimated_pose``: the same network fed the pose estimated by the pipeline,
  ``TwoViewSfM(PipelineConfig(flow_backend="classical")).run(...)`` (and its WBA depth,
  used only by a network configured to take it);
* ``wba``: the pipeline's WBA depth ``depth_r`` alone (pixels where it is 0 are unknown
  and left out; ``coverage`` says how many remain);
* ``network_gt_pose_on_wba_pixels``, ``network_estimated_pose_on_wba_pixels``: the two
  network depths over the WBA's pixels only, for a like-for-like comparison with ``wba``.

Metrics (:mod:`dtvsfm_jax.metrics.depth`): DeMoN's L1-inv, sc-inv and L1-rel, per pair
and then averaged over pairs. ``demon`` is DeMoN's protocol: the ground truth divided by
``||t_gt||``, the prediction (for ``||t|| = 1``) left as it is, so L1-inv and L1-rel also
measure the scale error of the translation; ``median_scaled`` first scales the
prediction by ``median(z*) / median(z)`` (scale-invariant). The pipeline's pose errors
(DeMoN's rotation and signed translation-angle errors, degrees) are reported too. Pairs
on which the pipeline failed are counted in ``pipeline_failures`` and left out of the
two pipeline-based methods.

Timing, all in this process on the same pairs: the network's first call (JIT
compilation) is reported apart as ``network_compile_ms``; ``network_median_ms`` is the
median of the remaining calls; ``pipeline_first_ms`` and ``pipeline_median_ms`` likewise
for the pipeline run.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

import numpy as np

from dtvsfm_jax.checkpoints.store import load_metadata
from dtvsfm_jax.data.synthetic import SceneConfig, render_pair
from dtvsfm_jax.depth.predict import DEFAULT_CHECKPOINT, load_depth_model, predict_depth
from dtvsfm_jax.metrics.depth import demon_depth_errors, demon_motion_errors, median_scaled_depth_errors
from dtvsfm_jax.pipeline.config import PipelineConfig
from dtvsfm_jax.pipeline.two_view import TwoViewSfM

#: First render seed of the held-out pairs (depth training uses 0.., validation 1e6..).
HELD_OUT_SEED_START = 2_000_000
#: Pair counts of a full and a quick run.
FULL_PAIRS, QUICK_PAIRS = 8, 2
METHODS = ("network_gt_pose", "network_estimated_pose", "wba", "network_gt_pose_on_wba_pixels",
           "network_estimated_pose_on_wba_pixels")
METRICS = ("l1_inv", "sc_inv", "l1_rel")


def _timed(function, *args):
    started = time.perf_counter()
    value = function(*args)
    return value, 1e3 * (time.perf_counter() - started)


def _errors_json(depth_pred, depth_gt, t_gt) -> dict:
    demon = demon_depth_errors(depth_pred, depth_gt, t_gt)
    scaled = median_scaled_depth_errors(depth_pred, depth_gt)
    return {"demon": {m: getattr(demon, m) for m in METRICS},
            "median_scaled": {m: getattr(scaled, m) for m in METRICS},
            "coverage": demon.n_valid / depth_gt.size}


def _mean_over_pairs(records: list[dict]) -> dict:
    if not records:
        return {"pairs": 0}
    summary = {"pairs": len(records), "coverage": float(np.mean([r["coverage"] for r in records]))}
    for protocol in ("demon", "median_scaled"):
        summary[protocol] = {m: float(np.mean([r[protocol][m] for r in records])) for m in METRICS}
    return summary


def run(num_pairs: int, checkpoint: Path) -> dict:
    model = load_depth_model(checkpoint)
    scene = load_metadata(checkpoint)["config"]["scene"]
    config = SceneConfig(width=scene["width"], height=scene["height"])
    pipeline = TwoViewSfM(PipelineConfig(flow_backend="classical"))
    per_pair, network_ms, pipeline_ms, failures = [], [], [], []
    for index in range(num_pairs):
        seed = HELD_OUT_SEED_START + index
        pair = render_pair(seed, config)
        t_gt = pair.T_0to1[:3, 3]
        depth_gt, gt_ms = _timed(predict_depth, model, pair.image_r, pair.image_s, pair.K, pair.K, pair.T_0to1)
        network_ms.append(gt_ms)
        result, run_ms = _timed(pipeline.run, pair.image_r, pair.image_s, pair.K, pair.K)
        pipeline_ms.append(run_ms)
        record = {"seed": seed, "network_gt_pose": _errors_json(depth_gt, pair.depth_r, t_gt)}
        if result.failed:
            failures.append({"seed": seed, "reason": result.failure_reason})
        else:
            depth_est, est_ms = _timed(predict_depth, model, pair.image_r, pair.image_s, pair.K, pair.K,
                                       result.T_0to1, result.depth_r)
            network_ms.append(est_ms)
            motion = demon_motion_errors(result.T_0to1, pair.T_0to1)
            on_wba = result.depth_r > 0
            record.update({
                "network_estimated_pose": _errors_json(depth_est, pair.depth_r, t_gt),
                "wba": _errors_json(result.depth_r, pair.depth_r, t_gt),
                "network_gt_pose_on_wba_pixels": _errors_json(np.where(on_wba, depth_gt, 0.0), pair.depth_r, t_gt),
                "network_estimated_pose_on_wba_pixels": _errors_json(np.where(on_wba, depth_est, 0.0),
                                                                     pair.depth_r, t_gt),
                "rotation_error_deg": float(motion.rotation),
                "translation_angle_error_deg": float(motion.translation_angle),
                "wba_status": str(result.flags.get("wba_status")),
            })
        per_pair.append(record)
    summary = {method: _mean_over_pairs([r[method] for r in per_pair if method in r]) for method in METHODS}
    estimated = [r for r in per_pair if "rotation_error_deg" in r]
    return {
        "pairs": num_pairs,
        "image_size": [config.width, config.height],
        "seeds": [HELD_OUT_SEED_START, HELD_OUT_SEED_START + num_pairs - 1],
        "checkpoint": str(checkpoint),
        "methods": summary,
        "pose_errors_deg": {
            "rotation_mean": float(np.mean([r["rotation_error_deg"] for r in estimated])) if estimated else None,
            "translation_angle_mean": (float(np.mean([r["translation_angle_error_deg"] for r in estimated]))
                                       if estimated else None),
        },
        "pipeline_failures": failures,
        "timings_ms": {
            "network_compile_ms": network_ms[0],
            "network_median_ms": float(np.median(network_ms[1:])) if len(network_ms) > 1 else None,
            "pipeline_first_ms": pipeline_ms[0],
            "pipeline_median_ms": float(np.median(pipeline_ms[1:])) if len(pipeline_ms) > 1 else None,
        },
        "per_pair": per_pair,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", required=True, help="file to write the results to")
    parser.add_argument("--quick", action="store_true", help=f"{QUICK_PAIRS} pairs instead of {FULL_PAIRS}")
    parser.add_argument("--pairs", type=int, default=None, help="number of held-out pairs (overrides --quick)")
    parser.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT, help="depth checkpoint")
    args = parser.parse_args(argv)
    num_pairs = args.pairs if args.pairs is not None else (QUICK_PAIRS if args.quick else FULL_PAIRS)
    if num_pairs < 1:
        parser.error("--pairs must be at least 1")
    results = {"command": shlex.join([Path(sys.argv[0]).as_posix(), *sys.argv[1:]]), "quick": args.quick,
               **run(num_pairs, args.checkpoint)}
    text = json.dumps(results, indent=2)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
