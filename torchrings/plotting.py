"""Pictures of ring states: snapshots like the paper's Fig. 2a, PNG arrays and movies.

Headless by construction: figures are :class:`matplotlib.figure.Figure` objects drawn on an
Agg canvas, never through ``pyplot``, so no display (and no GUI backend) is ever needed.
Each ring is one filled polygon of one :class:`~matplotlib.collections.PolyCollection`,
red for type 1 (minority) and green for type 2 (MODEL.md, "State"), inside the arena circle of
radius ``R0``.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from .params import ModelParams
from .state import RingState

#: Face colours by ring type (type 1 red, type 2 green) and their edge colours.
TYPE_COLORS = {1: "#d62728", 2: "#2ca02c"}
EDGE_COLORS = {1: "#7f1010", 2: "#145214"}
OTHER_COLOR = "#7f7f7f"

Frame = Any  # RingState, or a tuple (positions (N, n, 2), types (N,)[, title])


def _to_numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _colors(types: np.ndarray, table: dict[int, str]) -> list[str]:
    return [table.get(int(t), OTHER_COLOR) for t in types]


def _frame_arrays(frame: Frame, dt: float,
                  replica: int = 0) -> tuple[np.ndarray, np.ndarray, str | None]:
    if isinstance(frame, RingState):
        st = frame.replica(replica) if frame.n_systems > 1 else frame
        return _to_numpy(st.positions), _to_numpy(st.types), f"t = {st.time(dt):g}"
    if len(frame) not in (2, 3):
        raise ValueError("a frame must be a RingState or (positions, types[, title])")
    pos, types = _to_numpy(frame[0]), _to_numpy(frame[1])
    title = frame[2] if len(frame) == 3 else None
    return pos, types, title


def _setup_axes(ax: Axes, params: ModelParams, pad: float) -> None:
    R0 = params.R0
    lim = R0 * (1.0 + pad) + params.sigma
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    ax.set_axis_off()
    ax.add_patch(Circle((0.0, 0.0), R0, fill=False, edgecolor="black", linewidth=1.0,
                        zorder=3))


def draw_positions(positions: Any, types: Any, params: ModelParams, ax: Axes | None = None,
                   title: str | None = None, figsize: tuple[float, float] = (6.0, 6.0),
                   dpi: int = 100, edges: bool = True, pad: float = 0.04) -> Figure:
    """Draw rings given as arrays: ``positions (N, n, 2)`` and ``types (N,)`` (numpy or torch).

    See :func:`draw_state`; this is the same picture without a :class:`RingState`.
    """
    pos = np.asarray(_to_numpy(positions), dtype=np.float64)
    typ = np.asarray(_to_numpy(types)).astype(np.int64).ravel()
    if pos.ndim != 3 or pos.shape[-1] != 2 or pos.shape[0] != typ.size:
        raise ValueError(f"positions must be (N, n, 2) and types (N,), got {pos.shape} and "
                         f"{typ.shape}")
    if ax is None:
        fig = Figure(figsize=figsize, dpi=dpi)
        FigureCanvasAgg(fig)
        ax = fig.add_axes((0.0, 0.0, 1.0, 0.94 if title else 1.0))
    else:
        fig = ax.figure
    _setup_axes(ax, params, pad)
    coll = PolyCollection(list(pos), closed=True, facecolors=_colors(typ, TYPE_COLORS),
                          edgecolors=_colors(typ, EDGE_COLORS) if edges else "none",
                          linewidths=0.3 if edges else 0.0, zorder=2)
    coll.set_gid("rings")
    ax.add_collection(coll)
    if title:
        ax.set_title(title)
    return fig


def draw_state(state: RingState, params: ModelParams, ax: Axes | None = None, replica: int = 0,
               title: str | None = None, **kwargs: Any) -> Figure:
    """Snapshot of one replica: filled ring polygons coloured by type inside the arena circle.

    Args:
        state: the state (any device/dtype); for a batched state, ``replica`` is drawn.
        params: model parameters (``R0`` for the arena circle).
        ax: draw into this axes (its figure is returned); default a new headless figure.
        replica: which replica of a batched state.
        title: optional title, e.g. ``f"t = {state.time(params.dt):g}"``.
        **kwargs: ``figsize``, ``dpi``, ``edges`` (draw polygon outlines), ``pad``.

    Returns:
        The :class:`matplotlib.figure.Figure`. The rings are the single
        :class:`~matplotlib.collections.PolyCollection` with gid ``"rings"`` (one path per
        ring, in ring order); type 1 is red ``TYPE_COLORS[1]``, type 2 green ``TYPE_COLORS[2]``.
    """
    st = state.replica(replica) if state.n_systems > 1 else state
    return draw_positions(st.positions, st.types, params, ax=ax, title=title, **kwargs)


def figure_to_array(fig: Figure, alpha: bool = True) -> np.ndarray:
    """Render a figure with Agg to an ``(H, W, 4)`` (or ``(H, W, 3)``) uint8 array."""
    canvas = fig.canvas if isinstance(fig.canvas, FigureCanvasAgg) else FigureCanvasAgg(fig)
    canvas.draw()
    img = np.array(canvas.buffer_rgba(), dtype=np.uint8)
    return img if alpha else img[..., :3].copy()


def render_png(state: RingState, params: ModelParams, replica: int = 0,
               title: str | None = None, alpha: bool = False, **kwargs: Any) -> np.ndarray:
    """The snapshot of :func:`draw_state` as an image array.

    Returns ``(H, W, 3)`` uint8 RGB (``alpha=True``: ``(H, W, 4)`` RGBA), e.g. for
    TensorBoard's ``add_image(..., dataformats="HWC")``. ``H = W = figsize * dpi``.
    """
    fig = draw_state(state, params, replica=replica, title=title, **kwargs)
    return figure_to_array(fig, alpha=alpha)


def find_ffmpeg() -> str | None:
    """The ffmpeg executable to use, or None where there is none.

    In order: matplotlib's ``animation.ffmpeg_path`` (default ``ffmpeg``) found as a path
    or on ``PATH``, ``ffmpeg`` on ``PATH``, then the binary that the optional
    ``imageio-ffmpeg`` package ships (``pip install "torchrings[movie]"``).
    """
    from matplotlib import rcParams

    configured = str(rcParams.get("animation.ffmpeg_path", "ffmpeg"))
    for name in (configured, "ffmpeg"):
        found = shutil.which(name)
        if found:
            return found
    try:
        import imageio_ffmpeg
    except ImportError:
        return None
    try:
        exe = imageio_ffmpeg.get_ffmpeg_exe()
    except RuntimeError:  # the package is there but its binary is not
        return None
    return exe if shutil.which(exe) else None


@contextmanager
def ffmpeg_rc() -> Iterator[None]:
    """matplotlib's ffmpeg writer pointed at :func:`find_ffmpeg` (if it found one)."""
    import matplotlib

    exe = find_ffmpeg()
    with matplotlib.rc_context({"animation.ffmpeg_path": exe} if exe else {}):
        yield


