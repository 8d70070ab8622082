"""Sensor faults, applied to a clean run after it is generated.

Each fault is a pure function of the clean streams and its own random stream (seeded
from the run's seed and the fault's name), so turning a fault on changes only the
stream it acts on and no other sensor's noise, and the same seed gives the same faults.
``severity`` scales how often fault events happen (1.0: the documented rates).

Faults (see docs/simulation.md, "Sensor faults"):

``lidar_dropout``       bursts of scans with most beams missing (no return: ``inf``)
``lidar_spurious``      random short returns (dust, rain, a person's legs)
``wheel_slip``          seconds of large slip on one wheel (its encoder over-counts)
``encoder_glitch``      a few samples where one wheel's count jumps and stays offset
``camera_blur``         frames blurred by motion
``camera_overexposure`` frames washed out (saturated)
``camera_missing``      camera frames lost (not in the stream at all)
``stamp_jitter``        lidar and camera stamps jittered, kept strictly increasing
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from datasets_synthetic.errors import SimulationError
from semslam.core.records import (
    NS_PER_S,
    CameraStream,
    EncoderTicks,
    ImageReader,
    LidarScans,
)
from semslam.core.run import Run
from semslam.core.types import IntArray

FAULT_NAMES = (
    "lidar_dropout",
    "lidar_spurious",
    "wheel_slip",
    "encoder_glitch",
    "camera_blur",
    "camera_overexposure",
    "camera_missing",
    "stamp_jitter",
)

#: fault events per minute of run at severity 1
LIDAR_DROPOUT_BURSTS_PER_MIN = 3.0
#: a dropout burst lasts 0.4 to 2 s; in each of its scans this fraction of beams is lost
LIDAR_DROPOUT_SECONDS = (0.4, 2.0)
LIDAR_DROPOUT_FRACTION = (0.6, 0.95)
#: fraction of beams per scan replaced by a spurious return in [range_min, 1.5 m)
LIDAR_SPURIOUS_FRACTION = 0.02
LIDAR_SPURIOUS_MAX_RANGE = 1.5
WHEEL_SLIP_BURSTS_PER_MIN = 2.0
#: a slip burst lasts 1 to 3 s; the slipping wheel over-counts by 30 % to 100 %
WHEEL_SLIP_SECONDS = (1.0, 3.0)
WHEEL_SLIP_EXCESS = (0.3, 1.0)
ENCODER_GLITCHES_PER_MIN = 2.0
#: an encoder glitch adds this many ticks (either sign) to one wheel's count from then on
ENCODER_GLITCH_TICKS = (200, 1000)
#: fraction of camera frames hit by each camera fault
CAMERA_BLUR_FRACTION = 0.2
CAMERA_OVEREXPOSURE_FRACTION = 0.15
CAMERA_MISSING_FRACTION = 0.2
#: blur kernel length (pixels) of a blurred frame; over-exposure gain
CAMERA_BLUR_PIXELS = (7, 15)
CAMERA_OVEREXPOSURE_GAIN = (2.5, 4.0)
#: stamp jitter: Gaussian sigma (s), clipped to 3 sigma
STAMP_JITTER_SIGMA_S = 0.01


def parse_faults(text: str | Iterable[str]) -> tuple[str, ...]:
    """``"lidar_dropout,wheel_slip"`` -> validated names, in the canonical order."""
    parts = text.split(",") if isinstance(text, str) else list(text)
    names = {p.strip() for p in parts if p.strip()}
    unknown = names - set(FAULT_NAMES)
    if unknown:
        raise SimulationError(
            f"unknown sensor fault {sorted(unknown)[0]!r} (choose from {', '.join(FAULT_NAMES)})"
        )
    return tuple(n for n in FAULT_NAMES if n in names)


def fault_rng(seed: int, name: str) -> np.random.Generator:
    """The random stream of one fault: independent of every sensor's and other fault's."""
    return np.random.default_rng(np.random.SeedSequence([seed, 0xFA017, zlib.crc32(name.encode())]))


def apply_faults(run: Run, faults: str | Iterable[str], seed: int, severity: float = 1.0) -> Run:
    """The run with the named faults applied; what each did goes to ``info["faults"]``."""
    names = parse_faults(faults)
    if not names:
        return run
    if not (severity >= 0 and np.isfinite(severity)):
        raise SimulationError(f"simulation.fault_severity must be >= 0, got {severity}")
    report: dict[str, Any] = {}
    for name in names:
        rng = fault_rng(seed, name)
        run, what = _APPLY[name](run, rng, severity)
        report[name] = what
    info = dict(run.info)
    info["faults"] = report
    return replace(run, info=info)


# --- helpers -----------------------------------------------------------------------------


def _bursts(
    rng: np.random.Generator,
    t0: int,
    t1: int,
    per_min: float,
    seconds: tuple[float, float],
    severity: float,
) -> list[tuple[int, int]]:
    """Random ``[start, end)`` intervals (ns): a Poisson number, uniform start times."""
    span_s = max(t1 - t0, 0) / NS_PER_S
    n = int(rng.poisson(per_min * severity * span_s / 60.0))
    starts = np.sort(rng.uniform(t0, t1, n))
    lengths = rng.uniform(seconds[0], seconds[1], n) * NS_PER_S
    return [(int(s), int(s + d)) for s, d in zip(starts, lengths, strict=True)]


def _in_bursts(stamps: IntArray, bursts: list[tuple[int, int]]) -> NDArray[np.bool_]:
    mask = np.zeros(stamps.shape[0], bool)
    for a, b in bursts:
        mask |= (stamps >= a) & (stamps < b)
    return mask


def _pick(rng: np.random.Generator, n: int, fraction: float, severity: float) -> IntArray:
    """Sorted indices of about ``fraction * severity`` of ``n`` items."""
    p = min(fraction * severity, 1.0)
    return np.flatnonzero(rng.random(n) < p)


# --- lidar -------------------------------------------------------------------------------


def _lidar_dropout(run: Run, rng: np.random.Generator, sev: float) -> tuple[Run, dict[str, Any]]:
    lidar = run.lidar
    if lidar is None or len(lidar) == 0:
        return run, {"scans": []}
    st = lidar.stamps
    bursts = _bursts(
        rng, int(st[0]), int(st[-1]), LIDAR_DROPOUT_BURSTS_PER_MIN, LIDAR_DROPOUT_SECONDS, sev
    )
    hit = np.flatnonzero(_in_bursts(st, bursts))
    ranges = np.array(lidar.ranges)
    beams = ranges.shape[1]
    for i in hit.tolist():
        frac = rng.uniform(*LIDAR_DROPOUT_FRACTION)
        lost = rng.random(beams) < frac
        ranges[i, lost] = np.inf
    return replace(run, lidar=LidarScans(lidar.spec, st, ranges)), {"scans": hit.tolist()}


def _lidar_spurious(run: Run, rng: np.random.Generator, sev: float) -> tuple[Run, dict[str, Any]]:
    lidar = run.lidar
    if lidar is None or len(lidar) == 0:
        return run, {"beams": 0}
    ranges = np.array(lidar.ranges)
    p = min(LIDAR_SPURIOUS_FRACTION * sev, 1.0)
    mask = rng.random(ranges.shape) < p
    lo = lidar.spec.range_min
    hi = max(min(LIDAR_SPURIOUS_MAX_RANGE, lidar.spec.range_max), lo)
    short = rng.uniform(lo, hi, ranges.shape).astype(np.float32)
    ranges[mask] = short[mask]
    out = replace(run, lidar=LidarScans(lidar.spec, lidar.stamps, ranges))
    return out, {"beams": int(mask.sum())}


# --- wheels ------------------------------------------------------------------------------


def _rebuild(enc: EncoderTicks, left: IntArray, right: IntArray) -> EncoderTicks:
    return EncoderTicks(enc.stamps, left, right, enc.metres_per_tick, enc.wheel_base)


def _wheel_slip(run: Run, rng: np.random.Generator, sev: float) -> tuple[Run, dict[str, Any]]:
    enc = run.encoders
    if enc is None or len(enc) < 2:
        return run, {"bursts": []}
    st = enc.stamps
    bursts = _bursts(
        rng, int(st[0]), int(st[-1]), WHEEL_SLIP_BURSTS_PER_MIN, WHEEL_SLIP_SECONDS, sev
    )
    counts = [np.array(enc.left), np.array(enc.right)]
    steps = [np.diff(c).astype(np.float64) for c in counts]
    events = []
    for a, b in bursts:
        wheel = int(rng.integers(2))
        excess = float(rng.uniform(*WHEEL_SLIP_EXCESS))
        inside = (st[1:] >= a) & (st[1:] < b)
        steps[wheel][inside] *= 1.0 + excess
        events.append(
            {"start_ns": a, "end_ns": b, "wheel": ("left", "right")[wheel], "excess": excess}
        )
    new = [
        c[0] + np.concatenate([[0], np.round(np.cumsum(s)).astype(np.int64)])
        for c, s in zip(counts, steps, strict=True)
    ]
    return replace(run, encoders=_rebuild(enc, new[0], new[1])), {"bursts": events}


def _encoder_glitch(run: Run, rng: np.random.Generator, sev: float) -> tuple[Run, dict[str, Any]]:
    enc = run.encoders
    if enc is None or len(enc) < 2:
        return run, {"glitches": []}
    n = len(enc)
    span_s = (int(enc.stamps[-1]) - int(enc.stamps[0])) / NS_PER_S
    k = int(rng.poisson(ENCODER_GLITCHES_PER_MIN * sev * span_s / 60.0))
    at = np.sort(rng.integers(1, n, k))
    counts = [np.array(enc.left), np.array(enc.right)]
    events = []
    for i in at.tolist():
        wheel = int(rng.integers(2))
        jump = int(rng.integers(*ENCODER_GLITCH_TICKS)) * int(rng.choice([-1, 1]))
        counts[wheel][i:] += jump
        events.append({"sample": i, "wheel": ("left", "right")[wheel], "ticks": jump})
    return replace(run, encoders=_rebuild(enc, counts[0], counts[1])), {"glitches": events}


# --- camera ------------------------------------------------------------------------------


class _FaultyFrames:
    """A ``CameraStream.reader`` that spoils the frames it was told to (by file index)."""

    def __init__(self, inner: ImageReader, kind: str, params: dict[int, float]) -> None:
        self._inner = inner
        self._kind = kind
        self._params = params

    def __call__(self, path: Path) -> NDArray[np.uint8]:
        img = self._inner(path)
        p = self._params.get(int(Path(path).stem))
        if p is None:
            return img
        if self._kind == "blur":
            return motion_blur(img, int(p))
        return overexpose(img, p)


def motion_blur(img: NDArray[np.uint8], length: int) -> NDArray[np.uint8]:
    """A horizontal box blur of ``length`` pixels (the camera panned during exposure)."""
    f = img.astype(np.float32)
    pad = length // 2
    width = [(0, 0)] * f.ndim
    width[1] = (pad, length - 1 - pad)
    g = np.pad(f, width, mode="edge")
    c = np.cumsum(g, axis=1, dtype=np.float64)
    c = np.concatenate([np.zeros_like(c[:, :1]), c], axis=1)
    out = (c[:, length:] - c[:, :-length]) / length
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def overexpose(img: NDArray[np.uint8], gain: float) -> NDArray[np.uint8]:
    """Too long an exposure: brightness times ``gain``, saturated at 255."""
    return np.clip(img.astype(np.float32) * gain, 0, 255).astype(np.uint8)


def _camera_spoil(
    run: Run, rng: np.random.Generator, sev: float, kind: str
) -> tuple[Run, dict[str, Any]]:
    cams: dict[str, CameraStream] = {}
    report: dict[str, list[int]] = {}
    for name in sorted(run.cameras):
        cam = run.cameras[name]
        if kind == "blur":
            idx = _pick(rng, len(cam), CAMERA_BLUR_FRACTION, sev)
            lo, hi = CAMERA_BLUR_PIXELS
            vals: list[float] = rng.integers(lo, hi + 1, idx.shape[0]).astype(float).tolist()
        else:
            idx = _pick(rng, len(cam), CAMERA_OVEREXPOSURE_FRACTION, sev)
            vals = np.asarray(rng.uniform(*CAMERA_OVEREXPOSURE_GAIN, idx.shape[0])).tolist()
        params = {int(Path(cam.paths[i]).stem): v for i, v in zip(idx.tolist(), vals, strict=True)}
        reader = _FaultyFrames(cam.reader, kind, params)
        cams[name] = CameraStream(cam.name, cam.model, cam.stamps, cam.paths, reader)
        report[name] = idx.tolist()
    return replace(run, cameras={**run.cameras, **cams}), {"frames": report}


def _camera_blur(run: Run, rng: np.random.Generator, sev: float) -> tuple[Run, dict[str, Any]]:
    return _camera_spoil(run, rng, sev, "blur")


def _camera_overexposure(
    run: Run, rng: np.random.Generator, sev: float
) -> tuple[Run, dict[str, Any]]:
    return _camera_spoil(run, rng, sev, "overexposure")


def _camera_missing(run: Run, rng: np.random.Generator, sev: float) -> tuple[Run, dict[str, Any]]:
    cams: dict[str, CameraStream] = {}
    report: dict[str, list[int]] = {}
    for name in sorted(run.cameras):
        cam = run.cameras[name]
        lost = _pick(rng, len(cam), CAMERA_MISSING_FRACTION, sev)
        keep = np.setdiff1d(np.arange(len(cam)), lost)
        paths = tuple(cam.paths[i] for i in keep.tolist())
        cams[name] = CameraStream(cam.name, cam.model, cam.stamps[keep], paths, cam.reader)
        report[name] = lost.tolist()
    return replace(run, cameras={**run.cameras, **cams}), {"frames": report}


# --- time stamps -------------------------------------------------------------------------


def jitter_stamps(stamps: IntArray, rng: np.random.Generator, sigma_s: float) -> IntArray:
    """Stamps plus clipped Gaussian jitter, then made strictly increasing (each stamp at
    least 1 ns after the previous one, as a driver that never repeats a stamp does)."""
    n = stamps.shape[0]
    sigma = sigma_s * NS_PER_S
    jit = np.clip(rng.standard_normal(n) * sigma, -3 * sigma, 3 * sigma)
    out = np.maximum(stamps.astype(np.int64) + np.rint(jit).astype(np.int64), 0)
    # strictly increasing: out[i] >= out[i-1] + 1  <=>  out[i] - i non-decreasing
    ramp = np.arange(n, dtype=np.int64)
    return np.maximum.accumulate(out - ramp) + ramp


def _stamp_jitter(run: Run, rng: np.random.Generator, sev: float) -> tuple[Run, dict[str, Any]]:
    sigma = STAMP_JITTER_SIGMA_S * sev
    report: dict[str, float] = {}
    lidar = run.lidar
    if lidar is not None and len(lidar):
        st = jitter_stamps(lidar.stamps, rng, sigma)
        report["lidar_max_abs_ns"] = float(np.max(np.abs(st - lidar.stamps)))
        lidar = LidarScans(lidar.spec, st, lidar.ranges)
    cams: dict[str, CameraStream] = {}
    for name in sorted(run.cameras):
        cam = run.cameras[name]
        st = jitter_stamps(cam.stamps, rng, sigma)
        report[f"camera_{name}_max_abs_ns"] = (
            float(np.max(np.abs(st - cam.stamps))) if len(cam) else 0.0
        )
        cams[name] = CameraStream(cam.name, cam.model, st, cam.paths, cam.reader)
    return replace(run, lidar=lidar, cameras={**run.cameras, **cams}), report


_APPLY = {
    "lidar_dropout": _lidar_dropout,
    "lidar_spurious": _lidar_spurious,
    "wheel_slip": _wheel_slip,
    "encoder_glitch": _encoder_glitch,
    "camera_blur": _camera_blur,
    "camera_overexposure": _camera_overexposure,
    "camera_missing": _camera_missing,
    "stamp_jitter": _stamp_jitter,
}
