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
    The rate shown (and the ETA) is the current one, over the last ``every`` seconds or
    more (the steps since the previous log line), so a run that speeds up or slows down
    shows it at once; the line also gives the mean since the first step that completed
    (so that the compilation and the first neighbour build inside it count in neither);
    ``last``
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
        self.mark: tuple[int, float] | None = None  # (step, wall time) of the last log line
        self.current = float("nan")  # the rate between the last two marks
        self.last_log = time.perf_counter()
        self.last_bar = 0.0
        self.gamma = float((last or {}).get("gamma", math.nan))
        self.M = float((last or {}).get("M", math.nan))

    def rate(self, step: int, now: float | None = None) -> float:
        """Steps per wall second since the first completed step (nan before two)."""
        if self.first is None or step <= self.first[0]:
            return float("nan")
        now = time.perf_counter() if now is None else now
        return (step - self.first[0]) / (now - self.first[1])

    def current_rate(self, step: int, now: float | None = None) -> float:
        """Steps per wall second since the last log line (since the first completed step
        before the first line; nan before two steps)."""
        start = self.mark or self.first
        if start is None or step <= start[0]:
            return self.current
        now = time.perf_counter() if now is None else now
        return (step - start[0]) / (now - start[1])

    def line(self, step: int, now: float | None = None) -> str:
        now = time.perf_counter() if now is None else now
        rate = self.current_rate(step, now)
        mean = self.rate(step, now)
        eta = (self.total - step) / rate if rate > 0 else float("inf")
        shown = f"{rate:.0f}" if math.isfinite(rate) else "?"
        avg = f" (mean {mean:.0f})" if math.isfinite(mean) and self.mark is not None else ""
        return (f"step {step}/{self.total} t={step * self.dt:.2f} gamma={self.gamma:.4f} "
                f"M={self.M:.3f} {shown} steps/s{avg} ETA {_hms(eta)}")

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
            log.info(self.line(step, now))
            self.current = self.current_rate(step, now)
            self.mark = (step, now)
        if self.live and now - self.last_bar >= 0.25:
            self.last_bar = now
            frac = step / self.total if self.total else 1.0
            bar = "#" * int(30 * frac)
            sys.stderr.write(f"\r[{bar:<30}] {100 * frac:5.1f}% {self.line(step, now)}")
            sys.stderr.flush()

    def _clear(self) -> None:
        if self.live:
            sys.stderr.write("\r\033[K")

    def close(self, step: int) -> None:
        self._clear()
        log.info(self.line(step))
