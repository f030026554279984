"""The cost of a per-replica rebuild against a whole one (issue 19, thirteenth session):
on every replica of a campaign checkpoint, the medians of REPS rebuilds of the whole
batch and of replica 1 alone (its rows spliced into the table), with the time spent in
each piece of the partial one (eager steps' build, the C loops).

    python benchmarks/issue19/partial_build_cost.py CHECKPOINT [THREADS] [REPS]
"""

# ruff: noqa: E402  (threads are set before the imports that read them)

import sys
import time

import torch
import yaml

torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else 2)
reps = int(sys.argv[3]) if len(sys.argv) > 3 else 9

import torchrings.simulation as simulation
from torchrings import native
from torchrings import step_table as st
from torchrings.config import model_params
from torchrings.state import RingState

ckpt = torch.load(sys.argv[1], weights_only=False)
cfg = yaml.safe_load(ckpt["config_yaml"])
state = RingState.from_state_dict(ckpt["sim"]["state"])
sim = simulation.Simulation(model_params(cfg), state, seed=3,
                            skin=float(ckpt["sim"]["neighbours"]["skin"]))
sim.run(20)
spent: dict[str, float] = {}


def timed(module, name):
    inner = getattr(module, name)

    def wrapper(*args, **kw):
        t0 = time.perf_counter()
        out = inner(*args, **kw)
        spent[name] = spent.get(name, 0.0) + time.perf_counter() - t0
        return out

    setattr(module, name, wrapper)


for name in ("compiled_step_pairs", "splice_replicas", "merge_counts", "choose_capacity"):
    timed(simulation, name)
timed(st, "overflow_columns")
for name in ("cell_runs", "table_count", "table_fill"):
    timed(native, name)


def median_ms(fn):
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return sorted(times)[reps // 2] * 1e3


whole = median_ms(lambda: sim.rebuild_neighbors())
spent.clear()
part = median_ms(lambda: sim.rebuild_neighbors(replicas=[1]))
print(f"{sys.argv[1]}: {state.n_systems} replicas, {state.n_particles} particles, "
      f"{torch.get_num_threads()} thread(s), medians of {reps}")
print(f"  whole batch {whole:.2f} ms, replica 1 alone (spliced) {part:.2f} ms")
print("  in the partial one (mean ms per rebuild; overflow_columns counts the part's and "
      "the splice's): " + ", ".join(f"{k} {v / reps * 1e3:.2f}" for k, v in spent.items()))
