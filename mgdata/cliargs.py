"""Argument helpers every package's verbs share: whole-number bounds and one-line usage errors."""

from __future__ import annotations

import argparse
import sys

__all__ = ["at_least", "one_line_errors"]


def at_least(low: int):
    """An argparse ``type`` for a whole number ≥ ``low``, with a message that says so."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be ≥ {low}, got {value}")
        return value
    return parse


def one_line_errors(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Make ``parser`` report a bad flag in one line (argparse prints the whole usage block first)."""
    def error(message: str):
        print(f"{parser.prog}: error: {message} (see {parser.prog} --help)", file=sys.stderr)
        sys.exit(2)
    parser.error = error
    return parser
