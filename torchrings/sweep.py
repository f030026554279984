"""Finding and loading the jobs of a sweep directory (``<out>/<overrides>/``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf


@dataclass
class JobInfo:
    """One job directory of a sweep: its path, overrides and resolved config."""

    path: Path
    overrides: list[str]
    config: dict[str, Any]

    @property
    def name(self) -> str:
        return self.path.name


def find_jobs(sweep_dir: str | Path) -> list[JobInfo]:
    """Every job directory under ``sweep_dir`` (those holding ``.hydra/config.yaml``)."""
    out = []
    for cfg_path in sorted(Path(sweep_dir).glob("**/.hydra/config.yaml")):
        job = cfg_path.parent.parent
        ov_path = job / ".hydra" / "overrides.yaml"
        overrides = OmegaConf.to_container(OmegaConf.load(ov_path)) if ov_path.exists() else []
        out.append(JobInfo(job, list(overrides or []),
                           OmegaConf.to_container(OmegaConf.load(cfg_path))))
    return out
