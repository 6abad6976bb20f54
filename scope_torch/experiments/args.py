"""The experiments' command-line primitives: argument types, the one-line CLI error,
stderr logging and the help formatter (below :mod:`.common` and :mod:`.cluster`, which both use
them; no torch here, so a command's parser is built without it)."""

from __future__ import annotations

import argparse
import sys


class CLIError(ValueError):
    """An error the CLI reports as one line (``scope-torch CMD: error: ...``), exit status 2."""


def _int_at_least(text: str, lo: int) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= {lo}, got {text!r}") from None
    if v < lo:
        raise argparse.ArgumentTypeError(f"must be an integer >= {lo}, got {v}")
    return v


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1 (argparse names the option in its error)."""
    return _int_at_least(text, 1)


def nonnegative_int(text: str) -> int:
    """argparse type: an integer >= 0 (argparse names the option in its error)."""
    return _int_at_least(text, 0)


def positive_ints(text: str) -> tuple[int, ...]:
    """argparse type: comma-separated integers >= 1 (``"10,20"`` -> ``(10, 20)``)."""
    try:
        v = tuple(int(x) for x in str(text).split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must be comma-separated integers >= 1, got {text!r}"
        ) from None
    if not v or any(x < 1 for x in v):
        raise argparse.ArgumentTypeError(f"must be comma-separated integers >= 1, got {text!r}")
    return v


def log(quiet: bool, msg: str) -> None:
    """``msg`` on stderr unless ``quiet``."""
    if not quiet:
        print(msg, file=sys.stderr, flush=True)


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Descriptions kept as written; an option's default shown when it has one (not None or
    False)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        d = action.default
        if "%(default)" in text or d is None or d is False or d is argparse.SUPPRESS:
            return text
        if action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            text += " (default: %(default)s)"
        return text


def formatter() -> type[argparse.HelpFormatter]:
    """The experiments' help formatter (``formatter_class=``): defaults shown where set,
    descriptions kept as written."""
    return _Formatter
