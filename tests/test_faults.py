"""Fault injection on the runner: each fault a user or a cluster can inflict, with the
message, the exit status and the proof that no data was lost (the final state bitwise
equal to an uninterrupted run; frames and TensorBoard points neither lost nor doubled).

Small jobs (N = 30, float64), run in this process where only the job's code path
matters and as ``python -m torchrings.run`` subprocesses where the process does
(exit status, stderr, signals, locks, a full disk).
"""

from __future__ import annotations

import errno
import os
import resource
import shutil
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

from torchrings import read_trajectory
from torchrings.io import lock as L
from torchrings.io.checkpoint import (
    CorruptCheckpoint,
    list_checkpoints,
    load_checkpoint,
    save_checkpoint,
)
from torchrings.io.h5md import TrajectoryError, list_segments

SMALL = ["N=30", "dtype=float64", "log_every=0.2", "frame_every=0.5", "snapshot_every=1",
         "checkpoint_every=0.5", "progress_every=1000", "summary=false"]
T_MAX = 2.0  # 200 steps: checkpoints at 50, 100, 150, 200


# ---------------------------------------------------------------------- helpers
def compose(overrides: list[str]) -> dict:
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module

    import torchrings.run  # noqa: F401  (registers the schema and resolvers)
    from torchrings import config as C

    with initialize_config_module(config_module="torchrings.conf", version_base="1.3"):
        return C.to_dict(hydra_compose(config_name="config", overrides=overrides))


def run_job(job: Path, overrides: list[str], stop_at: int | None = None):
    """Run a job in this process; ``stop_at``: deliver SIGTERM's flag at that step (as
    the signal handler would), so the job checkpoints there and exits with 143."""
    from torchrings.run import Job
    from torchrings.simulation import Simulation

    cfg = {**compose([*SMALL, *overrides]), "threads": 1}
    n = torch.get_num_threads()
    job_obj = Job(cfg, job)
    original = Simulation.step

    def step(sim: Simulation) -> None:
        original(sim)
        if stop_at is not None and sim.state.step == stop_at:
            job_obj._signal(signal.SIGTERM)

    try:
        Simulation.step = step
        return job_obj.run()
    finally:
        Simulation.step = original
        torch.set_num_threads(n)


def cli(args: list[str], cwd: Path, **kw) -> subprocess.CompletedProcess:
    env = {**os.environ, "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "torchrings.run", *args], cwd=cwd,
                          capture_output=True, text=True, env=env, timeout=300, **kw)


