"""``dtvsfm train depth [options]``: train the pose-conditioned depth network.

``dtvsfm train depth --out PATH`` trains :mod:`dtvsfm_jax.depth.network` on synthetic
pairs with the ground-truth pose (:mod:`dtvsfm_jax.train.depth`) and writes ``PATH``
(msgpack) with its JSON sidecar; with ``--use-wba-depth`` it trains the completion
network on the pipeline's own pose and WBA output for those pairs (computed on first use
and cached under ``--wba-cache-dir``), warm-started from ``--init-from CKPT`` if given.
Options left out keep the value of the default
:class:`DepthTrainConfig`, or with ``--resume CKPT`` the value recorded in that
checkpoint's sidecar; training then continues from its step to ``--steps`` and writes
to ``--out`` (default: ``CKPT``). :data:`DEPTH_TRAINER` is the entry of
:data:`dtvsfm_jax.cli.train.TRAINERS`.
"""

from __future__ import annotations

import dataclasses

from dtvsfm_jax.cli.training_options import (add_training_arguments, given, parse_channels, run_training,
                                             training_overrides)


def add_depth_arguments(parser) -> None:
    """The options of ``dtvsfm train depth``."""
    from dtvsfm_jax.train.depth import LOSSES, DepthTrainConfig

    default = DepthTrainConfig()
    net = default.network
    option = add_training_arguments(parser, default)
    option("--encoder-channels", parse_channels, net.encoder_channels, "encoder channels, finest first")
    option("--decoder-channels", parse_channels, net.decoder_channels, "decoder channels, finest first")
    option("--attention-level", int, net.attention_level, "encoder level of the epipolar attention (1 = stride 2)")
    option("--attention-channels", int, net.attention_channels, "width of the attention's queries, keys, values")
    option("--num-depths", int, net.num_depths, "depth hypotheses along each epipolar line")
    option("--min-depth", float, net.min_depth, "nearest hypothesis, in units of ||t||")
    option("--max-depth", float, net.max_depth, "farthest hypothesis, in units of ||t||")
    parser.add_argument("--use-wba-depth", action="store_true", default=None,
                        help="train the completion network: the pipeline's WBA depth and weight as inputs")
    parser.add_argument("--loss", choices=LOSSES, default=None, help=f"training loss (default: {default.loss})")
    parser.add_argument("--init-from", default=None, help="depth checkpoint whose parameters start the network")
    option("--wba-cache-dir", str, default.wba_cache_dir, "cache of the pipeline's WBA output on the training pairs")


def depth_config_from_args(args, base):
    """``base`` with the options given on the command line replaced."""
    network = dataclasses.replace(base.network, **given(
        encoder_channels=args.encoder_channels, decoder_channels=args.decoder_channels,
        attention_level=args.attention_level, attention_channels=args.attention_channels,
        num_depths=args.num_depths, min_depth=args.min_depth, max_depth=args.max_depth,
        use_wba_depth=args.use_wba_depth))
    config = training_overrides(args, base, network)
    return dataclasses.replace(config, **given(loss=args.loss, init_from=args.init_from,
                                               wba_cache_dir=args.wba_cache_dir))


def train_depth_command(args) -> int:
    """Run ``dtvsfm train depth``; returns the exit status."""
    from dtvsfm_jax.train.depth import DepthTrainConfig, train_depth

    return run_training(args, DepthTrainConfig, depth_config_from_args, train_depth)


#: ``(help, function adding the options, function running it)`` of ``dtvsfm train depth``.
DEPTH_TRAINER = ("train the pose-conditioned depth network on synthetic pairs", add_depth_arguments,
                 train_depth_command)
