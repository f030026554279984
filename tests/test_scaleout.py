"""Scale-out: the launcher presets (submitit local, joblib, SLURM) and the status command.

End to end through ``python -m torchrings.run`` in subprocesses, N = 30 rings. The
launcher tests skip when the optional plugins (``.[slurm]``, ``.[joblib]``) are missing.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import wait_for
from omegaconf import OmegaConf
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from torchrings import read_trajectory
from torchrings.io.checkpoint import list_checkpoints, load_checkpoint
from torchrings.status import main as status_main
from torchrings.status import sweep_status

SMALL = ["N=30", "dtype=float64", "log_every=0.2", "frame_every=0.5", "snapshot_every=1000",
         "checkpoint_every=0.5", "progress_every=1000", "summary=false"]


def _env(**extra: str) -> dict[str, str]:
    return {**os.environ, "HYDRA_FULL_ERROR": "1", "OMP_NUM_THREADS": "1", **extra}


def run(args: list[str], cwd: Path, check: bool = True, env: dict | None = None,
        timeout: float = 300) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-m", "torchrings.run", *args], cwd=cwd,
                          capture_output=True, text=True, env=env or _env(), timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"run failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc


def popen(args: list[str], cwd: Path, env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "torchrings.run", *args], cwd=cwd,
                            env=env or _env(), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def jobs_in(sweep: Path) -> list[str]:
    return sorted(p.name for p in sweep.iterdir() if (p / ".hydra").is_dir())


def final(job: Path) -> dict:
    return load_checkpoint(list_checkpoints(job / "checkpoints")[-1][1])


def tb_scalars(job: Path, tag: str) -> list[tuple[int, float]]:
    ea = EventAccumulator(str(job), size_guidance={"scalars": 0})
    ea.Reload()
    return [(e.step, e.value) for e in ea.Scalars(tag)]


def children(pid: int) -> list[int]:
    """Processes whose parent is ``pid`` (from /proc)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat[stat.rindex(")") + 2:].split()[1]) == pid:
                out.append(int(d.name))
    return out


@pytest.fixture(scope="module")
def submitit_plugin() -> None:
    pytest.importorskip("submitit")
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")


@pytest.fixture(scope="module")
def joblib_plugin() -> None:
    pytest.importorskip("hydra_plugins.hydra_joblib_launcher")


# ---------------------------------------------------------------------- references
SWEEP = ["-m", "Pe=0.2,0.4", *SMALL, "t_max=3", "keep_checkpoints=100"]
SWEEP_JOBS = ["N=30,Pe=0.2,dtype=float64", "N=30,Pe=0.4,dtype=float64"]


@pytest.fixture(scope="module")
def basic_sweep(tmp_path_factory) -> Path:
    """A two-job sweep through Hydra's basic launcher (the jobs one after the other)."""
    root = tmp_path_factory.mktemp("basic")
    run([*SWEEP, f"out={root / 'out'}"], cwd=root)
    return root / "out"


def assert_same_outputs(a: Path, b: Path) -> None:
    """Two runs of a job left the same checkpoints, trajectory and TensorBoard curves."""
    assert [s for s, _ in list_checkpoints(a / "checkpoints")] == \
        [s for s, _ in list_checkpoints(b / "checkpoints")]
    ca, cb = final(a), final(b)
    assert ca["step"] == cb["step"] == 300
    for key in ("positions", "theta"):
        assert torch.equal(ca["sim"]["state"][key], cb["sim"]["state"][key])
    assert ca["last"] == cb["last"] and np.isfinite(ca["last"]["gamma"])
    ta, tb = read_trajectory(a), read_trajectory(b)
    assert np.array_equal(ta.steps, tb.steps) and np.array_equal(ta.positions, tb.positions)
    for obs in ("gamma", "M", "c_in"):
        assert np.array_equal(ta.observables[obs]["value"], tb.observables[obs]["value"])
    assert tb_scalars(a, "gamma") == tb_scalars(b, "gamma")


def run_in_process(job: Path, cfg: dict) -> None:
    """One job of the runner in this process (its code path minus Hydra's launcher)."""
    from torchrings.run import Job

    n = torch.get_num_threads()
    try:
        Job({**cfg, "threads": 1}, job).run()  # as OMP_NUM_THREADS=1 in the subprocesses
    finally:
        torch.set_num_threads(n)


