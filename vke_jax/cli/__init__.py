"""The `vke` command line: one module per subcommand, each with `add_parser` and `run`."""

import argparse
import sys

from . import estimate as _estimate
from . import montecarlo as _montecarlo
from . import reproduce as _reproduce
from . import simulate as _simulate
from . import tune as _tune

# Each subcommand module provides NAME, add_parser(subparsers) and run(args) -> int.
SUBCOMMANDS = [_simulate, _reproduce, _montecarlo, _tune, _estimate]


def build_parser() -> argparse.ArgumentParser:
    """The `vke` argument parser with all subcommands."""
    parser = argparse.ArgumentParser(
        prog="vke",
        description="vke_jax: vehicle state and tire-force estimation (simulate, filter, tune).",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for module in SUBCOMMANDS:
        module.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of `vke`; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except ValueError as err:
        # A user error found before any work: say what is wrong, no traceback.
        print(f"vke {args.command}: error: {err}", file=sys.stderr)
        return 2
