"""Wall time of each stage of the default pipeline on 640x480 pairs, both flow backends, and the start-up of a run.

``python benchmarks/pipeline_speed.py --json PATH [--quick] [--scannet DIR] [--pairs N] [--skip-startup]``

Pairs: the ScanNet sample (``../shared/data/scannet_sample`` beside the repository, or
``--scannet``) resized to 640x480 as the ScanNet-1500 protocol does; where it is absent,
synthetic pairs rendered at 640x480 (:func:`dtvsfm_jax.data.synthetic.render_pair`, seeds
``0..N-1``). ``--quick`` keeps :data:`QUICK_PAIRS` pairs.

Pipeline: ``TwoViewSfM(PipelineConfig())``, the defaults (OpenCV RANSAC and the MSAC
polish, both depth starts, 4 refinement rounds, the WBA's depth), once per flow backend
(``flow_backend`` "classical" and "learned", :data:`BACKENDS`) in the same process.

Stages (``stages``), each called on its own: the host stages as the pipeline calls them,
the JAX stages each compiled alone with :func:`solvers.compilation.jit` and blocked with
``jax.block_until_ready``:

* ``flow``: the flow backend on the pair, both directions and confidences (the classical
  flow with the epipolar fit of the pair's intrinsics, as the pipeline calls it);
* ``ransac``: :func:`~dtvsfm_jax.pipeline.initial_pose.host_initial_pose` (the grid
  sample, OpenCV's RANSAC, the MSAC polish);
* ``mask``: :func:`~dtvsfm_jax.pipeline.post_flow.weighted_evidence` (the confidence and
  RANSAC-inlier masks, the weights ``w = m c``, the sparse matches as extra sites);
* ``wba``: :func:`~dtvsfm_jax.pipeline.bundle_refinement.first_bundle_adjustment`, from
  both depth starts;
* ``refinement``: :func:`~dtvsfm_jax.pipeline.bundle_refinement.refinement_rounds`;
* ``depth_network``: the depth network of both views at the final pose, as
  ``--depth-source network`` runs it (not a stage of the default pipeline, whose depth is
  the WBA's; it is left out of the sum of stages).

In the pipeline ``mask``, ``wba`` and ``refinement`` run as one compiled program
(:func:`~dtvsfm_jax.pipeline.post_flow.refine_initial_pose`), so ``total_ms`` times the
pipeline's own ``TwoViewSfM.run`` on the same pairs (median over all pairs). A pair whose
RANSAC fails stops after it, in both paths; ``totals`` compares the sum of the stage
medians with the end-to-end median over the pairs that ran every stage
(``complete_pairs...``), holds the pipeline's own stage timings
(``pipeline_timings_ms``), and ``split_vs_pipeline_max_deg``, the largest pose
difference between the stage-by-stage path and the end-to-end call.

Timing: for each backend the first pair is run once untimed (compilation), then every
pair is timed; ``median_ms`` is the median over the pairs, ``compile_ms`` the untimed
run's time minus the first pair's timed time (near zero, up to noise, for host stages).

Start-up (``startup``, skipped with ``--skip-startup``): wall time of one
``dtvsfm run IMG0 IMG1 --intrinsics ... --out ...`` subprocess on the first pair
(classical flow, outputs under ``--out``) with an empty persistent compilation cache
folder (``cold_s``), then again with the folder it filled (``warm_s``);
:mod:`dtvsfm_jax.cli.compile_cache`.

The paper's figures (Chen, Kumar, Yu, RA-L 2023, on a GTX 1080 Ti) are printed beside
ours; they were measured on another machine.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dtvsfm_jax.cli.compile_cache import CACHE_DIR_ENV, DISABLE_ENV
from dtvsfm_jax.data.images import write_image
from dtvsfm_jax.data.pairs_file import read_pairs
from dtvsfm_jax.data.synthetic import SceneConfig, render_pair
from dtvsfm_jax.depth.predict import load_depth_model, predict_depth, predict_source_depth
from dtvsfm_jax.evaluation.pair_samples import load_pair_sample
from dtvsfm_jax.metrics.pose import pose_error
from dtvsfm_jax.pipeline import PipelineConfig, TwoViewSfM
from dtvsfm_jax.pipeline.bundle_refinement import first_bundle_adjustment, refinement_rounds
from dtvsfm_jax.pipeline.initial_pose import DenseFlow, flow_epipolar_fit, host_initial_pose, padded_sparse_matches
from dtvsfm_jax.pipeline.post_flow import weighted_evidence
from solvers.compilation import jit as solver_jit

REPO_ROOT = Path(__file__).resolve().parents[1]
SCANNET_SAMPLE = REPO_ROOT / ".." / "shared" / "data" / "scannet_sample"
#: Image size (width, height) of every pair.
SIZE = (640, 480)
#: Pairs of a full run (at most; the ScanNet sample has 15) and of --quick.
FULL_PAIRS, QUICK_PAIRS = 15, 3
#: Flow backends, in the order they run.
BACKENDS = ("classical", "learned")
#: The stages, in pipeline order; those of the default pipeline make up the sum of stages.
STAGES = ("flow", "ransac", "mask", "wba", "refinement", "depth_network")
DEFAULT_PIPELINE_STAGES = ("flow", "ransac", "mask", "wba", "refinement")
#: The paper's per-pair times (ms) on a GTX 1080 Ti, another machine.
PAPER_MACHINE = "GTX 1080 Ti (Chen, Kumar, Yu, RA-L 2023); another machine"
PAPER_MS = {"flow": 130.0, "ransac": 140.0, "wba": 210.0, "depth_network": 170.0}

_MASK = solver_jit(weighted_evidence, static_argnames="config")
_WBA = solver_jit(first_bundle_adjustment, static_argnames=("wba", "depth_start"))
_REFINEMENT = solver_jit(refinement_rounds, static_argnames=("refinement", "wba"))


class Pair(NamedTuple):
    """A pair as the pipeline gets it (640x480), and how ``dtvsfm run`` is given it (files, stored intrinsics)."""

    name: str
    image_r: np.ndarray
    image_s: np.ndarray
    K_r: np.ndarray
    K_s: np.ndarray
    run_arguments: list[str]


def scannet_pairs(folder: Path, count: int) -> list[Pair]:
    """The first ``count`` pairs of the ScanNet sample at :data:`SIZE`; ``run`` resizes the stored images."""
    pairs = []
    for record in read_pairs(folder / "pairs_with_gt.txt")[:count]:
        sample = load_pair_sample(record, folder, resize=SIZE)
        fx, fy, cx, cy = record.K0[0, 0], record.K0[1, 1], record.K0[0, 2], record.K0[1, 2]
        arguments = [str(folder / record.name0), str(folder / record.name1),
                     "--intrinsics", *(repr(float(v)) for v in (fx, fy, cx, cy)),
                     "--intrinsics1", *(repr(float(v)) for v in (record.K1[0, 0], record.K1[1, 1], record.K1[0, 2],
                                                                 record.K1[1, 2])),
                     "--resize", str(SIZE[0]), str(SIZE[1])]
        pairs.append(Pair(f"{record.name0} {record.name1}", sample.image_r, sample.image_s, sample.K_r, sample.K_s,
                          arguments))
    return pairs


def synthetic_pairs(count: int, folder: Path) -> list[Pair]:
    """``count`` synthetic pairs at :data:`SIZE` (seeds ``0..count-1``), written as PNGs into ``folder`` for ``run``."""
    pairs = []
    for seed in range(count):
        pair = render_pair(seed, SceneConfig(width=SIZE[0], height=SIZE[1]))
        paths = [folder / f"seed{seed}_{view}.png" for view in ("r", "s")]
        write_image(paths[0], pair.image_r)
        write_image(paths[1], pair.image_s)
        K = pair.K
        arguments = [str(paths[0]), str(paths[1]), "--intrinsics",
                     *(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))]
        pairs.append(Pair(f"synthetic seed {seed}", pair.image_r, pair.image_s, pair.K, pair.K, arguments))
    return pairs


def _timed(fn, *args, **kwargs):
    """``(fn(*args, **kwargs), wall time in ms)``, blocked until every array of the result is ready."""
    start = time.perf_counter()
    result = jax.block_until_ready(fn(*args, **kwargs))
    return result, 1000.0 * (time.perf_counter() - start)


def time_stages(pipeline: TwoViewSfM, depth_model, pair: Pair) -> tuple[dict, np.ndarray | None]:
    """Each stage of :data:`STAGES` on ``pair``, called alone: ``({stage: ms}, final pose or None)``.

    A pair whose RANSAC fails has no time for the later stages (and no pose).
    """
    config = pipeline.config
    times = {}
    # As the pipeline calls it: the classical flow with the epipolar fit of the known intrinsics.
    fit = {"epipolar_fit": flow_epipolar_fit(pair.K_r, pair.K_s, config)} if config.flow_backend == "classical" else {}
    prediction, times["flow"] = _timed(pipeline.flow_backend, pair.image_r, pair.image_s, **fit)
    flow = DenseFlow.of(prediction)
    sparse_matches = prediction.sparse if config.use_sparse_matches else None
    sparse = padded_sparse_matches(sparse_matches)
    K_r, K_s = jnp.asarray(pair.K_r, jnp.float32), jnp.asarray(pair.K_s, jnp.float32)
    host, times["ransac"] = _timed(host_initial_pose, flow, sparse_matches, pair.K_r, pair.K_s, config)
    if host.failure_reason is not None:
        return times, None
    evidence, times["mask"] = _timed(_MASK, flow, host.initial, K_r, K_s, sparse, config=config)
    first, times["wba"] = _timed(_WBA, host.initial.T, evidence.forward, evidence.backward, K_r, K_s, wba=config.wba,
                                 depth_start=config.wba_depth_start)
    geometry, times["refinement"] = _timed(_REFINEMENT, first, evidence.forward, evidence.backward, K_r, K_s,
                                           refinement=config.refinement, wba=config.wba)
    T = np.asarray(geometry.T, np.float64)
    if np.all(np.isfinite(T)) and np.linalg.norm(T[:3, 3]) > 0:
        _, times["depth_network"] = _timed(
            lambda: (predict_depth(depth_model, pair.image_r, pair.image_s, pair.K_r, pair.K_s, T),
                     predict_source_depth(depth_model, pair.image_r, pair.image_s, pair.K_r, pair.K_s, T)))
    return times, T


def time_pair(pipeline: TwoViewSfM, depth_model, pair: Pair) -> dict:
    """The stages alone, then ``TwoViewSfM.run`` end to end; times in ms and the two poses' difference (degrees)."""
    stages, T_split = time_stages(pipeline, depth_model, pair)
    start = time.perf_counter()
    result = pipeline.run(pair.image_r, pair.image_s, pair.K_r, pair.K_s)
    total_ms = 1000.0 * (time.perf_counter() - start)
    difference = None
    if T_split is not None and not result.failed:
        errors = pose_error(T_split, result.T_0to1, sign_ambiguous=False)
        difference = float(max(errors.rotation, errors.translation))
    return {"stages_ms": stages, "total_ms": total_ms, "pipeline_timings_ms": dict(result.timings_ms),
            "failed": result.failed, "split_vs_pipeline_deg": difference}


