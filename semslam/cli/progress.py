"""A plain stderr progress bar (no dependency); silent when stderr is not a terminal
unless forced, so logs and CI output stay clean."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class ProgressBar:
    def __init__(
        self,
        label: str,
        stream: TextIO | None = None,
        enabled: bool | None = None,
        min_interval: float = 0.1,
        statuses: bool = False,
    ) -> None:
        self.label = label
        self.stream = stream or sys.stderr
        self.enabled = self.stream.isatty() if enabled is None else enabled
        #: write the status lines of a long run (:meth:`status`), also when the bar is off
        self.statuses = statuses
        self.min_interval = min_interval
        self._last = 0.0
        self._start = time.monotonic()
        self._shown = False

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if done < total and now - self._last < self.min_interval:
            return
        self._last = now
        elapsed = now - self._start
        if total > 0:
            frac = min(1.0, done / total)
            bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
            eta = f" eta {elapsed / frac - elapsed:5.1f}s" if 0 < frac < 1 else ""
            text = f"\r{self.label} [{bar}] {100 * frac:5.1f}% {elapsed:6.1f}s{eta}"
        else:
            text = f"\r{self.label} {done} {elapsed:6.1f}s"
        self.stream.write(text)
        self.stream.flush()
        self._shown = True

    def status(self, line: str) -> None:
        """A long run's status line (``semslam.pipeline.StatusProgress``), on a line of
        its own above the bar (a redirected stderr gets it too: that is where a run of
        hours is watched)."""
        if not self.statuses:
            return
        clear = "\r\033[K" if self.enabled and self._shown else ""
        self.stream.write(f"{clear}{self.label}: {line}\n")
        self.stream.flush()
        self._last = 0.0  # redraw the bar on the next call

    def close(self) -> None:
        if self.enabled and self._shown:
            self.stream.write("\n")
            self.stream.flush()

    def __enter__(self) -> ProgressBar:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
