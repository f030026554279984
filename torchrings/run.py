"""``python -m torchrings.run``: the Hydra app that runs, logs and resumes jobs.

A job: config -> :class:`ModelParams` -> initial state or checkpoint ->
:class:`Simulation` -> observables every ``log_every`` -> writers (H5MD segments,
TensorBoard, checkpoints). The job directory is ``<out>/<overrides>``, so re-running
the same command resumes the same jobs; see README, "Resuming".
"""

from __future__ import annotations

import logging
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import hydra
import numpy as np
import torch
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from omegaconf import DictConfig, OmegaConf

from . import config as C
from . import native, stopsignals
from .io.atomic import (
    OutputError,
    atomic_write,
    ensure_writable_dir,
    remove_orphaned_temporaries,
)
from .io.checkpoint import (
    CORRUPT_DIR,
    CorruptCheckpoint,
    load_checkpoint,
    newest_valid_checkpoint,
    save_checkpoint,
)
from .io.h5md import DAMAGED_DIR, SegmentWriter, list_segments, truncate_after, verify_segments
from .io.lock import JobLock, JobLocked
from .io.reader import TRAJECTORY_DIR
from .io.tensorboard import TBLogger, discard_events, event_files
from .progress import Progress
from .simulation import Divergence, Simulation
from .state import RingState, init_state

log = logging.getLogger("torchrings")
#: Goes to the job's run.log only: tracebacks of the errors shown as one line.
trace_log = logging.getLogger("torchrings.trace")
trace_log.propagate = False

CHECKPOINT_DIR = "checkpoints"
RUN_LOG = "run.log"
#: Where ``resume=restart`` moves a job's earlier outputs.
DISCARDED_DIR = "discarded"
#: Scalars shown as metrics in TensorBoard's HParams dashboard.
METRICS = ("final/gamma", "final/M", "final/M_weight", "final/c_in")
#: Below this many particles ``threads=0`` runs one torch thread.
SMALL_SYSTEM = 10_000
#: torch's own thread count, read before any job of a multirun changes it.
TORCH_THREADS = torch.get_num_threads()
STOP_SIGNALS = stopsignals.STOP_SIGNALS
#: Exit statuses (README, "Resuming"): bad input or a refused run; an output that could
#: not be written; a numerical blow-up. A stop signal exits with 128 + its number.
EXIT_USAGE, EXIT_OUTPUT, EXIT_DIVERGED = 2, 3, 4


class JobError(Exception):
    """A user error or a refused run: printed as one line, exit status 2."""


class JobFailure(Exception):
    """A job that stopped on an error (an output that could not be written, a blow-up):
    printed as one line, exit status ``status``; the traceback is in the job's run.log."""

    def __init__(self, message: str, status: int) -> None:
        super().__init__(message)
        self.status = status


def _jobdir_name(override_dirname: str) -> str:
    name = override_dirname.replace("/", "_")
    return name if name else "default"


def _register() -> None:
    if not OmegaConf.has_resolver("tr_jobdir"):
        OmegaConf.register_new_resolver("tr_jobdir", _jobdir_name)
    if not OmegaConf.has_resolver("tr_non_identity"):
        OmegaConf.register_new_resolver("tr_non_identity", lambda: list(C.NON_IDENTITY_KEYS))
    ConfigStore.instance().store(name="run_schema", node=C.RunConfig)


_register()


# ---------------------------------------------------------------------- measuring
def measure(sim: Simulation) -> tuple[dict[str, float], dict[str, np.ndarray]]:
    """Observables and energies: replica means (floats) and per-replica arrays."""
    from .observables import observables_per_replica

    per = {k: np.asarray(torch.as_tensor(v).detach().cpu(), dtype=np.float64)
           for k, v in observables_per_replica(sim.state, sim.params_list).items()}
    B = sim.state.n_systems
    energies = sim.energy_terms()
    means = {k: float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
             for k, v in per.items()}
    for k, v in energies.items():
        means[f"energy/{k}"] = float(v) / B
    return means, per


