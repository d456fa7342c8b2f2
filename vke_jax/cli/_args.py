"""Argument parsers shared by several subcommands."""

import argparse


def parse_offsets(text: str) -> tuple[float, ...]:
    """Parse a comma-separated list of initial offsets e, e.g. "0.1,0.3,0.5,1"."""
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"offsets must be numbers like 0.1,0.3: {err}") from None
    if not values:
        raise argparse.ArgumentTypeError("give at least one offset")
    return values


def parse_names(text: str) -> tuple[str, ...]:
    """Parse a comma-separated list of names, e.g. "nd,ls" (blanks dropped)."""
    values = tuple(v.strip() for v in text.split(",") if v.strip())
    if not values:
        raise argparse.ArgumentTypeError("give at least one name")
    return values
