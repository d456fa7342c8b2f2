"""The `vke` command line: one module per subcommand, each with `add_parser` and `run`."""

import argparse
import sys

from ..compilation_cache import cli_compilation_cache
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
        sub.choices[module.NAME].add_argument(
            "--no-compile-cache", action="store_true",
            help="don't use the persistent compilation cache (default: on, in "
            "$VKE_JAX_CACHE_DIR or ~/.cache/vke_jax/xla; VKE_JAX_NO_CACHE=1 also turns it off)",
        )  # fmt: skip
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of `vke`; returns the process exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    # Before the command compiles anything: a second run of the same configuration then
    # loads its programs from disk instead of compiling them again.
    cli_compilation_cache(disabled=args.no_compile_cache)
    try:
        return int(args.run(args) or 0)
    except ValueError as err:
        # A user error found before any work: say what is wrong, no traceback.
        print(f"vke {args.command}: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        # A file that cannot be read or written (permissions, a full disk, a directory
        # where a file was expected): name it; the outputs were written atomically, so
        # nothing half-written is left behind.
        where = f" {err.filename!r}" if err.filename else ""
        print(f"vke {args.command}: error: cannot use{where}: {err.strerror or err}; check "
              "the path and its permissions.", file=sys.stderr)  # fmt: skip
        return 2
