"""``python -m torchrings.status <sweep_dir>``: where the jobs of a sweep stand.

One line per job: its state, progress ``t / t_max``, the last ``gamma`` and ``M``, the
age of the newest file written in its directory, and the job (its identity-defining
overrides, which are also its directory name). The state is one of

``finished``
    its newest checkpoint reached ``t_max``;
``running``
    not finished, and a file in the job directory was written less than
    ``--stale-after`` ago (default 15 minutes);
``stale``
    not finished, has a checkpoint, and nothing was written for ``--stale-after``:
    killed, preempted and not (yet) requeued, or waiting in the queue after a requeue;
``fresh``
    nothing computed yet (no checkpoint) and nothing written recently: a job of the
    sweep that has not started (listed from the sweep's ``multirun.yaml``), or one that
    died before its first checkpoint.

Progress, gamma and M are those of the newest checkpoint (what a requeued or re-run job
resumes from). ``t_max`` is ``--t-max`` if given, else the job's own (its
``.hydra/config.yaml``, written when it last started), or that of the sweep's last launch
(``multirun.yaml``) if the job is part of it and has not started since.
``--stale-after`` must exceed the longest quiet spell of a running job: the job log gets
a line every ``progress_every`` seconds (10 by default) and a checkpoint every
``checkpoint_every``. ``--json`` prints the same as a list of
objects; the exit status is 0, or 2 for a sweep directory that does not exist.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from .io.checkpoint import list_checkpoints
from .sweep import find_jobs

STATES = ("finished", "running", "stale", "fresh")
#: The subdir pattern of conf/config.yaml; multirun.yaml files with another are not expanded.
JOBDIR_PATTERN = "${tr_jobdir:${hydra.job.override_dirname}}"
DEFAULT_STALE_AFTER = 900.0


@dataclass
class JobStatus:
    """One job of a sweep, as :func:`sweep_status` sees it."""

    name: str                     # the directory, relative to the sweep directory
    state: str                    # one of STATES
    step: int = 0                 # of the newest checkpoint
    t: float = 0.0
    t_max: float | None = None
    gamma: float | None = None
    M: float | None = None
    age_s: float | None = None    # seconds since the newest write in the job directory
    overrides: list[str] = field(default_factory=list)
    path: str | None = None       # None for a job of the sweep that has no directory yet

    @property
    def progress(self) -> float | None:
        if not self.t_max:
            return None if self.t_max is None else 1.0
        return min(1.0, self.t / self.t_max)


# ---------------------------------------------------------------------- helpers
def parse_duration(text: str) -> float:
    """``"900"``, ``"90s"``, ``"15m"``, ``"2h"``, ``"1d"`` -> seconds."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*([smhd]?)\s*", str(text))
    if not m:
        raise argparse.ArgumentTypeError(f"not a duration: {text!r} (e.g. 900, 90s, 15m, 2h)")
    return float(m.group(1)) * {"": 1, "s": 1, "m": 60, "h": 3600, "d": 86400}[m.group(2)]


#: Files that the picture commands (torchrings.plot, torchrings.movie) write into a job
#: directory by default, and their temporary names: not a sign that the job is running.
PICTURE_FILES = re.compile(r"^\.?(summary|movie)(\.tmp\d+)?\.(png|pdf|svg|mp4|gif)$")


def newest_write(job_dir: Path) -> float | None:
    """The newest modification time of any file under ``job_dir`` (None if it has none),
    leaving out the summary figure and movie (:data:`PICTURE_FILES`)."""
    newest = None
    for root, _dirs, files in os.walk(job_dir):
        for name in files:
            if PICTURE_FILES.match(name):
                continue
            try:
                mtime = os.stat(os.path.join(root, name)).st_mtime
            except OSError:  # removed meanwhile (old checkpoints, temporary files)
                continue
            newest = mtime if newest is None else max(newest, mtime)
    return newest


def _mtime(path: Path) -> float:
    try:
        return path.stat().st_mtime
    except OSError:
        return 0.0


def _load(path: Path) -> dict[str, Any]:
    import torch

    try:  # lazily: only the small "step" and "last" entries are read
        return torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except (RuntimeError, TypeError):
        return torch.load(path, map_location="cpu", weights_only=True)


