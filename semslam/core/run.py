"""The run folder: ``run.json`` plus one ``.npz`` per stream, camera frames as PNG.

``Run.save(path)`` writes the whole folder atomically; :func:`load_run` validates every
member and raises :class:`RunFormatError` naming the file and the field.
"""

from __future__ import annotations

import functools
import json
import zipfile
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from semslam.core.atomic import atomic_directory, npz_bytes
from semslam.core.errors import RunFormatError, SemslamError
from semslam.core.grid import GridSpec
from semslam.core.mapped import npy_header, npz_mapped, release_pages
from semslam.core.png import encode_png, read_png
from semslam.core.records import (
    CHUNK_SAMPLES,
    CameraModel,
    CameraStream,
    EncoderStream,
    EncoderTicks,
    LidarScans,
    LidarSpec,
    PositionFixes,
    Trajectory,
    VelocitySamples,
    stamps_array,
)
from semslam.core.se2 import Pose2
from semslam.core.truth import GroundTruth, LandmarkTable
from semslam.core.types import FloatArray, IntArray

RUN_SCHEMA_VERSION = 1
SUPPORTED_RUN_SCHEMAS = (1,)
PLATFORMS = ("ground", "aerial")


@dataclass(frozen=True, slots=True)
class AltimeterSamples:
    """Height above ground (m), e.g. an aerial robot's barometer or rangefinder."""

    stamps: IntArray
    altitude: FloatArray

    def __post_init__(self) -> None:
        from semslam.core.checks import as_array

        object.__setattr__(self, "stamps", stamps_array(self.stamps, "altimeter.stamps"))
        object.__setattr__(
            self, "altitude", as_array(self.altitude, (self.stamps.shape[0],), "altimeter.altitude")
        )

    def __len__(self) -> int:
        return int(self.stamps.shape[0])


@dataclass(frozen=True)
class Run:
    """One robot's recording. Every stream is optional; synthetic runs carry ``truth``."""

    platform: str
    robot: str = "robot"
    seed: int | None = None
    world: str | None = None
    encoders: EncoderTicks | None = None
    #: the encoders left on disk and read in pieces (``load_run(path, stream=True)``);
    #: a run has at most one of ``encoders`` and ``encoder_stream``
    encoder_stream: EncoderStream | None = None
    velocities: VelocitySamples | None = None
    #: dead-reckoned ``odom_from_base`` poses (logs without encoders, aerial odometry)
    odometry: Trajectory | None = None
    lidar: LidarScans | None = None
    cameras: Mapping[str, CameraStream] = field(default_factory=dict)
    altimeter: AltimeterSamples | None = None
    truth: GroundTruth | None = None
    #: position-only reference fixes (GPS) for real logs, in the same world frame as truth
    reference: PositionFixes | None = None
    #: free-form provenance (source file, simulator settings); JSON-serialisable
    info: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.platform not in PLATFORMS:
            raise RunFormatError(f"run: platform must be one of {PLATFORMS}, got {self.platform!r}")
        if self.encoders is not None and self.encoder_stream is not None:
            raise RunFormatError("run: give the encoders in memory or as a stream, not both")

    def duration_ns(self) -> int:
        first, last = [], []
        for stamps in self._all_stamps():
            if stamps.size:
                first.append(int(stamps[0]))
                last.append(int(stamps[-1]))
        if self.encoder_stream is not None and len(self.encoder_stream):
            first.append(self.encoder_stream.first_stamp)
            last.append(self.encoder_stream.last_stamp)
        return max(last) - min(first) if first else 0

    def _all_stamps(self) -> list[IntArray]:
        out = [
            s.stamps
            for s in (
                self.encoders,
                self.velocities,
                self.odometry,
                self.lidar,
                self.altimeter,
                self.reference,
            )
            if s is not None
        ]
        out += [c.stamps for c in self.cameras.values()]
        return out

    def sensors(self) -> list[str]:
        names = [
            n
            for n in ("encoders", "velocities", "odometry", "lidar", "altimeter")
            if getattr(self, n) is not None or (n == "encoders" and self.encoder_stream is not None)
        ]
        return names + [f"camera:{c}" for c in self.cameras]

    def save(
        self,
        path: str | Path,
        frame_source: Mapping[str, Callable[[int], NDArray[np.uint8]]] | None = None,
    ) -> Path:
        """Write the run folder atomically and return its path."""
        return save_run(self, path)


