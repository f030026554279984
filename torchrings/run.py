"""``python -m torchrings.run``: the Hydra app that runs, logs and resumes jobs.

A job: config -> :class:`ModelParams` -> initial state or checkpoint ->
:class:`Simulation` -> observables every ``log_every`` -> writers (H5MD segments,
TensorBoard, checkpoints). The job directory is ``<out>/<overrides>``, so re-running
the same command resumes the same jobs; see README, "Resuming".
"""

from __future__ import annotations

import logging
import math
import signal
import sys
import time
from pathlib import Path
from typing import Any

import hydra
import numpy as np
import torch
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from . import config as C
from .forces import energy_terms
from .io.checkpoint import latest_checkpoint, save_checkpoint
from .io.h5md import SegmentWriter, truncate_after
from .io.reader import TRAJECTORY_DIR
from .io.tensorboard import TBLogger
from .progress import Progress
from .simulation import Simulation
from .state import RingState, init_state

log = logging.getLogger("torchrings")

CHECKPOINT_DIR = "checkpoints"
#: Scalars shown as metrics in TensorBoard's HParams dashboard.
METRICS = ("final/gamma", "final/M", "final/M_weight", "final/c_in")
#: Below this many particles ``threads=0`` runs one torch thread.
SMALL_SYSTEM = 10_000
#: torch's own thread count, read before any job of a multirun changes it.
TORCH_THREADS = torch.get_num_threads()
#: Signals that checkpoint and stop a job (USR2: SLURM/submitit preemption and timeout).
STOP_SIGNALS = tuple(getattr(signal, n) for n in ("SIGTERM", "SIGINT", "SIGUSR2")
                     if hasattr(signal, n))


class JobError(Exception):
    """A user error: printed as one line, the job exits with status 2."""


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
    energies = energy_terms(sim.state, sim.params_list, pairs=sim.pairs)
    means = {k: float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
             for k, v in per.items()}
    for k, v in energies.items():
        means[f"energy/{k}"] = float(v) / B
    return means, per