def run_backend(backend: str, pairs: list[Pair], depth_model, log) -> dict:
    """One flow backend: the first pair untimed (compilation), then every pair timed."""
    pipeline = TwoViewSfM(dataclasses.replace(PipelineConfig(), flow_backend=backend))
    log(f"{backend}: compiling on {pairs[0].name}")
    warmup = time_pair(pipeline, depth_model, pairs[0])
    timed = []
    for index, pair in enumerate(pairs):
        timed.append(time_pair(pipeline, depth_model, pair))
        log(f"{backend}: pair {index + 1}/{len(pairs)} total {timed[-1]['total_ms']:.0f} ms")
    return {"warmup": warmup, "pairs": timed, "names": [pair.name for pair in pairs]}


def _median(values) -> float | None:
    return float(np.median(values)) if len(values) else None


def _difference(a, b) -> float | None:
    return None if a is None or b is None else float(a - b)


def summarise(backend: str, runs: dict) -> tuple[list[dict], dict]:
    """The ``stages`` entries of one backend and its ``totals`` entry."""
    warmup, pairs = runs["warmup"], runs["pairs"]
    stages = []
    for name in STAGES:
        times = [p["stages_ms"][name] for p in pairs if name in p["stages_ms"]]
        stages.append({"name": name, "backend": backend, "median_ms": _median(times),
                       "compile_ms": _difference(warmup["stages_ms"].get(name), pairs[0]["stages_ms"].get(name)),
                       "n_pairs": len(times), "times_ms": times, "in_default_pipeline": name in DEFAULT_PIPELINE_STAGES,
                       "paper_ms": PAPER_MS.get(name)})
    complete = [p for p in pairs if all(name in p["stages_ms"] for name in DEFAULT_PIPELINE_STAGES)]
    timing_names = sorted({k for p in pairs for k in p["pipeline_timings_ms"]})
    differences = [p["split_vs_pipeline_deg"] for p in pairs if p["split_vs_pipeline_deg"] is not None]
    totals = {
        "median_ms": _median([p["total_ms"] for p in pairs]),
        "compile_ms": warmup["total_ms"] - pairs[0]["total_ms"],
        "complete_pairs": len(complete),
        "complete_pairs_median_ms": _median([p["total_ms"] for p in complete]),
        "complete_pairs_sum_of_stage_medians_ms": (
            sum(_median([p["stages_ms"][name] for p in complete]) for name in DEFAULT_PIPELINE_STAGES)
            if complete else None),
        "pipeline_timings_ms": {name: _median([p["pipeline_timings_ms"][name] for p in pairs
                                               if name in p["pipeline_timings_ms"]]) for name in timing_names},
        "times_ms": [p["total_ms"] for p in pairs],
        "failed_pairs": sum(p["failed"] for p in pairs),
        "split_vs_pipeline_max_deg": max(differences) if differences else None,
        "per_pair": [{"name": name, **record} for name, record in zip(runs["names"], pairs)],
    }
    return stages, totals


