"""A Hydra callback that checks the job (or sweep) directory before Hydra creates it.

Hydra creates the output directory itself, before the runner's code runs, and reports
a failure there as a traceback. This callback (``hydra.callbacks`` in conf/config.yaml)
tries first and turns a directory that cannot be created or written into one line
``torchrings.run: error: ...`` and exit status 2.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from .io.atomic import ensure_writable_dir


def _check(directory: str, what: str) -> None:
    path = Path(directory)
    try:
        ensure_writable_dir(path)
    except OSError as err:
        print(f"torchrings.run: error: cannot use {path} as the {what}: "
              f"{err.strerror or err}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None


class JobDirCheck(Callback):
    """``on_run_start``: the job directory; ``on_multirun_start``: the sweep directory."""

    def on_run_start(self, config: DictConfig, **kwargs: Any) -> None:
        _check(str(OmegaConf.select(config, "hydra.run.dir")), "job directory")

    def on_multirun_start(self, config: DictConfig, **kwargs: Any) -> None:
        _check(str(OmegaConf.select(config, "hydra.sweep.dir")), "sweep directory")