# --- writing ---------------------------------------------------------------------------------


def _pose_list(p: Pose2) -> list[float]:
    return [p.x, p.y, p.theta]


def camera_model_to_json(m: CameraModel) -> dict[str, Any]:
    return {
        "width": m.width,
        "height": m.height,
        "fx": m.fx,
        "fy": m.fy,
        "cx": m.cx,
        "cy": m.cy,
        "distortion": m.distortion.tolist(),
        "robot_from_camera": m.robot_from_camera.tolist(),
        "rate_hz": m.rate_hz,
    }


def save_run(run: Run, path: str | Path) -> Path:
    target = Path(path)
    sensors: dict[str, Any] = {}
    with atomic_directory(target) as tmp:

        def put(name: str, arrays: Mapping[str, np.ndarray]) -> None:
            (tmp / name).write_bytes(npz_bytes(arrays))

        if run.encoders is not None or run.encoder_stream is not None:
            e = run.encoders if run.encoders is not None else run.encoder_stream.load()  # type: ignore[union-attr]
            put("encoders.npz", {"stamps": e.stamps, "left": e.left, "right": e.right})
            sensors["encoders"] = {
                "file": "encoders.npz",
                "metres_per_tick": e.metres_per_tick,
                "wheel_base": e.wheel_base,
                "rate_hz": _rate(e.stamps),
            }
        if run.velocities is not None:
            v = run.velocities
            put("velocities.npz", {"stamps": v.stamps, "linear": v.linear, "angular": v.angular})
            sensors["velocities"] = {"file": "velocities.npz", "rate_hz": _rate(v.stamps)}
        if run.odometry is not None:
            put("odometry.npz", {"stamps": run.odometry.stamps, "poses": run.odometry.poses})
            sensors["odometry"] = {"file": "odometry.npz", "rate_hz": _rate(run.odometry.stamps)}
        if run.altimeter is not None:
            put(
                "altimeter.npz",
                {"stamps": run.altimeter.stamps, "altitude": run.altimeter.altitude},
            )
            sensors["altimeter"] = {"file": "altimeter.npz", "rate_hz": _rate(run.altimeter.stamps)}
        if run.reference is not None:
            put("reference.npz", {"stamps": run.reference.stamps, "xy": run.reference.xy})
            sensors["reference"] = {"file": "reference.npz", "rate_hz": _rate(run.reference.stamps)}
        if run.lidar is not None:
            s = run.lidar.spec
            put("lidar.npz", {"stamps": run.lidar.stamps, "ranges": run.lidar.ranges})
            sensors["lidar"] = {
                "file": "lidar.npz",
                "angle_min": s.angle_min,
                "angle_increment": s.angle_increment,
                "beams": s.beams,
                "range_min": s.range_min,
                "range_max": s.range_max,
                "rate_hz": s.rate_hz,
                "robot_from_lidar": _pose_list(s.robot_from_lidar),
            }
        cams: dict[str, Any] = {}
        for name, cam in run.cameras.items():
            folder = f"camera_{name}"
            (tmp / folder).mkdir()
            for i in range(len(cam)):
                (tmp / folder / f"{i:06d}.png").write_bytes(encode_png(cam.frame(i).image))
            put(f"{folder}.npz", {"stamps": cam.stamps})
            cams[name] = {
                "folder": folder,
                "stamps_file": f"{folder}.npz",
                "frames": len(cam),
                **camera_model_to_json(cam.model),
            }
        if cams:
            sensors["cameras"] = cams
        truth_meta = None
        if run.truth is not None:
            put("truth.npz", _truth_arrays(run.truth))
            truth_meta = {
                "file": "truth.npz",
                "grid": run.truth.grid.as_dict(),
                "platforms": sorted(run.truth.navigable),
            }
        meta = {
            "schema_version": RUN_SCHEMA_VERSION,
            "kind": "semslam-run",
            "platform": run.platform,
            "robot": run.robot,
            "seed": run.seed,
            "world": run.world,
            "duration_s": run.duration_ns() / 1e9,
            "units": {"time": "ns", "length": "m", "angle": "rad"},
            "sensors": sensors,
            "truth": truth_meta,
            "info": dict(run.info),
        }
        (tmp / "run.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return target


def _rate(stamps: IntArray) -> float:
    if stamps.size < 2:
        return 0.0
    return float(round((stamps.size - 1) / ((stamps[-1] - stamps[0]) / 1e9), 6))


def _truth_arrays(t: GroundTruth) -> dict[str, np.ndarray]:
    arrays: dict[str, np.ndarray] = {
        "stamps": t.trajectory.stamps,
        "poses": t.trajectory.poses,
        "terrain": t.terrain,
        **t.landmarks.as_arrays(),
    }
    for platform, raster in t.navigable.items():
        arrays[f"navigable_{platform}"] = raster
    if t.beam_hits is not None:
        arrays["beam_hits"] = t.beam_hits
    if t.altitude is not None:
        arrays["altitude"] = t.altitude
    return arrays


# --- reading ---------------------------------------------------------------------------------


class _Members:
    """Reads ``.npz`` members of one run folder, turning every failure into a RunFormatError."""

    def __init__(self, root: Path) -> None:
        self.root = root

    def npz(
        self, name: str, fields: tuple[str, ...], skip: tuple[str, ...] = ()
    ) -> dict[str, np.ndarray]:
        """Every member of ``name`` but those in ``skip`` (which are only checked to
        exist when listed in ``fields``)."""
        path = self.path(name)
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = [f for f in fields if f not in z.files]
                if missing:
                    raise RunFormatError(f"{path}: missing field {missing[0]!r}")
                return {f: z[f] for f in z.files if f not in skip}
        except RunFormatError:
            raise
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
            raise RunFormatError(f"{path}: truncated or not an .npz file ({err})") from err

    def mapped(self, name: str, fields: tuple[str, ...]) -> dict[str, np.ndarray] | None:
        """The members ``fields`` of ``name`` mapped from the file, read-only
        (:func:`semslam.core.mapped.npz_mapped`); ``None`` when they cannot be (the
        caller reads them with :meth:`npz`, which also reports what is wrong)."""
        return npz_mapped(self.path(name), fields)

    def path(self, name: str) -> Path:
        path = self.root / name
        if not path.is_file():
            raise RunFormatError(f"{path}: missing stream file")
        return path


def npz_shapes(path: Path, fields: tuple[str, ...]) -> dict[str, tuple[int, ...]]:
    """Shapes of members of an ``.npz`` from their headers, without reading the data."""
    try:
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
            out = {}
            for f in fields:
                if f"{f}.npy" not in names:
                    raise RunFormatError(f"{path}: missing field {f!r}")
                with zf.open(f"{f}.npy") as fh:
                    out[f] = npy_header(fh)[0]
            return out
    except RunFormatError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
        raise RunFormatError(f"{path}: truncated or not an .npz file ({err})") from err


def npz_row_chunks(
    path: Path, fields: tuple[str, ...], rows: int
) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
    """Equal-length members of an ``.npz`` read ``rows`` rows at a time, in lockstep:
    ``(first row, {field: rows})`` per piece, so memory stays one piece. Every failure
    (missing member, short member, unequal lengths, a bad header) is a RunFormatError
    naming the file."""
    try:
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
            missing = [f for f in fields if f"{f}.npy" not in names]
            if missing:
                raise RunFormatError(f"{path}: missing field {missing[0]!r}")
            handles = [zf.open(f"{f}.npy") for f in fields]
            try:
                heads = [npy_header(fh) for fh in handles]
                n = heads[0][0][0]
                for f, (shape, _) in zip(fields, heads, strict=True):
                    if shape[0] != n:
                        raise RunFormatError(
                            f"{path}: field {f!r} has {shape[0]} rows, {fields[0]!r} has {n}"
                        )
                step = max(1, int(rows))
                for start in range(0, n, step):
                    k = min(step, n - start)
                    piece = {}
                    for f, fh, (shape, dtype) in zip(fields, handles, heads, strict=True):
                        nbytes = k * int(np.prod(shape[1:], dtype=np.int64)) * dtype.itemsize
                        buf = fh.read(nbytes)
                        if len(buf) != nbytes:
                            raise EOFError(f"member {f!r} ends before its {n} rows")
                        piece[f] = np.frombuffer(buf, dtype).reshape((k, *shape[1:]))
                    yield start, piece
            finally:
                for fh in handles:
                    fh.close()
    except RunFormatError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as err:
        raise RunFormatError(f"{path}: truncated or not an .npz file ({err})") from err


def _increasing_across(stamps: IntArray, prev: int | None, start: int, where: str) -> None:
    """Stamps of one piece increase, also from the previous piece's last (``prev``);
    the index in the message is the row's in the whole stream."""
    joined = stamps if prev is None else np.concatenate([[prev], stamps])
    bad = np.flatnonzero(np.diff(joined) <= 0)
    if bad.size:
        i = int(bad[0])
        row = start + i + (0 if prev is not None else 1)
        raise RunFormatError(
            f"{where}: timestamps not increasing at index {row} "
            f"({int(joined[i])} then {int(joined[i + 1])})"
        )


def encoder_stream(
    path: Path, metres_per_tick: float, wheel_base: float, validate_rows: int = 4 * CHUNK_SAMPLES
) -> EncoderStream:
    """The encoders of ``path`` as a stream, validated in one pass over the file in pieces
    of ``validate_rows`` (every piece as :class:`EncoderTicks`, the stamps increasing
    across pieces)."""
    where = str(path)
    fields = ("stamps", "left", "right")

    def pieces(size: int) -> Iterator[EncoderTicks]:
        prev: int | None = None
        for start, z in npz_row_chunks(path, fields, size):
            stamps = np.asarray(z["stamps"])
            if stamps.dtype.kind in "iu":
                _increasing_across(
                    stamps.astype(np.int64), prev, start, f"{where}: encoders.stamps"
                )
            ticks = _wrap(
                where,
                functools.partial(
                    EncoderTicks, stamps, z["left"], z["right"], metres_per_tick, wheel_base
                ),
            )
            if len(ticks):
                prev = int(ticks.stamps[-1])
            yield ticks

    # parameters checked even for an empty stream; then one validating pass
    _wrap(
        where,
        lambda: EncoderTicks(
            np.zeros(0, np.int64),
            np.zeros(0, np.int64),
            np.zeros(0, np.int64),
            metres_per_tick,
            wheel_base,
        ),
    )
    n, first, last = 0, 0, 0
    for ticks in pieces(validate_rows):
        if len(ticks):
            first = int(ticks.stamps[0]) if n == 0 else first
            last = int(ticks.stamps[-1])
            n += len(ticks)
    return EncoderStream(metres_per_tick, wheel_base, n, first, last, pieces)


def _field(d: Mapping[str, Any], key: str, where: str, kind: type | tuple[type, ...]) -> Any:
    if key not in d:
        raise RunFormatError(f"{where}: missing field {key!r}")
    value = d[key]
    if isinstance(value, bool) or not isinstance(value, kind):
        raise RunFormatError(f"{where}: field {key!r} has the wrong type ({type(value).__name__})")
    return value


def _wrap(where: str, fn: Callable[[], Any]) -> Any:
    """Build a record; a validation error becomes a RunFormatError naming the file."""
    try:
        return fn()
    except RunFormatError:
        raise
    except (SemslamError, ValueError, TypeError, KeyError, IndexError) as err:
        raise RunFormatError(f"{where}: {err}") from err


def load_run(path: str | Path, *, stream: bool = False) -> Run:
    """Load and validate a run folder (or a ``run.json`` path).

    With ``stream``, what the mapping pipeline needs of a long run, without holding its
    high-rate streams: the encoders stay on disk as an :class:`EncoderStream` (validated
    in one pass, read in pieces), the truth trajectory keeps only the rows at and around
    the other sensors' stamps (interpolating it there gives the same poses) and the
    truth's ``beam_hits`` are checked but not loaded; the lidar ranges and the logged
    velocities are read in place from their files (memory-mapped, read-only:
    :mod:`semslam.core.mapped`) when they are stored uncompressed, as ``Run.save``
    writes them."""
    root = Path(path)
    if root.name == "run.json":
        root = root.parent
    meta_path = root / "run.json"
    if not root.exists():
        raise RunFormatError(f"{root}: no such run folder")
    if not meta_path.is_file():
        raise RunFormatError(f"{meta_path}: missing (not a run folder)")
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise RunFormatError(f"{meta_path}: not valid JSON ({err})") from err
    if not isinstance(meta, dict):
        raise RunFormatError(f"{meta_path}: expected a JSON object")
    where = str(meta_path)
    version = meta.get("schema_version")
    if version not in SUPPORTED_RUN_SCHEMAS:
        raise RunFormatError(
            f"{meta_path}: unsupported schema_version {version!r} (this semslam reads {SUPPORTED_RUN_SCHEMAS})"
        )
    platform = _field(meta, "platform", where, str)
    sensors = _field(meta, "sensors", where, dict)
    m = _Members(root)
    num = (int, float)

    encoders = velocities = odometry = lidar = altimeter = reference = None
    enc_stream: EncoderStream | None = None
    if "encoders" in sensors:
        s = sensors["encoders"]
        f = _field(s, "file", f"{where} sensors.encoders", str)
        mpt = float(_field(s, "metres_per_tick", f"{where} sensors.encoders", num))
        base = float(_field(s, "wheel_base", f"{where} sensors.encoders", num))
        if stream:
            enc_stream = encoder_stream(m.path(f), mpt, base)
        else:
            z = m.npz(f, ("stamps", "left", "right"))
            encoders = _wrap(
                str(root / f), lambda: EncoderTicks(z["stamps"], z["left"], z["right"], mpt, base)
            )
    if "velocities" in sensors:
        f = _field(sensors["velocities"], "file", f"{where} sensors.velocities", str)
        fields = ("stamps", "linear", "angular")
        z = (m.mapped(f, fields) if stream else None) or m.npz(f, fields)
        velocities = _wrap(
            str(root / f), lambda: VelocitySamples(z["stamps"], z["linear"], z["angular"])
        )
        # the checks read every page of a mapped file; the pipeline reads it once more
        release_pages(velocities.stamps, velocities.linear, velocities.angular)
    if "odometry" in sensors:
        f = _field(sensors["odometry"], "file", f"{where} sensors.odometry", str)
        z = m.npz(f, ("stamps", "poses"))
        odometry = _wrap(str(root / f), lambda: Trajectory(z["stamps"], z["poses"]))
    if "altimeter" in sensors:
        f = _field(sensors["altimeter"], "file", f"{where} sensors.altimeter", str)
        z = m.npz(f, ("stamps", "altitude"))
        altimeter = _wrap(str(root / f), lambda: AltimeterSamples(z["stamps"], z["altitude"]))
    if "reference" in sensors:
        f = _field(sensors["reference"], "file", f"{where} sensors.reference", str)
        z = m.npz(f, ("stamps", "xy"))
        reference = _wrap(str(root / f), lambda: PositionFixes(z["stamps"], z["xy"]))
    if "lidar" in sensors:
        s = sensors["lidar"]
        w = f"{where} sensors.lidar"
        f = _field(s, "file", w, str)
        pose = _field(s, "robot_from_lidar", w, list)
        spec = _wrap(
            w,
            lambda: LidarSpec(
                float(_field(s, "angle_min", w, num)),
                float(_field(s, "angle_increment", w, num)),
                int(_field(s, "beams", w, int)),
                float(_field(s, "range_min", w, num)),
                float(_field(s, "range_max", w, num)),
                float(_field(s, "rate_hz", w, num)),
                Pose2.from_array(pose),
            ),
        )
        # streamed: the ranges stay in the file, mapped (the pipeline reads each scan
        # once, in time order, and gives the pages back as it goes)
        z = (m.mapped(f, ("stamps", "ranges")) if stream else None) or m.npz(
            f, ("stamps", "ranges")
        )
        if z["ranges"].dtype.kind != "f":
            raise RunFormatError(
                f"{root / f}: field 'ranges' must be floating point, got {z['ranges'].dtype}"
            )
        lidar = _wrap(str(root / f), lambda: LidarScans(spec, z["stamps"], z["ranges"]))
        release_pages(lidar.ranges)
    cameras: dict[str, CameraStream] = {}
    for name, s in _field(sensors, "cameras", where, dict).items() if "cameras" in sensors else []:
        w = f"{where} sensors.cameras.{name}"
        if not isinstance(s, dict):
            raise RunFormatError(f"{w}: expected an object")
        model = _wrap(w, functools.partial(camera_model_from_json, s, w))
        folder = root / _field(s, "folder", w, str)
        sf = _field(s, "stamps_file", w, str)
        z = m.npz(sf, ("stamps",))
        n = int(z["stamps"].shape[0]) if z["stamps"].ndim == 1 else -1
        paths = tuple(folder / f"{i:06d}.png" for i in range(max(n, 0)))
        missing = [p for p in paths if not p.is_file()]
        if missing:
            raise RunFormatError(f"{missing[0]}: missing camera frame")
        cameras[name] = _wrap(
            str(root / sf),
            functools.partial(CameraStream, name, model, z["stamps"], paths, read_png),
        )
    truth = None
    if meta.get("truth") is not None:
        keep = None
        if stream:
            low_rate = [x.stamps for x in (odometry, lidar, altimeter, reference) if x is not None]
            low_rate += [c.stamps for c in cameras.values()]
            keep = np.unique(np.concatenate(low_rate)) if low_rate else None
        truth = _load_truth(root, meta["truth"], where, m, lidar, keep)
    info = meta.get("info") or {}
    if not isinstance(info, dict):
        raise RunFormatError(f"{where}: field 'info' must be an object")
    seed = meta.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int)):
        raise RunFormatError(f"{where}: field 'seed' must be an integer or null")
    return _wrap(
        where,
        lambda: Run(
            platform=platform,
            robot=str(meta.get("robot", "robot")),
            seed=seed,
            world=meta.get("world"),
            encoders=encoders,
            encoder_stream=enc_stream,
            velocities=velocities,
            odometry=odometry,
            lidar=lidar,
            cameras=cameras,
            altimeter=altimeter,
            truth=truth,
            reference=reference,
            info=info,
        ),
    )


