"""A dependency-free progress bar on stderr, silent when stderr is not a terminal or quiet."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")


def progress(
    items: Iterable[T], total: int | None = None, desc: str = "", quiet: bool = False
) -> Iterator[T]:
    """Yield ``items``, drawing ``desc [#####.....] k/n elapsed`` on stderr while it runs."""
    stream = sys.stderr
    show = not quiet and hasattr(stream, "isatty") and stream.isatty()
    if total is None:
        try:
            total = len(items)  # type: ignore[arg-type]
        except TypeError:
            total = None
    t0 = time.perf_counter()
    k = 0
    for item in items:
        yield item
        k += 1
        if show:
            el = time.perf_counter() - t0
            if total:
                bar = int(30 * k / total)
                stream.write(f"\r{desc} [{'#' * bar}{'.' * (30 - bar)}] {k}/{total} {el:.1f}s")
            else:
                stream.write(f"\r{desc} {k} {el:.1f}s")
            stream.flush()
    if show:
        stream.write("\n")
        stream.flush()
