"""Progress reporting for long work: library code calls a callback, only the CLI draws."""

from __future__ import annotations

from collections.abc import Callable

#: ``progress(done, total)``; ``total`` may be 0 when unknown
ProgressFn = Callable[[int, int], None]


def no_progress(done: int, total: int) -> None:
    """The default callback: report nothing."""