# ---------------------------------------------------------------------- the job
class Job:
    """One job of the runner, in ``job_dir``."""

    def __init__(self, cfg: dict[str, Any], job_dir: Path,
                 hydra_files: dict[str, str] | None = None) -> None:
        """``hydra_files``: name -> YAML of the job's ``.hydra/`` files, written once the
        run holds the job's lock and has accepted the config (never by a refused run)."""
        try:
            C.validate(cfg)
            self.params = C.model_params(cfg)
        except ValueError as err:
            raise JobError(str(err)) from None
        self.cfg = cfg
        self.job_dir = Path(job_dir)
        self.ckpt_dir = self.job_dir / CHECKPOINT_DIR
        self.identity = C.identity(cfg)
        self.hash = C.identity_hash(self.identity)
        self.dt = self.params[0].dt
        self.total_steps = int(round(cfg["t_max"] / self.dt))
        self.every = {k: max(1, int(round(cfg[k] / self.dt)))
                      for k in ("log_every", "frame_every", "snapshot_every",
                                "checkpoint_every")}
        self.stop_signal: int | None = None
        self.last: dict[str, float] = {}
        self.hydra_files = hydra_files
        self.traj_dir = self.job_dir / TRAJECTORY_DIR
        self.tb: TBLogger | None = None
        self.writer: SegmentWriter | None = None
        self.lock: JobLock | None = None
        self.newest: tuple[int, Path] | None = None  # the newest valid checkpoint
        self._log_handler: logging.Handler | None = None
        self._writes_failed = False
        #: what the closing line tells TensorBoard to watch (the sweep, in a multirun)
        self.tb_logdir: Path | None = None

    # ------------------------------------------------------------------ setup
    def threads(self) -> int:
        """torch CPU threads: ``threads``, or with ``threads=0`` one thread below
        ``SMALL_SYSTEM`` particles (a second thread does not pay there, and on a busy
        machine it is several times slower: benchmarks/RESULTS.md), else torch's default."""
        if self.cfg["threads"]:
            return int(self.cfg["threads"])
        particles = self.cfg["replicas"] * self.params[0].N * self.params[0].n
        return 1 if particles < SMALL_SYSTEM else TORCH_THREADS

    def _device(self) -> torch.device:
        dev = torch.device(self.cfg["device"])
        if dev.type == "cuda" and not torch.cuda.is_available():
            raise JobError(f"device = {self.cfg['device']!r} requested but CUDA is not "
                           "available on this machine")
        return dev

    def _simulation(self, ckpt: dict[str, Any] | None) -> Simulation:
        cfg = self.cfg
        device, dtype = self._device(), getattr(torch, cfg["dtype"])
        seeds = C.replica_seeds(cfg)
        kwargs = dict(seed=seeds, skin=cfg["skin"], check_every=cfg["check_every"],
                      compile=cfg["compile"], skin_steps=cfg["skin_steps"])
        if ckpt is None:
            state = init_state(self.params[0], mode=cfg["init"], seed=seeds,
                               device=device, dtype=dtype, replicas=cfg["replicas"])
            return Simulation(self.params, state, **kwargs)
        state = RingState.from_state_dict(ckpt["sim"]["state"]).to(device, dtype)
        sim = Simulation(self.params, state, **kwargs)
        sim.load_state_dict(ckpt["sim"])
        return sim

    # ------------------------------------------------------------------ the job directory
    def _open_job_dir(self) -> None:
        """Create the job directory, take its lock, then start its run.log."""
        try:
            ensure_writable_dir(self.job_dir)
        except OSError as err:
            raise JobError(f"cannot use {self.job_dir} as the job directory: "
                           f"{err.strerror or err}") from None
        self.lock = JobLock(self.job_dir)
        try:
            self.lock.acquire()
        except JobLocked as err:
            self.lock = None
            raise JobError(str(err)) from None
        except OSError as err:
            self.lock = None
            raise JobError(f"cannot lock {self.job_dir}: {err.strerror or err}") from None
        handler = logging.FileHandler(self.job_dir / RUN_LOG)
        handler.setFormatter(logging.Formatter(
            "[%(asctime)s][%(name)s][%(levelname)s] - %(message)s"))
        logging.getLogger().addHandler(handler)
        trace_log.addHandler(handler)
        self._log_handler = handler
        for d in (self.ckpt_dir, self.traj_dir):
            for p in remove_orphaned_temporaries(d):
                log.info("removed %s, left by a writer that was killed", p)

    def _close_job_dir(self) -> None:
        if self._log_handler is not None:
            logging.getLogger().removeHandler(self._log_handler)
            trace_log.removeHandler(self._log_handler)
            self._log_handler.close()
            self._log_handler = None
        if self.lock is not None:
            self.lock.release()
            self.lock = None

    def _write_hydra_files(self) -> None:
        for name, text in (self.hydra_files or {}).items():
            atomic_write(self.job_dir / ".hydra" / name,
                         lambda tmp, text=text: Path(tmp).write_text(text))

    def _discard_outputs(self) -> Path:
        """Move the job's checkpoints, trajectory and TensorBoard events into
        ``discarded/<time>/`` (``resume=restart``)."""
        dest = self.job_dir / DISCARDED_DIR / time.strftime("%Y%m%d-%H%M%S")
        dest.mkdir(parents=True, exist_ok=True)
        for p in (self.ckpt_dir, self.traj_dir, *event_files(self.job_dir)):
            if p.exists():
                os.replace(p, dest / p.name)
        return dest

    # ------------------------------------------------------------------ resuming
    def _load(self) -> dict[str, Any] | None:
        """The checkpoint to resume from (None: start fresh), after verifying the
        checkpoints and segments: damaged ones are moved aside and named, the run falls
        back to the newest valid checkpoint, and one older than a damaged segment when
        that segment can be regenerated from it."""
        mode = self.cfg["resume"]
        search = newest_valid_checkpoint(self.ckpt_dir)
        for orig, dest, reason in search.damaged:
            log.warning("checkpoint %s is damaged (%s); moved to %s", orig, reason, dest)
        segments = list_segments(self.traj_dir)
        corrupt = sorted((self.ckpt_dir / CORRUPT_DIR).glob("*")) if (
            self.ckpt_dir / CORRUPT_DIR).is_dir() else []
        if mode == "restart":
            if search.valid or segments or corrupt or event_files(self.job_dir):
                dest = self._discard_outputs()
                log.info("resume = restart: the earlier outputs were moved to %s", dest)
            return None
        ckpt = search.checkpoint
        if ckpt is None:
            found = []
            if segments:
                found.append(f"{len(segments)} trajectory segment(s) up to step "
                             f"{segments[-1][1]}")
            if corrupt:
                found.append(f"{len(corrupt)} damaged checkpoint(s) in "
                             f"{self.ckpt_dir / CORRUPT_DIR}")
            if mode == "must":
                raise JobError(f"resume = must but {self.ckpt_dir} holds no valid checkpoint"
                               + (f" (found {', '.join(found)})" if found else ""))
            if found:
                raise JobError(
                    f"{self.job_dir} holds {', '.join(found)} but no valid checkpoint to "
                    "resume from; re-run with resume=restart to start over (the existing "
                    f"outputs are moved to {self.job_dir / DISCARDED_DIR})")
            return None
        if mode == "never":
            raise JobError(
                f"resume = never but {self.job_dir} already holds a run (step "
                f"{ckpt['step']}); delete it or use resume=auto to continue it")
        theirs = ckpt.get("identity", {})
        if ckpt.get("identity_hash") != self.hash and not C.same_identity(theirs,
                                                                          self.identity):
            diff = C.identity_diff(C.canonical_identity(theirs),
                                   C.canonical_identity(self.identity))
            raise JobError(
                f"checkpoint in {self.ckpt_dir} is from a different config; differing "
                f"keys: {'; '.join(diff)}")
        if search.damaged:
            log.warning("falling back to checkpoint %s (step %d), the newest valid one",
                        search.path, ckpt["step"])
        self.newest = (int(ckpt["step"]), search.path)
        return self._check_segments(ckpt, search.valid)

    def _check_segments(self, ckpt: dict[str, Any], valid: list[tuple[int, Path]]
                        ) -> dict[str, Any]:
        """Damaged or missing segments up to the checkpoint: move them aside, and resume
        from a checkpoint older than the first of them when one is left (the run then
        regenerates them bit for bit); else say that their data are lost."""
        problems = verify_segments(self.traj_dir, up_to=int(ckpt["step"]))
        if not problems:
            return ckpt
        for p in problems:
            where = ""
            if p.path.exists():
                dest = self.traj_dir / DAMAGED_DIR
                dest.mkdir(exist_ok=True)
                os.replace(p.path, dest / p.path.name)
                where = f"; moved to {dest / p.path.name}"
            log.warning("trajectory segment %s (steps %d-%d) is %s%s", p.path.name, p.first,
                        p.last, p.reason, where)
        first = min(p.first for p in problems)
        for step, path in reversed(valid):
            if step < first:
                try:
                    older = load_checkpoint(path)
                except CorruptCheckpoint:
                    continue
                log.warning("resuming from the older checkpoint %s (step %d) to regenerate "
                            "the damaged segments", path, step)
                self.newest = (step, path)
                return older
        log.warning("the data of those segments are lost: no checkpoint older than step %d "
                    "is left to regenerate them from (keep_checkpoints keeps more); "
                    "read_trajectory(job, on_damage='skip') reads the rest", first)
        return ckpt

    # ------------------------------------------------------------------ writers
    def _signal(self, signum: int) -> None:
        self.stop_signal = signum

    def _tb(self, method: str, *args: Any) -> None:
        """A TensorBoard call, its failure reported as an :class:`OutputError`."""
        try:
            getattr(self.tb, method)(*args)
        except OutputError:
            raise
        except Exception as err:  # the event writer's thread reports OSError, or others
            raise OutputError(self.tb.logdir, err) from err

    def _checkpoint(self, sim: Simulation) -> None:
        sim.check_health()  # never keep a diverged state as good
        self.writer.flush()  # segments first: a crash in between leaves no gap
        self._tb("flush")
        step = sim.state.step
        try:
            path = save_checkpoint(self.ckpt_dir, step, {
                "sim": sim.state_dict(), "identity": self.identity,
                "identity_hash": self.hash, "config_yaml": self.config_yaml,
                "last": dict(self.last),
            }, keep=self.cfg["keep_checkpoints"])
        except CorruptCheckpoint as err:  # read back wrong: the disk did not keep it
            raise OutputError(err.path, OSError(f"read back damaged ({err.reason})")) from err
        self.newest = (step, path)
        self.lock.heartbeat()

    def _record(self, sim: Simulation, step: int, progress: Progress | None) -> None:
        t = step * self.dt
        due = [step % self.every[k] == 0 for k in ("log_every", "frame_every",
                                                    "snapshot_every")]
        if not any(due):
            return
        sim.check_health()  # one sync per record: nothing diverged is written
        if due[0]:
            means, per = measure(sim)
            self.last = means
            self.writer.add_observables(step, t, {k: v if v.size > 1 else v.reshape(())
                                                  for k, v in per.items()})
            scalars = dict(means)
            if sim.state.n_systems > 1:
                for k in ("gamma", "M", "c_in"):
                    for b, v in enumerate(per[k]):
                        scalars[f"replicas/{k}_{b}"] = v
            if progress is not None:
                scalars["perf/steps_per_s"] = progress.current_rate(step)
            scalars["perf/neighbour_builds"] = sim.nlist.n_builds
            if sim.state.n_systems > 1:  # per-replica rebuilds: the replica lists built
                scalars["perf/replica_list_builds"] = sim.nlist.n_replica_builds
            self._tb("scalars", step, scalars)
            if progress is not None:
                progress.update(step, means)
        if due[1]:
            self.writer.add_frame(step, t, sim.state.positions.detach().cpu().numpy())
        if due[2]:
            from .plotting import render_png

            rgb = render_png(sim.state, self.params[0], title=f"t = {t:.1f}")
            self._tb("image", step, "snapshot", rgb)

    def _close_writers(self) -> None:
        if self.tb is not None:
            try:
                self.tb.close()
            except Exception as err:  # already failed: say so once, in the log
                if not self._writes_failed:
                    log.warning("closing TensorBoard's writer failed: %s", err)
            self.tb = None

    # ------------------------------------------------------------------ run
    def run(self) -> dict[str, float]:
        """Run the job. Stop signals are caught from the very start (from the start of
        the process in ``python -m torchrings.run``): one that arrives before the job
        started exits at once with nothing to save; later, each is answered once with
        a checkpoint between two steps, and further ones are ignored while it exits."""
        self._signals = stopsignals.StopSignals(self._signal)
        early = stopsignals.pending()
        if early is not None:
            self._signals.close(stopping=True)
            log.info("%s before the job started: nothing computed, nothing to save",
                     signal.Signals(early).name)
            raise SystemExit(128 + early)
        stopping = False
        t0 = time.perf_counter()
        try:
            result = self._run()
            log.info("outputs in %s (%.1f s); watch with: tensorboard --logdir %s; pictures: "
                     "python -m torchrings.plot %s, python -m torchrings.movie %s",
                     self.job_dir, time.perf_counter() - t0, self.tb_logdir or self.job_dir,
                     self.job_dir, self.job_dir)
            return result
        except SystemExit:
            stopping = True
            raise
        except (OutputError, Divergence) as err:
            stopping = True
            self._writes_failed = isinstance(err, OutputError)
            trace_log.error("the job stopped on this error:", exc_info=True)
            raise self._failure(err) from None
        finally:
            self._signals.close(stopping)
            self._close_writers()
            self._close_job_dir()

    def _failure(self, err: Exception) -> JobFailure:
        if self.newest is not None:
            step, path = self.newest
            kept = (f"the newest valid checkpoint is {path} (step {step}, "
                    f"t = {step * self.dt:g})")
            if isinstance(err, Divergence):
                kept += ", its state checked good"
        else:
            kept = "no checkpoint was written yet"
        if isinstance(err, OutputError):
            return JobFailure(f"{err}; {kept}; free space (or fix the error) and re-run the "
                              "same command to resume", EXIT_OUTPUT)
        return JobFailure(f"{err}; {kept}", EXIT_DIVERGED)

    def _run(self) -> dict[str, float]:
        cfg = self.cfg
        self._open_job_dir()
        torch.set_num_threads(self.threads())
        ckpt = self._load()
        self._write_hydra_files()
        sim = self._simulation(ckpt)
        log.info("device %s, %s, %d torch threads, %d replica(s) of %d rings, %s pair loop",
                 sim.state.device, cfg["dtype"], torch.get_num_threads(), sim.state.n_systems,
                 self.params[0].N, native.pair_loop_name(sim.state.positions))
        start = sim.state.step
        self.config_yaml = OmegaConf.to_yaml(OmegaConf.create(cfg))
        if ckpt is not None:
            self.last = dict(ckpt.get("last", {}))
            if start >= self.total_steps:
                log.info("job %s is complete at t = %.2f (t_max = %s); raise t_max to "
                         "extend it", self.job_dir, start * self.dt, cfg["t_max"])
                return self.last
            log.info("resuming %s from step %d (t = %.2f)", self.job_dir, start,
                     start * self.dt)
        else:
            for p in discard_events(self.job_dir):  # a run killed before its checkpoint
                log.info("removed %s (a run that stopped before its first checkpoint)", p)
            log.info("starting %s", self.job_dir)
        truncate_after(self.traj_dir, start)
        st = sim.state
        self.writer = SegmentWriter(self.traj_dir, st.types.cpu().numpy(),
                                    st.system.cpu().numpy(), cfg, self.config_yaml,
                                    self.params[0].R0)
        try:
            self.tb = TBLogger(self.job_dir, purge_step=start + 1 if ckpt is not None else None)
        except Exception as err:
            raise OutputError(self.job_dir, err) from err
        if ckpt is None:
            self._tb("hparams", {k: v for k, v in self.identity.items()
                                 if v is not None and not isinstance(v, list)}, list(METRICS))
            self._record(sim, 0, None)
        progress = Progress(self.total_steps, self.dt, cfg["progress_every"],
                            last=self.last)
        while sim.state.step < self.total_steps:
            if self.stop_signal is not None:
                self._on_signal(sim)
            sim.step()
            step = sim.state.step
            self._record(sim, step, progress)
            if step % self.every["checkpoint_every"] == 0 or step == self.total_steps:
                self._checkpoint(sim)
            progress.update(step)
        progress.close(sim.state.step)
        self._tb("scalars", sim.state.step, {m: self.last.get(m.split("/", 1)[1], math.nan)
                                             for m in METRICS})
        if cfg["summary"]:
            self._summary()
        return self.last

    def _summary(self) -> None:
        """The job's summary figure (``torchrings.plot``); a failure only warns."""
        from .plot import write_summary

        try:
            path = write_summary(self.job_dir)
        except Exception as err:
            log.warning("the summary figure could not be made: %s", err)
            trace_log.warning("summary figure", exc_info=True)
        else:
            log.info("summary figure: %s", path)

    def _on_signal(self, sim: Simulation) -> None:
        """Checkpoint at a clean point between steps, then hand the signal on.

        Without a foreign handler the job exits with ``128 + signum``. Under submitit
        (SLURM or its local executor) its handler is called next: on the preemption
        signal (USR2) it requeues the job with the same arguments and exits, and the
        requeued job resumes from this checkpoint; SIGTERM it ignores, so the run goes on.
        """
        signum, self.stop_signal = self.stop_signal, None
        self._checkpoint(sim)
        step = sim.state.step
        name = signal.Signals(signum).name
        handler = self._signals.previous(signum)
        if callable(handler) and handler is not signal.default_int_handler:
            log.info("%s at step %d: checkpoint written; passing the signal on", name, step)
            handler(signum, None)
            return
        log.info("%s at step %d: checkpoint written; re-run the same command to resume",
                 name, step)
        raise SystemExit(128 + signum)


