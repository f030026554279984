"""Progress reporting: a log line at a wall-clock interval, a live bar on a terminal."""

from __future__ import annotations

import logging
import math
import sys
import time

log = logging.getLogger("torchrings")


def _hms(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    s = int(round(seconds))
    return f"{s // 3600:d}:{s % 3600 // 60:02d}:{s % 60:02d}"


class Progress:
    """Reports ``step, t, gamma, M, steps/s, ETA``.

    A log line (for Hydra's job log and SLURM output) every ``every`` wall seconds;
    when stderr is a terminal, also a live one-line bar redrawn at most 4 times a second.
    The rate (and the ETA) count from the first step that completed, so that the
    compilation and the first neighbour build inside it do not distort them; ``last``
    (the observables of the last record, kept in a checkpoint) fills gamma and M of a
    resumed run until its next record.
    """

    def __init__(self, total_steps: int, dt: float, every: float,
                 live: bool | None = None, last: dict[str, float] | None = None) -> None:
        self.total = total_steps
        self.dt = dt
        self.every = every
        self.live = sys.stderr.isatty() if live is None else live
        self.first: tuple[int, float] | None = None  # (step, wall time) of the first update
        self.last_log = time.perf_counter()
        self.last_bar = 0.0
        self.gamma = float((last or {}).get("gamma", math.nan))
        self.M = float((last or {}).get("M", math.nan))

    def rate(self, step: int) -> float:
        """Steps per wall second since the first completed step (nan before two)."""
        if self.first is None or step <= self.first[0]:
            return float("nan")
        return (step - self.first[0]) / (time.perf_counter() - self.first[1])

    def line(self, step: int) -> str:
        rate = self.rate(step)
        eta = (self.total - step) / rate if rate > 0 else float("inf")
        shown = f"{rate:.0f}" if math.isfinite(rate) else "?"
        return (f"step {step}/{self.total} t={step * self.dt:.2f} gamma={self.gamma:.4f} "
                f"M={self.M:.3f} {shown} steps/s ETA {_hms(eta)}")

    def update(self, step: int, observables: dict[str, float] | None = None) -> None:
        if observables:
            self.gamma = observables.get("gamma", self.gamma)
            self.M = observables.get("M", self.M)
        now = time.perf_counter()
        if self.first is None:
            self.first = (step, now)
        if now - self.last_log >= self.every:
            self.last_log = now
            self._clear()
            log.info(self.line(step))
        if self.live and now - self.last_bar >= 0.25:
            self.last_bar = now
            frac = step / self.total if self.total else 1.0
            bar = "#" * int(30 * frac)
            sys.stderr.write(f"\r[{bar:<30}] {100 * frac:5.1f}% {self.line(step)}")
            sys.stderr.flush()

    def _clear(self) -> None:
        if self.live:
            sys.stderr.write("\r\033[K")

    def close(self, step: int) -> None:
        self._clear()
        log.info(self.line(step))