def camera_model_from_json(s: Mapping[str, Any], where: str) -> CameraModel:
    num = (int, float)
    return CameraModel(
        int(_field(s, "width", where, int)),
        int(_field(s, "height", where, int)),
        float(_field(s, "fx", where, num)),
        float(_field(s, "fy", where, num)),
        float(_field(s, "cx", where, num)),
        float(_field(s, "cy", where, num)),
        np.asarray(_field(s, "distortion", where, list), dtype=np.float64),
        np.asarray(_field(s, "robot_from_camera", where, list), dtype=np.float64),
        float(s.get("rate_hz", 0.0)),
    )


def _load_truth(
    root: Path,
    t: Any,
    where: str,
    m: _Members,
    lidar: LidarScans | None,
    keep: IntArray | None = None,
) -> GroundTruth:
    """The truth; with ``keep`` (sorted stamps), its trajectory only at the rows at and
    around those stamps, read in pieces, and ``beam_hits`` checked but not loaded."""
    w = f"{where} truth"
    if not isinstance(t, dict):
        raise RunFormatError(f"{w}: expected an object")
    f = _field(t, "file", w, str)
    grid = _wrap(w, lambda: GridSpec.from_dict(_field(t, "grid", w, dict)))
    platforms = _field(t, "platforms", w, list)
    lm_fields = tuple(
        f"landmarks_{k}" for k in ("ids", "kind", "cls", "xy", "xy2", "radius", "height")
    )
    required = ("stamps", "poses", "terrain", *lm_fields, *(f"navigable_{p}" for p in platforms))
    lazy = ("stamps", "poses", "altitude", "beam_hits") if keep is not None else ()
    z = m.npz(f, required, skip=lazy)
    here = str(root / f)
    if keep is None:
        traj = _wrap(here, lambda: Trajectory(z["stamps"], z["poses"]))
        hits = z.get("beam_hits")
        altitude = z.get("altitude")
        hits_shape = None if hits is None else hits.shape
    else:
        traj, altitude = _truth_rows(m.path(f), keep, here)
        hits = None
        with zipfile.ZipFile(m.path(f)) as zf:
            has_hits = "beam_hits.npy" in zf.namelist()
        hits_shape = npz_shapes(m.path(f), ("beam_hits",))["beam_hits"] if has_hits else None
    if hits_shape is not None and lidar is not None and hits_shape != lidar.ranges.shape:
        raise RunFormatError(
            f"{here}: field 'beam_hits' has shape {hits_shape}, lidar ranges {lidar.ranges.shape}"
        )
    lms = _wrap(here, lambda: LandmarkTable(*(z[k] for k in lm_fields)))
    return _wrap(
        here,
        lambda: GroundTruth(
            traj,
            lms,
            grid,
            z["terrain"],
            {p: z[f"navigable_{p}"] for p in platforms},
            hits,
            altitude,
        ),
    )


