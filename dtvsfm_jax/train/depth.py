"""Training of the pose-conditioned depth network (:mod:`dtvsfm_jax.depth.network`) on synthetic scenes.

Data. Pairs are rendered once per run (:func:`dtvsfm_jax.train.pair_pool.render_pool`) from
the seeds ``train_seed_start + [0, num_train_pairs)``; validation uses the disjoint
held-out seeds ``val_seed_start + [0, num_val_pairs)``. A batch draws, from
``numpy.random.default_rng((seed, step))`` (so a resumed run sees the same batches),
pairs, a random horizontal and vertical flip of each
(:func:`dtvsfm_jax.train.pair_pool.flip_pair`) and a random direction: the reference view
is view 0 with ``T_0to1`` or view 1 with ``T_0to1^{-1}``.

Scale. Two-view depth is known up to the scale of the translation. The network is fed
the ground-truth pose with its translation normalised, ``t / ||t||``, and the
ground-truth depth is divided by ``||t||``: the network predicts depth in units of the
baseline, as :func:`dtvsfm_jax.depth.predict.predict_depth` returns it.

Loss: the L1 depth loss of the paper (Sec. III-C), over the pixels with a ground-truth
depth (finite and positive; every pixel of a synthetic scene)::

    L = (1 / |V|) sum_{p in V} |Z(p) - Z*(p) / ||t|||.

With ``network.use_wba_depth`` the extra input stands in for the WBA depth: the
ground-truth depth times ``exp(wba_noise_std * n)``, ``n ~ N(0, 1)`` per pixel, with a
fraction ``wba_dropout`` of the pixels set to 0 (unknown).

Data split, optimiser (gradient clipping, AdamW, warm-up and cosine schedule) and
bookkeeping: :mod:`dtvsfm_jax.train.schedule`, shared with every training loop.

Checkpoints (:mod:`dtvsfm_jax.checkpoints.store`): the state ``{"params", "opt_state",
"step"}`` and a sidecar with the configuration, the step, the command of every run that
contributed (with its wall time), the total training wall time and the validation
results (the mean loss and DeMoN's L1-inv, sc-inv and L1-rel with the ground-truth pose).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from dtvsfm_jax.depth.network import DepthNetConfig, DepthNetwork
from dtvsfm_jax.errors import InputError
from dtvsfm_jax.metrics.depth import depth_errors
from dtvsfm_jax.train.pair_pool import PairPool, flip_pair, render_pool
from dtvsfm_jax.train.schedule import TrainSchedule, make_optimizer
from dtvsfm_jax.train.training_run import TrainResult, TrainingRun
from solvers.lie import se3_inverse

#: Sidecar field naming what a checkpoint holds.
CHECKPOINT_MODEL = "depth"
#: Offset of the validation's random key (proxy WBA depth) from the training seed.
VALIDATION_KEY_OFFSET = 1


@dataclasses.dataclass(frozen=True)
class DepthTrainConfig(TrainSchedule):
    """Options of :func:`train_depth`; sizes in pixels, learning rates per step.

    The data split, optimiser and bookkeeping fields are :class:`~.schedule.TrainSchedule`'s
    (with smaller defaults here); ``wba_noise_std`` and ``wba_dropout`` corrupt the
    ground-truth depth into the proxy WBA depth input (:func:`wba_depth_proxy`).
    """

    num_train_pairs: int = 64
    num_val_pairs: int = 8
    steps: int = 1200
    eval_every: int = 400
    checkpoint_every: int = 200
    network: DepthNetConfig = DepthNetConfig()
    wba_noise_std: float = 0.1
    wba_dropout: float = 0.3

    def __post_init__(self):
        super().__post_init__()
        if not (self.wba_noise_std >= 0 and 0 <= self.wba_dropout < 1):
            raise InputError("invalid DepthTrainConfig: wba_noise_std >= 0, wba_dropout in [0, 1) required")


class DepthBatch(NamedTuple):
    """Network inputs and targets, batch axis first; depths in units of ``||t||``."""

    image_r: np.ndarray  # (B, H, W, 3)
    image_s: np.ndarray  # (B, H, W, 3)
    K: np.ndarray  # (B, 3, 3), shared by both views
    T: np.ndarray  # (B, 4, 4) reference to source, ||t|| = 1
    depth_r: np.ndarray  # (B, H, W) ground truth / ||t||


def unit_translation(T: np.ndarray) -> tuple[np.ndarray, float]:
    """``(T with t / ||t||, ||t||)``; InputError for a zero or non-finite translation."""
    norm = float(np.linalg.norm(T[:3, 3]))
    if not (np.isfinite(norm) and norm > 0.0):
        raise InputError(f"the translation of T must be finite and non-zero, got {T[:3, 3]}")
    T = np.array(T, copy=True)
    T[:3, 3] /= norm
    return T, norm


def depth_example(pool: PairPool, index: int, flip_x: bool = False, flip_y: bool = False,
                  swap: bool = False) -> DepthBatch:
    """Pair ``index`` as one example (no batch axis): flipped, and with the views swapped if ``swap``."""
    pair = flip_pair(pool, index, flip_x, flip_y)
    reference, source = (1, 0) if swap else (0, 1)
    T = np.asarray(se3_inverse(jnp.asarray(pair.T_0to1))) if swap else pair.T_0to1
    T_unit, norm = unit_translation(T)
    return DepthBatch(pair.images[reference], pair.images[source], pair.K, T_unit.astype(np.float32),
                      (pair.depths[reference] / norm).astype(np.float32))


def sample_batch(pool: PairPool, config: DepthTrainConfig, step: int) -> DepthBatch:
    """The batch of ``step``: random pairs, flips and directions, deterministic in ``(seed, step)``."""
    rng = np.random.default_rng((config.seed, step))
    indices = rng.integers(pool.images.shape[0], size=config.batch_size)
    choices = rng.integers(2, size=(config.batch_size, 3)).astype(bool)
    examples = [depth_example(pool, i, *c) for i, c in zip(indices, choices)]
    return DepthBatch(*(np.stack(field) for field in zip(*examples)))


def validation_batches(pool: PairPool, batch_size: int) -> list[DepthBatch]:
    """The reference direction of every pair of ``pool``, unflipped, in batches of at most ``batch_size``."""
    examples = [depth_example(pool, i) for i in range(pool.images.shape[0])]
    return [DepthBatch(*(np.stack(field) for field in zip(*examples[start:start + batch_size])))
            for start in range(0, len(examples), batch_size)]


def depth_l1_loss(depth_pred: jnp.ndarray, depth_gt: jnp.ndarray) -> jnp.ndarray:
    """Mean ``|Z - Z*|`` over the pixels whose ground truth is finite and positive; 0 if there is none."""
    valid = jnp.isfinite(depth_gt) & (depth_gt > 0)
    error = jnp.where(valid, jnp.abs(depth_pred - jnp.where(valid, depth_gt, 0.0)), 0.0)
    return error.sum() / jnp.maximum(valid.sum(), 1)


def wba_depth_proxy(key: jax.Array, depth_gt: jnp.ndarray, noise_std: float, dropout: float) -> jnp.ndarray:
    """Stand-in for the WBA depth at training time: noisy ground truth with holes (0 = unknown)."""
    noise_key, drop_key = jax.random.split(key)
    noisy = depth_gt * jnp.exp(noise_std * jax.random.normal(noise_key, depth_gt.shape, depth_gt.dtype))
    return jnp.where(jax.random.uniform(drop_key, depth_gt.shape) < dropout, 0.0, noisy)


@functools.lru_cache(maxsize=4)
def _jitted_init(network_config: DepthNetConfig):
    return jax.jit(DepthNetwork(network_config).init)


def init_params(network_config: DepthNetConfig, height: int, width: int, seed: int = 0):
    """Fresh network parameters for images of ``height x width`` (the parameters fit any size)."""
    image = jnp.zeros((1, height, width, 3), jnp.float32)
    K = jnp.eye(3, dtype=jnp.float32)[None]
    T = jnp.eye(4, dtype=jnp.float32)[None]
    depth = jnp.ones((1, height, width), jnp.float32)
    return _jitted_init(network_config)(jax.random.PRNGKey(seed), image, image, K, K, T, depth)


def init_train_state(config: DepthTrainConfig) -> dict:
    """Fresh ``{"params", "opt_state", "step"}`` from ``config.seed``."""
    params = init_params(config.network, config.scene.height, config.scene.width, config.seed)
    return {"params": params, "opt_state": make_optimizer(config).init(params), "step": jnp.asarray(0, jnp.int32)}


def _wba_input(config: DepthTrainConfig, key, depth_gt):
    """The proxy WBA depth when the network takes one, else None."""
    if not config.network.use_wba_depth:
        return None
    return wba_depth_proxy(key, depth_gt, config.wba_noise_std, config.wba_dropout)


@functools.lru_cache(maxsize=4)
def make_train_step(config: DepthTrainConfig):
    """A jitted ``(state, batch) -> (state, loss)`` for ``config`` (cached: one compilation per config)."""
    network = DepthNetwork(config.network)
    optimizer = make_optimizer(config)

    def loss_fn(params, batch: DepthBatch, step):
        wba = _wba_input(config, jax.random.fold_in(jax.random.PRNGKey(config.seed), step), batch.depth_r)
        depth = network.apply(params, batch.image_r, batch.image_s, batch.K, batch.K, batch.T, wba)
        return depth_l1_loss(depth, batch.depth_r)

    @jax.jit
    def train_step(state: dict, batch: DepthBatch):
        loss, grads = jax.value_and_grad(loss_fn)(state["params"], batch, state["step"])
        updates, opt_state = optimizer.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        return {"params": params, "opt_state": opt_state, "step": state["step"] + 1}, loss

    return train_step


@functools.lru_cache(maxsize=4)
def _batched_apply(network_config: DepthNetConfig):
    network = DepthNetwork(network_config)
    return jax.jit(lambda params, b, wba: network.apply(params, b.image_r, b.image_s, b.K, b.K, b.T, wba))


def evaluate_depth(params, config: DepthTrainConfig, batches: list[DepthBatch]) -> dict:
    """Mean L1 loss and DeMoN's depth errors (per pair, then averaged) with the ground-truth pose."""
    apply = _batched_apply(config.network)
    losses, errors = [], []
    for batch in batches:
        wba = _wba_input(config, jax.random.PRNGKey(config.seed + VALIDATION_KEY_OFFSET), jnp.asarray(batch.depth_r))
        depth = np.asarray(apply(params, batch, wba))
        for pred, gt in zip(depth, batch.depth_r):
            losses.append(float(depth_l1_loss(pred, gt)))
            errors.append(depth_errors(pred, gt))
    return {"loss": float(np.mean(losses)), "l1_inv": float(np.mean([e.l1_inv for e in errors])),
            "sc_inv": float(np.mean([e.sc_inv for e in errors])),
            "l1_rel": float(np.mean([e.l1_rel for e in errors]))}