def newest_checkpoint(job_dir: Path) -> dict[str, Any] | None:
    """``{"step", "last"}`` of the newest loadable checkpoint of a job, or None."""
    for step, path in reversed(list_checkpoints(job_dir / "checkpoints")):
        try:
            ckpt = _load(path)
        except Exception:  # a file being replaced, or truncated by a crash
            continue
        return {"step": int(ckpt.get("step", step)), "last": dict(ckpt.get("last", {}))}
    return None


def _finite(x: Any) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _jobdir_name(override_dirname: str) -> str:
    name = override_dirname.replace("/", "_")  # as torchrings.run names job directories
    return name if name else "default"


def expected_jobs(multirun_yaml: Path) -> tuple[dict[str, list[str]], float | None]:
    """The job directories a sweep's last launch creates (name -> overrides), and its t_max.

    Expands the launch's ``hydra.sweeper.params`` and command-line overrides as Hydra's
    basic sweeper does; returns ``({}, None)`` where that is not possible (another
    sweeper, another ``hydra.sweep.subdir``, an unreadable file).
    """
    try:
        from hydra._internal.config_loader_impl import get_overrides_dirname
        from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
        from hydra.core.override_parser.overrides_parser import OverridesParser

        cfg = OmegaConf.load(multirun_yaml)
        hydra = cfg.hydra
        sweeper = str(OmegaConf.select(hydra, "sweeper._target_", default=""))
        subdir = OmegaConf.to_container(hydra.sweep, resolve=False).get("subdir")
        if not sweeper.endswith("BasicSweeper") or subdir != JOBDIR_PATTERN:
            return {}, None
        params = OmegaConf.to_container(hydra.sweeper, resolve=False).get("params") or {}
        args = [f"{k}={v}" for k, v in params.items()] + list(hydra.overrides.task)
        parser = OverridesParser.create()
        od = hydra.job.config.override_dirname
        exclude = _exclude_keys(od)
        out = {}
        for batch in BasicSweeper.split_arguments(parser.parse_overrides(args), None):
            for job in batch:
                name = get_overrides_dirname(parser.parse_overrides(job), exclude,
                                             str(od.item_sep), str(od.kv_sep))
                out[_jobdir_name(name)] = list(job)
        t_max = _finite(OmegaConf.to_container(cfg, resolve=False).get("t_max"))
        return out, t_max
    except Exception:
        return {}, None


def _exclude_keys(od: Any) -> list[str]:
    raw = OmegaConf.to_container(od, resolve=False).get("exclude_keys")
    if isinstance(raw, list):
        return [str(k) for k in raw]
    from .config import NON_IDENTITY_KEYS  # conf/config.yaml: ${tr_non_identity:}

    return list(NON_IDENTITY_KEYS)


def _state(finished: bool, has_ckpt: bool, age: float | None, stale_after: float) -> str:
    if finished:
        return "finished"
    if age is not None and age < stale_after:
        return "running"
    return "stale" if has_ckpt else "fresh"


# ---------------------------------------------------------------------- the sweep
def sweep_status(sweep_dir: str | Path, stale_after: float = DEFAULT_STALE_AFTER,
                 t_max: float | None = None, now: float | None = None) -> list[JobStatus]:
    """The status of every job under ``sweep_dir``, sorted by name.

    A job is a directory holding ``.hydra/config.yaml`` (at any depth), plus the jobs a
    ``multirun.yaml`` under ``sweep_dir`` lists that have no directory yet.
    """
    sweep_dir = Path(sweep_dir)
    now = time.time() if now is None else now
    launches = {}  # job path -> (overrides, t_max, when) of the last launch listing it
    for mr in sorted(sweep_dir.glob("**/multirun.yaml")):
        jobs, mr_t_max = expected_jobs(mr)
        for name, ov in jobs.items():
            launches[mr.parent / name] = (ov, mr_t_max, _mtime(mr))

    out: list[JobStatus] = []
    seen = set()
    for job in find_jobs(sweep_dir):
        seen.add(job.path)
        cfg = job.config
        ckpt = newest_checkpoint(job.path)
        dt = _finite(cfg.get("dt"))
        target = _finite(cfg.get("t_max"))  # as of the job's last start
        _, mr_t_max, launched = launches.get(job.path, (None, None, None))
        if mr_t_max is not None and launched > _mtime(job.path / ".hydra" / "config.yaml"):
            target = mr_t_max  # relaunched since (e.g. with a larger t_max), not started yet
        target = t_max if t_max is not None else target
        step = ckpt["step"] if ckpt else 0
        t = step * dt if dt else 0.0
        finished = (ckpt is not None and target is not None and dt is not None
                    and step >= int(round(target / dt)))
        mtime = newest_write(job.path)
        age = None if mtime is None else max(0.0, now - mtime)
        last = ckpt["last"] if ckpt else {}
        out.append(JobStatus(
            name=job.path.relative_to(sweep_dir).as_posix(),
            state=_state(finished, ckpt is not None, age, stale_after),
            step=step, t=t, t_max=target, gamma=_finite(last.get("gamma")),
            M=_finite(last.get("M")), age_s=age, overrides=list(job.overrides),
            path=str(job.path)))
    for path, (ov, mr_t_max, _) in launches.items():
        if path not in seen:
            out.append(JobStatus(name=path.relative_to(sweep_dir).as_posix(), state="fresh",
                                 t_max=t_max if t_max is not None else mr_t_max,
                                 overrides=list(ov)))
    return sorted(out, key=lambda s: s.name)