def popen(args: list[str], cwd: Path, **kw) -> subprocess.Popen:
    env = {**os.environ, "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "torchrings.run", *args], cwd=cwd,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, **kw)


def newest(job: Path) -> dict:
    return load_checkpoint(list_checkpoints(job / "checkpoints")[-1][1])


def tb_steps(job: Path, tag: str = "gamma") -> list[int]:
    ea = EventAccumulator(str(job), size_guidance={"scalars": 0})
    ea.Reload()
    return [e.step for e in ea.Scalars(tag)]


def assert_same_run(a: Path, b: Path, tb: bool = True) -> None:
    """Final states bitwise equal; frames, observables and TensorBoard points the same,
    none lost or doubled."""
    ca, cb = newest(a), newest(b)
    assert ca["step"] == cb["step"]
    for key in ("positions", "theta"):
        assert torch.equal(ca["sim"]["state"][key], cb["sim"]["state"][key])
    ta, tb_ = read_trajectory(a), read_trajectory(b)
    assert np.array_equal(ta.steps, tb_.steps)
    assert np.array_equal(ta.positions, tb_.positions)
    for name in ("gamma", "M"):
        assert np.array_equal(ta.observables[name]["step"], tb_.observables[name]["step"])
        assert np.array_equal(ta.observables[name]["value"], tb_.observables[name]["value"])
    if tb:
        assert tb_steps(a) == tb_steps(b)
        steps = tb_steps(b)
        assert steps == sorted(set(steps))  # no duplicate, no overlap


def one_error_line(stderr: str) -> str:
    lines = [ln for ln in stderr.splitlines() if ln.strip()]
    assert "Traceback" not in stderr, stderr
    assert len(lines) == 1, stderr
    assert lines[0].startswith("torchrings.run: error: "), stderr
    return lines[0]


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    """The uninterrupted run every fault is compared with."""
    job = tmp_path_factory.mktemp("ref") / "job"
    run_job(job, [f"t_max={T_MAX}", "keep_checkpoints=100"])
    return job


# ---------------------------------------------------------------------- exactness
@pytest.mark.parametrize("extra", [[], ["check_every=4"], ["dtype=float32"]])
def test_resume_after_a_signal_is_bitwise_the_uninterrupted_run(tmp_path: Path,
                                                                extra: list[str]) -> None:
    """A checkpoint taken by a signal at an odd step, and another checkpoint_every, do
    not change the run: the Verlet list is restored, not rebuilt."""
    ref, job = tmp_path / "ref", tmp_path / "job"
    run_job(ref, [f"t_max={T_MAX}", *extra])
    with pytest.raises(SystemExit) as stop:
        run_job(job, [f"t_max={T_MAX}", "checkpoint_every=0.37", *extra], stop_at=113)
    assert stop.value.code == 128 + signal.SIGTERM
    assert [s for s, _ in list_checkpoints(job / "checkpoints")][-1] == 113
    run_job(job, [f"t_max={T_MAX}", "checkpoint_every=0.37", *extra])
    ca, cb = newest(ref), newest(job)
    assert ca["step"] == cb["step"] == 200
    for key in ("positions", "theta"):
        assert torch.equal(ca["sim"]["state"][key], cb["sim"]["state"][key])
    ta, tb = read_trajectory(ref), read_trajectory(job)
    assert np.array_equal(ta.positions, tb.positions)
    assert np.array_equal(ta.observables["gamma"]["value"], tb.observables["gamma"]["value"])


# ---------------------------------------------------------------------- one writer
def test_lock_refuses_a_second_holder_and_names_the_first(tmp_path: Path) -> None:
    first = L.JobLock(tmp_path).acquire()
    with pytest.raises(L.JobLocked, match=f"pid {os.getpid()}"):
        L.JobLock(tmp_path).acquire()
    first.release()
    L.JobLock(tmp_path).acquire().release()  # released: free again


def test_lock_without_os_locks_trusts_a_live_recorded_holder(tmp_path: Path,
                                                             monkeypatch) -> None:
    def no_locks(fd: int, op: int) -> None:
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(L.fcntl, "flock", no_locks)
    (tmp_path / L.LOCK_FILE).write_text(
        f'{{"host": "{L.socket.gethostname()}", "pid": 1, "since": "then"}}')
    with pytest.raises(L.JobLocked, match="pid 1"):  # pid 1 is alive
        L.JobLock(tmp_path).acquire()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (tmp_path / L.LOCK_FILE).write_text(
        f'{{"host": "{L.socket.gethostname()}", "pid": {dead.pid}, "since": "then"}}')
    L.JobLock(tmp_path).acquire().release()  # a dead holder: taken over


def test_a_second_writer_is_refused_and_writes_nothing(tmp_path: Path) -> None:
    job = tmp_path / "job"
    args = [*SMALL, "t_max=100", f"hydra.run.dir={job}"]
    first = popen(args, tmp_path)
    try:
        assert wait_for(lambda: bool(list_checkpoints(job / "checkpoints")), 120)
        config = (job / ".hydra" / "config.yaml").read_bytes()
        events = sorted(job.glob("events.out.tfevents.*"))
        second = cli([*SMALL, "t_max=50", f"hydra.run.dir={job}"], tmp_path)
        assert second.returncode == 2
        line = one_error_line(second.stderr)
        assert "in use by a live run" in line and f"pid {first.pid}" in line
        assert (job / ".hydra" / "config.yaml").read_bytes() == config
        assert sorted(job.glob("events.out.tfevents.*")) == events
        assert "in use" not in (job / "run.log").read_text()
    finally:
        first.send_signal(signal.SIGTERM)
        first.communicate(timeout=120)
    assert first.returncode == 128 + signal.SIGTERM


# ---------------------------------------------------------------------- checkpoints
def corrupt(path: Path, how: str) -> None:
    data = bytearray(path.read_bytes())
    if how == "truncated":
        path.write_bytes(bytes(data[: len(data) // 2]))
        return
    raw = load_checkpoint(path)["sim"]["state"]["positions"].numpy().tobytes()
    at = bytes(data).find(raw)
    assert at > 0
    if how == "overwritten":
        data[at + 80: at + 160] = b"\x7f" * 80
    else:  # the lowest bit of one coordinate
        data[at + 8] ^= 0x01
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("how", ["truncated", "overwritten", "flipped_bit"])
def test_damaged_newest_checkpoint_is_moved_aside_and_the_run_falls_back(
        tmp_path: Path, reference: Path, how: str, caplog) -> None:
    job = tmp_path / "job"
    run_job(job, [f"t_max={T_MAX}", "keep_checkpoints=100"])
    bad = list_checkpoints(job / "checkpoints")[-1][1]
    corrupt(bad, how)
    with pytest.raises(CorruptCheckpoint):
        load_checkpoint(bad)
    caplog.set_level("INFO", logger="torchrings")
    run_job(job, [f"t_max={T_MAX}", "keep_checkpoints=100"])
    text = caplog.text
    assert f"checkpoint {bad} is damaged" in text and "falling back" in text
    assert (job / "checkpoints" / "corrupt" / bad.name).is_file()  # kept, not deleted
    assert "resuming" in text and "from step 150" in text
    assert_same_run(reference, job)


def test_every_checkpoint_damaged_refuses_to_start_over_unless_asked(tmp_path: Path,
                                                                     reference: Path) -> None:
    job = tmp_path / "job"
    run_job(job, [f"t_max={T_MAX}"])
    for _, p in list_checkpoints(job / "checkpoints"):
        corrupt(p, "overwritten")
    segments = list_segments(job / "trajectory")
    from torchrings.run import JobError

    with pytest.raises(JobError, match="no valid checkpoint") as refused:
        run_job(job, [f"t_max={T_MAX}"])
    assert "3 damaged checkpoint(s)" in str(refused.value)
    assert "resume=restart" in str(refused.value)
    assert list_segments(job / "trajectory") == segments  # nothing deleted
    with pytest.raises(JobError, match="resume = must .* no valid checkpoint"):
        run_job(job, [f"t_max={T_MAX}", "resume=must"])
    run_job(job, [f"t_max={T_MAX}", "resume=restart"])
    (kept,) = (job / "discarded").iterdir()  # the old outputs, moved aside
    assert len(list((kept / "checkpoints" / "corrupt").iterdir())) == 3
    assert_same_run(reference, job)


def test_rotation_keeps_the_older_checkpoints_when_the_new_one_reads_back_wrong(
        tmp_path: Path, monkeypatch) -> None:
    from torchrings.io import checkpoint as CK

    for step in (1, 2):
        save_checkpoint(tmp_path, step, {"x": torch.ones(3) * step}, keep=1)
    assert [s for s, _ in list_checkpoints(tmp_path)] == [2]
    real = CK.load_checkpoint

    def reads_back_wrong(path: Path, verify: bool = True) -> dict:
        if path.name.endswith("3.pt"):
            raise CorruptCheckpoint(path, "checksum mismatch")
        return real(path, verify)

    monkeypatch.setattr(CK, "load_checkpoint", reads_back_wrong)
    with pytest.raises(CorruptCheckpoint):
        save_checkpoint(tmp_path, 3, {"x": torch.zeros(3)}, keep=1)
    assert 2 in [s for s, _ in list_checkpoints(tmp_path)]  # the valid one survives


# ---------------------------------------------------------------------- segments
def test_missing_or_truncated_segment_is_named_and_regenerated(tmp_path: Path,
                                                               reference: Path) -> None:
    job = tmp_path / "job"
    run_job(job, [f"t_max={T_MAX}", "keep_checkpoints=100"])
    segs = list_segments(job / "trajectory")
    gone, cut = segs[1][2], segs[2][2]
    gone.unlink()
    cut.write_bytes(cut.read_bytes()[:1000])
    with pytest.raises(TrajectoryError) as err:
        read_trajectory(job)
    assert gone.name in str(err.value) and "missing" in str(err.value)
    assert cut.name in str(err.value) and "truncated" in str(err.value)
    partial = read_trajectory(job, on_damage="skip")
    assert partial.steps.size == read_trajectory(reference).steps.size - 2  # one frame each
    run_job(job, [f"t_max={T_MAX}", "keep_checkpoints=100"])  # "complete" before: repairs
    assert (job / "trajectory" / "damaged" / cut.name).is_file()
    assert_same_run(reference, job, tb=False)


# ---------------------------------------------------------------------- small things
def test_orphans_stale_events_and_explicit_defaults(tmp_path: Path, reference: Path) -> None:
    """Orphaned temporaries are removed; a run killed before its first checkpoint leaves
    no doubled TensorBoard points; ``eps_A=350`` (the default made explicit) resumes the
    same job."""
    job = tmp_path / "job"
    run_job(job, [f"t_max={T_MAX}", "keep_checkpoints=100"])
    shutil.rmtree(job / "checkpoints")  # as if killed before the first checkpoint:
    shutil.rmtree(job / "trajectory")   # only its TensorBoard events are left
    (job / "checkpoints").mkdir()
    orphan = job / "checkpoints" / ".ckpt_000000000050.pt.tmp99999"
    orphan.write_bytes(b"half")
    run_job(job, ["t_max=1", "keep_checkpoints=100"])
    assert not orphan.exists()
    assert tb_steps(job) == list(range(0, 101, 20))  # once each
    run_job(job, [f"t_max={T_MAX}", "keep_checkpoints=100", "eps_A=350"])
    assert_same_run(reference, job)


def test_refused_config_keeps_hydra_files_and_bad_dirs_are_one_line(tmp_path: Path) -> None:
    job = tmp_path / "job"
    assert cli([*SMALL, "t_max=0.5", f"hydra.run.dir={job}"], tmp_path).returncode == 0
    before = {p.name: p.read_bytes() for p in (job / ".hydra").iterdir()}
    refused = cli([*SMALL, "t_max=0.5", "Lambda=1.5", f"hydra.run.dir={job}"], tmp_path)
    assert refused.returncode == 2
    assert "different config" in one_error_line(refused.stderr)
    assert {p.name: p.read_bytes() for p in (job / ".hydra").iterdir()} == before
    done = cli([*SMALL, "t_max=0.5", f"hydra.run.dir={job}"], tmp_path)
    assert f"--logdir {job}" in done.stdout  # the job, not `out`
    (tmp_path / "a_file").write_text("")
    for where in (tmp_path / "a_file" / "job", Path("/proc/no_such_dir")):
        bad = cli([*SMALL, "t_max=0.1", f"hydra.run.dir={where}"], tmp_path)
        assert bad.returncode == 2
        assert f"cannot use {where}" in one_error_line(bad.stderr)


# ---------------------------------------------------------------------- blow-ups
@pytest.mark.parametrize("check_every", [1, 5])
def test_blow_up_stops_with_one_line_and_keeps_only_good_checkpoints(
        tmp_path: Path, check_every: int) -> None:
    job = tmp_path / "job"
    proc = cli(["N=30", "dtype=float64", "dt=0.2", "eps_P=200", "t_max=40",
                "checkpoint_every=0.4", "log_every=0.4", "progress_every=1000",
                f"check_every={check_every}", f"hydra.run.dir={job}"], tmp_path)
    assert proc.returncode == 4, proc.stderr
    line = one_error_line(proc.stderr)
    assert "diverged at step" in line and "dt = 0.2" in line
    step = int(line.split("diverged at step ")[1].split()[0])
    assert step < 200  # caught within the first steps, long before t_max
    for s, path in list_checkpoints(job / "checkpoints"):
        assert s < step
        assert torch.isfinite(load_checkpoint(path)["sim"]["state"]["positions"]).all()
    assert "Traceback" in (job / "run.log").read_text()  # kept for the developer


# ---------------------------------------------------------------------- full disks
def _small_tmpfs(path: Path, size: str) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True)
    return proc.returncode == 0


def _assert_clean_io_stop(proc: subprocess.CompletedProcess, job: Path, reason: str) -> None:
    assert proc.returncode == 3, proc.stderr
    line = one_error_line(proc.stderr)
    assert "writing " in line and reason in line and "newest valid checkpoint" in line
    for _, path in list_checkpoints(job / "checkpoints"):
        load_checkpoint(path)  # every checkpoint left is valid


def test_full_disk_stops_cleanly_and_resumes_without_loss(tmp_path: Path,
                                                          reference: Path) -> None:
    mnt = tmp_path / "disk"
    if not _small_tmpfs(mnt, "400k"):
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    try:
        job = mnt / "job"
        proc = cli([*SMALL, "frame_every=0.01", "t_max=20", "keep_checkpoints=100",
                    f"hydra.run.dir={job}"], tmp_path)
        _assert_clean_io_stop(proc, job, "No space left on device")
        moved = tmp_path / "job"
        shutil.copytree(job, moved, symlinks=True)
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)
    ok = cli([*SMALL, "frame_every=0.01", f"t_max={T_MAX}", "keep_checkpoints=100",
              f"hydra.run.dir={moved}"], tmp_path)
    assert ok.returncode == 0, ok.stderr
    ref = tmp_path / "ref"
    run_job(ref, ["frame_every=0.01", f"t_max={T_MAX}", "keep_checkpoints=100"])
    assert_same_run(ref, moved, tb=False)


def test_file_size_limit_is_an_io_error_named_in_one_line(tmp_path: Path) -> None:
    job = tmp_path / "job"

    def limit() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (150_000, 150_000))

    env = {**os.environ, "HYDRA_FULL_ERROR": "0", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "torchrings.run", *SMALL, "frame_every=0.05",
                           "t_max=20", f"hydra.run.dir={job}"], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=300, preexec_fn=limit)
    _assert_clean_io_stop(proc, job, "File too large")


