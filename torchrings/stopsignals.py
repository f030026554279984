"""The runner's stop signals, caught from the start of the process.

In ``python -m torchrings.run`` (and ``torchrings-run``) this module is the first
import of the package and calls :func:`install_early` before torch, Hydra or numpy are
imported (2-10 s of imports), so a SIGTERM, SIGINT or SIGUSR2 that arrives while
the job is still setting up is recorded instead of killing the process half-way
through an import; the job then acts on it once (:class:`StopSignals`). Standard
library only, so that importing it costs nothing.
"""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Callable
from typing import Any

#: Signals that checkpoint and stop a job (USR2: SLURM/submitit preemption and timeout).
STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGTERM", "SIGINT", "SIGUSR2")
                     if hasattr(signal, n))

_early: dict[int, Any] = {}  # signal -> the handler before install_early
_pending: list[int] = []
_listener: Callable[[int], None] | None = None


def _record(signum: int, _frame: Any) -> None:
    if _listener is not None:
        _listener(signum)
    else:
        _pending.append(signum)


def install_early() -> None:
    """Record the stop signals from now on (call first thing in the process)."""
    for s in STOP_SIGNALS:
        if s not in _early:
            _early[s] = signal.signal(s, _record)


def installed_early() -> bool:
    return bool(_early)


def pending() -> int | None:
    """The first stop signal received while no job listened (and forget them all)."""
    first = _pending[0] if _pending else None
    _pending.clear()
    return first


class StopSignals:
    """A job's stop-signal handling: calls ``on_signal(signum)`` for each stop signal
    while active; :meth:`previous` gives the handler to hand a signal on to (submitit's,
    when it installed one before the job).

    With :func:`install_early` in force the early handler stays and only the listener
    changes; otherwise the job installs its own handlers and restores the old ones on
    :meth:`close`, except after a stop, when further stop signals are ignored until the
    process has exited (a second SIGTERM must not kill it mid-exit).
    """

    def __init__(self, on_signal: Callable[[int], None]) -> None:
        global _listener
        self._old: dict[int, Any] = {}
        if installed_early():
            _listener = on_signal
        else:
            self._old = {s: signal.signal(s, lambda n, _f: on_signal(n))
                         for s in STOP_SIGNALS}

    def previous(self, signum: int) -> Any:
        return _early.get(signum) if installed_early() else self._old.get(signum)

    def close(self, stopping: bool) -> None:
        global _listener
        if installed_early():
            _listener = (lambda _n: None) if stopping else None
            return
        for s, h in self._old.items():
            signal.signal(s, signal.SIG_IGN if stopping else h)


def launched_as_runner() -> bool:
    """True in ``python -m torchrings.run`` and ``torchrings-run`` (judged from the
    command line, before anything else is imported)."""
    argv = list(getattr(sys, "orig_argv", []))
    if "-m" in argv[:-1] and argv[argv.index("-m") + 1] == "torchrings.run":
        return True
    return os.path.basename(sys.argv[0] if sys.argv else "") == "torchrings-run"


if launched_as_runner():  # imported first by torchrings/__init__.py
    install_early()