def _cache_contents(folder: Path) -> dict:
    files = [p for p in folder.rglob("*") if p.is_file()]
    return {"entries": len(files), "bytes": sum(p.stat().st_size for p in files)}


def measure_startup(pair: Pair, out_root: Path, log) -> dict:
    """``dtvsfm run`` on ``pair`` in a fresh process, with an empty and then a filled compilation cache."""
    with tempfile.TemporaryDirectory(prefix="dtvsfm_compile_cache_") as cache:
        env = {k: v for k, v in os.environ.items() if k != DISABLE_ENV}
        env[CACHE_DIR_ENV] = cache
        runs = {}
        for label in ("cold", "warm"):
            out = out_root / f"startup_{label}"
            arguments = ["run", *pair.run_arguments, "--out", str(out)]
            log(f"start-up, {label} cache: dtvsfm {' '.join(arguments)}")
            start = time.perf_counter()
            completed = subprocess.run([sys.executable, "-m", "dtvsfm_jax.cli.main", *arguments], env=env,
                                       capture_output=True, text=True)
            wall_s = time.perf_counter() - start
            summary = out / "pose.json"
            runs[label] = {"command": f"dtvsfm {' '.join(arguments)}", "wall_s": wall_s,
                           "exit_status": completed.returncode,
                           "timings_ms": json.loads(summary.read_text())["timings_ms"] if summary.is_file() else None,
                           "cache_after": _cache_contents(Path(cache))}
            if completed.returncode not in (0, 1):
                runs[label]["error"] = (completed.stderr.strip().splitlines() or ["(no output)"])[-1]
    return {"cache_dir_env": CACHE_DIR_ENV, "cold_s": runs["cold"]["wall_s"], "warm_s": runs["warm"]["wall_s"],
            "warm_over_cold": runs["warm"]["wall_s"] / runs["cold"]["wall_s"], **runs}


