"""Trajectory output in the H5MD layout, as closed segment files.

A plain HDF5 file being appended to can be left unreadable by a crash, so the
trajectory is a series of segment files ``trajectory/seg_<first>_<last>.h5``, each
written whole and atomically (temporary file, fsync, rename) when the run
checkpoints. A crash loses only frames after the last checkpoint, and the resumed
run regenerates exactly those (the run is deterministic); segments newer than the
checkpoint being resumed are removed first, so frames are never duplicated.

Each segment is an H5MD 1.1 file:
``/h5md`` (version, author, creator), ``/particles/rings/position/{step,time,value}``
with ``value`` float32 ``(frames, R, n, 2)`` (one row per ring of n particles, chunked,
gzip), ``/particles/rings/{id,species,system}`` ``(R,)``, ``/particles/rings/box``,
``/observables/<name>/{step,time,value}`` (``value`` ``(k,)`` or ``(k, B)`` for B
replicas), ``/parameters`` (the resolved config as attributes and as YAML).

Every segment written is listed in ``trajectory/index.json`` (:data:`MANIFEST`) with
its step range, size and SHA-256; :func:`verify_segments` checks the files against it,
and :func:`read_segments` names a missing, truncated or altered segment
(:class:`TrajectoryError`) instead of leaving a silent gap.
"""

from __future__ import annotations

import hashlib
import io
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from .. import __version__
from .atomic import atomic_write

SEGMENT = re.compile(r"^seg_(\d{12})_(\d{12})\.h5$")
#: The list of segments written, with their checksums.
MANIFEST = "index.json"
#: Where damaged segments are moved (kept, not deleted).
DAMAGED_DIR = "damaged"


class TrajectoryError(Exception):
    """A trajectory with a missing, truncated or altered segment (the message names it)."""

    def __init__(self, problems: list[SegmentProblem]) -> None:
        self.problems = problems
        names = "; ".join(f"{p.path} ({p.reason})" for p in problems)
        super().__init__(f"damaged trajectory: {names}")


@dataclass
class SegmentProblem:
    """A segment that is listed but missing, or present but unreadable or altered."""

    path: Path
    first: int
    last: int
    reason: str