def train_depth(config: DepthTrainConfig, checkpoint_path, *, resume_from=None, command: str = "",
                progress: bool = True) -> TrainResult:
    """Train (or continue training) the depth network and write checkpoints to ``checkpoint_path``.

    With ``resume_from`` the state, step, run history and validation log come from that
    checkpoint, whose network configuration must equal ``config.network``; training
    continues to ``config.steps``. Validation runs every ``eval_every`` steps and at the
    end; a checkpoint is written every ``checkpoint_every`` steps and at the end.
    """
    run = TrainingRun(CHECKPOINT_MODEL, DepthNetConfig, config, checkpoint_path, command, init_train_state(config),
                      resume_from)
    state, validation, start_step = run.state, run.validation, run.start_step
    train_pool = render_pool(range(config.train_seed_start, config.train_seed_start + config.num_train_pairs),
                             config.scene, progress, "render training pairs")
    val_pool = render_pool(range(config.val_seed_start, config.val_seed_start + config.num_val_pairs),
                           config.scene, progress, "render validation pairs")
    val_batches = validation_batches(val_pool, config.batch_size)
    train_step = make_train_step(config)

    metadata = None
    bar = tqdm(range(start_step, config.steps), initial=start_step, total=config.steps, desc="train depth",
               disable=not progress)
    for step in bar:
        state, loss = train_step(state, sample_batch(train_pool, config, step))
        done = step + 1
        if done % 10 == 0 or done == config.steps:
            bar.set_postfix(loss=f"{float(loss):.3f}")
        if done % config.eval_every == 0 or done == config.steps:
            result = evaluate_depth(state["params"], config, val_batches)
            validation.append({"step": done, **result})
            bar.write(f"step {done}: " + ", ".join(f"{k} {v:.4g}" for k, v in result.items()))
        if done % config.checkpoint_every == 0 or done == config.steps:
            metadata = run.write(state, done)
    bar.close()
    if metadata is None:  # nothing left to train: the checkpoint is already at config.steps
        metadata = run.write(state, start_step)
    return TrainResult(state, validation, metadata)
