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
    """

    def __init__(self, start_step: int, total_steps: int, dt: float, every: float,
                 live: bool | None = None) -> None:
        self.start_step = start_step
        self.total = total_steps
        self.dt = dt
        self.every = every
        self.live = sys.stderr.isatty() if live is None else live
        self.t0 = time.perf_counter()
        self.last_log = self.t0
        self.last_bar = 0.0
        self.gamma = float("nan")
        self.M = float("nan")

    def rate(self, step: int) -> float:
        el = time.perf_counter() - self.t0
        return (step - self.start_step) / el if el > 0 else float("nan")

    def line(self, step: int) -> str:
        rate = self.rate(step)
        eta = (self.total - step) / rate if rate > 0 else float("inf")
        return (f"step {step}/{self.total} t={step * self.dt:.2f} gamma={self.gamma:.4f} "
                f"M={self.M:.3f} {rate:.0f} steps/s ETA {_hms(eta)}")

    def update(self, step: int, observables: dict[str, float] | None = None) -> None:
        if observables:
            self.gamma = observables.get("gamma", self.gamma)
            self.M = observables.get("M", self.M)
        now = time.perf_counter()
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
