"""``python -m torchrings.plot <job_dir>``: a job's one-page summary figure.

One PNG to read at a glance: ``gamma(t)``, ``M(t)`` and ``c_in(t)``, ``c_out(t)`` on the
left (every replica as a thin line, their mean as a thick one), the last frame on the right
(replica 0 of a batched job, or ``--replica``). Written to ``<job_dir>/summary.png`` unless
``-o`` says otherwise (``.png``, ``.pdf`` or ``.svg``). Like the movie it reads only closed
segment files, so it works on a running job too. The exit status is 0, or 2 for a user
error (one line on stderr).

From Python: :func:`write_summary` (what the runner calls at the end of a job) and
:func:`draw_summary` (the :class:`~matplotlib.figure.Figure`).
"""

from __future__ import annotations

import argparse
import os
import warnings
from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .jobview import JobError, JobView, run_cli
from .plotting import draw_positions

SUFFIXES = (".png", ".pdf", ".svg")
SUMMARY_NAME = "summary.png"
#: (observable, label, colour) of each curve, by panel.
PANELS = (
    (("gamma", r"$\gamma$", "C0"),),
    (("M", "M", "C5"),),  # not C2 or C3: those are the rings' green and red
    (("c_in", r"$c_{in}$", "C1"), ("c_out", r"$c_{out}$", "C4")),
)
YLABELS = (r"$\gamma$ (segregation)", "M (type-1 rings per cluster)",
           r"$c_{in}$, $c_{out}$")


def _curves(ax: Axes, obs: dict[str, dict[str, np.ndarray]],
            curves: tuple[tuple[str, str, str], ...]) -> None:
    """Each replica thin, the replica mean thick, for each observable of ``curves``."""
    for name, label, color in curves:
        if name not in obs:
            continue
        t, v = obs[name]["time"], obs[name]["value"]
        if v.shape[1] > 1:
            ax.plot(t, v, color=color, lw=0.6, alpha=0.35)
            with warnings.catch_warnings():  # all-NaN rows (no type-1 contact yet)
                warnings.simplefilter("ignore", RuntimeWarning)
                mean = np.nanmean(v, axis=1)
            ax.plot(t, mean, color=color, lw=2.0, label=f"{label}, mean of {v.shape[1]}")
        else:
            ax.plot(t, v[:, 0], color=color, lw=1.6, label=label)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8, loc="best")


def draw_summary(job: str | Path | JobView, replica: int = 0) -> Figure:
    """The summary :class:`~matplotlib.figure.Figure` of a job (headless, Agg).

    Args:
        job: the job directory (or its ``trajectory/``), or a :class:`JobView` of it.
        replica: the replica of a batched job whose last frame is drawn.

    Raises:
        JobError: no job there, no segment yet, ``replica`` out of range.
    """
    view = job if isinstance(job, JobView) else JobView(job)
    view.check_replica(replica)
    obs = view.observables()
    fig = Figure(figsize=(12.0, 6.4), dpi=100, facecolor="white")
    FigureCanvasAgg(fig)
    gs = fig.add_gridspec(3, 2, width_ratios=(1.0, 1.0), left=0.07, right=0.995,
                          bottom=0.08, top=0.91, wspace=0.04, hspace=0.12)
    axes = [fig.add_subplot(gs[k, 0]) for k in range(3)]
    for k, (ax, curves) in enumerate(zip(axes, PANELS, strict=True)):
        _curves(ax, obs, curves)
        ax.set_ylabel(YLABELS[k], fontsize=9)
        if k < 2:
            ax.sharex(axes[2])
            ax.tick_params(labelbottom=False)
    axes[2].set_xlabel(r"t ($\tau_R$)")
    t_last = max((float(o["time"][-1]) for o in obs.values() if o["time"].size), default=0.0)
    t_max = view.config.get("t_max")
    of = f" / {t_max:g}" if isinstance(t_max, (int, float)) else ""
    fig.suptitle(f"{view.name}:  {view.describe()},  t = {t_last:g}{of}", fontsize=12)

    snap = fig.add_subplot(gs[:, 1])
    if view.frames:
        ref = view.frames[-1]
        pos = next(view.iter_positions([ref]))
        mask = view.rings(replica)
        label = f"{view.replica_label(replica)}\n" if view.replicas > 1 else ""
        draw_positions(pos[mask], view.types[mask], view.params[replica], ax=snap)
        snap.text(0.0, 1.0, f"{label}last frame, t = {ref.time:g}", transform=snap.transAxes,
                  ha="left", va="top", fontsize=10)
    else:
        snap.set_axis_off()
        snap.text(0.5, 0.5, "no frame yet", ha="center", va="center", transform=snap.transAxes)
    return fig


def write_summary(job_dir: Path, out: Path | None = None, replica: int = 0) -> Path:
    """Write the summary figure of a job and return its path.

    Args:
        job_dir: the job directory (or its ``trajectory/``).
        out: the file (``.png``, ``.pdf``, ``.svg``); default ``<job_dir>/summary.png``.
        replica: the replica of a batched job whose last frame is drawn.

    The file is written to a temporary name beside ``out`` and renamed, so a reader never
    sees half a figure.

    Raises:
        JobError: no job there, no segment yet, ``replica`` out of range, a bad suffix.
    """
    if out is not None and Path(out).suffix.lower() not in SUFFIXES:
        raise JobError(f"output {out} must end in {', '.join(SUFFIXES)}")
    view = JobView(job_dir)
    fig = draw_summary(view, replica=replica)
    out = view.job_dir / SUMMARY_NAME if out is None else Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.tmp{os.getpid()}{out.suffix}")
    try:
        fig.savefig(tmp, dpi=fig.dpi)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m torchrings.plot",
        description="Write a torchrings job's summary figure: gamma(t), M(t), c_in/c_out(t) "
                    "(every replica and their mean) and the last frame.")
    ap.add_argument("job_dir", type=Path, help="a job directory (holding trajectory/)")
    ap.add_argument("-o", "--output", type=Path, default=None, metavar="FILE",
                    help=f"the figure, .png, .pdf or .svg (default: JOB_DIR/{SUMMARY_NAME})")
    ap.add_argument("--replica", type=int, default=0, metavar="B",
                    help="of a batched job, the replica whose last frame is drawn (default 0)")
    a = ap.parse_args(argv)
    return run_cli("torchrings.plot", lambda: write_summary(a.job_dir, a.output,
                                                            replica=a.replica))


if __name__ == "__main__":
    raise SystemExit(main())
