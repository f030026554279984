"""Checkpoints: atomic, the last few kept, loadable with ``torch.load(weights_only=True)``.

A checkpoint holds the simulation's :meth:`Simulation.state_dict` (state, step,
generator states, neighbour-list capacity), the job identity and its hash, the
resolved config, and the writers' positions, so that a resumed run continues bit for
bit where the checkpoint was taken.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import torch

from .atomic import atomic_write

PATTERN = re.compile(r"^ckpt_(\d{12})\.pt$")
FORMAT_VERSION = 1


def checkpoint_path(directory: Path, step: int) -> Path:
    return Path(directory) / f"ckpt_{step:012d}.pt"


def list_checkpoints(directory: Path) -> list[tuple[int, Path]]:
    """``(step, path)`` of the complete checkpoints in ``directory``, oldest first."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    out = []
    for p in directory.iterdir():
        m = PATTERN.match(p.name)
        if m:
            out.append((int(m.group(1)), p))
    return sorted(out)


def save_checkpoint(directory: Path, step: int, payload: dict[str, Any], keep: int) -> Path:
    """Write ``payload`` atomically as the checkpoint of ``step``; keep the last ``keep``."""
    path = checkpoint_path(directory, step)
    payload = {"format_version": FORMAT_VERSION, "step": int(step), **payload}
    atomic_write(path, lambda tmp: torch.save(payload, tmp))
    for _, old in list_checkpoints(directory)[:-keep]:
        old.unlink(missing_ok=True)
    return path


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Load a checkpoint with ``weights_only=True`` onto the CPU."""
    return torch.load(path, map_location="cpu", weights_only=True)


def latest_checkpoint(directory: Path) -> dict[str, Any] | None:
    """The newest loadable checkpoint in ``directory`` (corrupt ones are skipped)."""
    for _, path in reversed(list_checkpoints(directory)):
        try:
            return load_checkpoint(path)
        except Exception:  # a truncated file from a crash of a non-atomic copy
            continue
    return None
