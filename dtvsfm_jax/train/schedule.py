"""What every training loop shares: the data split, the optimiser and its schedule, the bookkeeping.

Data: ``num_train_pairs`` synthetic pairs of ``scene`` from seed ``train_seed_start`` on,
``num_val_pairs`` held-out pairs from ``val_seed_start`` on (the two seed ranges must not
overlap), batches of ``batch_size``.

Optimiser (:func:`make_optimizer`): the gradient is clipped to global norm
``clip_norm``, then AdamW with weight decay ``weight_decay`` on the learning rate::

    lr(k) = learning_rate * k / warmup_steps                      k < warmup_steps
    lr(k) = cosine decay from learning_rate to learning_rate * final_learning_rate_ratio
            at k = steps                                          afterwards

``steps`` is the total number of optimiser steps (a resumed run continues to it);
validation runs every ``eval_every`` steps and a checkpoint is written every
``checkpoint_every`` steps; ``seed`` seeds the parameters and the batch order.
"""

from __future__ import annotations

import dataclasses
import optax

from dtvsfm_jax.data.synthetic import SceneConfig
from dtvsfm_jax.errors import InputError


@dataclasses.dataclass(frozen=True)
class TrainSchedule:
    """The shared settings of a training run (module docstring).

    A model's configuration extends it with its own fields, among them ``network``: the
    network's configuration, a dataclass with a ``from_dict`` of its own.
    """

    scene: SceneConfig = SceneConfig(width=96, height=72)
    num_train_pairs: int = 160
    num_val_pairs: int = 16
    train_seed_start: int = 0
    val_seed_start: int = 1_000_000
    batch_size: int = 4
    steps: int = 1500
    learning_rate: float = 2e-3
    final_learning_rate_ratio: float = 0.05
    warmup_steps: int = 50
    weight_decay: float = 1e-4
    clip_norm: float = 1.0
    eval_every: int = 500
    checkpoint_every: int = 250
    seed: int = 0

    def __post_init__(self):
        train = range(self.train_seed_start, self.train_seed_start + self.num_train_pairs)
        val = range(self.val_seed_start, self.val_seed_start + self.num_val_pairs)
        checks = [
            (self.num_train_pairs >= 1 and self.num_val_pairs >= 1, "num_train_pairs and num_val_pairs must be >= 1"),
            (max(train.start, val.start) >= min(train.stop, val.stop),
             f"training seeds {train} and validation seeds {val} overlap"),
            (self.batch_size >= 1 and self.steps >= 1, "batch_size and steps must be >= 1"),
            (self.learning_rate > 0 and 0 <= self.final_learning_rate_ratio <= 1, "bad learning-rate schedule"),
            (self.warmup_steps >= 0, "warmup_steps must be non-negative"),
            (self.weight_decay >= 0 and self.clip_norm > 0, "weight_decay >= 0 and clip_norm > 0 required"),
            (self.eval_every >= 1 and self.checkpoint_every >= 1, "eval_every and checkpoint_every must be >= 1"),
        ]
        for ok, message in checks:
            if not ok:
                raise InputError(f"invalid {type(self).__name__}: {message}")

    @classmethod
    def from_dict(cls, values: dict):
        """Inverse of :func:`dataclasses.asdict` after a JSON round trip (lists become tuples)."""
        values = dict(values)
        network_config = type(next(f.default for f in dataclasses.fields(cls) if f.name == "network"))
        network = network_config.from_dict(values.pop("network"))
        scene = SceneConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.pop("scene").items()})
        return cls(network=network, scene=scene, **values)


def make_optimizer(config: TrainSchedule) -> optax.GradientTransformation:
    """Gradient clipping then AdamW on the warm-up + cosine schedule of the module docstring."""
    schedule = optax.warmup_cosine_decay_schedule(
        init_value=0.0 if config.warmup_steps else config.learning_rate,
        peak_value=config.learning_rate,
        warmup_steps=config.warmup_steps,
        decay_steps=max(config.steps, config.warmup_steps + 1),
        end_value=config.learning_rate * config.final_learning_rate_ratio,
    )
    return optax.chain(optax.clip_by_global_norm(config.clip_norm),
                       optax.adamw(schedule, weight_decay=config.weight_decay))
