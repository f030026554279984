"""Snapshots and movies render headless (Agg), one polygon per ring."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402
from matplotlib.colors import to_rgba  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402
from PIL import Image  # noqa: E402

from torchrings.params import ModelParams  # noqa: E402
from torchrings.plotting import (  # noqa: E402
    TYPE_COLORS,
    draw_positions,
    draw_state,
    find_ffmpeg,
    render_png,
    write_movie,
)
from torchrings.state import init_state  # noqa: E402


@pytest.fixture(scope="module")
def setup() -> tuple[ModelParams, object]:
    p = ModelParams(N=60)
    return p, init_state(p, "mixed", seed=0, replicas=2)


def rings_collection(fig: Figure) -> PolyCollection:
    colls = [c for c in fig.axes[0].collections if isinstance(c, PolyCollection)]
    assert len(colls) == 1
    return colls[0]


def test_snapshot_one_polygon_per_ring_coloured_by_type(setup) -> None:
    p, st = setup
    fig = draw_state(st, p, replica=1, title="t = 0")
    assert isinstance(fig, Figure)
    coll = rings_collection(fig)
    assert coll.get_gid() == "rings"
    paths = coll.get_paths()
    assert len(paths) == p.N == 60
    types = st.replica(1).types.numpy()
    face = coll.get_facecolors()
    red, green = np.array(to_rgba(TYPE_COLORS[1])), np.array(to_rgba(TYPE_COLORS[2]))
    assert np.allclose(face[types == 1], red) and np.allclose(face[types == 2], green)
    # the polygon vertices are the ring particles of that replica
    np.testing.assert_allclose(paths[5].vertices[:p.n], st.replica(1).positions[5].numpy())
    circles = [a for a in fig.axes[0].patches if isinstance(a, Circle)]
    assert len(circles) == 1 and circles[0].get_radius() == pytest.approx(p.R0)
    assert fig.axes[0].get_title() == "t = 0"


def test_render_png_headless_shows_both_colours(setup) -> None:
    p, st = setup
    img = render_png(st, p, figsize=(3.0, 3.0), dpi=50)
    assert img.dtype == np.uint8 and img.shape == (150, 150, 3)
    rgba = render_png(st, p, figsize=(3.0, 3.0), dpi=50, alpha=True)
    assert rgba.shape == (150, 150, 4)
    r, g, b = (img[..., k].astype(int) for k in range(3))
    assert ((r > 150) & (g < 80) & (b < 80)).sum() > 100  # red rings
    assert ((g > 120) & (r < 80) & (b < 80)).sum() > 100  # green rings


def test_draw_into_given_axes_and_float32_torch_inputs(setup) -> None:
    p, st = setup
    fig = Figure()
    ax = fig.add_subplot(1, 2, 2)
    out = draw_positions(st.positions[:p.N].to(torch.float32), st.types[:p.N], p, ax=ax)
    assert out is fig
    assert len([c for c in ax.collections if isinstance(c, PolyCollection)][0].get_paths()) \
        == p.N
    with pytest.raises(ValueError):
        draw_positions(np.zeros((3, 10, 2)), np.ones(4), p)


def test_write_gif_has_one_frame_per_state(setup, tmp_path) -> None:
    p, st = setup
    rng = np.random.default_rng(0)
    base = st.replica(0).positions.numpy()
    types = st.replica(0).types.numpy()

    def frames():  # a generator: frames are rendered one at a time
        for k in range(5):
            yield base + 0.5 * k * rng.standard_normal((1, 1, 2)), types, f"t = {k}"

    out = write_movie(frames(), p, tmp_path / "movie.gif", fps=5, dpi=30, figsize=(3, 3))
    with Image.open(out) as im:
        assert im.n_frames == 5
        assert im.size == (90, 90)
    # RingState frames work too
    out2 = write_movie([st, st.replica(1)], p, tmp_path / "states.gif", dpi=20, figsize=(2, 2))
    with Image.open(out2) as im:
        assert im.n_frames == 2


def test_movie_errors(setup, tmp_path) -> None:
    p, st = setup
    with pytest.raises(ValueError, match="gif or .mp4"):
        write_movie([st], p, tmp_path / "movie.avi")
    with pytest.raises(ValueError, match="no frames"):
        write_movie([], p, tmp_path / "movie.gif")
    if find_ffmpeg() is None:
        with pytest.raises(RuntimeError, match="ffmpeg"):
            write_movie([st], p, tmp_path / "movie.mp4")
    else:
        out = write_movie([st, st.replica(1)], p, tmp_path / "movie.mp4", dpi=40,
                          figsize=(2, 2))
        assert out.stat().st_size > 0
