"""Throughput of the batched post-flow pipeline against batch size and device count, with the per-pair loop as peer.

``python benchmarks/batch_throughput.py --json PATH [--quick]``

Workload: 160x120 synthetic pairs (:func:`dtvsfm_jax.data.synthetic.render_pair`), flow
= ground truth + N(0, 0.2 px), confidence = visibility; ``NUM_DISTINCT`` pairs are
rendered and repeated to fill the largest batch (the arithmetic does not depend on the
values). Pipeline: :data:`CONFIG` (``ransac_backend="jax"``, the other settings the
defaults of :class:`~dtvsfm_jax.pipeline.config.PipelineConfig`).

Modes, all timed in the same worker process after compilation (the first call is
reported as ``compile_ms``), medians of ``repeats`` runs:

* ``batched``: :func:`dtvsfm_jax.pipeline.batched.estimate_poses` on a batch of ``B``
  (host arrays in, device arrays out, ``block_until_ready``), ``pairs_per_s = B / t``;
* ``loop``: the per-pair function :func:`dtvsfm_jax.pipeline.post_flow.estimate_pose_from_flow`
  (jitted, compiled once) called once per pair in a Python loop over ``loop_pairs``
  pairs already on the device, with the batch's per-pair keys, blocking at the end.

Devices: every device count runs in its own subprocess with
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` (CPU devices simulated over the
same cores), which runs the loop as well, so each ratio compares peers of one process.
A worker that fails or exceeds ``worker_timeout_s`` is listed in ``worker_failures``
(the JSON is written regardless).

Where the time goes (``stage_profile``, in the one-device worker): the two stages of the
pipeline timed alone, batched (vmapped, jitted) and per pair: (a) the grid sample and
the JAX RANSAC, (b) the mask, WBA and refinement rounds
(:func:`dtvsfm_jax.pipeline.bundle_refinement.bundle_adjust_and_refine` on the RANSAC pose
and masks the pipeline returned), and the round trip of a trivial jitted call (the
per-call dispatch overhead that batching removes).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

#: Rendered pairs, repeated to fill a batch.
NUM_DISTINCT = 8
#: Image size (width, height).
SIZE = (160, 120)
#: Flow noise (pixels).
FLOW_NOISE_PX = 0.2


@dataclasses.dataclass(frozen=True)
class ThroughputConfig:
    batches: tuple[int, ...] = (1, 2, 4, 8, 16, 32, 64)
    device_counts: tuple[int, ...] = (1, 2, 4)
    device_batch: int = 16
    loop_pairs: int = 16
    repeats: int = 3
    profile_batch: int = 16
    worker_timeout_s: float = 3600.0


QUICK = ThroughputConfig(batches=(1, 4, 16), device_counts=(1, 2), device_batch=16, loop_pairs=4, repeats=2,
                         profile_batch=4, worker_timeout_s=600.0)


def _pipeline_config():
    from dtvsfm_jax.pipeline.batched import BATCHED_CONFIG

    return BATCHED_CONFIG


def _inputs(batch: int) -> dict:
    import numpy as np

    from dtvsfm_jax.data.synthetic import SceneConfig, render_pair

    rng = np.random.default_rng(0)
    pairs = [render_pair(seed, SceneConfig(width=SIZE[0], height=SIZE[1])) for seed in range(NUM_DISTINCT)]
    picks = [pairs[b % NUM_DISTINCT] for b in range(batch)]
    noisy = lambda a: (a + rng.normal(0.0, FLOW_NOISE_PX, a.shape)).astype(np.float32)  # noqa: E731
    return {
        "flows_r2s": np.stack([noisy(p.flow_r2s) for p in picks]),
        "flows_s2r": np.stack([noisy(p.flow_s2r) for p in picks]),
        "confidences_r": np.stack([p.valid_r for p in picks]).astype(np.float32),
        "confidences_s": np.stack([p.valid_s for p in picks]).astype(np.float32),
        "K_r": np.stack([p.K for p in picks]).astype(np.float32),
        "K_s": np.stack([p.K for p in picks]).astype(np.float32),
        "T_gt": np.stack([p.T_0to1 for p in picks]),
    }


def _time(fn, repeats: int):
    """``(compile_ms, median_ms, all_ms)``: the first call, then the median of ``repeats`` calls."""
    import jax
    import numpy as np

    start = time.perf_counter()
    jax.block_until_ready(fn())
    compile_ms = 1e3 * (time.perf_counter() - start)
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        runs.append(1e3 * (time.perf_counter() - start))
    return compile_ms, float(np.median(runs)), runs


def _slice(data: dict, batch: int) -> dict:
    return {k: v[:batch] for k, v in data.items() if k != "T_gt"}


def _stage_profile(data: dict, batch: int, repeats: int, config) -> dict:
    """Stage times, batched vs per pair, and the dispatch overhead (module docstring)."""
    import jax
    import jax.numpy as jnp

    from dtvsfm_jax.pipeline.batched import estimate_poses, pair_keys
    from dtvsfm_jax.pipeline.bundle_refinement import DirectionSites, ExtraSites, bundle_adjust_and_refine
    from dtvsfm_jax.pipeline.initial_pose import DenseFlow, jax_initial_pose, padded_sparse_matches
    from solvers.compilation import jit as solver_jit

    inputs = {k: jnp.asarray(v) for k, v in _slice(data, batch).items()}
    keys = pair_keys(jax.random.key(config.seed), batch)

    no_sparse = padded_sparse_matches(None)

    def ransac_stage(flow_r2s, flow_s2r, conf_r, conf_s, K_r, K_s, key):
        flow = DenseFlow(flow_r2s, flow_s2r, conf_r, conf_s)
        return jax_initial_pose(flow, K_r, K_s, no_sparse, key, config).T

    estimate = estimate_poses(**_slice(data, batch), key=jax.random.key(config.seed), config=config)
    weight_r, weight_s = estimate.mask_r * inputs["confidences_r"], estimate.mask_s * inputs["confidences_s"]
    empty = ExtraSites(jnp.zeros((0, 2)), jnp.zeros((0, 2)), jnp.zeros((0,)))

    def wba_stage(T0, flow_r2s, flow_s2r, w_r, w_s, K_r, K_s):
        return bundle_adjust_and_refine(T0, DirectionSites(flow_r2s, w_r, empty), DirectionSites(flow_s2r, w_s, empty),
                                        K_r, K_s, refinement=config.refinement, wba=config.wba,
                                        depth_start=config.wba_depth_start).T

    ransac_args = (inputs["flows_r2s"], inputs["flows_s2r"], inputs["confidences_r"], inputs["confidences_s"],
                   inputs["K_r"], inputs["K_s"], keys)
    wba_args = (estimate.T_ransac, inputs["flows_r2s"], inputs["flows_s2r"], weight_r, weight_s, inputs["K_r"],
                inputs["K_s"])
    profile = {"batch": batch}
    for name, stage, args in (("ransac", ransac_stage, ransac_args), ("wba_refinement", wba_stage, wba_args)):
        batched_fn, single_fn = solver_jit(jax.vmap(stage)), solver_jit(stage)
        _, batched_ms, _ = _time(lambda: batched_fn(*args), repeats)  # noqa: B023
        _, loop_ms, _ = _time(lambda: [single_fn(*(a[b] for a in args)) for b in range(batch)], repeats)  # noqa: B023
        profile[name] = {"batched_ms_per_pair": batched_ms / batch, "loop_ms_per_pair": loop_ms / batch,
                         "speedup": loop_ms / batched_ms}
    trivial = jax.jit(lambda x: x + 1.0)
    x = jnp.zeros(())
    _, trivial_ms, _ = _time(lambda: [trivial(x) for _ in range(100)], repeats)
    profile["dispatch_ms_per_call"] = trivial_ms / 100
    return profile


def worker(devices: int, config: ThroughputConfig, profile: bool) -> dict:
    """Runs in a subprocess whose XLA_FLAGS simulate ``devices`` CPU devices."""
    import jax
    import jax.numpy as jnp

    from dtvsfm_jax.pipeline.batched import batch_mesh, estimate_poses, pair_keys
    from dtvsfm_jax.pipeline.initial_pose import DenseFlow, padded_sparse_matches
    from dtvsfm_jax.pipeline.post_flow import estimate_pose_from_flow

    assert len(jax.devices()) == devices, jax.devices()
    pipeline = _pipeline_config()
    batches = config.batches if devices == 1 else (config.device_batch,)
    largest = max(batches + (config.loop_pairs, config.profile_batch))
    data = _inputs(largest)
    mesh = batch_mesh()
    key = jax.random.key(pipeline.seed)
    cases = []
    for batch in batches:
        inputs = _slice(data, batch)
        compile_ms, median_ms, runs = _time(lambda: estimate_poses(**inputs, key=key, config=pipeline,  # noqa: B023
                                                                    mesh=mesh).T, config.repeats)
        cases.append({"mode": "batched", "batch": batch, "devices": devices, "pairs_per_s": 1e3 * batch / median_ms,
                      "median_ms": median_ms, "runs_ms": runs, "compile_ms": compile_ms})
        print(json.dumps(cases[-1]), file=sys.stderr, flush=True)

    per_pair = [(DenseFlow(*(jnp.asarray(data[name][b])
                             for name in ("flows_r2s", "flows_s2r", "confidences_r", "confidences_s"))),
                 jnp.asarray(data["K_r"][b]), jnp.asarray(data["K_s"][b])) for b in range(config.loop_pairs)]
    keys, no_sparse = pair_keys(key, config.loop_pairs), padded_sparse_matches(None)
    compile_ms, median_ms, runs = _time(
        lambda: [estimate_pose_from_flow(*per_pair[b], no_sparse, keys[b], config=pipeline).T
                 for b in range(config.loop_pairs)], config.repeats)
    cases.append({"mode": "loop", "batch": config.loop_pairs, "devices": devices,
                  "pairs_per_s": 1e3 * config.loop_pairs / median_ms, "median_ms": median_ms, "runs_ms": runs,
                  "compile_ms": compile_ms})
    print(json.dumps(cases[-1]), file=sys.stderr, flush=True)
    result = {"cases": cases}
    if profile:
        result["stage_profile"] = _stage_profile(data, config.profile_batch, config.repeats, pipeline)
        print(json.dumps(result["stage_profile"]), file=sys.stderr, flush=True)
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, required=True)
    parser.add_argument("--quick", action="store_true", help="batches 1, 4, 16; 1 and 2 devices")
    parser.add_argument("--device-counts", type=int, nargs="+", default=None,
                        help="simulated device counts to run (default: 1 2 4; quick: 1 2)")
    parser.add_argument("--worker-devices", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    config = QUICK if args.quick else ThroughputConfig()
    if args.device_counts:
        config = dataclasses.replace(config, device_counts=tuple(args.device_counts))
    if args.worker_devices is not None:
        result = worker(args.worker_devices, config, profile=args.worker_devices == 1)
        args.json.write_text(json.dumps(result))
        return 0

    root = Path(__file__).resolve().parent.parent
    cases, profile, worker_wall_s, failures = [], None, {}, []
    args.json.parent.mkdir(parents=True, exist_ok=True)
    for devices in config.device_counts:
        part = args.json.with_suffix(f".devices{devices}.part.json")
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}", JAX_PLATFORMS="cpu")
        command = [sys.executable, str(Path(__file__).resolve()), "--json", str(part), "--worker-devices",
                   str(devices)] + (["--quick"] if args.quick else [])
        start = time.perf_counter()
        try:
            completed = subprocess.run(command, cwd=root, env=env, timeout=config.worker_timeout_s)
        except subprocess.TimeoutExpired:
            failures.append({"devices": devices, "error": f"worker timed out after {config.worker_timeout_s:.0f} s"})
            continue
        finally:
            worker_wall_s[devices] = time.perf_counter() - start
        if completed.returncode != 0:
            failures.append({"devices": devices, "error": f"worker exited with status {completed.returncode}"})
            continue
        result = json.loads(part.read_text())
        part.unlink()
        cases += result["cases"]
        profile = result.get("stage_profile", profile)

    loop_1 = next((c for c in cases if c["mode"] == "loop" and c["devices"] == 1), None)
    batched_16 = next((c for c in cases if c["mode"] == "batched" and c["devices"] == 1 and c["batch"] == 16), None)
    ratio = batched_16["pairs_per_s"] / loop_1["pairs_per_s"] if batched_16 and loop_1 else None
    import jax

    output = {
        "command": " ".join([Path(sys.executable).name] + sys.argv),
        "config": dataclasses.asdict(config),
        "pipeline_config": dataclasses.asdict(_pipeline_config()),
        "size": list(SIZE),
        "cpu_count": os.cpu_count(),
        "jax_version": jax.__version__,
        "cases": cases,
        "batched16_over_loop": ratio,
        "target_batched16_over_loop_min": 5.0,
        "target_met": ratio is not None and ratio >= 5.0,
        "stage_profile": profile,
        "worker_failures": failures,
        "worker_wall_s": worker_wall_s,
    }
    args.json.write_text(json.dumps(output, indent=2))
    for c in cases:
        print(f"{c['mode']:8s} batch {c['batch']:3d} devices {c['devices']}: {c['pairs_per_s']:.2f} pairs/s "
              f"(median {c['median_ms']:.0f} ms, compile {c['compile_ms']:.0f} ms)")
    print(f"batched@16 / loop: {ratio}")
    for failure in failures:
        print(f"devices {failure['devices']}: {failure['error']}")
    print(json.dumps(profile, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
