"""Progress on stderr, dependency-free: a bar on a terminal, plain lines elsewhere.

On a terminal :func:`progress` redraws ``desc [#####.....] k/n elapsed`` in place. When stderr
is not a terminal (a log file, a pipe, CI), it writes plain lines instead: one when the work
starts, one at most every ``every`` seconds while it runs (with an estimate of the time left)
and one when it ends, so that a long run is never silent. ``quiet=True`` writes nothing.
:func:`note` writes one line (the same ``quiet`` rule).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")

__all__ = ["progress", "note"]


def note(message: str, quiet: bool = False) -> None:
    """Write ``message`` as one line on stderr (flushed), unless ``quiet``."""
    if not quiet:
        sys.stderr.write(message.rstrip("\n") + "\n")
        sys.stderr.flush()


def progress(
    items: Iterable[T],
    total: int | None = None,
    desc: str = "",
    quiet: bool = False,
    every: float = 10.0,
) -> Iterator[T]:
    """Yield ``items``, reporting on stderr how far the loop is (see the module doc).

    Args:
        items: the work, an iterable (its ``len`` is the total when ``total`` is None).
        total: the number of items, when ``items`` has no length.
        desc: what is being done, at the start of each line.
        quiet: write nothing.
        every: seconds between the plain lines' updates (not on a terminal).
    """
    stream = sys.stderr
    tty = hasattr(stream, "isatty") and stream.isatty()
    if total is None:
        try:
            total = len(items)  # type: ignore[arg-type]
        except TypeError:
            total = None
    of = f"/{total}" if total else ""
    t0 = time.perf_counter()
    last = t0
    if not quiet and not tty:
        stream.write(f"{desc}: 0{of} ...\n")
        stream.flush()
    k = 0
    for item in items:
        yield item
        k += 1
        if quiet:
            continue
        now = time.perf_counter()
        el = now - t0
        if tty:
            if total:
                bar = int(30 * k / total)
                stream.write(f"\r{desc} [{'#' * bar}{'.' * (30 - bar)}] {k}/{total} {el:.1f}s")
            else:
                stream.write(f"\r{desc} {k} {el:.1f}s")
            stream.flush()
        elif now - last >= every and (not total or k < total):
            last = now
            left = f", ~{el / k * (total - k):.0f} s left" if total else ""
            stream.write(f"{desc}: {k}{of} ({el:.1f} s{left})\n")
            stream.flush()
    if not quiet:
        el = time.perf_counter() - t0
        stream.write("\n" if tty else f"{desc}: {k}{of} done in {el:.1f} s\n")
        stream.flush()
