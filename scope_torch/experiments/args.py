"""The experiments' command-line primitives: argument types, the one-line CLI error and
stderr logging (below :mod:`.common` and :mod:`.cluster`, which both use them)."""

from __future__ import annotations

import argparse
import sys


class CLIError(ValueError):
    """An error the CLI reports as one line (``scope-torch CMD: error: ...``), exit status 2."""


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1 (argparse names the option in its error)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {v}")
    return v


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
