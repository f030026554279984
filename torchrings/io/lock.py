"""One writer per job: an exclusive lock on ``<job>/.lock`` held for the life of the run.

The lock is an ``flock`` on an open file, so the operating system releases it when the
process ends in any way (exit, crash, ``kill -9``): a killed job never blocks its own
resume, and there is no stale lock to clean up. The file records who holds it (host,
pid, start time), which the refusal message of a second writer names.

Cluster file systems: ``flock`` is honoured across nodes on NFSv4 (the Linux client
maps it to a POSIX lock), on Lustre mounted with ``-o flock`` and on GPFS/BeeGFS; where
the file system does not support locks at all (``ENOLCK``/``EOPNOTSUPP``), the lock
falls back to the recorded holder: a live pid on the same host, or a different host
that wrote the file less than :data:`FOREIGN_HOST_GRACE_S` ago, refuses the run.
"""

from __future__ import annotations

import datetime as _dt
import errno
import fcntl
import json
import os
import socket
import time
from pathlib import Path
from typing import Any

LOCK_FILE = ".lock"
#: Without OS locks: how long a holder on another host (whose pid cannot be checked)
#: is taken as live after it last touched the lock file (the runner touches it at each
#: checkpoint).
FOREIGN_HOST_GRACE_S = 3600.0


class JobLocked(Exception):
    """Another live process holds the job's lock (the message names it)."""


def _holder(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text() or "{}")
    except (OSError, ValueError):
        return {}


def _describe(job_dir: Path, holder: dict[str, Any]) -> str:
    who = ", ".join(f"{k} {holder[k]}" for k in ("host", "pid", "since") if k in holder)
    return (f"{job_dir} is in use by a live run ({who or 'holder unknown'}); refusing to "
            "start a second writer on the same job (wait for it to end, or stop it)")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class JobLock:
    """The exclusive lock of one job directory. :meth:`acquire` or raise
    :class:`JobLocked`; :meth:`release` (also on ``with`` exit)."""

    def __init__(self, job_dir: Path) -> None:
        self.job_dir = Path(job_dir)
        self.path = self.job_dir / LOCK_FILE
        self._fd: int | None = None
        self._os_lock = False

    def acquire(self) -> JobLock:
        """Take the lock without waiting. The job directory must exist."""
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            self._os_lock = True
        except BlockingIOError:
            os.close(fd)
            raise JobLocked(_describe(self.job_dir, _holder(self.path))) from None
        except OSError as err:
            if err.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS):
                os.close(fd)
                raise
            self._check_recorded_holder(fd)
        self._fd = fd
        me = {"host": socket.gethostname(), "pid": os.getpid(),
              "since": _dt.datetime.now().astimezone().isoformat(timespec="seconds")}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(me).encode(), 0)
        return self

    def _check_recorded_holder(self, fd: int) -> None:
        """No OS locks on this file system: trust the recorded holder instead."""
        holder = _holder(self.path)
        if not holder or holder.get("pid") == os.getpid():
            return
        if holder.get("host") == socket.gethostname():
            live = _pid_alive(int(holder.get("pid", -1)))
        else:
            live = time.time() - self.path.stat().st_mtime < FOREIGN_HOST_GRACE_S
        if live:
            os.close(fd)
            raise JobLocked(_describe(self.job_dir, holder))

    def heartbeat(self) -> None:
        """Touch the lock file (its age tells a holder on a lock-less file system apart
        from a dead one)."""
        if self._fd is not None:
            os.utime(self.path)

    def release(self) -> None:
        if self._fd is not None:
            try:
                if self._os_lock:
                    fcntl.flock(self._fd, fcntl.LOCK_UN)
            finally:
                os.close(self._fd)
                self._fd = None

    def __enter__(self) -> JobLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
