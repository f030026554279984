"""Checkpoints: atomic, verified, the last few kept, loadable with ``torch.load``.

A checkpoint holds the simulation's :meth:`Simulation.state_dict` (state, step,
generator states, neighbour-list reference positions and capacity), the job identity
and its hash, the resolved config, and the writers' positions, so that a resumed run
continues bit for bit where the checkpoint was taken.

Each checkpoint carries ``checksum``, a SHA-256 over its whole content (every tensor's
bytes, dtype and shape, every key and value; :func:`content_digest`), checked on load:
a truncated file fails to load and a file whose bytes were changed fails the checksum,
and either is reported as :class:`CorruptCheckpoint`. Checkpoints written before
checksums existed (``format_version`` 1) load unverified.
"""

from __future__ import annotations

import hashlib
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from .atomic import atomic_write

PATTERN = re.compile(r"^ckpt_(\d{12})\.pt$")
#: 2: with ``checksum``; 1: without (loads unverified).
FORMAT_VERSION = 2
#: Where damaged checkpoints are moved (kept, never deleted).
CORRUPT_DIR = "corrupt"


class CorruptCheckpoint(Exception):
    """A checkpoint file that cannot be trusted: unreadable, truncated or altered."""

    def __init__(self, path: Path, reason: str) -> None:
        super().__init__(f"{path}: {reason}")
        self.path = Path(path)
        self.reason = reason


def checkpoint_path(directory: Path, step: int) -> Path:
    return Path(directory) / f"ckpt_{step:012d}.pt"


def list_checkpoints(directory: Path) -> list[tuple[int, Path]]:
    """``(step, path)`` of the checkpoint files in ``directory``, oldest first."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    out = []
    for p in directory.iterdir():
        m = PATTERN.match(p.name)
        if m:
            out.append((int(m.group(1)), p))
    return sorted(out)


def _feed(h: Any, obj: Any) -> None:
    """Feed a canonical serialization of ``obj`` (tensors, containers, scalars) to ``h``."""
    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous().reshape(-1)
        h.update(f"T{t.dtype}{tuple(obj.shape)}".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    elif isinstance(obj, dict):
        h.update(f"D{len(obj)}".encode())
        for k in sorted(obj, key=str):
            h.update(f"K{k!r}".encode())
            _feed(h, obj[k])
    elif isinstance(obj, (list, tuple)):
        h.update(f"L{len(obj)}".encode())
        for v in obj:
            _feed(h, v)
    elif isinstance(obj, (bytes, bytearray)):
        h.update(b"B" + bytes(obj))
    else:
        h.update(f"V{type(obj).__name__}:{obj!r}".encode())


def content_digest(payload: dict[str, Any]) -> str:
    """SHA-256 (hex) of a checkpoint's content, the ``checksum`` key left out."""
    h = hashlib.sha256()
    _feed(h, {k: v for k, v in payload.items() if k != "checksum"})
    return h.hexdigest()


def load_checkpoint(path: Path, verify: bool = True) -> dict[str, Any]:
    """Load a checkpoint with ``weights_only=True`` onto the CPU and verify its checksum.

    Raises :class:`CorruptCheckpoint` naming the file when it cannot be read or its
    content does not match its checksum.
    """
    path = Path(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # truncated zip, garbage pickle, unreadable file
        raise CorruptCheckpoint(path, f"unreadable ({type(err).__name__}: "
                                      f"{str(err).splitlines()[0] if str(err) else ''})"
                                ) from None
    if not isinstance(payload, dict) or "step" not in payload:
        raise CorruptCheckpoint(path, "not a torchrings checkpoint")
    if verify and "checksum" in payload and content_digest(payload) != payload["checksum"]:
        raise CorruptCheckpoint(path, "checksum mismatch (the file's content was altered)")
    if verify and "checksum" not in payload and int(payload.get("format_version", 1)) >= 2:
        raise CorruptCheckpoint(path, "checksum missing")
    return payload


def save_checkpoint(directory: Path, step: int, payload: dict[str, Any], keep: int) -> Path:
    """Write ``payload`` atomically as the checkpoint of ``step``; keep the last ``keep``.

    The new file is read back and verified before older ones are rotated out, so a
    failed or damaged write never leaves the job without a valid checkpoint.
    """
    path = checkpoint_path(directory, step)
    payload = {"format_version": FORMAT_VERSION, "step": int(step), **payload}
    payload["checksum"] = content_digest(payload)
    atomic_write(path, lambda tmp: torch.save(payload, tmp))
    load_checkpoint(path)  # raises CorruptCheckpoint: then nothing older is removed
    for _, old in list_checkpoints(directory)[:-keep]:
        old.unlink(missing_ok=True)
    return path


def move_aside(path: Path, subdir: str = CORRUPT_DIR) -> Path:
    """Move a damaged file into ``<its folder>/<subdir>/`` (kept, not deleted)."""
    path = Path(path)
    dest_dir = path.parent / subdir
    dest_dir.mkdir(exist_ok=True)
    dest = dest_dir / path.name
    if dest.exists():
        dest = dest_dir / f"{path.name}.{time.strftime('%Y%m%d-%H%M%S')}.{os.getpid()}"
    os.replace(path, dest)
    return dest


@dataclass
class CheckpointSearch:
    """What :func:`newest_valid_checkpoint` found."""

    checkpoint: dict[str, Any] | None
    path: Path | None
    #: ``(original path, where it was moved, reason)`` of each damaged checkpoint
    damaged: list[tuple[Path, Path, str]]
    #: the valid checkpoints, oldest first (``(step, path)``)
    valid: list[tuple[int, Path]]


def newest_valid_checkpoint(directory: Path, move_damaged: bool = True) -> CheckpointSearch:
    """The newest checkpoint of ``directory`` that loads and verifies.

    Every damaged checkpoint met on the way (newer than the one returned) is moved to
    ``<directory>/corrupt/`` when ``move_damaged``; the older ones are verified too, so
    that :attr:`CheckpointSearch.valid` lists only checkpoints a fallback can trust.
    """
    found: dict[str, Any] | None = None
    found_path: Path | None = None
    damaged: list[tuple[Path, Path, str]] = []
    valid: list[tuple[int, Path]] = []
    for step, path in reversed(list_checkpoints(directory)):
        try:
            ckpt = load_checkpoint(path)
        except CorruptCheckpoint as err:
            dest = move_aside(path) if move_damaged else path
            damaged.append((path, dest, err.reason))
            continue
        valid.append((step, path))
        if found is None:
            found, found_path = ckpt, path
    return CheckpointSearch(found, found_path, damaged, sorted(valid))


def latest_checkpoint(directory: Path) -> dict[str, Any] | None:
    """The newest checkpoint of ``directory`` that loads and verifies (read only)."""
    for _, path in reversed(list_checkpoints(directory)):
        try:
            return load_checkpoint(path)
        except CorruptCheckpoint:
            continue
    return None
