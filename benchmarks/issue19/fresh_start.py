"""A fresh compiled start from the lattice (the Fig. 4 model: Lambda = 10, 30:70, Pe 0.8,
adaptive skin), as a new run begins: the wall time of the first STEPS steps, the number of
graphs compiled, and every rebuild that took more than a second or changed the table's
capacity (where the compiles land).

With ``both`` (or ``before``), a commit's package (imported as ``torchrings_before``, see
``ab_commits.py``) runs the same start first, and the two trajectories are compared.

    python benchmarks/issue19/fresh_start.py N STEPS [REPLICAS] [after|before|both] [THREADS]
"""

# ruff: noqa: E402  (threads are set and sys.path prepared before the imports)

import sys
import time
from importlib import import_module

import torch

sys.path.insert(0, "/tmp/abpkg")
N, steps = int(sys.argv[1]), int(sys.argv[2])
replicas = int(sys.argv[3]) if len(sys.argv) > 3 else 1
which = sys.argv[4] if len(sys.argv) > 4 else "after"
torch.set_num_threads(int(sys.argv[5]) if len(sys.argv) > 5 else 1)
from torch._dynamo.utils import counters

packages = (("before", "torchrings_before"),) if which in ("both", "before") else ()
packages += (("after", "torchrings"),) if which != "before" else ()
sims = {}
for name, pkg in packages:
    params = import_module(pkg + ".params").ModelParams(N=N, f=0.3, Pe=0.8, Lambda=10.0)
    state = import_module(pkg + ".state").init_state(params, mode="mixed", seed=4,
                                                     dtype=torch.float32, replicas=replicas)
    sim = import_module(pkg + ".simulation").Simulation(params, state, seed=4, compile=True,
                                                        skin_steps=20)
    inner, t0 = sim.rebuild_neighbors, time.perf_counter()
    last = {"t": t0, "cap": None}

    def logged(at=None, replicas=None, sim=sim, inner=inner, t0=t0, last=last, name=name):
        a = time.perf_counter()
        inner(at, replicas)
        b = time.perf_counter()
        cap = sim.step_pairs.capacity
        if b - a > 1.0 or a - last["t"] > 1.0 or cap != last["cap"]:
            print(f"  {name} step {sim.state.step:6d} at {b - t0:6.1f} s: build {b - a:5.2f} s, "
                  f"steps since the last build {a - last['t']:5.2f} s, capacity {cap}, "
                  f"skin {sim.nlist.skin}", flush=True)
        last["t"], last["cap"] = b, cap

    sim.rebuild_neighbors = logged
    graphs = counters["stats"]["unique_graphs"]
    sim.run(steps)
    wall = time.perf_counter() - t0
    print(f"{name}: {steps} steps of {replicas} x {N} rings from the lattice in {wall:.1f} s "
          f"({sim.nlist.n_builds} builds, {counters['stats']['unique_graphs'] - graphs} graphs "
          f"compiled, final capacity {sim.step_pairs.capacity}, "
          f"{torch.get_num_threads()} thread(s))", flush=True)
    sims[name] = sim
if len(sims) == 2:
    a, b = sims["before"].state, sims["after"].state
    print(f"max |x_before - x_after| = {float((a.positions - b.positions).abs().max()):.3g}, "
          f"theta equal: {bool(torch.equal(a.theta, b.theta))}")
