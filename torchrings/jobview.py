"""A job directory as the picture commands see it: config, replicas, frames one at a time.

:func:`torchrings.read_trajectory` loads every frame of a job into memory; the movie and
summary commands need only an index of the frames (step, time, which segment) and one
frame at a time, so that a long job of many rings renders in constant memory. Only closed
segment files are read (they are written whole and atomically), so a job that is still
running shows what it has checkpointed so far.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import yaml

from .config import model_params
from .io.h5md import list_segments
from .io.reader import TRAJECTORY_DIR
from .params import ModelParams

#: What a job directory holds (any of them) once its job has started.
JOB_MARKERS = (TRAJECTORY_DIR, "checkpoints", ".hydra/config.yaml", "run.log")


class JobError(ValueError):
    """A user error (no job there, no frames yet, a replica out of range): one line."""


@dataclass(frozen=True)
class FrameRef:
    """Where one position frame is: its step and time, its segment file and index there."""

    step: int
    time: float
    path: Path
    index: int


def _dedupe_last(step: np.ndarray) -> np.ndarray:
    """Indices that sort ``step`` keeping the last occurrence of each repeated step."""
    order = np.argsort(step, kind="stable")
    s = step[order]
    keep = np.ones(s.size, bool)
    keep[:-1] = s[1:] != s[:-1]
    return order[keep]


class JobView:
    """The closed segments of one job of ``python -m torchrings.run``.

    Args:
        path: the job directory (holding ``trajectory/``), or its ``trajectory/`` folder.

    Raises:
        JobError: ``path`` is not a directory, holds no job, or the job has written no
            segment yet (the first is written at its first checkpoint).
    """

    def __init__(self, path: str | Path) -> None:
        path = Path(path)
        if not path.is_dir():
            raise JobError(f"{path} is not a directory")
        if any((path / m).exists() for m in JOB_MARKERS):
            self.job_dir, self.traj_dir = path, path / TRAJECTORY_DIR
        elif list_segments(path):
            self.job_dir, self.traj_dir = path.parent, path
        else:
            raise JobError(f"{path} holds no torchrings job (none of "
                           f"{', '.join(JOB_MARKERS)})")
        self.segments = [p for _, _, p in list_segments(self.traj_dir)]
        if not self.segments:
            raise JobError(f"job {self.job_dir} has no frames yet: no closed segment in "
                           f"{self.traj_dir} (the first is written at the job's first "
                           f"checkpoint, every checkpoint_every)")
        with self._open(self.segments[-1]) as h5:
            rings = h5["particles/rings"]
            self.types = rings["species"][()].astype(np.int64)
            self.system = rings["system"][()].astype(np.int64)
            self.config: dict[str, Any] = yaml.safe_load(
                str(h5["parameters"].attrs["config_yaml"]))
        self.params: list[ModelParams] = model_params(self.config)
        self.frames = self._index_frames()

    @property
    def name(self) -> str:
        """The job's directory name (its identity-defining overrides, or ``default``)."""
        return self.job_dir.resolve().name

    @property
    def replicas(self) -> int:
        return len(self.params)

    def _open(self, path: Path) -> h5py.File:
        try:
            return h5py.File(path, "r")
        except FileNotFoundError:
            raise JobError(f"segment {path} vanished while it was read (the job was "
                           f"resumed meanwhile?); run the command again") from None

    def _index_frames(self) -> list[FrameRef]:
        refs: list[FrameRef] = []
        for path in self.segments:
            with self._open(path) as h5:
                g = h5["particles/rings"].get("position")
                if g is None:
                    continue
                refs += [FrameRef(int(s), float(t), path, i)
                         for i, (s, t) in enumerate(zip(g["step"][()], g["time"][()],
                                                        strict=True))]
        keep = _dedupe_last(np.array([r.step for r in refs], dtype=np.int64))
        return [refs[i] for i in keep]

    def check_replica(self, b: int) -> int:
        """``b`` if it is a replica of this job, else :class:`JobError` naming the range."""
        if not 0 <= b < self.replicas:
            raise JobError(f"replica {b} is out of range: job {self.name} has "
                           f"{self.replicas} replica(s), 0..{self.replicas - 1}")
        return b

    def rings(self, b: int) -> np.ndarray:
        """Boolean ``(R,)`` mask of the rings of replica ``b``."""
        return self.system == self.check_replica(b)

    def iter_positions(self, refs: list[FrameRef]) -> Iterator[np.ndarray]:
        """The ``(R, n, 2)`` float32 positions of each frame of ``refs``, read one at a time
        (each segment file is opened once per run of consecutive frames in it)."""
        h5: h5py.File | None = None
        try:
            for ref in refs:
                if h5 is None or Path(h5.filename) != ref.path:
                    if h5 is not None:
                        h5.close()
                    h5 = self._open(ref.path)
                yield h5["particles/rings/position/value"][ref.index]
        finally:
            if h5 is not None:
                h5.close()

    def observables(self) -> dict[str, dict[str, np.ndarray]]:
        """name -> ``{"step", "time" (k,), "value" (k, B)}``, joined over segments."""
        rows: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
        for path in self.segments:
            with self._open(path) as h5:
                for name, g in h5["observables"].items():
                    v = g["value"][()].astype(np.float64)
                    rows.setdefault(name, []).append(
                        (g["step"][()], g["time"][()], v.reshape(v.shape[0], -1)))
        out = {}
        for name, parts in rows.items():
            step = np.concatenate([p[0] for p in parts])
            keep = _dedupe_last(step)
            out[name] = {"step": step[keep],
                         "time": np.concatenate([p[1] for p in parts])[keep],
                         "value": np.concatenate([p[2] for p in parts])[keep]}
        return out

    def replica_label(self, b: int) -> str:
        """``replica b`` plus the keys that differ between replicas (Pe, Lambda)."""
        parts = [f"replica {b}"]
        for key in ("Pe", "Lambda"):
            if len({getattr(p, key) for p in self.params}) > 1:
                parts.append(f"{key} = {getattr(self.params[b], key):g}")
        return ", ".join(parts)

    def describe(self) -> str:
        """One line: N, f, Pe, Lambda (or their per-replica lists), replicas."""
        p = self.params[0]

        def val(key: str) -> str:
            vals = [getattr(q, key) for q in self.params]
            return f"{vals[0]:g}" if len(set(vals)) == 1 else ",".join(f"{v:g}" for v in vals)

        text = f"N = {p.N}, f = {p.f:g}, Pe = {val('Pe')}, Lambda = {val('Lambda')}"
        return text + (f", {self.replicas} replicas" if self.replicas > 1 else "")


def run_cli(prog: str, make: Callable[[], Path]) -> int:
    """A picture command's ending: print the file ``make()`` wrote and return 0, or print
    its :class:`JobError` as one line ``<prog>: error: ...`` and return 2."""
    try:
        out = make()
    except JobError as err:
        print(f"{prog}: error: {err}", file=sys.stderr, flush=True)
        return 2
    print(out, flush=True)
    return 0
