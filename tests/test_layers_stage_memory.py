"""The layers stage starts by giving the memory the finished pipeline freed back to the
system (the C heap keeps freed pages otherwise, and the layers' rasters come on top)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from semslam.layers_stage import release_freed_memory


def _resident_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc, needs glibc")
def test_freed_heap_pages_go_back_to_the_system() -> None:
    # 96 MB in 64 KB arrays (below the C library's mmap threshold: heap memory), all freed
    # but the last one, which keeps the heap from shrinking by itself
    blocks = [np.ones(8192) for _ in range(1536)]
    last = blocks[-1]
    del blocks
    before = _resident_mb()
    release_freed_memory()
    assert _resident_mb() < before - 48
    assert last.sum() == 8192