def file_digest(path: Path) -> str:
    """SHA-256 (hex) of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_manifest(directory: Path) -> dict[str, dict[str, Any]]:
    """Segment name -> ``{"first", "last", "bytes", "sha256"}`` (empty if none yet).

    A manifest that cannot be parsed is treated as absent (the segments are then only
    checked for readability).
    """
    path = Path(directory) / MANIFEST
    try:
        data = json.loads(path.read_text())
        return dict(data["segments"])
    except (OSError, ValueError, KeyError, TypeError):
        return {}


def write_manifest(directory: Path, segments: dict[str, dict[str, Any]]) -> None:
    """Atomically replace the manifest of ``directory``."""
    blob = json.dumps({"format": 1, "segments": dict(sorted(segments.items()))}, indent=1)
    atomic_write(Path(directory) / MANIFEST, lambda tmp: Path(tmp).write_text(blob))


def _attr(value: Any) -> Any:
    if value is None:
        return "None"
    if isinstance(value, (list, tuple)):
        return np.asarray(value)
    return value


class SegmentWriter:
    """Buffers frames and observables; :meth:`flush` writes them as one segment."""

    def __init__(self, directory: Path, types: np.ndarray, system: np.ndarray,
                 parameters: dict[str, Any], config_yaml: str, radius: float) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.types = np.asarray(types, dtype=np.int32)
        self.system = np.asarray(system, dtype=np.int32)
        self.parameters = parameters
        self.config_yaml = config_yaml
        self.radius = float(radius)
        self._frames: list[tuple[int, float, np.ndarray]] = []
        self._obs: dict[str, list[tuple[int, float, np.ndarray]]] = {}

    def add_frame(self, step: int, time: float, positions: np.ndarray) -> None:
        self._frames.append((int(step), float(time), np.asarray(positions, np.float32)))

    def add_observables(self, step: int, time: float, values: dict[str, Any]) -> None:
        for name, v in values.items():
            self._obs.setdefault(name, []).append((int(step), float(time),
                                                   np.asarray(v, np.float64)))

    @property
    def pending(self) -> bool:
        return bool(self._frames) or any(self._obs.values())

    def _steps(self) -> list[int]:
        steps = [s for s, _, _ in self._frames]
        for rows in self._obs.values():
            steps += [s for s, _, _ in rows]
        return steps

    def flush(self) -> Path | None:
        """Write the buffered data as a closed segment file (no-op if empty)."""
        if not self.pending:
            return None
        steps = self._steps()
        first, last = min(steps), max(steps)
        path = self.directory / f"seg_{first:012d}_{last:012d}.h5"
        entry: dict[str, Any] = {}

        def write(tmp: Path) -> None:
            # HDF5 writes into memory and Python writes the file: a full disk then fails
            # one plain write() instead of leaving h5py objects that cannot be closed
            # (they crashed the interpreter at exit)
            buffer = io.BytesIO()
            self._write(buffer)
            data = buffer.getvalue()
            with open(tmp, "wb") as fh:
                fh.write(data)
            entry.update(first=first, last=last, bytes=len(data),
                         sha256=hashlib.sha256(data).hexdigest())

        atomic_write(path, write)
        manifest = read_manifest(self.directory)
        manifest[path.name] = entry
        write_manifest(self.directory, manifest)
        self._frames.clear()
        self._obs.clear()
        return path

    def _write(self, target: Any) -> None:
        with h5py.File(target, "w") as h5:
            meta = h5.create_group("h5md")
            meta.attrs["version"] = np.array([1, 1])
            meta.create_group("author").attrs["name"] = "torchrings"
            creator = meta.create_group("creator")
            creator.attrs["name"] = "torchrings"
            creator.attrs["version"] = __version__
            rings = h5.create_group("particles/rings")
            box = rings.create_group("box")
            box.attrs["dimension"] = 2
            box.attrs["boundary"] = np.array([b"none", b"none"])
            box.attrs["arena_radius"] = self.radius
            rings.create_dataset("id", data=np.arange(self.types.size, dtype=np.int32))
            rings.create_dataset("species", data=self.types)
            rings.create_dataset("system", data=self.system)
            if self._frames:
                pos = rings.create_group("position")
                value = np.stack([f[2] for f in self._frames])
                pos.create_dataset("step", data=np.array([f[0] for f in self._frames]))
                pos.create_dataset("time", data=np.array([f[1] for f in self._frames]))
                pos.create_dataset("value", data=value, compression="gzip",
                                   compression_opts=4, shuffle=True,
                                   chunks=(1,) + value.shape[1:])
            obs = h5.create_group("observables")
            for name, rows in self._obs.items():
                g = obs.create_group(name)
                g.create_dataset("step", data=np.array([r[0] for r in rows]))
                g.create_dataset("time", data=np.array([r[1] for r in rows]))
                g.create_dataset("value", data=np.stack([r[2] for r in rows]))
            par = h5.create_group("parameters")
            for k, v in self.parameters.items():
                par.attrs[k] = _attr(v)
            par.attrs["config_yaml"] = self.config_yaml


def list_segments(directory: Path) -> list[tuple[int, int, Path]]:
    """``(first_step, last_step, path)`` of the complete segments, in order."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    out = []
    for p in directory.iterdir():
        m = SEGMENT.match(p.name)
        if m:
            out.append((int(m.group(1)), int(m.group(2)), p))
    return sorted(out)


def truncate_after(directory: Path, step: int) -> int:
    """Remove segments holding data after ``step`` (they will be regenerated), and their
    manifest entries."""
    removed = 0
    for _, last, path in list_segments(directory):
        if last > step:
            path.unlink()
            removed += 1
    manifest = read_manifest(directory)
    kept = {k: v for k, v in manifest.items() if int(v["last"]) <= step}
    if kept != manifest:
        write_manifest(directory, kept)
    return removed


def _readable(path: Path) -> str | None:
    """None if ``path`` opens as an HDF5 segment, else the reason."""
    try:
        with h5py.File(path, "r") as h5:
            h5["particles/rings/species"][()]
            for g in h5["observables"].values():
                g["value"][()]
            if "position" in h5["particles/rings"]:
                h5["particles/rings/position/value"][()]
        return None
    except Exception as err:  # truncated or garbled HDF5
        return f"unreadable: {str(err).splitlines()[0] if str(err) else type(err).__name__}"


