"""Training of the flow network (:mod:`dtvsfm_jax.flow.network`) on synthetic scenes.

Data. Training pairs are rendered once per run
(:func:`dtvsfm_jax.train.pair_pool.render_pool`) from the seeds
``train_seed_start + [0, num_train_pairs)``; validation uses the disjoint held-out
seeds ``val_seed_start + [0, num_val_pairs)``. A batch draws pairs and a random
horizontal and vertical flip of each (:func:`dtvsfm_jax.train.pair_pool.flip_pair`,
which keeps the camera consistent with the mirrored images) from
``numpy.random.default_rng((seed, step))``, so a run is reproducible step by step and
a resumed run sees the same batches.

Ground truth is induced on the fly, inside the jitted step, from the ground-truth pose
and depth (the paper's Eq. 2, :func:`dtvsfm_jax.geometry.induced_flow`):
``Y_{r->s}`` from ``(T, depth_r)`` and ``Y_{s->r}`` from ``(T^{-1}, depth_s)``; a pixel
is supervised when its point is visible in the other view (the renderer's occlusion
mask) and the induced flow lands inside the other image.

Loss. Both directions, every level of the network (each upsampled to the input
resolution): ``sum_l w_l NLL_l`` with the mixture negative log-likelihood of
:mod:`dtvsfm_jax.flow.mixture` and ``w_l = level_weight_decay^(L-1-l)`` (the finest
level has weight 1).

Data split, optimiser (gradient clipping, AdamW, warm-up and cosine schedule) and
bookkeeping: :mod:`dtvsfm_jax.train.schedule`, shared with every training loop.

Checkpoints (:mod:`dtvsfm_jax.checkpoints.store`): the state ``{"params", "opt_state",
"step"}`` and a sidecar with the configuration, the step, the command of every run
that contributed (with its wall time) and the validation results.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from dtvsfm_jax.flow.mixture import (
    confidence,
    mixture_from_logits,
    negative_log_likelihood,
)
from dtvsfm_jax.flow.network import FlowNetConfig, FlowNetwork
from dtvsfm_jax.geometry import induced_flow
from dtvsfm_jax.train.pair_pool import PairPool, flip_pair, render_pool
from dtvsfm_jax.train.schedule import TrainSchedule, make_optimizer
from dtvsfm_jax.train.training_run import TrainResult, TrainingRun
from solvers.lie import se3_inverse

#: Sidecar field naming what a checkpoint holds.
CHECKPOINT_MODEL = "flow"
#: Fractions of pixels removed (most uncertain first) for the sparsification curve.
SPARSIFICATION_FRACTIONS = tuple(np.round(np.arange(0.0, 1.0, 0.05), 2))


@dataclasses.dataclass(frozen=True)
class FlowTrainConfig(TrainSchedule):
    """Everything that defines a flow training run; override the default with ``dataclasses.replace``.

    The data split, optimiser and bookkeeping fields are :class:`~.schedule.TrainSchedule`'s.
    ``level_weight_decay`` is the loss weight ratio of each coarser level (module
    docstring); ``confident_threshold`` separates confident pixels in the validation metrics.
    """

    network: FlowNetConfig = FlowNetConfig()
    level_weight_decay: float = 0.5
    confident_threshold: float = 0.5


def sample_batch(pool: PairPool, config: FlowTrainConfig, step: int) -> PairPool:
    """The batch of ``step``: random pairs with random flips, deterministic in ``(seed, step)``."""
    rng = np.random.default_rng((config.seed, step))
    indices = rng.integers(pool.images.shape[0], size=config.batch_size)
    flips = rng.integers(2, size=(config.batch_size, 2)).astype(bool)
    pairs = [flip_pair(pool, i, fx, fy) for i, (fx, fy) in zip(indices, flips)]
    return PairPool(*(np.stack(field) for field in zip(*pairs)))


def ground_truth_flows(batch: PairPool):
    """Induced flows of both directions, stacked like the network's output.

    Returns ``(flow (2B, H, W, 2), valid (2B, H, W))``: ``r -> s`` for the first ``B``
    entries, ``s -> r`` for the last ``B``.
    """
    def one_pair(K, T, depths, visible):
        flow_r2s, in_view_r = induced_flow(T, K, K, depths[0])
        flow_s2r, in_view_s = induced_flow(se3_inverse(T), K, K, depths[1])
        return flow_r2s, flow_s2r, in_view_r & visible[0], in_view_s & visible[1]

    flow_r2s, flow_s2r, valid_r, valid_s = jax.vmap(one_pair)(batch.K, batch.T_0to1, batch.depths, batch.visible)
    return jnp.concatenate([flow_r2s, flow_s2r]), jnp.concatenate([valid_r, valid_s])


def init_train_state(config: FlowTrainConfig) -> dict:
    """Fresh ``{"params", "opt_state", "step"}`` from ``config.seed``."""
    scene = config.scene
    image = jnp.zeros((1, scene.height, scene.width, 3), jnp.float32)
    params = FlowNetwork(config.network).init(jax.random.PRNGKey(config.seed), image, image)
    return {"params": params, "opt_state": make_optimizer(config).init(params), "step": jnp.asarray(0, jnp.int32)}


def flow_loss(params, network: FlowNetwork, batch: PairPool, level_weight_decay: float):
    """``(loss, metrics)`` of a batch: the level-weighted NLL of both directions (see the module docstring)."""
    images_r, images_s = batch.images[:, 0], batch.images[:, 1]
    flow_gt, valid = ground_truth_flows(batch)
    estimates = network.apply(params, images_r, images_s, all_levels=True)
    mixture_config = network.config.mixture
    nlls = [negative_log_likelihood(mixture_from_logits(e.logits, mixture_config), e.flow, flow_gt, valid)
            for e in estimates]
    weights = [level_weight_decay ** (len(nlls) - 1 - level) for level in range(len(nlls))]
    loss = sum(w * nll for w, nll in zip(weights, nlls))
    endpoint_error = jnp.linalg.norm(estimates[-1].flow - flow_gt, axis=-1)
    epe = jnp.sum(jnp.where(valid, endpoint_error, 0.0)) / jnp.maximum(jnp.sum(valid), 1)
    return loss, {"loss": loss, "nll": nlls[-1], "epe": epe}


@functools.partial(jax.jit, static_argnames="config")
def train_step(state: dict, batch: PairPool, config: FlowTrainConfig):
    """One optimiser step: ``(state, batch) -> (state, metrics)`` (jitted; one compilation per config)."""
    network, optimizer = FlowNetwork(config.network), make_optimizer(config)
    grads, metrics = jax.grad(flow_loss, has_aux=True)(state["params"], network, batch, config.level_weight_decay)
    updates, opt_state = optimizer.update(grads, state["opt_state"], state["params"])
    metrics["grad_norm"] = optax.global_norm(grads)
    return {"params": optax.apply_updates(state["params"], updates), "opt_state": opt_state,
            "step": state["step"] + 1}, metrics


@functools.partial(jax.jit, static_argnames="config")
def _validation_batch(params, batch: PairPool, config: FlowNetConfig):
    """Per-pixel end-point error, confidence and supervision mask (both directions) and the mean NLL."""
    estimate = FlowNetwork(config).apply(params, batch.images[:, 0], batch.images[:, 1])
    mixture = mixture_from_logits(estimate.logits, config.mixture)
    flow_gt, valid = ground_truth_flows(batch)
    endpoint_error = jnp.linalg.norm(estimate.flow - flow_gt, axis=-1)
    nll = negative_log_likelihood(mixture, estimate.flow, flow_gt, valid)
    return endpoint_error, confidence(mixture, config.mixture.radius), valid, nll


def sparsification(endpoint_error: np.ndarray, confidence: np.ndarray,
                   fractions=SPARSIFICATION_FRACTIONS) -> dict:
    """Sparsification curve of 1D arrays: mean EPE of the pixels left after removing the least
    confident ``fraction`` of them, for each fraction; the same for the oracle (removing
    the largest errors first); and the areas under both curves (mean over fractions)."""
    count = endpoint_error.size
    by_confidence = endpoint_error[np.argsort(-confidence, kind="stable")]
    by_oracle = np.sort(endpoint_error)
    kept = [max(1, int(round((1.0 - f) * count))) for f in fractions]
    curve = [float(by_confidence[:k].mean()) for k in kept]
    oracle = [float(by_oracle[:k].mean()) for k in kept]
    return {"fractions": [float(f) for f in fractions], "curve": curve, "oracle": oracle,
            "sparsification_auc": float(np.mean(curve)), "oracle_auc": float(np.mean(oracle))}


def evaluate_flow(params, network_config: FlowNetConfig, pool: PairPool, batch_size: int,
                  confident_threshold: float) -> dict:
    """EPE over all supervised pixels and over confident ones (both directions), NLL and sparsification."""
    errors, confidences, nlls = [], [], []
    for start in range(0, pool.images.shape[0], batch_size):
        batch = PairPool(*(field[start:start + batch_size] for field in pool))
        endpoint_error, conf, valid, nll = _validation_batch(params, batch, network_config)
        valid = np.asarray(valid)
        errors.append(np.asarray(endpoint_error)[valid])
        confidences.append(np.asarray(conf)[valid])
        nlls.append(float(nll) * valid.sum())
    errors, confidences = np.concatenate(errors), np.concatenate(confidences)
    confident = confidences >= confident_threshold
    curves = sparsification(errors, confidences)
    return {
        "epe_all": float(errors.mean()),
        "epe_confident": float(errors[confident].mean()) if confident.any() else float("nan"),
        "frac_confident": float(confident.mean()),
        "frac_under_1px": float((errors < 1.0).mean()),
        "nll": float(np.sum(nlls) / errors.size),
        "sparsification_auc": curves["sparsification_auc"],
        "oracle_auc": curves["oracle_auc"],
        "confident_threshold": confident_threshold,
    }


def _json_ready(metrics: dict) -> dict:
    """NaN (no confident pixel) becomes ``None`` so the sidecar stays strict JSON."""
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in metrics.items()}


def train_flow(config: FlowTrainConfig, checkpoint_path, *, resume_from=None, command: str = "",
               progress: bool = True) -> TrainResult:
    """Train (or continue training) the flow network and write checkpoints to ``checkpoint_path``.

    With ``resume_from`` the state, step, history and validation log come from that
    checkpoint, whose network configuration must equal ``config.network``; training
    continues to ``config.steps``. Validation runs every ``eval_every`` steps and at
    the end, a checkpoint is written every ``checkpoint_every`` steps and at the end.
    A non-finite loss (checked every 10 steps) stops the run with FloatingPointError
    before a checkpoint can store the broken state.
    """
    run = TrainingRun(CHECKPOINT_MODEL, FlowNetConfig, config, checkpoint_path, command, init_train_state(config),
                      resume_from)
    state, validation, start_step = run.state, run.validation, run.start_step
    train_pool = render_pool(range(config.train_seed_start, config.train_seed_start + config.num_train_pairs),
                             config.scene, progress, "render training pairs")
    val_pool = render_pool(range(config.val_seed_start, config.val_seed_start + config.num_val_pairs),
                           config.scene, progress, "render validation pairs")

    metadata = None
    bar = tqdm(range(start_step, config.steps), initial=start_step, total=config.steps, desc="train flow",
               disable=not progress)
    for step in bar:
        state, metrics = train_step(state, sample_batch(train_pool, config, step), config)
        done = step + 1
        if done % 10 == 0 or done == config.steps:
            loss = float(metrics["loss"])
            if not np.isfinite(loss):
                raise FloatingPointError(f"non-finite training loss at step {done}; the last checkpoint written "
                                         f"to {checkpoint_path} (if any) precedes it")
            bar.set_postfix(loss=f"{loss:.3f}", epe=f"{float(metrics['epe']):.2f}")
        if done % config.eval_every == 0 or done == config.steps:
            result = evaluate_flow(state["params"], config.network, val_pool, config.batch_size,
                                   config.confident_threshold)
            validation.append(_json_ready({"step": done, **result}))
            bar.write(f"step {done}: " + ", ".join(f"{k} {v:.4g}" for k, v in result.items()))
        if done % config.checkpoint_every == 0 or done == config.steps:
            metadata = run.write(state, done)
    bar.close()
    if metadata is None:  # nothing left to train: the checkpoint is already at config.steps
        metadata = run.write(state, start_step)
    return TrainResult(state, validation, metadata)