def _truth_rows(path: Path, keep: IntArray, where: str) -> tuple[Trajectory, FloatArray | None]:
    """The truth trajectory (and altitude) at the rows that interpolating it at ``keep``
    uses: for each stamp the last row before and the first at or after it, plus the
    first and last rows. Every piece is checked as the whole would be."""
    with zipfile.ZipFile(path) as zf:
        fields: tuple[str, ...] = ("stamps", "poses")
        if "altitude.npy" in zf.namelist():
            fields += ("altitude",)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in fields}
    prev: int | None = None
    prev_row: dict[str, np.ndarray] | None = None
    last_taken = True
    for start, z in npz_row_chunks(path, fields, 4 * CHUNK_SAMPLES):
        stamps = np.asarray(z["stamps"])
        if stamps.dtype.kind not in "iu":
            # the record's own check gives the message
            _wrap(where, functools.partial(Trajectory, z["stamps"], z["poses"]))
        stamps = stamps.astype(np.int64)
        _increasing_across(stamps, prev, start, f"{where}: trajectory.stamps")
        _wrap(where, functools.partial(Trajectory, z["stamps"][:1], z["poses"][:1]))
        if not np.all(np.isfinite(z["poses"])):
            raise RunFormatError(f"{where}: trajectory.poses: contains NaN or inf")
        # wanted stamps in (previous row, this row]: this row is the first at or after
        # them, the previous row the last before them
        lo = np.concatenate([[prev if prev is not None else np.iinfo(np.int64).min], stamps])
        counts = np.searchsorted(keep, lo, side="right")
        hit = np.diff(counts) > 0
        take = hit.copy()
        if start == 0:
            take[0] = True
        take[:-1] |= hit[1:]
        if prev_row is not None and hit[0]:
            for k in fields:
                parts[k].append(prev_row[k])
        for k in fields:
            parts[k].append(np.array(z[k][take]))
        prev = int(stamps[-1]) if stamps.size else prev
        prev_row = {k: np.array(z[k][-1:]) for k in fields} if stamps.size else prev_row
        last_taken = bool(take[-1]) if take.size else True
    if prev_row is not None and not last_taken:
        for k in fields:
            parts[k].append(prev_row[k])
    arrays: dict[str, np.ndarray] = {
        k: np.concatenate(v) if v else np.zeros((0, 3) if k == "poses" else 0)
        for k, v in parts.items()
    }
    # a row can be taken twice (after one stamp, before the next piece's)
    _, first = np.unique(arrays["stamps"], return_index=True)
    arrays = {k: v[first] for k, v in arrays.items()}
    traj = _wrap(where, lambda: Trajectory(arrays["stamps"], arrays["poses"]))
    return traj, arrays.get("altitude")
