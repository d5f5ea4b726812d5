"""``dtvsfm train MODEL [options]``: train a network; ``MODEL`` is ``flow`` or ``depth``.

``dtvsfm train flow --out PATH`` trains the flow network on synthetic pairs
(:mod:`dtvsfm_jax.train.flow`) and writes ``PATH`` (msgpack) with its JSON sidecar.
Options left out keep the value of the default :class:`FlowTrainConfig`, or with
``--resume CKPT`` the value recorded in that checkpoint's sidecar; training then
continues from its step to ``--steps`` and writes to ``--out`` (default: ``CKPT``).
Each model is its own sub-sub-command, added to :data:`TRAINERS`.
"""

from __future__ import annotations

import argparse
import dataclasses

from dtvsfm_jax.cli.train_depth import DEPTH_TRAINER
from dtvsfm_jax.cli.training_options import (add_training_arguments, given, parse_channels, run_training,
                                             training_overrides)


def _add_flow_arguments(parser) -> None:
    from dtvsfm_jax.train.flow import FlowTrainConfig

    default = FlowTrainConfig()
    net = default.network
    option = add_training_arguments(parser, default)
    option("--stem-channels", int, net.stem_channels, "channels of the stride-2 stem")
    option("--pyramid-channels", parse_channels, net.pyramid_channels, "pyramid channels, finest first")
    option("--decoder-channels", parse_channels, net.decoder_channels, "flow decoder channels")
    option("--uncertainty-channels", parse_channels, net.uncertainty_channels, "uncertainty decoder channels")
    option("--local-radius", int, net.local_radius, "local correlation radius")
    option("--radius", float, net.mixture.radius, "confidence radius R in pixels")
    parser.add_argument("--decode-stem", default=None, action=argparse.BooleanOptionalAction,
                        help=f"also refine the flow at stride 2 on the stem's features (default: {net.decode_stem})")


def flow_config_from_args(args, base):
    """``base`` with the options given on the command line replaced."""
    mixture = dataclasses.replace(base.network.mixture, **given(radius=args.radius))
    network = dataclasses.replace(base.network, mixture=mixture, **given(
        stem_channels=args.stem_channels, pyramid_channels=args.pyramid_channels, decoder_channels=args.decoder_channels,
        uncertainty_channels=args.uncertainty_channels, local_radius=args.local_radius, decode_stem=args.decode_stem))
    return training_overrides(args, base, network)


def _train_flow(args) -> int:
    from dtvsfm_jax.train.flow import FlowTrainConfig, train_flow

    return run_training(args, FlowTrainConfig, flow_config_from_args, train_flow)


#: Model name -> (help, function adding its options, function running it).
TRAINERS = {
    "flow": ("train the uncertainty-aware flow network on synthetic pairs", _add_flow_arguments, _train_flow),
    "depth": DEPTH_TRAINER,
}


def register(subparsers) -> None:
    """Add ``train`` and its per-model sub-commands."""
    parser = subparsers.add_parser("train", help="train a network", description=__doc__.split("\n\n")[0])
    models = parser.add_subparsers(dest="model", metavar="MODEL")
    parser.set_defaults(func=lambda args: parser.print_help() or 2)
    for name, (help_, add_arguments, run) in TRAINERS.items():
        model_parser = models.add_parser(name, help=help_, description=help_)
        add_arguments(model_parser)
        model_parser.set_defaults(func=run)
