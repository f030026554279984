"""TensorBoard logging: one writer per job, purged on resume so curves never overlap."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from torch.utils.tensorboard import SummaryWriter
from torch.utils.tensorboard.summary import hparams

TB_DIR = "tensorboard"


class TBLogger:
    """Scalars, snapshot images and HParams of one job, keyed by the step counter.

    On resume the writer is opened with ``purge_step`` = the checkpoint's step, so
    TensorBoard discards events a killed run wrote after that checkpoint: the
    continued curves neither duplicate nor overlap.
    """

    def __init__(self, job_dir: Path, purge_step: int | None = None) -> None:
        self.writer = SummaryWriter(str(Path(job_dir) / TB_DIR), purge_step=purge_step,
                                    flush_secs=30)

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