def verify_segments(directory: Path, up_to: int | None = None) -> list[SegmentProblem]:
    """The damaged segments of ``directory``: listed in the manifest but missing, or
    present with another size or checksum, or (not listed: written before manifests
    existed) not readable. ``up_to``: only segments whose first step is at most it."""
    directory = Path(directory)
    manifest = read_manifest(directory)
    present = {p.name: (first, last, p) for first, last, p in list_segments(directory)}
    problems = []
    for name, e in manifest.items():
        first, last = int(e["first"]), int(e["last"])
        if up_to is not None and first > up_to:
            continue
        path = directory / name
        if name not in present:
            problems.append(SegmentProblem(path, first, last, "missing"))
        elif path.stat().st_size != int(e["bytes"]):
            problems.append(SegmentProblem(path, first, last,
                                           f"truncated or altered: {path.stat().st_size} "
                                           f"bytes, {e['bytes']} written"))
        elif file_digest(path) != e["sha256"]:
            problems.append(SegmentProblem(path, first, last, "checksum mismatch"))
    for name, (first, last, path) in present.items():
        if name in manifest or (up_to is not None and first > up_to):
            continue
        reason = _readable(path)
        if reason is not None:
            problems.append(SegmentProblem(path, first, last, reason))
    return sorted(problems, key=lambda p: p.first)


@dataclass
class Trajectory:
    """A job's output as read back by :func:`read_trajectory`.

    Attributes:
        steps, times: ``(frames,)`` of the position frames.
        positions: ``(frames, R, n, 2)`` float32 (``R = B N`` rings over replicas).
        types: ``(R,)`` ring types in {1, 2}; ``system``: ``(R,)`` replica index.
        observables: name -> dict with ``step``, ``time`` ``(k,)`` and ``value``
            ``(k,)`` (or ``(k, B)`` per replica).
        parameters: the resolved config of the job.
    """

    steps: np.ndarray
    times: np.ndarray
    positions: np.ndarray
    types: np.ndarray
    system: np.ndarray
    observables: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)
    parameters: dict[str, Any] = field(default_factory=dict)


def _dedupe(step: np.ndarray, *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
    order = np.argsort(step, kind="stable")
    step = step[order]
    keep = np.ones(step.size, bool)
    keep[:-1] = step[1:] != step[:-1]  # last occurrence of each step wins
    return (step[keep],) + tuple(a[order][keep] for a in arrays)


def read_segments(directory: Path, on_damage: str = "raise") -> Trajectory:
    """Read and join every segment of ``directory``, after checking them against the
    manifest (:func:`verify_segments`).

    Args:
        on_damage: ``"raise"``: a missing, truncated or altered segment raises
            :class:`TrajectoryError` naming it; ``"skip"``: read the intact segments
            only (the gap is then in the data).
    """
    if on_damage not in ("raise", "skip"):
        raise ValueError(f"on_damage = {on_damage!r} is invalid: allowed raise, skip")
    problems = verify_segments(directory)
    if problems and on_damage == "raise":
        raise TrajectoryError(problems)
    bad = {p.path.name for p in problems}
    steps, times, frames = [], [], []
    obs: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    types = system = None
    parameters: dict[str, Any] = {}
    for _, _, path in list_segments(directory):
        if path.name in bad:
            continue
        with h5py.File(path, "r") as h5:
            rings = h5["particles/rings"]
            types = rings["species"][()]
            system = rings["system"][()]
            if "position" in rings:
                steps.append(rings["position/step"][()])
                times.append(rings["position/time"][()])
                frames.append(rings["position/value"][()])
            for name, g in h5["observables"].items():
                obs.setdefault(name, []).append((g["step"][()], g["time"][()],
                                                 g["value"][()]))
            parameters = {k: (v.item() if hasattr(v, "item") and np.ndim(v) == 0 else v)
                          for k, v in h5["parameters"].attrs.items()}
    if types is None:
        raise FileNotFoundError(f"no trajectory segments in {directory}")
    if frames:
        st, tm, pos = _dedupe(np.concatenate(steps), np.concatenate(times),
                              np.concatenate(frames))
    else:
        st, tm = np.zeros(0, np.int64), np.zeros(0)
        pos = np.zeros((0,) + (types.size, 0, 2), np.float32)
    observables = {}
    for name, rows in obs.items():
        s, t, v = _dedupe(np.concatenate([r[0] for r in rows]),
                          np.concatenate([r[1] for r in rows]),
                          np.concatenate([r[2] for r in rows]))
        observables[name] = {"step": s, "time": t, "value": v}
    return Trajectory(st, tm, pos, types, system, observables, parameters)
