"""Atomic file writes: temporary file in the same folder, fsync, rename, fsync folder."""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from pathlib import Path

#: The temporary files of :func:`atomic_write` (``.<name>.tmp<pid>``).
TMP_PATTERN = re.compile(r"^\..+\.tmp\d+$")


class OutputError(Exception):
    """Writing an output file failed (disk full, I/O error, permissions).

    Attributes: ``path`` (the file that was being written), ``error`` (the cause).
    """

    def __init__(self, path: Path, error: BaseException) -> None:
        self.path = Path(path)
        self.error = error
        super().__init__(f"writing {self.path} failed: {describe_error(error, self.path)}")


def describe_error(error: BaseException, path: Path) -> str:
    """A short reason for a failed write: the OS error's text where there is one (also
    when h5py or torch wrapped it), else the first line of the message and the free
    space left where ``path`` lives."""
    if isinstance(error, OSError) and error.errno:
        return f"{os.strerror(error.errno)} (errno {error.errno})"
    text = str(error)
    m = re.search(r"errno = (\d+)", text)
    if m:
        return f"{os.strerror(int(m.group(1)))} (errno {m.group(1)})"
    reason = text.splitlines()[0] if text else type(error).__name__
    for folder in (Path(path), *Path(path).parents):
        try:
            st = os.statvfs(folder)
        except OSError:
            continue
        return f"{reason} ({st.f_bavail * st.f_frsize} bytes free there)"
    return reason


def ensure_writable_dir(path: Path) -> None:
    """Create ``path`` (and its parents) and prove it writable with a probe file; raise
    ``OSError`` otherwise."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    probe = path / f".write-test.{os.getpid()}"
    probe.write_bytes(b"")
    probe.unlink()


def fsync_dir(path: Path) -> None:
    """Make a rename inside ``path`` durable."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call ``write(tmp)`` then rename ``tmp`` to ``path``: readers see all or nothing.

    Raises :class:`OutputError` naming ``path`` when the write fails (``OSError``, or the
    ``RuntimeError`` with which torch and h5py report a failed write); the temporary file
    is removed.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write(tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        fsync_dir(path.parent)
    except (OSError, RuntimeError) as err:
        raise OutputError(path, err) from err
    finally:
        try:
            if tmp.exists():
                tmp.unlink()
        except OSError:
            pass


def remove_orphaned_temporaries(directory: Path) -> list[Path]:
    """Delete the temporary files that killed writers left in ``directory`` (call only
    while holding the job's lock, when no other writer can be live)."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    removed = []
    for p in directory.iterdir():
        if p.is_file() and TMP_PATTERN.match(p.name):
            p.unlink(missing_ok=True)
            removed.append(p)
    return removed
