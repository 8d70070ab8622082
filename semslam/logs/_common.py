"""Helpers shared by the log loaders."""

from __future__ import annotations

import numpy as np

from semslam.core.errors import FormatError
from semslam.core.types import FloatArray, IntArray


class LogFormatError(FormatError):
    """A real log is missing, truncated or malformed; the message names file and line."""


def seconds_to_ns(t: FloatArray) -> IntArray:
    return np.round(np.asarray(t, dtype=np.float64) * 1e9).astype(np.int64)


def strictly_increasing(stamps: IntArray, name: str) -> IntArray:
    """Indices of the samples to keep so that stamps increase strictly (later duplicates and
    samples that go back in time are dropped); raises when nothing sensible remains."""
    keep = [0] if stamps.size else []
    last = stamps[0] if stamps.size else 0
    for i in range(1, stamps.size):
        if stamps[i] > last:
            keep.append(i)
            last = stamps[i]
    if stamps.size and len(keep) < 0.5 * stamps.size:
        raise LogFormatError(f"{name}: timestamps out of order in more than half of the samples")
    return np.asarray(keep, dtype=np.int64)
