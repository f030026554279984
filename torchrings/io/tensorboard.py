"""TensorBoard logging: one writer per job, purged on resume so curves never overlap.

The event files live in the job directory itself, so ``tensorboard --logdir <sweep>``
lists each job under its directory's name (``Lambda=1.5,Pe=0.2``) and a sweep's runs
compare side by side; a resumed job appends to the same run. Jobs written before this
layout (events in ``<job>/tensorboard/``) have their event files moved up on resume.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams

#: The folder that held a job's event files before they moved into the job directory.
LEGACY_TB_DIR = "tensorboard"
EVENTS_GLOB = "events.out.tfevents.*"


def event_files(job_dir: Path) -> list[Path]:
    """The job's TensorBoard event files (in the job directory, and the legacy folder)."""
    job_dir = Path(job_dir)
    return sorted(job_dir.glob(EVENTS_GLOB)) + sorted((job_dir / LEGACY_TB_DIR).glob(
        EVENTS_GLOB))


def adopt_legacy_events(job_dir: Path) -> None:
    """Move event files of the old ``<job>/tensorboard/`` layout into the job directory."""
    legacy = Path(job_dir) / LEGACY_TB_DIR
    if not legacy.is_dir():
        return
    for p in legacy.glob(EVENTS_GLOB):
        os.replace(p, Path(job_dir) / p.name)
    try:
        legacy.rmdir()
    except OSError:
        pass  # something else lives there: leave it


def discard_events(job_dir: Path) -> list[Path]:
    """Delete the job's event files (a fresh start regenerates everything they held)."""
    files = event_files(job_dir)
    for p in files:
        p.unlink(missing_ok=True)
    return files


class TBLogger:
    """Scalars, snapshot images and HParams of one job, keyed by the step counter.

    On resume the writer is opened with ``purge_step`` = the checkpoint's step + 1, so
    TensorBoard discards events a killed run wrote after that checkpoint: the
    continued curves neither duplicate nor overlap.
    """

    def __init__(self, job_dir: Path, purge_step: int | None = None) -> None:
        adopt_legacy_events(job_dir)
        self.logdir = Path(job_dir)
        self.writer = SummaryWriter(str(self.logdir), purge_step=purge_step, flush_secs=30)

    def scalars(self, step: int, values: dict[str, float]) -> None:
        for tag, v in values.items():
            self.writer.add_scalar(tag, float(v), global_step=int(step))

    def image(self, step: int, tag: str, rgb: np.ndarray) -> None:
        self.writer.add_image(tag, rgb, global_step=int(step), dataformats="HWC")

    def hparams(self, hparam_dict: dict[str, Any], metric_names: list[str]) -> None:
        """Register the job's hyper-parameters; the metrics are the scalars named
        ``metric_names`` (logged by :meth:`scalars`), shown in the HParams dashboard."""
        clean = {k: (v if isinstance(v, (int, float, str, bool)) else str(v))
                 for k, v in hparam_dict.items()}
        exp, ssi, sei = hparams(clean, {m: 0.0 for m in metric_names})
        fw = self.writer._get_file_writer()
        for summary in (exp, ssi, sei):
            fw.add_summary(summary)

    def flush(self) -> None:
        self.writer.flush()

    def close(self) -> None:
        self.writer.close()
