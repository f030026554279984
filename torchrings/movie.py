"""``python -m torchrings.movie <job_dir>``: a movie of a job's frames.

Rings filled by type as in the snapshots (type 1 red, type 2 green), the arena circle,
and the time stamp of each frame. MP4 (H.264) where an ffmpeg is found
(:func:`torchrings.plotting.find_ffmpeg`: on ``PATH``, or the one the ``movie`` extra
ships, ``pip install "torchrings[movie]"``), an animated GIF otherwise; ``-o`` chooses by
its suffix. A batched job shows every replica in a grid, or the ones ``--replica`` names.

Only closed segment files are read, so a job that is still running gives a movie of what it
has checkpointed so far. Frames are read and drawn one at a time; the movie is written to a
temporary file beside the output and renamed when complete. The exit status is 0, or 2 for
a user error (one line on stderr: no job there, no frames yet, a replica out of range, an
unknown suffix, MP4 asked for without ffmpeg).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
from matplotlib.animation import PillowWriter
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure

from .jobview import JobError, JobView, run_cli
from .plotting import (
    EDGE_COLORS,
    TYPE_COLORS,
    _colors,
    _setup_axes,
    ffmpeg_rc,
    find_ffmpeg,
    movie_writer,
)

SUFFIXES = (".mp4", ".gif")
DPI = 100
HEADER_PX = 40   # the band above the panels that holds the time stamp


def default_output(job_dir: Path) -> Path:
    """``<job_dir>/movie.mp4`` where an ffmpeg is found, else ``<job_dir>/movie.gif``."""
    return job_dir / ("movie.mp4" if find_ffmpeg() else "movie.gif")


def grid_shape(k: int) -> tuple[int, int]:
    """``(rows, cols)`` of a near-square grid of ``k`` panels, wider than tall."""
    cols = math.ceil(math.sqrt(k))
    return math.ceil(k / cols), cols


def panel_px(k: int) -> int:
    """Pixel size of each (square) panel for ``k`` panels: 600, 400 from two on."""
    return 600 if k == 1 else 400


class _ProgressBar:
    """``[#####     ]  12/120 frames`` on stderr, only when stderr is a terminal."""

    def __init__(self, total: int, live: bool | None = None) -> None:
        self.total = total
        self.live = sys.stderr.isatty() if live is None else live

    def __call__(self, done: int) -> None:
        if not self.live:
            return
        frac = done / self.total if self.total else 1.0
        sys.stderr.write(f"\r[{'#' * int(30 * frac):<30}] {done:>{len(str(self.total))}}/"
                         f"{self.total} frames")
        if done >= self.total:
            sys.stderr.write("\n")
        sys.stderr.flush()


class PaletteGifWriter(PillowWriter):
    """matplotlib's PillowWriter, each frame kept as a palette image (1 byte a pixel
    instead of 3), since Pillow holds every frame of a GIF until it writes the file."""

    def grab_frame(self, **savefig_kwargs: object) -> None:
        super().grab_frame(**savefig_kwargs)
        self._frames[-1] = self._frames[-1].convert("RGB").quantize(colors=256)


def render_movie(job_dir: str | Path, out: str | Path | None = None, every: int = 1,
                 fps: float = 10.0, replicas: list[int] | None = None,
                 progress: Callable[[int], None] | None = None) -> Path:
    """Write the movie of a job and return its path.

    Args:
        job_dir: the job directory (or its ``trajectory/``).
        out: the movie file (``.mp4`` or ``.gif``); default :func:`default_output`.
        every: take every ``every``-th frame (the first always).
        fps: frames per second of the movie.
        replicas: the replicas to show (one panel each); default all of them.
        progress: called with the number of frames drawn so far (after each frame);
            default a bar on stderr when stderr is a terminal.

    Raises:
        JobError: no job, no frames yet, a replica out of range, a bad suffix, ``every``
            or ``fps`` not positive, MP4 without ffmpeg.
    """
    view = JobView(job_dir)
    out = default_output(view.job_dir) if out is None else Path(out)
    if out.suffix.lower() not in SUFFIXES:
        raise JobError(f"output {out} must end in .mp4 or .gif")
    if every < 1:
        raise JobError(f"--every must be >= 1, got {every}")
    if not fps > 0:
        raise JobError(f"--fps must be > 0, got {fps}")
    shown = list(range(view.replicas)) if replicas is None else [
        view.check_replica(b) for b in replicas]
    if not shown:
        raise JobError("no replica to show")
    if not view.frames:
        raise JobError(f"job {view.name} has no frames yet: its segments in {view.traj_dir} "
                       f"hold observables only (frames are written every frame_every)")
    try:
        writer = (PaletteGifWriter(fps=fps) if out.suffix.lower() == ".gif"
                  else movie_writer(out, fps))
    except (RuntimeError, ValueError) as err:
        raise JobError(str(err)) from None
    refs = view.frames[::every]
    progress = _ProgressBar(len(refs)) if progress is None else progress

    rows, cols = grid_shape(len(shown))
    px = panel_px(len(shown))
    fig = Figure(figsize=(cols * px / DPI, (rows * px + HEADER_PX) / DPI), dpi=DPI,
                 facecolor="white")
    FigureCanvasAgg(fig)
    top = rows * px / (rows * px + HEADER_PX)
    stamp = fig.text(0.01, (1 + top) / 2, "", ha="left", va="center", fontsize=14)
    room = cols * px // 6 - 20  # characters of 8 pt text right of the stamp
    name = view.name if len(view.name) <= room else view.name[:room - 3] + "..."
    fig.text(0.99, (1 + top) / 2, name, ha="right", va="center", fontsize=8, color="0.4")
    panels = []
    for k, b in enumerate(shown):
        r, c = divmod(k, cols)
        ax = fig.add_axes((c / cols, top * (1 - (r + 1) / rows), 1 / cols, top / rows))
        _setup_axes(ax, view.params[b], 0.04)
        mask = view.rings(b)
        typ = view.types[mask]
        coll = PolyCollection([], closed=True, zorder=2, linewidths=0.3,
                              facecolors=_colors(typ, TYPE_COLORS),
                              edgecolors=_colors(typ, EDGE_COLORS))
        ax.add_collection(coll)
        if view.replicas > 1:
            ax.text(0.02, 0.98, view.replica_label(b), transform=ax.transAxes, ha="left",
                    va="top", fontsize=9)
        panels.append((mask, coll))

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.tmp{os.getpid()}{out.suffix}")
    try:
        with ffmpeg_rc(), writer.saving(fig, str(tmp), DPI):
            for k, (ref, pos) in enumerate(zip(refs, view.iter_positions(refs),
                                               strict=True), start=1):
                for mask, coll in panels:
                    coll.set_verts(list(np.asarray(pos[mask], dtype=np.float64)))
                stamp.set_text(f"t = {ref.time:.1f}")
                writer.grab_frame()
                progress(k)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return out


def parse_replicas(text: str) -> list[int] | None:
    """``"all"`` -> None (every replica); ``"0"``, ``"0,2,3"`` -> a list."""
    if text.strip().lower() == "all":
        return None
    try:
        return [int(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"not a replica list: {text!r} (e.g. 0, 0,2,3 or all)") from None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m torchrings.movie",
        description="Render a movie of a torchrings job's frames (MP4 where ffmpeg is "
                    "found, else GIF). Works on a running job (its closed segments).")
    ap.add_argument("job_dir", type=Path, help="a job directory (holding trajectory/)")
    ap.add_argument("-o", "--output", type=Path, default=None, metavar="FILE",
                    help="the movie, .mp4 or .gif (default: JOB_DIR/movie.mp4 where ffmpeg "
                         "is found, else JOB_DIR/movie.gif)")
    ap.add_argument("--every", type=int, default=1, metavar="K",
                    help="use every K-th frame (default 1: all)")
    ap.add_argument("--fps", type=float, default=10.0, metavar="F",
                    help="frames per second (default 10)")
    ap.add_argument("--replica", type=parse_replicas, default=None, metavar="B",
                    help="of a batched job, the replica to show, or several (0,2,3) in a "
                         "grid, or all (default: all)")
    a = ap.parse_args(argv)
    return run_cli("torchrings.movie", lambda: render_movie(
        a.job_dir, a.output, every=a.every, fps=a.fps, replicas=a.replica))


if __name__ == "__main__":
    raise SystemExit(main())
