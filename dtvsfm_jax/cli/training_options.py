"""What ``dtvsfm train flow`` and ``dtvsfm train depth`` share: options, overrides, the run.

Every training option defaults to ``None`` on the command line, meaning "keep the value
of the base configuration" (the default config, or with ``--resume CKPT`` the config
recorded in that checkpoint's sidecar); :func:`training_overrides` returns only the
options that were given.
"""

from __future__ import annotations

import dataclasses
import shlex
import sys

from dtvsfm_jax.errors import InputError


def parse_channels(text: str) -> tuple[int, ...]:
    """``"16,24,32"`` -> ``(16, 24, 32)``; InputError unless positive integers."""
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        values = ()
    if not values or min(values) < 1:
        raise InputError(f"channel list {text!r} must be comma-separated positive integers, e.g. 16,24,32")
    return values


def add_training_arguments(parser, default):
    """Add the options every trainer has; returns ``option(flag, type, current, help)`` for more."""

    def option(flag, type_, current, help_):
        if type_ is parse_channels:
            current = ",".join(map(str, current))
        parser.add_argument(flag, type=type_, default=None, help=f"{help_} (default: {current})")

    parser.add_argument("--out", default=None, help="checkpoint to write (.msgpack; the .json sidecar goes beside it)")
    parser.add_argument("--resume", default=None, help="checkpoint to continue from")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    option("--steps", int, default.steps, "total optimiser steps")
    option("--batch-size", int, default.batch_size, "pairs per batch")
    option("--width", int, default.scene.width, "width of the synthetic images")
    option("--height", int, default.scene.height, "height of the synthetic images")
    option("--learning-rate", float, default.learning_rate, "peak learning rate")
    option("--final-learning-rate-ratio", float, default.final_learning_rate_ratio, "final / peak learning rate")
    option("--warmup-steps", int, default.warmup_steps, "linear warm-up steps")
    option("--weight-decay", float, default.weight_decay, "AdamW weight decay")
    option("--clip-norm", float, default.clip_norm, "global gradient-norm clip")
    option("--train-pairs", int, default.num_train_pairs, "number of training seeds")
    option("--val-pairs", int, default.num_val_pairs, "number of held-out validation seeds")
    option("--eval-every", int, default.eval_every, "validate every N steps")
    option("--checkpoint-every", int, default.checkpoint_every, "write a checkpoint every N steps")
    option("--seed", int, default.seed, "seed of the initialisation and the batch order")
    return option


def given(**values) -> dict:
    """The entries whose value is not ``None`` (the options given on the command line)."""
    return {k: v for k, v in values.items() if v is not None}


def training_overrides(args, base, network):
    """``base`` with the common options given and with ``network`` as its network config."""
    scene = dataclasses.replace(base.scene, **given(width=args.width, height=args.height))
    return dataclasses.replace(base, network=network, scene=scene, **given(
        steps=args.steps, batch_size=args.batch_size, learning_rate=args.learning_rate,
        final_learning_rate_ratio=args.final_learning_rate_ratio, warmup_steps=args.warmup_steps,
        weight_decay=args.weight_decay, clip_norm=args.clip_norm, num_train_pairs=args.train_pairs,
        num_val_pairs=args.val_pairs, eval_every=args.eval_every, checkpoint_every=args.checkpoint_every,
        seed=args.seed))


def run_training(args, config_class, config_from_args, train) -> int:
    """Resolve the config (default or resumed, then the options), train, report; exit status."""
    from dtvsfm_jax.checkpoints.store import load_metadata

    if args.out is None and args.resume is None:
        raise InputError("--out: give the checkpoint to write (or --resume CKPT to continue one)")
    base = config_class.from_dict(load_metadata(args.resume)["config"]) if args.resume else config_class()
    config = config_from_args(args, base)
    out = args.out if args.out is not None else args.resume
    command = "dtvsfm " + shlex.join(sys.argv[1:])
    result = train(config, out, resume_from=args.resume, command=command, progress=not args.no_progress)
    last = result.validation[-1] if result.validation else {}
    print(f"step {result.metadata['step']}: checkpoint written to {out} "
          f"(training wall time {result.metadata['train_wall_time_s']} s); "
          + ", ".join(f"{k} {v:.4g}" for k, v in last.items() if isinstance(v, float)))
    return 0