# ---------------------------------------------------------------------- signals
def _catches(pid: int, signum: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    mask = int(next(ln for ln in status.splitlines() if ln.startswith("SigCgt:")).split()[1],
               16)
    return bool(mask >> (signum - 1) & 1)


@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="needs /proc")
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_signal_during_imports_exits_cleanly_with_nothing_written(tmp_path: Path,
                                                                 signum: int) -> None:
    job = tmp_path / "job"
    proc = popen([*SMALL, "t_max=5", f"hydra.run.dir={job}"], tmp_path)
    # the runner's handler is in place within the package's first import, before torch
    assert wait_for(lambda: _catches(proc.pid, signal.SIGTERM), 60, interval=0.005)
    proc.send_signal(signum)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signum, err
    assert "Traceback" not in err
    assert not list_checkpoints(job / "checkpoints")


def test_second_sigterm_during_the_checkpoint_does_not_kill(tmp_path: Path,
                                                           reference: Path) -> None:
    job = tmp_path / "job"
    args = [*SMALL, f"t_max={T_MAX}", "keep_checkpoints=100", f"hydra.run.dir={job}"]
    proc = popen(args, tmp_path)
    assert wait_for(lambda: bool(list_checkpoints(job / "checkpoints")), 120, interval=0.01)
    for _ in range(3):
        proc.send_signal(signal.SIGTERM)
        time.sleep(0.005)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err  # 143, never -15
    assert out.count("SIGTERM at step") == 1  # answered once
    assert cli(args, tmp_path).returncode == 0
    assert_same_run(reference, job)