# ---------------------------------------------------------------------- the job
class Job:
    """One job of the runner, in ``job_dir``."""

    def __init__(self, cfg: dict[str, Any], job_dir: Path) -> None:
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
                      compile=cfg["compile"])
        if ckpt is None:
            state = init_state(self.params[0], mode=cfg["init"], seed=seeds,
                               device=device, dtype=dtype, replicas=cfg["replicas"])
            return Simulation(self.params, state, **kwargs)
        state = RingState.from_state_dict(ckpt["sim"]["state"]).to(device, dtype)
        sim = Simulation(self.params, state, **kwargs)
        sim.load_state_dict(ckpt["sim"])
        return sim

    def _load(self) -> dict[str, Any] | None:
        ckpt = latest_checkpoint(self.ckpt_dir)
        mode = self.cfg["resume"]
        if ckpt is None:
            if mode == "must":
                raise JobError(f"resume = must but {self.ckpt_dir} holds no checkpoint")
            return None
        if mode == "never":
            raise JobError(
                f"resume = never but {self.job_dir} already holds a run (step "
                f"{ckpt['step']}); delete it or use resume=auto to continue it")
        if ckpt.get("identity_hash") != self.hash:
            diff = C.identity_diff(ckpt.get("identity", {}), self.identity)
            raise JobError(
                f"checkpoint in {self.ckpt_dir} is from a different config; differing "
                f"keys: {'; '.join(diff)}")
        return ckpt

    # ------------------------------------------------------------------ writers
    def _signal(self, signum: int, _frame: Any) -> None:
        self.stop_signal = signum

    def _checkpoint(self, sim: Simulation) -> None:
        self.writer.flush()  # segments first: a crash in between leaves no gap
        self.tb.flush()
        save_checkpoint(self.ckpt_dir, sim.state.step, {
            "sim": sim.state_dict(), "identity": self.identity,
            "identity_hash": self.hash, "config_yaml": self.config_yaml,
            "last": dict(self.last),
        }, keep=self.cfg["keep_checkpoints"])

    def _record(self, sim: Simulation, step: int, progress: Progress | None) -> None:
        t = step * self.dt
        if step % self.every["log_every"] == 0:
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
                scalars["perf/steps_per_s"] = progress.rate(step)
            scalars["perf/neighbour_builds"] = sim.nlist.n_builds
            self.tb.scalars(step, scalars)
            if progress is not None:
                progress.update(step, means)
        if step % self.every["frame_every"] == 0:
            self.writer.add_frame(step, t, sim.state.positions.detach().cpu().numpy())
        if step % self.every["snapshot_every"] == 0:
            from .plotting import render_png

            rgb = render_png(sim.state, self.params[0], title=f"t = {t:.1f}")
            self.tb.image(step, "snapshot", rgb)

    # ------------------------------------------------------------------ run
    def run(self) -> dict[str, float]:
        """Run the job. The stop signals are caught from the very start, so a signal that
        arrives while the job sets up is acted on (checkpoint, exit) before the first step."""
        old = {s: signal.signal(s, self._signal) for s in STOP_SIGNALS}
        self.tb: TBLogger | None = None
        try:
            return self._run(old)
        finally:
            for s, h in old.items():
                signal.signal(s, h)
            if self.tb is not None:
                self.tb.close()

    def _run(self, old: dict[int, Any]) -> dict[str, float]:
        cfg = self.cfg
        torch.set_num_threads(self.threads())
        ckpt = self._load()
        sim = self._simulation(ckpt)
        log.info("device %s, %s, %d torch threads, %d replica(s) of %d rings",
                 sim.state.device, cfg["dtype"], torch.get_num_threads(), sim.state.n_systems,
                 self.params[0].N)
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
            log.info("starting %s", self.job_dir)
        traj_dir = self.job_dir / TRAJECTORY_DIR
        truncate_after(traj_dir, start)
        st = sim.state
        self.writer = SegmentWriter(traj_dir, st.types.cpu().numpy(), st.system.cpu().numpy(),
                                    cfg, self.config_yaml, self.params[0].R0)
        self.tb = TBLogger(self.job_dir, purge_step=start + 1 if ckpt is not None else None)
        if ckpt is None:
            self.tb.hparams({k: v for k, v in self.identity.items()
                             if v is not None and not isinstance(v, list)}, list(METRICS))
            self._record(sim, 0, None)
        progress = Progress(self.total_steps, self.dt, cfg["progress_every"],
                            last=self.last)
        while sim.state.step < self.total_steps:
            if self.stop_signal is not None:
                self._on_signal(sim, old)
            sim.step()
            step = sim.state.step
            self._record(sim, step, progress)
            if step % self.every["checkpoint_every"] == 0 or step == self.total_steps:
                self._checkpoint(sim)
            progress.update(step)
        progress.close(sim.state.step)
        self.tb.scalars(sim.state.step, {m: self.last.get(m.split("/", 1)[1], math.nan)
                                         for m in METRICS})
        return self.last

    def _on_signal(self, sim: Simulation, old: dict[int, Any]) -> None:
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
        handler = old.get(signum)
        if callable(handler) and handler is not signal.default_int_handler:
            log.info("%s at step %d: checkpoint written; passing the signal on", name, step)
            self.tb.flush()
            handler(signum, None)
            return
        log.info("%s at step %d: checkpoint written; re-run the same command to resume",
                 name, step)
        raise SystemExit(128 + signum)


def _error(msg: str) -> None:
    print(f"torchrings.run: error: {msg}", file=sys.stderr, flush=True)
    raise SystemExit(2)


@hydra.main(version_base="1.3", config_path="pkg://torchrings.conf", config_name="config")
def main(cfg: DictConfig) -> float:
    """Run one job (Hydra calls this once per job of a multirun)."""
    job_dir = Path(HydraConfig.get().runtime.output_dir)
    t0 = time.perf_counter()
    try:
        result = Job(C.to_dict(cfg), job_dir).run()
    except JobError as err:
        _error(str(err))
    out = Path(cfg.out).resolve()
    log.info("outputs in %s (%.1f s); watch with: tensorboard --logdir %s", job_dir,
             time.perf_counter() - t0, out)
    return float(result.get("gamma", math.nan))


if __name__ == "__main__":
    main()
