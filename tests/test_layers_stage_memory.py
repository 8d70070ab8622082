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


def test_layers_stage_gives_pages_back_after_occupancy_and_classification(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # the occupancy's submap tiles (50 MB on park's hour) and the cue stack are freed
    # before the next raster is made: without the calls the bundle's save was the peak
    import semslam.layers_stage as ls
    from datasets_synthetic import simulate
    from semslam.config import SemslamConfig
    from semslam.pipeline import Pipeline

    run = simulate("office", platform="ground", duration_s=6.0, seed=2)
    cfg = SemslamConfig()
    result = Pipeline(cfg).run(run)
    calls: list[str] = []
    for name in ("build_occupancy", "build_cues", "classify_cues", "release_freed_memory"):
        original = getattr(ls, name)

        def traced(*a: object, _f: object = original, _n: str = name, **k: object) -> object:
            out = _f(*a, **k)  # type: ignore[operator]
            calls.append(_n)
            return out

        monkeypatch.setattr(ls, name, traced)
    layers = ls.semantic_layers(run, result, cfg)
    assert layers.observed.any()
    assert calls == [
        "release_freed_memory",
        "build_occupancy",
        "release_freed_memory",
        "build_cues",
        "classify_cues",
        "release_freed_memory",
    ]
