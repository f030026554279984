"""``read_trajectory(job_dir)``: a job's frames and observables, whatever the layout."""

from __future__ import annotations

from pathlib import Path

from .h5md import Trajectory, read_segments

TRAJECTORY_DIR = "trajectory"


def read_trajectory(job_dir: str | Path) -> Trajectory:
    """Read the output of one job of ``python -m torchrings.run``.

    Accepts the job directory (holding ``trajectory/``) or the ``trajectory/`` folder
    itself. Joins the closed segment files in step order, so a job that was killed
    mid-write reads back everything up to its last checkpoint.

    Returns:
        :class:`torchrings.io.h5md.Trajectory` with ``steps``, ``times``,
        ``positions`` ``(frames, N, n, 2)``, ``types``, ``system``, ``observables``
        (name -> ``{"step", "time", "value"}``) and ``parameters``.
    """
    job_dir = Path(job_dir)
    seg_dir = job_dir / TRAJECTORY_DIR if (job_dir / TRAJECTORY_DIR).is_dir() else job_dir
    return read_segments(seg_dir)