def movie_writer(path: str | Path, fps: float) -> Any:
    """A matplotlib movie writer for ``path``: Pillow for ``.gif``, ffmpeg (H.264,
    yuv420p) for ``.mp4``. Use it inside ``with ffmpeg_rc():``, as :func:`write_movie`.

    Raises:
        ValueError: another suffix.
        RuntimeError: ``.mp4`` and no ffmpeg (:func:`find_ffmpeg`).
    """
    from matplotlib import animation

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".gif":
        return animation.PillowWriter(fps=fps)
    if suffix != ".mp4":
        raise ValueError(f"movie path {path} must end in .gif or .mp4")
    if find_ffmpeg() is None:
        raise RuntimeError(
            f"cannot write {path}: MP4 needs ffmpeg, which was not found (not on PATH, "
            f"no imageio-ffmpeg); pip install 'torchrings[movie]', or write a .gif")
    return animation.FFMpegWriter(fps=fps, codec="libx264",
                                  extra_args=["-pix_fmt", "yuv420p"])


def write_movie(frames: Iterable[Frame], params: ModelParams, path: str | Path, fps: int = 10,
                dpi: int = 80, figsize: tuple[float, float] = (6.0, 6.0),
                edges: bool = True) -> Path:
    """Render a sequence of frames to a GIF (Pillow) or MP4 (ffmpeg) movie.

    Args:
        frames: iterable (may be a generator) of ``(positions (N, n, 2), types (N,))`` or
            ``(positions, types, title)`` tuples (numpy or torch), or ``RingState`` objects
            (replica 0, titled with their time ``t = step dt``). Frames are rendered one at
            a time, so a long run need not fit in memory as figures.
        params: model parameters (``R0``).
        path: output file; the suffix picks the writer: ``.gif`` (Pillow) or ``.mp4``
            (ffmpeg: see :func:`find_ffmpeg`).
        fps: frames per second.

    Returns:
        The path written. Note that GIF encoders merge *identical* consecutive frames.

    Raises:
        ValueError: unknown suffix, or no frames.
        RuntimeError: MP4 requested but ffmpeg is not available.
    """
    path = Path(path)
    writer = movie_writer(path, fps)

    it = iter(frames)
    try:
        first = next(it)
    except StopIteration:
        raise ValueError("write_movie: no frames given") from None
    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.0, 0.0, 1.0, 0.94))
    _setup_axes(ax, params, 0.04)
    coll = PolyCollection([], closed=True, zorder=2, linewidths=0.3 if edges else 0.0)
    ax.add_collection(coll)
    title = ax.set_title("")

    def show(frame: Frame, k: int) -> None:
        pos, typ, text = _frame_arrays(frame, params.dt)
        typ = typ.astype(np.int64).ravel()
        coll.set_verts(list(np.asarray(pos, dtype=np.float64)))
        coll.set_facecolors(_colors(typ, TYPE_COLORS))
        coll.set_edgecolors(_colors(typ, EDGE_COLORS) if edges else "none")
        title.set_text(text if text is not None else f"frame {k}")

    path.parent.mkdir(parents=True, exist_ok=True)
    with ffmpeg_rc(), writer.saving(fig, str(path), dpi):
        show(first, 0)
        writer.grab_frame()
        for k, frame in enumerate(it, start=1):
            show(frame, k)
            writer.grab_frame()
    return path