def _error(msg: str, status: int = EXIT_USAGE) -> None:
    print(f"torchrings.run: error: {msg}", file=sys.stderr, flush=True)
    raise SystemExit(status)


def _thread_error(args: threading.ExceptHookArgs) -> None:
    """A writer thread's error goes to run.log; the job reports it as one line when the
    writer is next used."""
    trace_log.error("error in thread %s", getattr(args.thread, "name", "?"),
                    exc_info=(args.exc_type, args.exc_value, args.exc_traceback))


def _hydra_files(cfg: DictConfig) -> dict[str, str]:
    """The ``.hydra/`` files Hydra would write (config, hydra, overrides)."""
    hc = HydraConfig.get()
    return {"config.yaml": OmegaConf.to_yaml(cfg),
            "hydra.yaml": OmegaConf.to_yaml(OmegaConf.create({"hydra": hc})),
            "overrides.yaml": OmegaConf.to_yaml(OmegaConf.create(list(hc.overrides.task)))}


@hydra.main(version_base="1.3", config_path="pkg://torchrings.conf", config_name="config")
def main(cfg: DictConfig) -> float:
    """Run one job (Hydra calls this once per job of a multirun)."""
    logging.raiseExceptions = False  # a full disk must not print a traceback per log line
    threading.excepthook = _thread_error  # TensorBoard's writer thread: to run.log only
    hc = HydraConfig.get()
    job_dir = Path(hc.runtime.output_dir)
    try:
        job = Job(C.to_dict(cfg), job_dir, hydra_files=_hydra_files(cfg))
        job.tb_logdir = Path(cfg.out).resolve() if hc.mode == RunMode.MULTIRUN else job_dir
        result = job.run()
    except JobError as err:
        _error(str(err))
    except JobFailure as err:
        _error(str(err), err.status)
    return float(result.get("gamma", math.nan))


if __name__ == "__main__":
    main()
