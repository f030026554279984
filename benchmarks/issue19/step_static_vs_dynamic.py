"""The compiled step alone on one step table, with its overflow levels' shapes static
(unmarked clones of the tensors) or dynamic (as the simulation marks them), alternating
in one process; prints the median and min ms per step of each and checks that both give
the same positions.

    python benchmarks/issue19/step_static_vs_dynamic.py CHECKPOINT THREADS ROUNDS CALLS [one]

``one`` runs replica 0 of the checkpoint, else every replica (a batched system).
"""

# ruff: noqa: E402  (threads are set before the imports)

import statistics
import sys
import time

import torch
import yaml

torch.set_num_threads(int(sys.argv[2]))
from torchrings.config import model_params
from torchrings.simulation import Simulation
from torchrings.state import RingState

ckpt = torch.load(sys.argv[1], weights_only=False)
cfg = yaml.safe_load(ckpt["config_yaml"])
params, state = model_params(cfg), RingState.from_state_dict(ckpt["sim"]["state"])
if len(sys.argv) > 5 and sys.argv[5] == "one":
    params, state = params[0], state.replica(0)
sim = Simulation(params, state, seed=3, skin=0.65, compile=True)
sim.run(2)
s, nl = sim.state, sim.nlist
tables = {"dynamic": sim.step_pairs.tensors()}
tables["static"] = tuple(t.clone() for t in tables["dynamic"])  # clones carry no marks


def args(sp):
    return (s.positions, s.theta, sim._noise(), nl.reference, sp, sim._lam_rows, sim._v0,
            sim._noise_r, sim._k)


for sp in tables.values():  # compile both
    for _ in range(3):
        sim._step_fn(*args(sp))
rounds, calls = int(sys.argv[3]), int(sys.argv[4])
ms = {name: [] for name in tables}
for r in range(rounds):
    for name in (("static", "dynamic") if r % 2 == 0 else ("dynamic", "static")):
        a = args(tables[name])
        t0 = time.perf_counter()
        for _ in range(calls):
            sim._step_fn(*a)
        ms[name].append((time.perf_counter() - t0) / calls * 1e3)
same = args(tables["static"])
equal = torch.equal(sim._step_fn(*same)[0], sim._step_fn(same[0], *same[1:4], tables["dynamic"],
                                                          *same[5:])[0])
for name, v in ms.items():
    print(f"{name:8s}: median {statistics.median(v):.3f} ms, min {min(v):.3f} ms per step "
          f"({rounds} x {calls} calls, {torch.get_num_threads()} thread(s))")
print(f"capacity {sim.step_pairs.capacity}, {s.n_particles} particles, same positions: {equal}")
