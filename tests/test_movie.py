"""``python -m torchrings.movie`` and ``python -m torchrings.plot`` on small real jobs."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib.colors import to_rgb
from PIL import Image

from torchrings import movie, plot, plotting
from torchrings.io.h5md import list_segments
from torchrings.jobview import JobError, JobView
from torchrings.status import newest_write

TINY = ["N=12", "t_max=0.6", "log_every=0.1", "frame_every=0.1", "checkpoint_every=0.3",
        "snapshot_every=10", "progress_every=1000"]
FRAMES = 7  # steps 0, 10, ..., 60
RED, GREEN = (np.array(to_rgb(plotting.TYPE_COLORS[k])) * 255 for k in (1, 2))


def _run_job(out: Path, *args: str) -> Path:
    env = {**os.environ, "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "torchrings.run", *TINY, *args,
                           f"out={out}"], cwd=out.parent, capture_output=True, text=True,
                          env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    (job,) = [p for p in out.iterdir() if p.is_dir()]
    return job


@pytest.fixture(scope="module")
def job(tmp_path_factory) -> Path:
    """One replica of 12 rings, 7 frames in two closed segments."""
    return _run_job(tmp_path_factory.mktemp("single") / "out")


@pytest.fixture(scope="module")
def batched(tmp_path_factory) -> Path:
    """Two replicas (Pe 0.2 and 0.8) of 12 rings, 7 frames."""
    return _run_job(tmp_path_factory.mktemp("batched") / "out", "replicas=2",
                    "replica_Pe=[0.2,0.8]")


def near(img: np.ndarray, rgb: np.ndarray, tol: float) -> int:
    """Pixels of ``img`` (H, W, 3) within ``tol`` (max channel difference) of ``rgb``."""
    return int((np.abs(img.astype(float) - rgb).max(axis=-1) <= tol).sum())


def gif_frames(path: Path) -> list[np.ndarray]:
    out = []
    with Image.open(path) as im:
        for k in range(im.n_frames):
            im.seek(k)
            out.append(np.asarray(im.convert("RGB")))
    return out


def mp4_frames(path: Path, w: int, h: int) -> np.ndarray:
    """Decode an MP4 with the ffmpeg that wrote it: ``(frames, h, w, 3)`` uint8."""
    raw = subprocess.run([plotting.find_ffmpeg(), "-v", "error", "-i", str(path), "-f",
                          "rawvideo", "-pix_fmt", "rgb24", "-"], capture_output=True,
                         check=True, timeout=60).stdout
    assert len(raw) % (w * h * 3) == 0, "frame size differs from the expected one"
    return np.frombuffer(raw, np.uint8).reshape(-1, h, w, 3)


def test_the_job_fixtures_have_the_expected_frames(job, batched) -> None:
    view = JobView(job)
    assert [r.step for r in view.frames] == list(range(0, 61, 10))
    assert len(view.segments) == 2 and view.replicas == 1
    b = JobView(batched)
    assert b.replicas == 2 and [p.Pe for p in b.params] == [0.2, 0.8]
    assert b.rings(1).sum() == 12 and b.types.size == 24


def test_gif_one_frame_per_saved_frame_rings_filled_by_type(job, tmp_path, capsys) -> None:
    out = tmp_path / "m.gif"
    assert movie.main([str(job), "-o", str(out)]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    frames = gif_frames(out)
    assert len(frames) == FRAMES
    assert frames[0].shape == (640, 600, 3)  # a 600 px panel under a 40 px time stamp
    types = JobView(job).types
    n1, n2 = int((types == 1).sum()), int((types == 2).sum())
    for img in (frames[0], frames[-1]):
        red, green = near(img, RED, 6), near(img, GREEN, 6)
        # one ring is about A0 = 6.25 sigma^2, at (600 / 2 (R0 + 1.14)) px per sigma
        ring_px = 6.25 * (600 / (2 * (JobView(job).params[0].R0 * 1.04 + 1))) ** 2
        assert 0.6 * n1 * ring_px < red < 1.4 * n1 * ring_px, (red, n1 * ring_px)
        assert 0.6 * n2 * ring_px < green < 1.4 * n2 * ring_px, (green, n2 * ring_px)
    assert not np.array_equal(frames[0], frames[-1])  # the rings moved, the stamp changed
    assert not list(tmp_path.glob(".m.tmp*"))  # the temporary file was renamed


def test_every_k_takes_every_kth_frame(job, tmp_path) -> None:
    out = tmp_path / "every.gif"
    assert movie.main([str(job), "-o", str(out), "--every", "3", "--fps", "4"]) == 0
    with Image.open(out) as im:
        assert im.n_frames == 3  # frames 0, 3, 6
        assert im.info["duration"] == 250


def test_batched_job_grid_and_one_replica(batched, tmp_path) -> None:
    grid = tmp_path / "grid.gif"
    assert movie.main([str(batched), "-o", str(grid)]) == 0
    frames = gif_frames(grid)
    assert len(frames) == FRAMES and frames[0].shape == (440, 800, 3)  # 1 x 2 panels
    left, right = frames[-1][40:, :400], frames[-1][40:, 400:]
    for half in (left, right):  # 4 red and 8 green rings in each panel
        assert near(half, RED, 6) > 1000 and near(half, GREEN, 6) > 2 * 1000
    one = tmp_path / "one.gif"
    assert movie.main([str(batched), "-o", str(one), "--replica", "1"]) == 0
    single = gif_frames(one)
    assert len(single) == FRAMES and single[0].shape == (640, 600, 3)
    both = tmp_path / "both.gif"
    assert movie.main([str(batched), "-o", str(both), "--replica", "1,0"]) == 0
    assert gif_frames(both)[0].shape == (440, 800, 3)


def test_mp4_where_ffmpeg_is_present(job, tmp_path) -> None:
    if plotting.find_ffmpeg() is None:
        pytest.skip("no ffmpeg (pip install 'torchrings[movie]')")
    out = tmp_path / "m.mp4"
    assert movie.main([str(job), "-o", str(out), "--fps", "5"]) == 0
    frames = mp4_frames(out, 600, 640)
    assert frames.shape == (FRAMES, 640, 600, 3)
    # H.264 in yuv420p shifts colours a little and blurs edges: count the ring interiors
    gif = gif_frames(movie.render_movie(job, tmp_path / "ref.gif"))
    for k in (0, FRAMES - 1):
        for rgb in (RED, GREEN):
            assert near(frames[k], rgb, 30) == pytest.approx(near(gif[k], rgb, 6), rel=0.15)


def test_default_output_follows_ffmpeg(job, tmp_path, monkeypatch) -> None:
    copy = tmp_path / "job"
    shutil.copytree(job, copy)
    monkeypatch.setattr(movie, "find_ffmpeg", lambda: None)
    assert movie.render_movie(copy, every=6) == copy / "movie.gif"
    monkeypatch.setattr(movie, "find_ffmpeg", lambda: "/usr/bin/ffmpeg")
    assert movie.default_output(copy) == copy / "movie.mp4"


def test_mp4_without_ffmpeg_is_a_one_line_error(job, tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.setattr(plotting, "find_ffmpeg", lambda: None)
    assert movie.main([str(job), "-o", str(tmp_path / "m.mp4")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("torchrings.movie: error: ") and err.count("\n") == 1
    assert "MP4 needs ffmpeg" in err and "torchrings[movie]" in err
    assert not list(tmp_path.iterdir())


def test_a_running_job_shows_its_closed_segments(job, tmp_path) -> None:
    """A job being written: one closed segment, a segment being written (its temporary
    file) and no second segment yet."""
    running = tmp_path / "running"
    (running / "trajectory").mkdir(parents=True)
    first = list_segments(job / "trajectory")[0][2]
    shutil.copy(first, running / "trajectory" / first.name)
    (running / "trajectory" / ".seg_000000000040_000000000060.h5.tmp99").write_bytes(b"\0" * 99)
    out = tmp_path / "r.gif"
    assert movie.main([str(running), "-o", str(out)]) == 0
    with Image.open(out) as im:
        assert im.n_frames == 4  # steps 0..30 (the checkpoint at t = 0.3)
    assert plot.write_summary(running).name == "summary.png"


def _cli(module: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True,
                          text=True, timeout=120, env={**os.environ, "OMP_NUM_THREADS": "1"})


def test_user_errors_are_one_line_exit_2(job, tmp_path, capsys) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    fresh = tmp_path / "fresh"  # started, no checkpoint yet
    (fresh / "checkpoints").mkdir(parents=True)
    (fresh / "run.log").write_text("starting\n")
    cases = [
        ([str(tmp_path / "nowhere")], "is not a directory"),
        ([str(empty)], "holds no torchrings job"),
        ([str(fresh)], "has no frames yet"),
        ([str(job), "--replica", "1"], "replica 1 is out of range: job N=12 has 1 replica"),
        ([str(job), "-o", str(tmp_path / "m.avi")], "must end in .mp4 or .gif"),
        ([str(job), "--every", "0"], "--every must be >= 1"),
    ]
    for args, msg in cases:
        assert movie.main(args) == 2, args
        err = capsys.readouterr().err
        assert err.startswith("torchrings.movie: error: ") and err.count("\n") == 1, err
        assert msg in err, err
    for args, msg in [([str(empty)], "holds no torchrings job"),
                      ([str(job), "-o", str(tmp_path / "s.jpg")], "must end in .png"),
                      ([str(job), "--replica", "3"], "replica 3 is out of range")]:
        assert plot.main(args) == 2, args
        err = capsys.readouterr().err
        assert err.startswith("torchrings.plot: error: ") and err.count("\n") == 1, err
        assert msg in err, err
    # the real command line: one line on stderr, no traceback
    proc = _cli("torchrings.movie", str(fresh))
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1
    assert proc.stderr.startswith("torchrings.movie: error: job ")
    assert "fresh has no frames yet: no closed segment in" in proc.stderr


def test_progress_bar_only_on_a_terminal(capsys) -> None:
    movie._ProgressBar(7, live=False)(3)
    assert capsys.readouterr().err == ""
    bar = movie._ProgressBar(7, live=True)
    bar(3)
    assert capsys.readouterr().err == f"\r[{'#' * 12:<30}] 3/7 frames"
    bar(7)
    assert capsys.readouterr().err.endswith("] 7/7 frames\n")


def test_summary_png_curves_and_last_frame(job, tmp_path) -> None:
    copy = tmp_path / "job"
    shutil.copytree(job, copy)
    before = newest_write(copy)
    out = plot.write_summary(copy)
    assert out == copy / "summary.png"
    assert newest_write(copy) == before  # status does not take the figure for a running job
    with Image.open(out) as im:
        assert im.size == (1200, 640)
        img = np.asarray(im.convert("RGB"))
    left, right = img[:, :600], img[:, 600:]
    # the last frame on the right: 4 red, 8 green rings; the curves on the left
    assert near(right, RED, 4) > 1500 and near(right, GREEN, 4) > 3000
    assert near(left, RED, 4) < 50 and near(left, GREEN, 4) < 50  # no curve in ring colours
    blue = np.array(to_rgb("C0")) * 255  # gamma
    assert near(left, blue, 10) > 300


def test_summary_of_a_batched_job_draws_each_replica_and_the_mean(batched, tmp_path) -> None:
    fig = plot.draw_summary(batched, replica=1)
    gamma_ax = fig.axes[0]
    lines = gamma_ax.get_lines()
    assert len(lines) == 3  # two replicas and their mean
    obs = JobView(batched).observables()["gamma"]["value"]
    assert obs.shape == (7, 2)
    np.testing.assert_allclose(lines[2].get_ydata(), obs.mean(axis=1))
    assert [line.get_linewidth() for line in lines] == [0.6, 0.6, 2.0]
    assert "replica 1, Pe = 0.8" in fig.axes[3].texts[0].get_text()
    with pytest.raises(JobError, match="replica 2 is out of range"):
        plot.draw_summary(batched, replica=2)
    out = plot.write_summary(batched, tmp_path / "b.png")
    with Image.open(out) as im:
        assert im.size == (1200, 640)