# ---------------------------------------------------------------------- submitit local
@pytest.fixture(scope="module")
def local_sweep(submitit_plugin, tmp_path_factory) -> dict:
    """The same sweep through submitit's local executor; job Pe=0.4 gets the preemption
    signal (USR2, what SLURM sends) after its first checkpoint, as a cluster job would."""
    if not Path("/proc/self/stat").exists():
        pytest.skip("finds the job's process through /proc")
    root = tmp_path_factory.mktemp("local")
    out = root / "out"
    job = out / SWEEP_JOBS[1]
    proc = popen([*SWEEP, "hydra/launcher=local", f"out={out}"], cwd=root)

    def task_of_job() -> tuple[Path, int] | None:
        """The submitit folder and pid of the python process running job Pe=0.4."""
        for folder in (out / ".submitit").glob("[0-9]*"):
            if any(f"/{SWEEP_JOBS[1]}" in p.read_text() for p in folder.glob("*_log.out")):
                # the folder is named by the job id, the pid of the job's controller
                for pid in children(int(folder.name)):
                    if "submitit.core._submit" in Path(f"/proc/{pid}/cmdline").read_text():
                        return folder, pid
        return None

    try:
        assert wait_for(lambda: len(list_checkpoints(job / "checkpoints")) >= 1, 120)
        assert wait_for(lambda: task_of_job() is not None, 30)
        folder, pid = task_of_job()
        os.kill(pid, signal.SIGUSR2)
        log, _ = proc.communicate(timeout=240)
    finally:
        proc.kill()
    assert proc.returncode == 0, log
    return {"out": out, "folder": folder}


def test_submitit_local_sweep_matches_basic_launcher(local_sweep: dict,
                                                     basic_sweep: Path) -> None:
    out = local_sweep["out"]
    assert jobs_in(basic_sweep) == jobs_in(out) == SWEEP_JOBS
    # the jobs really went through submitit: one result pickle per job
    assert len(list((out / ".submitit").glob("*/*_result.pkl"))) == 2
    assert not (basic_sweep / ".submitit").exists()
    assert_same_outputs(basic_sweep / SWEEP_JOBS[0], out / SWEEP_JOBS[0])
    # the preempted job: see the next test
    a, b = final(basic_sweep / SWEEP_JOBS[1]), final(out / SWEEP_JOBS[1])
    assert a["step"] == b["step"] == 300
    assert torch.allclose(a["sim"]["state"]["positions"], b["sim"]["state"]["positions"],
                          rtol=0, atol=1e-9)


def test_preempted_job_is_requeued_and_resumes(local_sweep: dict, basic_sweep: Path,
                                               tmp_path: Path) -> None:
    job = local_sweep["out"] / SWEEP_JOBS[1]
    log = (job / "run.log").read_text()
    m = re.search(r"SIGUSR2 at step (\d+): checkpoint written; passing the signal on", log)
    assert m, log
    s = int(m.group(1))
    assert 0 < s < 300, "the job finished before the signal"
    assert f"from step {s} " in log  # the requeued job resumed from the signal's checkpoint
    sub_logs = "".join(p.read_text() for p in local_sweep["folder"].glob("*_log.*"))
    assert "Requeued job" in sub_logs and "Job completed successfully" in sub_logs
    steps = [k for k, _ in list_checkpoints(job / "checkpoints")]
    assert s in steps and steps[-1] == 300
    got = final(job)

    # against the uninterrupted run: equal to float64 round-off, since the extra
    # checkpoint rebuilds the Verlet list at step s, which may reorder the force sums
    ref = final(basic_sweep / SWEEP_JOBS[1])
    diff = (ref["sim"]["state"]["positions"] - got["sim"]["state"]["positions"]).abs().max()
    print(f"preempted vs uninterrupted: max |dx| = {diff.item():.3g} (signal at step {s})")
    assert diff.item() < 1e-9
    assert ref["last"]["M"] == got["last"]["M"]
    assert abs(ref["last"]["gamma"] - got["last"]["gamma"]) < 1e-9

    # against a run with a checkpoint at the same step s (stopped there, then extended):
    # bit for bit, so the requeue itself loses nothing
    cfg = OmegaConf.to_container(OmegaConf.load(job / ".hydra" / "config.yaml"))
    same = tmp_path / "same"
    run_in_process(same, {**cfg, "t_max": s / 100})
    run_in_process(same, cfg)
    for key in ("positions", "theta"):
        assert torch.equal(final(same)["sim"]["state"][key], got["sim"]["state"][key])


