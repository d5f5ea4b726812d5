"""Entry point of the ``dtvsfm`` command.

Each sub-command lives in its own module of this package and exposes
``register(subparsers)``, which adds its parser and sets ``func`` (a callable taking the
parsed arguments and returning an exit status). Bad input raises
:class:`dtvsfm_jax.errors.InputError`; it is printed as one line and the exit status is 2.
Before a command runs, JAX's persistent compilation cache is turned on unless the global
option ``--no-compile-cache`` says otherwise (:mod:`.compile_cache`).
"""

from __future__ import annotations

import argparse
import sys

from dtvsfm_jax.cli.compile_cache import CACHE_DIR_ENV, DISABLE_ENV, compile_cache_dir, configure_compile_cache
from dtvsfm_jax.errors import InputError

#: Sub-command modules, in the order ``dtvsfm --help`` lists them.
COMMAND_MODULES = ("demo", "run", "synth", "train", "eval")


def build_parser() -> argparse.ArgumentParser:
    """The top-level parser with every registered sub-command."""
    import importlib

    parser = argparse.ArgumentParser(
        prog="dtvsfm",
        description="Dense two-view structure from motion with a differentiable weighted bundle adjustment.",
    )
    parser.add_argument("--no-compile-cache", action="store_true",
                        help=f"do not read or write JAX's persistent compilation cache ({compile_cache_dir()}, "
                             f"moved by {CACHE_DIR_ENV}); also {DISABLE_ENV}=1")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(f"dtvsfm_jax.cli.{name}").register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run ``dtvsfm`` with ``argv`` (default: ``sys.argv[1:]``); returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    configure_compile_cache(args.no_compile_cache)
    try:
        return int(args.func(args) or 0)
    except InputError as error:
        print(f"dtvsfm: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("dtvsfm: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
