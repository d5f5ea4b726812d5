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

Loss, over the pixels with a ground-truth depth (finite and positive; every pixel of a
synthetic scene), with ``Z*`` the ground truth divided by ``||t||``: ``loss = "l1"``, the
L1 depth loss of the paper (Sec. III-C), or ``"l1_rel"``, the relative error that DeMoN's
L1-rel reports::

    L_l1 = (1 / |V|) sum_{p in V} |Z(p) - Z*(p)|,
    L_l1_rel = (1 / |V|) sum_{p in V} |Z(p) - Z*(p)| / Z*(p).

Depth completion (``network.use_wba_depth``). The network is then fed what the pipeline
gives it at run time: the pose *estimated* by the pipeline and its WBA depth and weight
on the same pairs (:mod:`dtvsfm_jax.train.wba_pairs`, computed once and cached under
``wba_cache_dir``), while the target stays the ground truth. Validation does the same on
the held-out pairs.

Warm start: ``init_from`` names a depth checkpoint whose parameters start the network
(:func:`embed_parameters`: each array is copied into the leading block of the new one,
so the decoder's extra input channels and the gate head keep their fresh initialisation).

Data split, optimiser (gradient clipping, AdamW, warm-up and cosine schedule) and
bookkeeping: :mod:`dtvsfm_jax.train.schedule`, shared with every training loop.

Checkpoints (:mod:`dtvsfm_jax.checkpoints.store`): the state ``{"params", "opt_state",
"step"}`` and a sidecar with the configuration, the step, the command of every run that
contributed (with its wall time), the total training wall time and the validation
results (the mean loss and DeMoN's L1-inv, sc-inv and L1-rel with the ground-truth
pose, or for a completion network with the estimated pose and WBA inputs).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import flax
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
from dtvsfm_jax.train.wba_pairs import WBAPool, flip_wba_pair, pipeline_wba_pool
from solvers.lie import se3_inverse

#: Sidecar field naming what a checkpoint holds.
CHECKPOINT_MODEL = "depth"
#: The training losses (module docstring).
LOSSES = ("l1", "l1_rel")


@dataclasses.dataclass(frozen=True)
class DepthTrainConfig(TrainSchedule):
    """Options of :func:`train_depth`; sizes in pixels, learning rates per step.

    The data split, optimiser and bookkeeping fields are :class:`~.schedule.TrainSchedule`'s
    (with smaller defaults here); ``loss`` is one of :data:`LOSSES`; ``init_from`` a depth
    checkpoint to warm-start from (or None); ``wba_cache_dir`` where a completion
    network's pipeline outputs are cached (module docstring).
    """

    num_train_pairs: int = 64
    num_val_pairs: int = 8
    steps: int = 1200
    eval_every: int = 400
    checkpoint_every: int = 200
    network: DepthNetConfig = DepthNetConfig()
    loss: str = "l1"
    init_from: str | None = None
    wba_cache_dir: str = "out/wba_pairs"

    def __post_init__(self):
        super().__post_init__()
        if self.loss not in LOSSES:
            raise InputError(f"invalid DepthTrainConfig: loss must be one of {LOSSES}, got {self.loss!r}")


class DepthBatch(NamedTuple):
    """Network inputs and targets, batch axis first; depths in units of ``||t||``."""

    image_r: np.ndarray  # (B, H, W, 3)
    image_s: np.ndarray  # (B, H, W, 3)
    K: np.ndarray  # (B, 3, 3), shared by both views
    T: np.ndarray  # (B, 4, 4) the input pose, reference to source, ||t|| = 1 (estimated for a completion network)
    depth_r: np.ndarray  # (B, H, W) ground truth / ||t_gt||
    wba_depth: np.ndarray | None = None  # (B, H, W) the pipeline's WBA depth, unit ||t_est|| = 1; 0 = unobserved
    wba_weight: np.ndarray | None = None  # (B, H, W) its weight; 0 = unobserved


def unit_translation(T: np.ndarray) -> tuple[np.ndarray, float]:
    """``(T with t / ||t||, ||t||)``; InputError for a zero or non-finite translation."""
    norm = float(np.linalg.norm(T[:3, 3]))
    if not (np.isfinite(norm) and norm > 0.0):
        raise InputError(f"the translation of T must be finite and non-zero, got {T[:3, 3]}")
    T = np.array(T, copy=True)
    T[:3, 3] /= norm
    return T, norm


def depth_example(pool: PairPool | WBAPool, index: int, flip_x: bool = False, flip_y: bool = False,
                  swap: bool = False) -> DepthBatch:
    """Pair ``index`` as one example (no batch axis): flipped, and with the views swapped if ``swap``.

    From a :class:`PairPool` the input pose is the ground truth; from a
    :class:`~dtvsfm_jax.train.wba_pairs.WBAPool` it is the pipeline's estimate, with the
    WBA depth and weight of the reference view.
    """
    reference, source = (1, 0) if swap else (0, 1)
    if isinstance(pool, WBAPool):
        pair, T_est, wba_depth, wba_weight = flip_wba_pair(pool, index, flip_x, flip_y)
    else:
        pair = flip_pair(pool, index, flip_x, flip_y)
    T = np.asarray(se3_inverse(jnp.asarray(pair.T_0to1))) if swap else pair.T_0to1
    T_unit, norm = unit_translation(T)
    depth_r = (pair.depths[reference] / norm).astype(np.float32)
    if not isinstance(pool, WBAPool):
        return DepthBatch(pair.images[reference], pair.images[source], pair.K, T_unit.astype(np.float32), depth_r)
    T_input = np.asarray(se3_inverse(jnp.asarray(T_est))) if swap else T_est
    return DepthBatch(pair.images[reference], pair.images[source], pair.K, T_input.astype(np.float32), depth_r,
                      wba_depth[reference], wba_weight[reference])


def num_pairs(pool: PairPool | WBAPool) -> int:
    """The number of pairs of ``pool``."""
    return (pool.pairs if isinstance(pool, WBAPool) else pool).images.shape[0]


def stack_examples(examples: list[DepthBatch]) -> DepthBatch:
    """The examples stacked on a new first (batch) axis."""
    return DepthBatch(*(None if field[0] is None else np.stack(field) for field in zip(*examples)))


def sample_batch(pool: PairPool | WBAPool, config: DepthTrainConfig, step: int) -> DepthBatch:
    """The batch of ``step``: random pairs, flips and directions, deterministic in ``(seed, step)``."""
    rng = np.random.default_rng((config.seed, step))
    indices = rng.integers(num_pairs(pool), size=config.batch_size)
    choices = rng.integers(2, size=(config.batch_size, 3)).astype(bool)
    return stack_examples([depth_example(pool, i, *c) for i, c in zip(indices, choices)])


def validation_batches(pool: PairPool | WBAPool, batch_size: int) -> list[DepthBatch]:
    """The reference direction of every pair of ``pool``, unflipped, in batches of at most ``batch_size``."""
    examples = [depth_example(pool, i) for i in range(num_pairs(pool))]
    return [stack_examples(examples[start:start + batch_size]) for start in range(0, len(examples), batch_size)]


def depth_loss(depth_pred: jnp.ndarray, depth_gt: jnp.ndarray, loss: str = "l1") -> jnp.ndarray:
    """Mean ``|Z - Z*|`` (``"l1"``) or ``|Z - Z*| / Z*`` (``"l1_rel"``) over the pixels whose ground truth
    is finite and positive; 0 if there is none."""
    valid = jnp.isfinite(depth_gt) & (depth_gt > 0)
    target = jnp.where(valid, depth_gt, 1.0)
    error = jnp.abs(depth_pred - target)
    if loss == "l1_rel":
        error = error / target
    return jnp.where(valid, error, 0.0).sum() / jnp.maximum(valid.sum(), 1)


def embed_parameters(fresh, trained):
    """``fresh`` with each array of ``trained`` at the same path copied into its leading block.

    An array of ``trained`` of the same shape replaces its counterpart; one smaller along
    some axes (a convolution given extra input channels) fills the leading slice; paths
    that ``trained`` lacks (new layers) keep their fresh values. ValueError for an array
    larger than its counterpart.
    """
    trained_flat = flax.traverse_util.flatten_dict(flax.core.unfreeze(trained))
    merged = {}
    for path, value in flax.traverse_util.flatten_dict(flax.core.unfreeze(fresh)).items():
        old = trained_flat.get(path)
        if old is not None:
            if old.ndim != value.ndim or any(o > n for o, n in zip(old.shape, value.shape)):
                raise ValueError(f"parameter {'/'.join(path)}: {old.shape} does not fit into {value.shape}")
            value = jnp.asarray(value).at[tuple(slice(0, n) for n in old.shape)].set(old)
        merged[path] = value
    return flax.traverse_util.unflatten_dict(merged)


@functools.lru_cache(maxsize=4)
def _jitted_init(network_config: DepthNetConfig):
    return jax.jit(DepthNetwork(network_config).init)


def init_params(network_config: DepthNetConfig, height: int, width: int, seed: int = 0):
    """Fresh network parameters for images of ``height x width`` (the parameters fit any size)."""
    image = jnp.zeros((1, height, width, 3), jnp.float32)
    K = jnp.eye(3, dtype=jnp.float32)[None]
    T = jnp.eye(4, dtype=jnp.float32)[None]
    depth = jnp.ones((1, height, width), jnp.float32)
    return _jitted_init(network_config)(jax.random.PRNGKey(seed), image, image, K, K, T, depth, depth)


def init_train_state(config: DepthTrainConfig) -> dict:
    """Fresh ``{"params", "opt_state", "step"}`` from ``config.seed`` (warm-started from ``init_from``)."""
    params = init_params(config.network, config.scene.height, config.scene.width, config.seed)
    if config.init_from is not None:
        from dtvsfm_jax.depth.predict import load_depth_model

        params = embed_parameters(params, load_depth_model(config.init_from).params)
    return {"params": params, "opt_state": make_optimizer(config).init(params), "step": jnp.asarray(0, jnp.int32)}


@functools.lru_cache(maxsize=4)
def make_train_step(config: DepthTrainConfig):
    """A jitted ``(state, batch) -> (state, loss)`` for ``config`` (cached: one compilation per config)."""
    network = DepthNetwork(config.network)
    optimizer = make_optimizer(config)

    def loss_fn(params, batch: DepthBatch):
        depth = network.apply(params, batch.image_r, batch.image_s, batch.K, batch.K, batch.T, batch.wba_depth,
                              batch.wba_weight)
        return depth_loss(depth, batch.depth_r, config.loss)

    @jax.jit
    def train_step(state: dict, batch: DepthBatch):
        loss, grads = jax.value_and_grad(loss_fn)(state["params"], batch)
        updates, opt_state = optimizer.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        return {"params": params, "opt_state": opt_state, "step": state["step"] + 1}, loss

    return train_step


@functools.lru_cache(maxsize=4)
def _batched_apply(network_config: DepthNetConfig):
    network = DepthNetwork(network_config)
    return jax.jit(lambda params, b: network.apply(params, b.image_r, b.image_s, b.K, b.K, b.T, b.wba_depth,
                                                   b.wba_weight))


def evaluate_depth(params, config: DepthTrainConfig, batches: list[DepthBatch]) -> dict:
    """Mean loss and DeMoN's depth errors (per pair, then averaged) with the batches' input poses."""
    apply = _batched_apply(config.network)
    losses, errors = [], []
    for batch in batches:
        depth = np.asarray(apply(params, batch))
        for pred, gt in zip(depth, batch.depth_r):
            losses.append(float(depth_loss(pred, gt, config.loss)))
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
    train_seeds = range(config.train_seed_start, config.train_seed_start + config.num_train_pairs)
    val_seeds = range(config.val_seed_start, config.val_seed_start + config.num_val_pairs)
    train_pool = render_pool(train_seeds, config.scene, progress, "render training pairs")
    val_pool = render_pool(val_seeds, config.scene, progress, "render validation pairs")
    if config.network.use_wba_depth:
        val_pool = pipeline_wba_pool(val_pool, val_seeds, config.scene, config.wba_cache_dir, progress=progress,
                                     description="pipeline on validation pairs")
        train_pool = pipeline_wba_pool(train_pool, train_seeds, config.scene, config.wba_cache_dir,
                                       progress=progress, description="pipeline on training pairs")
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