# ---------------------------------------------------------------------- joblib
HOOK = '''\
"""Test hook: when a job creates its Progress (after the runner applied `threads`), record
its pid and torch's thread count, and wait (up to 120 s) until the other job has got as far.
Two jobs that run at the same time both see the other ("met"); a launcher that ran them one
after the other leaves the first alone past the timeout ("alone"). No timing race decides it."""
import os
import sys

_LOG = os.environ.get("TORCHRINGS_TEST_THREADS_LOG")
if _LOG:
    import importlib.abc
    import importlib.machinery

    class _PatchProgress(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name != "torchrings.progress":
                return None
            spec = importlib.machinery.PathFinder.find_spec(name, path)
            exec_module = spec.loader.exec_module

            def patched(module):
                exec_module(module)
                init = module.Progress.__init__

                def __init__(self, *args, **kwargs):
                    import time

                    import torch
                    meet = os.environ["TORCHRINGS_TEST_RENDEZVOUS"]
                    open(os.path.join(meet, str(os.getpid())), "w").close()
                    deadline = time.monotonic() + 120.0
                    while len(os.listdir(meet)) < 2 and time.monotonic() < deadline:
                        time.sleep(0.05)
                    met = "met" if len(os.listdir(meet)) >= 2 else "alone"
                    with open(_LOG, "a") as f:
                        f.write(f"{os.getpid()} {torch.get_num_threads()} {met}\\n")
                    init(self, *args, **kwargs)

                module.Progress.__init__ = __init__

            spec.loader.exec_module = patched
            return spec

    sys.meta_path.insert(0, _PatchProgress())
'''


def test_joblib_runs_two_jobs_at_once_with_one_thread_each(joblib_plugin, basic_sweep: Path,
                                                         tmp_path: Path) -> None:
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(HOOK)
    threads_log = tmp_path / "threads.log"
    rendezvous = tmp_path / "rendezvous"
    rendezvous.mkdir()
    # 2 threads per job by default here: without `threads=1`, 2 jobs would oversubscribe
    env = _env(OMP_NUM_THREADS="2", MKL_NUM_THREADS="2",
               TORCHRINGS_TEST_THREADS_LOG=str(threads_log),
               TORCHRINGS_TEST_RENDEZVOUS=str(rendezvous),
               PYTHONPATH=os.pathsep.join(filter(None, [str(hook),
                                                        os.environ.get("PYTHONPATH")])))
    out = tmp_path / "out"
    run([*SWEEP, "hydra/launcher=pool", "hydra.launcher.n_jobs=2", "threads=1",
         f"out={out}"], cwd=tmp_path, env=env)
    assert jobs_in(out) == SWEEP_JOBS
    for name in SWEEP_JOBS:
        assert_same_outputs(basic_sweep / name, out / name)
    records = [line.split() for line in threads_log.read_text().splitlines()]
    assert len(records) == 2 and len({pid for pid, _, _ in records}) == 2  # two workers
    assert all(n == "1" for _, n, _ in records), records  # torch.get_num_threads() == 1
    # both jobs were running at the same time: each waited at the rendezvous for the other
    assert all(met == "met" for _, _, met in records), records


# ---------------------------------------------------------------------- SLURM
def test_slurm_preset_writes_a_requeueing_gpu_sbatch(submitit_plugin, tmp_path: Path) -> None:
    """Without a cluster: fake `srun` and `sbatch` record what the preset submits."""
    bin_ = tmp_path / "bin"
    bin_.mkdir()
    (bin_ / "srun").write_text("#!/bin/sh\nexit 0\n")
    (bin_ / "sbatch").write_text('#!/bin/sh\ncp "$1" "$SBATCH_COPY"\n'
                                 'echo "sbatch: error: no cluster in the tests" >&2\nexit 1\n')
    for f in bin_.iterdir():
        f.chmod(0o755)
    script = tmp_path / "job.sbatch"
    env = _env(PATH=f"{bin_}{os.pathsep}{os.environ['PATH']}", SBATCH_COPY=str(script))
    out = tmp_path / "out"
    proc = run(["-m", "hydra/launcher=slurm", "hydra.launcher.partition=gpu", "device=cuda",
                "Pe=0.2,0.4", "N=30", f"out={out}"], cwd=tmp_path, check=False, env=env)
    assert proc.returncode != 0 and "no cluster in the tests" in proc.stderr
    text = script.read_text()
    for flag in ("--partition=gpu", "--gpus-per-node=1", "--cpus-per-task=4", "--mem=16GB",
                 "--time=240", "--signal=USR2@120", "--requeue", "--open-mode=append",
                 "--array=0-1%2", "--ntasks-per-node=1"):
        assert f"#SBATCH {flag}\n" in text, (flag, text)
    assert "export OMP_NUM_THREADS=$SLURM_CPUS_PER_TASK" in text
    from submitit.core.utils import DelayedSubmission

    pickles = sorted((out / ".submitit").glob("*.pkl"))
    assert len(pickles) == 2
    for p in pickles:
        d = DelayedSubmission.load(p)
        assert d._timeout_countdown == 20  # max_num_timeout: requeues after a time limit
        assert "device=cuda" in d.args[0]


