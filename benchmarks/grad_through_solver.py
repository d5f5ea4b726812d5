"""Gradient through the solver: learning to re-weight the confidence by backpropagating a pose loss through the WBA.

``python benchmarks/grad_through_solver.py --json PATH [--quick]``

Data: synthetic pairs (:func:`dtvsfm_jax.data.synthetic.render_pair`) with a moving
object (:mod:`dtvsfm_jax.reweighting.structured_outliers`): a striped rectangle whose
flow is exact for the object but 4-7 px off the static scene's motion, with full
confidence. Training seeds and held-out seeds are disjoint.

Model and loss: :class:`dtvsfm_jax.reweighting.ConfidenceReweighting` multiplies the
confidence; the WBA (:func:`dtvsfm_jax.wba.solve_wba_dense`, ``iterations`` LM steps,
float32) gives the pose and :func:`dtvsfm_jax.reweighting.pose_loss` compares it with the
ground truth. Initial pose of every WBA: the ground truth perturbed by a rotation of
``init_rotation_deg`` about a random axis and a rotation of the translation direction
by ``init_translation_deg`` about a random axis (fixed per pair), not the RANSAC pose,
so that the experiment measures the solver's gradient and not RANSAC's failures.
Training: optax ``chain(clip_by_global_norm, adam)`` with a cosine decay of the learning
rate to ``final_lr_fraction`` of its start, minibatches drawn from the training pairs,
gradients by the implicit adjoint.

Reported: held-out mean pose error ``max(e_R, e_t)`` (degrees, signed translation, the
protocol of :mod:`dtvsfm_jax.metrics.pose`) of the untrained network (which reproduces
the raw confidence exactly, see :mod:`dtvsfm_jax.reweighting.network`; the raw
confidence and the oracle that drops the object are reported beside it) and of the
trained one; the training curve (PNG beside the JSON); the time of one training step
(forward WBA, adjoint, optimiser update) with the implicit and with the unrolled adjoint,
the median over ``timing_repeats`` steps on the same minibatch after compilation, both
in this process, and the compile times; the cosine between the two adjoints' gradients
(at the initial and the trained parameters) and the fraction of held-out WBAs that
converged (the implicit adjoint is exact only at a minimum).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np
import optax

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from dtvsfm_jax.data.synthetic import SceneConfig  # noqa: E402
from dtvsfm_jax.metrics.pose import pose_error  # noqa: E402
from dtvsfm_jax.reweighting import ConfidenceReweighting  # noqa: E402
from dtvsfm_jax.reweighting.structured_outliers import MovingObjectConfig, moving_object_pairs  # noqa: E402
from dtvsfm_jax.reweighting.training import PairBatch, make_batch, make_train_step, reweighted_wba  # noqa: E402
from dtvsfm_jax.wba import WBA_SOLVER, WBAConfig  # noqa: E402
from solvers import Implicit, Status, Unrolled  # noqa: E402
from solvers.compilation import jit as solver_jit  # noqa: E402
from solvers.lie import so3_exp  # noqa: E402


@dataclasses.dataclass(frozen=True)
class ExperimentConfig:
    width: int = 64
    height: int = 48
    train_pairs: int = 32
    heldout_pairs: int = 16
    batch_size: int = 8
    steps: int = 150
    learning_rate: float = 2e-2
    final_lr_fraction: float = 0.05
    clip_norm: float = 1.0
    wba_iterations: int = 10
    hidden_channels: tuple[int, ...] = (16, 16)
    init_rotation_deg: float = 2.0
    init_translation_deg: float = 5.0
    eval_every: int = 10
    timing_repeats: int = 5
    train_seed_start: int = 1000
    heldout_seed_start: int = 5000
    seed: int = 0


QUICK = ExperimentConfig(train_pairs=8, heldout_pairs=8, batch_size=4, steps=40, eval_every=5, timing_repeats=3)


def _random_axis(rng: np.random.Generator) -> np.ndarray:
    axis = rng.normal(size=3)
    return axis / np.linalg.norm(axis)


def perturbed_poses(T_gt: np.ndarray, rotation_deg: float, translation_deg: float, seed: int) -> np.ndarray:
    """``T_gt`` ``(B, 4, 4)`` with its rotation and translation direction turned by the given angles."""
    rng = np.random.default_rng(seed)
    out = np.array(T_gt, np.float64)
    for T in out:
        turn_R = np.asarray(so3_exp(jnp.asarray(_random_axis(rng) * np.deg2rad(rotation_deg))), np.float64)
        turn_t = np.asarray(so3_exp(jnp.asarray(_random_axis(rng) * np.deg2rad(translation_deg))), np.float64)
        T[:3, :3] = turn_R @ T[:3, :3]
        T[:3, 3] = turn_t @ T[:3, 3]
    return out


def _select(batch: PairBatch, index) -> PairBatch:
    return PairBatch(*(x[index] for x in batch))


def _mean_pose_error(T, T_gt) -> float:
    return float(np.mean(pose_error(np.asarray(T), np.asarray(T_gt), sign_ambiguous=False).pose))


def _timed(fn, *args):
    start = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, 1e3 * (time.perf_counter() - start)


def _cosine(a, b) -> float:
    va = jnp.concatenate([x.ravel() for x in jax.tree_util.tree_leaves(a)])
    vb = jnp.concatenate([x.ravel() for x in jax.tree_util.tree_leaves(b)])
    return float(jnp.vdot(va, vb) / (jnp.linalg.norm(va) * jnp.linalg.norm(vb)))


def _plot(path: Path, losses, eval_steps, heldout_errors, oracle_error):
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(np.arange(len(losses)), losses, label="training minibatch loss (deg)")
    ax.plot(eval_steps, heldout_errors, "o-", label="held-out mean pose error (deg)")
    ax.axhline(oracle_error, color="gray", linestyle="--", label="held-out, object masked out (oracle)")
    ax.set_xlabel("training step")
    ax.set_ylabel("degrees")
    ax.set_title("Re-weighting trained through the WBA (implicit adjoint)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run(config: ExperimentConfig, json_path: Path) -> dict:
    scene = SceneConfig(width=config.width, height=config.height)
    start = time.perf_counter()
    train_pairs = moving_object_pairs(range(config.train_seed_start, config.train_seed_start + config.train_pairs),
                                      scene, MovingObjectConfig())
    heldout_pairs = moving_object_pairs(
        range(config.heldout_seed_start, config.heldout_seed_start + config.heldout_pairs), scene, MovingObjectConfig())
    render_s = time.perf_counter() - start
    perturb = lambda pairs, seed: perturbed_poses(np.stack([p.T_0to1 for p in pairs]),  # noqa: E731
                                                  config.init_rotation_deg, config.init_translation_deg, seed)
    train = make_batch(train_pairs, perturb(train_pairs, config.seed))
    heldout = make_batch(heldout_pairs, perturb(heldout_pairs, config.seed + 1))

    model = ConfidenceReweighting(hidden_channels=config.hidden_channels)
    params = model.init(jax.random.key(config.seed), train.features_r[:1])
    schedule = optax.cosine_decay_schedule(config.learning_rate, config.steps, alpha=config.final_lr_fraction)
    optimizer = optax.chain(optax.clip_by_global_norm(config.clip_norm), optax.adam(schedule))
    wba_solver = dataclasses.replace(WBA_SOLVER, max_iterations=config.wba_iterations)
    implicit, unrolled = (WBAConfig(solver=wba_solver, adjoint=a) for a in (Implicit(), Unrolled()))
    solve = solver_jit(lambda p, b: reweighted_wba(model, p, b, implicit))
    evaluate = lambda p, b: solve(p, b).T  # noqa: E731
    converged = lambda p, b: float(np.mean(np.asarray(solve(p, b).status) == Status.CONVERGED))  # noqa: E731

    # Baselines on the held-out pairs: raw confidence (a network that outputs 1), the oracle.
    ones = jax.tree_util.tree_map(jnp.zeros_like, params)
    ones["params"]["logit"]["bias"] = jnp.full_like(ones["params"]["logit"]["bias"], 30.0)
    oracle = heldout._replace(confidence_r=heldout.confidence_r * ~np.stack([p.object_r for p in heldout_pairs]),
                              confidence_s=heldout.confidence_s * ~np.stack([p.object_s for p in heldout_pairs]))
    initial_params = params
    T_before, eval_compile_ms = _timed(evaluate, params, heldout)
    before = _mean_pose_error(T_before, heldout.T_gt)
    raw = _mean_pose_error(evaluate(ones, heldout), heldout.T_gt)
    oracle_error = _mean_pose_error(evaluate(params, oracle), heldout.T_gt)
    print(f"held-out mean pose error: untrained {before:.3f} deg, raw confidence {raw:.3f}, oracle {oracle_error:.3f}",
          flush=True)

    step_implicit = make_train_step(model, optimizer, implicit)
    step_unrolled = make_train_step(model, optimizer, unrolled)
    rng = np.random.default_rng(config.seed)
    opt_state = optimizer.init(params)
    losses, step_ms, eval_steps, heldout_errors = [], [], [0], [before]
    compile_ms_implicit = None
    for step in range(config.steps):
        index = rng.choice(config.train_pairs, size=config.batch_size, replace=False)
        (params, opt_state, loss, _), ms = _timed(step_implicit, params, opt_state, _select(train, index))
        if compile_ms_implicit is None:
            compile_ms_implicit = ms
        else:
            step_ms.append(ms)
        losses.append(float(loss))
        if (step + 1) % config.eval_every == 0 or step + 1 == config.steps:
            eval_steps.append(step + 1)
            heldout_errors.append(_mean_pose_error(evaluate(params, heldout), heldout.T_gt))
            print(f"step {step + 1}: minibatch loss {losses[-1]:.3f}, held-out error {heldout_errors[-1]:.3f} deg, "
                  f"step {np.median(step_ms) if step_ms else float('nan'):.1f} ms", flush=True)
    T_after = evaluate(params, heldout)
    after = _mean_pose_error(T_after, heldout.T_gt)
    after_errors = pose_error(np.asarray(T_after), np.asarray(heldout.T_gt), sign_ambiguous=False)

    # Timing of both adjoints on one minibatch, from the same parameters and optimiser state.
    timing_batch = _select(train, np.arange(config.batch_size))
    timings, grads, initial_grads = {}, {}, {}
    for name, step_fn in (("implicit", step_implicit), ("unrolled", step_unrolled)):
        (_, _, _, grads[name]), compile_ms = _timed(step_fn, params, opt_state, timing_batch)
        initial_grads[name] = step_fn(initial_params, optimizer.init(initial_params), timing_batch)[3]
        times = [_timed(step_fn, params, opt_state, timing_batch)[1] for _ in range(config.timing_repeats)]
        timings[name] = (float(np.median(times)), compile_ms, times)
        print(f"{name}: step {timings[name][0]:.1f} ms (median of {times}), first call {compile_ms:.0f} ms", flush=True)

    curve_png = json_path.with_suffix(".png")
    _plot(curve_png, losses, eval_steps, heldout_errors, oracle_error)
    return {
        "command": " ".join([Path(sys.executable).name] + sys.argv),
        "config": dataclasses.asdict(config),
        "initial_pose": "ground truth perturbed (init_rotation_deg, init_translation_deg), not RANSAC",
        "pose_error_before_deg": before,
        "pose_error_after_deg": after,
        "after_over_before": after / before,
        "target_after_over_before_max": 0.7,
        "target_met": after <= 0.7 * before,
        "pose_error_raw_confidence_deg": raw,
        "pose_error_oracle_mask_deg": oracle_error,
        "heldout_rotation_error_after_deg": after_errors.rotation.tolist(),
        "heldout_translation_error_after_deg": after_errors.translation.tolist(),
        "step_ms_implicit": timings["implicit"][0],
        "step_ms_unrolled": timings["unrolled"][0],
        "step_ms_implicit_during_training_median": float(np.median(step_ms)) if step_ms else None,
        "compile_ms_implicit_first_training_step": compile_ms_implicit,
        "compile_ms_unrolled_first_call": timings["unrolled"][1],
        "eval_compile_ms": eval_compile_ms,
        "gradient_cosine_implicit_vs_unrolled_trained": _cosine(grads["implicit"], grads["unrolled"]),
        "gradient_cosine_implicit_vs_unrolled_initial": _cosine(initial_grads["implicit"], initial_grads["unrolled"]),
        "heldout_wba_converged_fraction_before": converged(initial_params, heldout),
        "heldout_wba_converged_fraction_after": converged(params, heldout),
        "training_loss": losses,
        "heldout_error_steps": eval_steps,
        "heldout_error_deg": heldout_errors,
        "render_s": render_s,
        "curve_png": str(curve_png),
        "devices": [str(d) for d in jax.devices()],
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, required=True, help="output JSON path (the PNG goes beside it)")
    parser.add_argument("--quick", action="store_true", help="small run: 8 + 8 pairs, 40 steps")
    args = parser.parse_args(argv)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    result = run(QUICK if args.quick else ExperimentConfig(), args.json)
    args.json.write_text(json.dumps(result, indent=2))
    summary = {k: result[k] for k in ("pose_error_before_deg", "pose_error_after_deg", "after_over_before",
                                      "step_ms_implicit", "step_ms_unrolled", "curve_png")}
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
