"""End-to-end tests of ``python -m torchrings.run`` (subprocesses, small N)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import wait_for
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.backend.event_processing.plugin_event_multiplexer import EventMultiplexer
from tensorboard.plugins.hparams import plugin_data_pb2

from torchrings import read_trajectory
from torchrings.io.checkpoint import list_checkpoints, load_checkpoint

SMALL = ["N=30", "dtype=float64", "log_every=0.2", "frame_every=0.5", "snapshot_every=1",
         "checkpoint_every=0.5", "progress_every=1000", "summary=false"]
DEFAULT_JOB = "N=30,dtype=float64"  # the job directory: the identity-defining overrides


def run(args: list[str], cwd: Path, check: bool = True, **kw) -> subprocess.CompletedProcess:
    env = {**os.environ, "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "torchrings.run", *args], cwd=cwd,
                          capture_output=True, text=True, env=env, timeout=300, **kw)
    if check and proc.returncode != 0:
        raise AssertionError(f"run failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc


def events(job: Path) -> EventAccumulator:
    ea = EventAccumulator(str(job),
                          size_guidance={"scalars": 0, "images": 0, "tensors": 0})
    ea.Reload()
    return ea


def final_positions(job: Path) -> torch.Tensor:
    step, path = list_checkpoints(job / "checkpoints")[-1]
    return load_checkpoint(path)["sim"]["state"]["positions"]


def test_progress_rate_excludes_the_first_step_and_resume_shows_last_values(
        monkeypatch) -> None:
    """The rate counts from the first completed step (a compile inside it does not
    count), so the ETA is right from the first line; a resumed run shows the gamma and M
    of its checkpoint until its next record."""
    from torchrings import progress as P

    clock = iter([0.0, 100.0, 101.0, 101.0])  # init; step 501 done after a 100 s compile
    monkeypatch.setattr(P.time, "perf_counter", lambda: next(clock))
    prog = P.Progress(1000, dt=0.01, every=1e9, live=False, last={"gamma": 0.7, "M": 3.0})
    prog.update(501)
    assert np.isnan(prog.rate(501))
    prog.update(601)  # 100 steps in 1 s
    line = prog.line(601)
    assert "gamma=0.7000 M=3.000 100 steps/s ETA 0:00:04" in line


def test_progress_shows_the_current_rate_and_the_mean(monkeypatch) -> None:
    """After a slow stretch the line shows the rate since the last line, not the mean."""
    from torchrings import progress as P

    now = [0.0]
    monkeypatch.setattr(P.time, "perf_counter", lambda: now[0])
    lines: list[str] = []
    monkeypatch.setattr(P.log, "info", lambda msg: lines.append(msg))
    prog = P.Progress(10_000, dt=0.01, every=10.0, live=False)
    prog.update(1)                    # the first step, at t = 0
    now[0] = 10.0
    prog.update(101)                  # 100 steps in 10 s: a log line at 10 steps/s
    now[0] = 20.0
    prog.update(1101)                 # 1000 steps in the next 10 s
    assert "10 steps/s ETA" in lines[0]
    assert "100 steps/s (mean 55) ETA 0:01:29" in lines[1]


def test_multirun_two_jobs_write_tensorboard_and_h5md(tmp_path: Path) -> None:
    run(["-m", "Pe=0.2,0.4", *SMALL, "t_max=1", f"out={tmp_path / 'out'}"], cwd=tmp_path)
    jobs = sorted(p.name for p in (tmp_path / "out").iterdir() if p.is_dir())
    assert jobs == ["N=30,Pe=0.2,dtype=float64", "N=30,Pe=0.4,dtype=float64"]
    # `tensorboard --logdir out` lists each job under its directory's name
    mux = EventMultiplexer().AddRunsFromDirectory(str(tmp_path / "out"))
    assert sorted(mux.Runs()) == jobs
    for name in jobs:
        job = tmp_path / "out" / name
        ea = events(job)
        tags = ea.Tags()
        assert {"gamma", "M", "M_weight", "c_in", "area_mean"} <= set(tags["scalars"])
        assert "energy/perimeter" in tags["scalars"]
        steps = [e.step for e in ea.Scalars("gamma")]
        assert steps == list(range(0, 101, 20))
        gamma = np.array([e.value for e in ea.Scalars("gamma")])
        assert np.all((gamma > 0.3) & (gamma < 1.0))
        assert [e.step for e in ea.Images("snapshot")] == [0, 100]
        hp = ea.PluginTagToContent("hparams")
        start = plugin_data_pb2.HParamsPluginData.FromString(
            hp["_hparams_/session_start_info"]).session_start_info
        assert start.hparams["Pe"].number_value == float(name.split(",")[1].split("=")[1])
        assert start.hparams["N"].number_value == 30
        exp = plugin_data_pb2.HParamsPluginData.FromString(hp["_hparams_/experiment"])
        metrics = {m.name.tag for m in exp.experiment.metric_infos}
        assert {"final/gamma", "final/M"} <= metrics
        assert {"final/gamma", "final/M"} <= set(tags["scalars"])
        traj = read_trajectory(job)
        assert traj.positions.shape == (3, 30, 10, 2)
        assert traj.positions.dtype == np.float32
        assert list(traj.steps) == [0, 50, 100]
        assert list(traj.observables["gamma"]["step"]) == list(range(0, 101, 20))
        assert float(traj.parameters["Pe"]) == float(name.split(",")[1].split("=")[1])


def test_finished_job_writes_its_summary_figure(tmp_path: Path) -> None:
    from PIL import Image

    job = tmp_path / "job"
    out = run([*SMALL[:-1], "t_max=0.5", f"hydra.run.dir={job}"], cwd=tmp_path)
    assert f"summary figure: {job / 'summary.png'}" in out.stdout + out.stderr
    with Image.open(job / "summary.png") as im:
        assert im.size[0] > 600 and im.size[1] > 300


def test_kill9_then_resume_is_bitwise_equal(tmp_path: Path) -> None:
    args = [*SMALL, "t_max=6"]
    run([*args, f"out={tmp_path / 'a'}"], cwd=tmp_path)
    job_a = tmp_path / "a" / DEFAULT_JOB

    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torchrings.run", *args, f"out={tmp_path / 'b'}"]
    job_b = tmp_path / "b" / DEFAULT_JOB
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    assert wait_for(lambda: len(list_checkpoints(job_b / "checkpoints")) >= 1, 120)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = [s for s, _ in list_checkpoints(job_b / "checkpoints")]
    assert max(done) < 600, "the run finished before it could be killed"
    partial = read_trajectory(job_b)  # readable after a kill -9, up to the checkpoint
    assert partial.steps.size >= 1 and partial.steps[-1] <= max(done)

    out = run([*args, f"out={tmp_path / 'b'}"], cwd=tmp_path)
    assert "resuming" in out.stdout + out.stderr
    assert torch.equal(final_positions(job_a), final_positions(job_b))

    ta, tb = read_trajectory(job_a), read_trajectory(job_b)
    assert np.array_equal(tb.steps, np.arange(0, 601, 50))
    assert np.array_equal(ta.positions, tb.positions)
    for name in ("gamma", "M"):
        assert np.array_equal(tb.observables[name]["step"], np.arange(0, 601, 20))
        assert np.array_equal(ta.observables[name]["value"], tb.observables[name]["value"])
    tb_steps = [e.step for e in events(job_b).Scalars("gamma")]
    assert tb_steps == list(range(0, 601, 20))  # strictly increasing, no gap or duplicate
    mux = EventMultiplexer().AddRunsFromDirectory(str(tmp_path / "b"))
    assert list(mux.Runs()) == [DEFAULT_JOB]  # the resumed job is still one run

    again = run([*args, f"out={tmp_path / 'b'}"], cwd=tmp_path)
    assert "complete" in again.stdout + again.stderr
    longer = run([*SMALL, "t_max=7", f"out={tmp_path / 'b'}"], cwd=tmp_path)
    assert "resuming" in longer.stdout + longer.stderr
    assert list_checkpoints(job_b / "checkpoints")[-1][0] == 700
    assert read_trajectory(job_b).steps[-1] == 700


@pytest.mark.parametrize("override, key", [
    ("bogus_key=1", "bogus_key"),
    ("N=abc", "N"),
    ("N=1", "N"),
    ("f=1.5", "f"),
    ("resume=sometimes", "resume"),
    ("replica_seed=[1,2]", "replica_seed"),  # replicas = 1
    ("skin_steps=-5", "skin_steps"),
])
def test_bad_input_exits_nonzero_naming_the_key(tmp_path: Path, override: str,
                                                key: str) -> None:
    proc = run([override, "t_max=0.1", f"out={tmp_path}"], cwd=tmp_path, check=False)
    assert proc.returncode != 0
    lines = [ln for ln in proc.stderr.splitlines() if key in ln]
    assert lines, proc.stderr
    assert not any(tmp_path.rglob("*.pt"))


def test_identity_of_jobs_without_replica_seed_is_unchanged() -> None:
    """``replica_seed`` came after jobs had been run: left unset it is not part of the
    identity, so those jobs keep their hashes and resume (hashes from before the key)."""
    from hydra import compose, initialize_config_module

    import torchrings.run  # noqa: F401  (registers the schema)
    from torchrings import config as C

    def ident(overrides: list[str]) -> dict:
        with initialize_config_module(config_module="torchrings.conf", version_base="1.3"):
            return C.identity(C.to_dict(compose(config_name="config", overrides=overrides)))

    assert C.identity_hash(ident([])) == "bc4d100316597de2"
    assert C.identity_hash(ident(["+experiment=fig3", "Pe=0.2"])) == "c01c5a7fcc6b892a"
    # the adaptive skin is a performance knob: it can be switched on for a job under way
    assert C.identity_hash(ident(["skin_steps=20"])) == "bc4d100316597de2"
    seeded = ident(["replicas=2", "replica_seed=[3,3]"])
    assert seeded["replica_seed"] == [3, 3]
    assert C.identity_hash(seeded) != C.identity_hash(ident(["replicas=2"]))


def test_replica_seed_gives_common_starts(tmp_path: Path) -> None:
    """Replicas with the same ``replica_seed`` offset start from the same configuration
    and get the same noise: at equal parameters they stay equal, and equal to the seed
    ``seed + offset`` run alone (to rounding: the batch's table has its own capacity and
    rebuilds replicas close to their limit with the one that needs it, so their pair sums
    may be added in different orders); a different offset gives a different start."""
    common = ["seed=3", "replicas=3", "replica_seed=[2,2,3]", "replica_Lambda=[1.5,1.5,1.5]"]
    run([*SMALL, *common, "t_max=1", f"out={tmp_path / 'a'}"], cwd=tmp_path)
    run([*SMALL, "seed=5", "Lambda=1.5", "t_max=1", f"out={tmp_path / 'b'}"], cwd=tmp_path)
    (job_a,) = (tmp_path / "a").iterdir()
    (job_b,) = (tmp_path / "b").iterdir()
    a0 = torch.as_tensor(read_trajectory(job_a).positions[0])
    a, b = final_positions(job_a), final_positions(job_b)
    n = a.shape[0] // 3
    assert torch.equal(a[:n], a[n:2 * n])
    assert torch.equal(a0[:n], torch.as_tensor(read_trajectory(job_b).positions[0]))
    assert float((a[:n] - b).abs().max()) < 1e-9
    assert not torch.allclose(a0[:n], a0[2 * n:], atol=1.0)
    assert not torch.allclose(a[:n], a[2 * n:], atol=1.0)
    # the batch logs its replica lists' builds (none at the record before the first
    # step; then 1 to 3 replica lists per build)
    builds = {k: [e.value for e in events(job_a).Scalars(k)] for k in
              ("perf/replica_list_builds", "perf/neighbour_builds")}
    assert builds["perf/replica_list_builds"][0] == builds["perf/neighbour_builds"][0] == 0
    events_, lists = builds["perf/neighbour_builds"][-1], builds["perf/replica_list_builds"][-1]
    assert events_ >= 2 and events_ <= lists <= 3 * events_  # 1 to 3 lists per build
    assert "perf/replica_list_builds" not in events(job_b).Tags()["scalars"]


def test_mismatched_checkpoint_is_refused_and_nothing_lost(tmp_path: Path) -> None:
    job = tmp_path / "job"
    run([*SMALL, "t_max=0.5", f"hydra.run.dir={job}"], cwd=tmp_path)
    before = {p: p.read_bytes() for p in job.rglob("*") if p.is_file()
              and p.name != ".lock" and p.suffix != ".log"}  # .hydra/ included
    assert any(".hydra" in p.parts for p in before)
    proc = run([*SMALL, "t_max=0.5", "Lambda=1.5", f"hydra.run.dir={job}"], cwd=tmp_path,
               check=False)
    assert proc.returncode == 2
    msg = [ln for ln in proc.stderr.splitlines() if "different config" in ln]
    assert len(msg) == 1 and "Lambda: 10.0 -> 1.5" in msg[0]
    for p, data in before.items():
        assert p.read_bytes() == data
    never = run([*SMALL, "t_max=1", "resume=never", f"hydra.run.dir={job}"], cwd=tmp_path,
                check=False)
    assert never.returncode == 2 and "resume = never" in never.stderr
    must = run([*SMALL, "resume=must", f"hydra.run.dir={tmp_path / 'fresh'}"], cwd=tmp_path,
               check=False)
    assert must.returncode == 2 and "resume = must" in must.stderr


def test_sigterm_writes_checkpoint_and_resumes(tmp_path: Path) -> None:
    args = [*SMALL, "t_max=20", "checkpoint_every=10", f"out={tmp_path}"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    job = tmp_path / DEFAULT_JOB
    proc = subprocess.Popen([sys.executable, "-m", "torchrings.run", *args], cwd=tmp_path,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert wait_for(lambda: any((job / "trajectory").glob("*")) or
                     any(job.glob("events.out.tfevents.*")), 120)
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, out
    assert "SIGTERM" in out
    steps = [s for s, _ in list_checkpoints(job / "checkpoints")]
    assert len(steps) == 1 and 0 <= steps[0] < 2000
    traj = read_trajectory(job)
    assert traj.observables["gamma"]["step"][-1] <= steps[0]