def _cell(value, digits=0) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def table(stages: list[dict], totals: dict) -> str:
    """Medians per stage and backend (ms), compile time, the paper's figure."""
    header = "| stage | " + " | ".join(f"{b} median | {b} compile" for b in totals) + f" | paper ({PAPER_MACHINE}) |"
    lines = [header, "|---|" + "---:|---:|" * len(totals) + "---:|"]
    by_key = {(s["name"], s["backend"]): s for s in stages}
    for name in STAGES:
        cells = [f"{_cell(by_key[name, b]['median_ms'])} | {_cell(by_key[name, b]['compile_ms'])}" for b in totals]
        label = name if name in DEFAULT_PIPELINE_STAGES else f"{name} (not in the default pipeline)"
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {_cell(PAPER_MS.get(name))} |")
    lines.append("| sum of the default stages, pairs with every stage | " + " | ".join(
        f"{_cell(t['complete_pairs_sum_of_stage_medians_ms'])} | -" for t in totals.values()) + " | |")
    lines.append("| TwoViewSfM.run end to end, pairs with every stage | " + " | ".join(
        f"{_cell(t['complete_pairs_median_ms'])} | -" for t in totals.values()) + " | |")
    lines.append("| TwoViewSfM.run end to end, all pairs | " + " | ".join(
        f"{_cell(t['median_ms'])} | {_cell(t['compile_ms'])}" for t in totals.values()) + " | |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", required=True, help="write every figure here")
    parser.add_argument("--quick", action="store_true", help=f"{QUICK_PAIRS} pairs")
    parser.add_argument("--scannet", help=f"ScanNet-style pairs folder (default: {SCANNET_SAMPLE} when present)")
    parser.add_argument("--pairs", type=int, help=f"number of pairs (default: {FULL_PAIRS}, --quick {QUICK_PAIRS})")
    parser.add_argument("--skip-startup", action="store_true", help="do not measure the cold and warm start-up")
    parser.add_argument("--out", default="out/pipeline_speed",
                        help="output folder of the start-up runs (default: %(default)s)")
    args = parser.parse_args(argv)
    count = args.pairs or (QUICK_PAIRS if args.quick else FULL_PAIRS)
    if count < 1:
        parser.error("--pairs must be at least 1")

    def log(message):
        print(f"pipeline_speed: {message}", file=sys.stderr, flush=True)

    started = time.perf_counter()
    load_at_start = os.getloadavg()
    scannet = Path(args.scannet) if args.scannet else SCANNET_SAMPLE
    with tempfile.TemporaryDirectory(prefix="pipeline_speed_") as folder:
        if (scannet / "pairs_with_gt.txt").is_file():
            source, pairs = f"ScanNet sample ({scannet}), resized to {SIZE[0]}x{SIZE[1]}", scannet_pairs(scannet, count)
        else:
            log(f"no {scannet / 'pairs_with_gt.txt'}: synthetic pairs")
            source = f"synthetic, {SIZE[0]}x{SIZE[1]}, seeds 0..{count - 1}"
            pairs = synthetic_pairs(count, Path(folder))
        log(f"{len(pairs)} pairs: {source}")
        depth_model = load_depth_model()
        stages, totals = [], {}
        for backend in BACKENDS:
            backend_stages, totals[backend] = summarise(backend, run_backend(backend, pairs, depth_model, log))
            stages += backend_stages
        startup = None if args.skip_startup else measure_startup(pairs[0], Path(args.out), log)

    print(f"# Pipeline speed ({len(pairs)} pairs: {source}; medians after compilation, ms)\n")
    print(table(stages, totals))
    if startup is not None:
        print(f"\nStart-up, `dtvsfm run` on {pairs[0].name}: cold cache {startup['cold_s']:.1f} s, warm cache "
              f"{startup['warm_s']:.1f} s (warm / cold = {startup['warm_over_cold']:.2f})")
    payload = {
        "command": "python " + " ".join(sys.argv),
        "quick": args.quick,
        "pairs": {"source": source, "count": len(pairs), "names": [p.name for p in pairs], "size": list(SIZE)},
        "config": dataclasses.asdict(PipelineConfig()),
        "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "device": str(jax.devices()[0]),
                    "jax": jax.__version__, "load_average_at_start": list(load_at_start),
                    "in_process_compilation_cache": jax.config.jax_compilation_cache_dir},
        "stages": stages,
        "total_ms": {backend: t["median_ms"] for backend, t in totals.items()},
        "totals": totals,
        "paper": {"machine": PAPER_MACHINE, "stages_ms": PAPER_MS},
        "cold_s": None if startup is None else startup["cold_s"],
        "warm_s": None if startup is None else startup["warm_s"],
        "startup": startup,
        "elapsed_s": time.perf_counter() - started,
    }
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(payload, indent=2, allow_nan=False))
    log(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
