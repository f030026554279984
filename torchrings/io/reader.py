"""``read_trajectory(job_dir)``: a job's frames and observables, whatever the layout."""

from __future__ import annotations

from pathlib import Path

from .h5md import Trajectory, read_segments

TRAJECTORY_DIR = "trajectory"


def read_trajectory(job_dir: str | Path, on_damage: str = "raise") -> Trajectory:
    """Read the output of one job of ``python -m torchrings.run``.

    Accepts the job directory (holding ``trajectory/``) or the ``trajectory/`` folder
    itself. Joins the closed segment files in step order, so a job that was killed
    mid-write reads back everything up to its last checkpoint. Every segment is
    checked against the trajectory's manifest first: a missing, truncated or altered
    one raises :class:`~torchrings.io.h5md.TrajectoryError` naming it
    (``on_damage="skip"`` reads the intact ones instead).

    Returns:
        :class:`torchrings.io.h5md.Trajectory` with ``steps``, ``times``,
        ``positions`` ``(frames, N, n, 2)``, ``types``, ``system``, ``observables``
        (name -> ``{"step", "time", "value"}``) and ``parameters``.
    """
    job_dir = Path(job_dir)
    seg_dir = job_dir / TRAJECTORY_DIR if (job_dir / TRAJECTORY_DIR).is_dir() else job_dir
    return read_segments(seg_dir, on_damage=on_damage)