# ---------------------------------------------------------------------- status
def test_status_reports_finished_partial_and_fresh_jobs(tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    # the basic launcher runs seed 0, 1, 2 one after the other; SIGTERM during seed 1
    proc = popen(["-m", "seed=0,1,2", *SMALL, "t_max=3", f"out={out}"], cwd=tmp_path)
    second = out / "N=30,dtype=float64,seed=1" / "checkpoints"
    try:
        assert wait_for(lambda: len(list_checkpoints(second)) >= 1, 120)
        proc.send_signal(signal.SIGTERM)
        log, _ = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, log
    names = ["N=30,dtype=float64,seed=0", "N=30,dtype=float64,seed=1",
             "N=30,dtype=float64,seed=2"]
    assert jobs_in(out) == names[:2]  # seed 2 never started

    st = {j.name: j for j in sweep_status(out)}
    assert sorted(st) == names
    done, part, fresh = (st[n] for n in names)
    assert (done.state, done.step, done.t, done.t_max) == ("finished", 300, 3.0, 3.0)
    assert done.gamma == final(out / names[0])["last"]["gamma"] and done.M is not None
    assert part.state == "running"  # written just now
    assert 0 < part.step < 300 and part.t == pytest.approx(part.step / 100)
    assert part.t_max == 3.0
    assert part.step == list_checkpoints(second)[-1][0] and part.gamma is not None
    assert fresh.state == "fresh" and fresh.path is None and fresh.t == 0
    assert "seed=2" in fresh.overrides and fresh.t_max == 3.0
    assert [j.state for j in sweep_status(out, stale_after=0)] == ["finished", "stale",
                                                                  "fresh"]
    # judged against a longer run, the finished job becomes partial
    assert [j.state for j in sweep_status(out, stale_after=0, t_max=6)] == ["stale"] * 2 + [
        "fresh"]

    assert status_main([str(out)]) == 0  # python -m torchrings.status <out>
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].split()[:2] == ["STATE", "T"]
    assert re.match(r"finished\s+3 / 3\s+100%\s+\d\.\d{4}\s+\S+\s+\S+\s+" + re.escape(names[0]),
                    lines[1]), lines[1]
    assert lines[2].startswith("running") and lines[3].startswith("fresh ")
    assert lines[-1] == "3 jobs: 1 finished, 1 running, 0 stale, 1 fresh"
    assert status_main([str(out), "--json", "--stale-after", "0s", "--state", "stale"]) == 0
    (only,) = json.loads(capsys.readouterr().out)
    assert only["name"] == names[1] and only["state"] == "stale"
    assert 0 < only["progress"] < 1

    # a job that died before its first checkpoint (only .hydra/ and its log), an hour ago
    dead = out / "N=30,dtype=float64,seed=7"
    (dead / ".hydra").mkdir(parents=True)
    for f in ("config.yaml", "overrides.yaml"):
        (dead / ".hydra" / f).write_bytes((out / names[0] / ".hydra" / f).read_bytes())
    (dead / "run.log").write_text("[...] starting\n")
    hour_ago = time.time() - 3600
    for p in (dead / ".hydra" / "config.yaml", dead / ".hydra" / "overrides.yaml",
              dead / "run.log"):
        os.utime(p, (hour_ago, hour_ago))
    st = {j.name: j for j in sweep_status(out)}
    assert (st[dead.name].state, st[dead.name].t, st[dead.name].gamma) == ("fresh", 0, None)
    assert 3500 < st[dead.name].age_s < 3700
    assert sweep_status(out, stale_after=7200)[-1].state == "running"


@pytest.mark.parametrize("preset, launcher, key, value", [
    ("slurm", "SlurmLauncher", "device", "cuda"),
    ("workstation", "JoblibLauncher", "threads", 1),
])
def test_cluster_presets_set_launcher_and_job_keys(preset: str, launcher: str, key: str,
                                                   value: object) -> None:
    from hydra import compose, initialize_config_module

    import torchrings.run  # noqa: F401  (registers the schema)

    with initialize_config_module(config_module="torchrings.conf", version_base="1.3"):
        cfg = compose(config_name="config", overrides=[f"+cluster={preset}"],
                      return_hydra_config=True)
        assert cfg.hydra.launcher._target_.endswith(launcher)
        assert cfg[key] == value
        over = compose(config_name="config", overrides=[f"+cluster={preset}", f"{key}=0"])
        assert over[key] in (0, "0")  # the command line wins
    from torchrings.config import NON_IDENTITY_KEYS
    assert "cluster" in NON_IDENTITY_KEYS
