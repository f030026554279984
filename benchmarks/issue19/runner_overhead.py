"""The runner's cost over the bare step, measured inside one run (issue 19).

A :class:`torchrings.run.Job` with the Fig. 4 experiment config (N = 10^4, compiled,
float32) runs from a settled state (replica 0 of the campaign's N = 10^4 checkpoint) while
``Simulation.step`` and the job's record and checkpoint are timed. The overhead is the
job loop's wall time over the same steps' ``Simulation.step`` time, minus one: both are
measured over the same interval, so the machine's drift cancels (it does not between two
separate runs). The first ``warm`` steps (compilation of the step and of the record's
energies) are left out, and so is the summary figure after the loop.

    python benchmarks/issue19/runner_overhead.py [steps] [warm] [threads] [checkpoint]
        [OVERRIDE ...]

``checkpoint``: the campaign checkpoint to start from (default: the N = 10^4 job's).
``OVERRIDE``: more Hydra overrides, for example ``skin=0.65 skin_steps=0``: the job
starts at the default skin, and with the experiment's adaptive skin (``skin_steps: 20``)
its first skin changes (one compile each) fall inside the timed steps.
"""

# ruff: noqa: E402  (threads are set before the imports)

import cProfile
import glob
import json
import os
import pstats
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

steps = int(sys.argv[1]) if len(sys.argv) > 1 else 3000
warm = int(sys.argv[2]) if len(sys.argv) > 2 else 300
threads = int(sys.argv[3]) if len(sys.argv) > 3 else 2
ckpt_path = (sys.argv[4] if len(sys.argv) > 4 else sorted(glob.glob(
    "experiments/campaign/fig4/+experiment=fig4,Pe=0.4,replicas=2/checkpoints/*.pt"))[-1])

from hydra import compose, initialize_config_module

import torchrings.run as run
from torchrings import config as C
from torchrings.simulation import Simulation
from torchrings.state import RingState

dt = 0.01
t_max = (steps + warm) * dt
with initialize_config_module(config_module="torchrings.conf", version_base="1.3"):
    cfg = compose("config", overrides=["+experiment=fig4", "Pe=0.4", "compile=true",
                                       f"threads={threads}", f"t_max={t_max:g}",
                                       "progress_every=1000000", *sys.argv[5:]])
cfg = C.to_dict(cfg)
job_dir = Path(tempfile.mkdtemp(prefix="runner_overhead_"))
job = run.Job(cfg, job_dir)
assert abs(job.dt - dt) < 1e-15

ck = torch.load(ckpt_path, weights_only=False)
settled = RingState.from_state_dict(ck["sim"]["state"]).replica(0)


def settled_start(*_args, **_kwargs) -> RingState:
    """The job's initial state: the settled one (step counter reset), not the lattice;
    the job builds its simulation from it as it would from ``init_state``."""
    return replace(settled, step=0)


run.init_state = settled_start
#: RECORD_PROFILE=1: cProfile the records and checkpoints and print their top entries
profiles = ({"record": cProfile.Profile(), "checkpoint": cProfile.Profile()}
            if os.environ.get("RECORD_PROFILE") else {})
clock = {"step": 0.0, "record": 0.0, "checkpoint": 0.0, "n_record": 0, "n_ckpt": 0}
mark = {}
orig_step, orig_record, orig_ckpt = Simulation.step, run.Job._record, run.Job._checkpoint


def timed_step(self):
    if self.state.step == warm:
        mark["t0"] = time.perf_counter()
        mark["builds0"] = self.nlist.n_builds
    t0 = time.perf_counter()
    orig_step(self)
    if self.state.step > warm:
        clock["step"] += time.perf_counter() - t0


def timed(name, orig):
    def f(self, sim, *a):
        step = sim.state.step
        due = name == "checkpoint" or step % self.every["log_every"] == 0
        prof = profiles.get(name) if due and step > warm else None
        t0 = time.perf_counter()
        if prof is not None:
            prof.enable()
        orig(self, sim, *a)
        if prof is not None:
            prof.disable()
        if step > warm:
            clock[name] += time.perf_counter() - t0
            clock["n_" + ("ckpt" if name == "checkpoint" else name)] += due
        if step == self.total_steps and name == "checkpoint":
            mark["t1"] = time.perf_counter()  # the loop's end (then the summary figure)
    return f


Simulation.step = timed_step
run.Job._record = timed("record", orig_record)
run.Job._checkpoint = timed("checkpoint", orig_ckpt)
job.run()
wall = mark["t1"] - mark["t0"]
other = wall - clock["step"] - clock["record"] - clock["checkpoint"]
out = {"steps": steps, "warm": warm, "threads": threads, "wall_s": wall,
       "step_s": clock["step"], "record_s": clock["record"], "records": clock["n_record"],
       "checkpoint_s": clock["checkpoint"], "checkpoints": clock["n_ckpt"],
       "other_s": other, "overhead": wall / clock["step"] - 1.0,
       "steps_per_s_runner": steps / wall, "steps_per_s_bare": steps / clock["step"]}
print(json.dumps(out, indent=1))
print(f"runner {steps / wall:.1f} steps/s, bare step {steps / clock['step']:.1f} steps/s: "
      f"overhead {100 * out['overhead']:.1f}% (record {100 * clock['record'] / clock['step']:.1f}"
      f"%, checkpoint {100 * clock['checkpoint'] / clock['step']:.1f}%, rest "
      f"{100 * other / clock['step']:.1f}%)")
for name, prof in profiles.items():
    print(f"---- {name}")
    pstats.Stats(prof).sort_stats("cumulative").print_stats(25)