# ---------------------------------------------------------------------- printing
def _age(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    for unit, size in (("d", 86400), ("h", 3600), ("m", 60)):
        if seconds >= size:
            return f"{seconds / size:.1f}{unit}"
    return f"{seconds:.0f}s"


def _num(x: float | None, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def format_table(jobs: list[JobStatus]) -> str:
    head = ("STATE", "T / T_MAX", "DONE", "GAMMA", "M", "AGE", "JOB")
    rows = []
    for j in jobs:
        done = j.progress
        rows.append((j.state, f"{j.t:g} / {_num(j.t_max, 'g')}",
                     "-" if done is None else f"{100 * done:.0f}%",
                     _num(j.gamma, ".4f"), _num(j.M, ".3g"), _age(j.age_s), j.name))
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head) - 1)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r[:-1], widths, strict=True)) + "  " + r[-1]
             for r in [head, *rows]]
    counts = ", ".join(f"{sum(j.state == s for j in jobs)} {s}" for s in STATES)
    lines.append(f"{len(jobs)} jobs: {counts}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m torchrings.status",
        description="List the jobs of a torchrings sweep: state (finished, running, stale, "
                    "fresh), progress t / t_max, last gamma and M.",
        epilog="running vs stale: a job is running if a file in its directory was written "
               "within --stale-after. See the module docstring (pydoc torchrings.status).")
    ap.add_argument("sweep_dir", type=Path, nargs="+",
                    help="a sweep directory (the `out` of the sweep; job directories are "
                         "found at any depth below it)")
    ap.add_argument("--stale-after", type=parse_duration, default=DEFAULT_STALE_AFTER,
                    metavar="DURATION",
                    help="an unfinished job with no write for this long is stale (or fresh, "
                         "without a checkpoint); seconds or 90s, 15m, 2h (default: 15m)")
    ap.add_argument("--t-max", type=float, default=None,
                    help="judge progress against this t_max instead of the jobs' own")
    ap.add_argument("--state", action="append", choices=STATES, default=None,
                    help="list only jobs in this state (repeatable); the summary counts all")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    a = ap.parse_args(argv)
    jobs: list[JobStatus] = []
    for d in a.sweep_dir:
        if not d.is_dir():
            print(f"torchrings.status: error: {d} is not a directory", file=sys.stderr)
            return 2
        found = sweep_status(d, stale_after=a.stale_after, t_max=a.t_max)
        if len(a.sweep_dir) > 1:
            for j in found:
                j.name = f"{d.as_posix().rstrip('/')}/{j.name}"
        jobs += found
    shown = [j for j in jobs if a.state is None or j.state in a.state]
    if a.json:
        text = json.dumps([{**asdict(j), "progress": j.progress} for j in shown], indent=1)
    else:
        text = format_table(shown)
        if a.state is not None:  # the summary line counts every job
            text = text.rsplit("\n", 1)[0] + "\n" + format_table(jobs).rsplit("\n", 1)[1]
    try:
        print(text, flush=True)
    except BrokenPipeError:  # `... | head`
        sys.stderr.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
