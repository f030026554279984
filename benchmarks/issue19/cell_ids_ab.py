"""The cells in C against the cells in torch (fourteenth session, issue 19): whole
rebuilds of each system, in one process, alternating blocks with
``native.cell_ids`` (this code) and with it replaced by ``neighbors.cell_ids`` (the
torch passes the C cell runs used before), medians over all blocks. Systems from
``init_state`` (mixed) and 30 compiled float32 steps at the default skin.

    python benchmarks/issue19/cell_ids_ab.py [THREADS] [ROUNDS] [SYSTEMS]

``SYSTEMS``: comma-separated ``BxN`` (default ``16x500,1x8000,1x10000,1x100000``).
"""

# ruff: noqa: E402  (threads are set before the imports)

import sys
import time

import torch

torch.set_num_threads(int(sys.argv[1]) if len(sys.argv) > 1 else 2)
rounds = int(sys.argv[2]) if len(sys.argv) > 2 else 6
systems = sys.argv[3] if len(sys.argv) > 3 else "16x500,1x8000,1x10000,1x100000"

from torchrings import bench, native
from torchrings import neighbors as nb
from torchrings.params import ModelParams
from torchrings.simulation import DEFAULT_SKIN, Simulation
from torchrings.state import init_state

in_c = native.cell_ids
forms = {"torch cells": nb.cell_ids, "C cells": in_c}
sims = {}
for spec in systems.split(","):
    B, N = (int(v) for v in spec.split("x"))
    params = ModelParams(N=N, **bench.BENCH_MODEL)
    s = init_state(params, mode="mixed", seed=0, dtype=torch.float32, replicas=B)
    sims[spec] = Simulation(params, s, seed=0, skin=DEFAULT_SKIN, compile=True)
    sims[spec].run(30)

reps = 3
times = {(k, f): [] for k in sims for f in forms}
tables = {}
for r in range(rounds):
    for f in (list(forms) if r % 2 == 0 else list(forms)[::-1]):
        native.cell_ids = forms[f]
        for k, sim in sims.items():
            for _ in range(reps):
                t0 = time.perf_counter()
                sim.rebuild_neighbors()
                times[k, f].append(time.perf_counter() - t0)
            tables.setdefault(k, {})[f] = sim.step_pairs.main.clone()
native.cell_ids = in_c
print(f"{torch.get_num_threads()} thread(s), {rounds} rounds of {reps} rebuilds, medians")
for k in sims:
    same = torch.equal(tables[k]["torch cells"], tables[k]["C cells"])
    row = [f"{f} {sorted(times[k, f])[len(times[k, f]) // 2] * 1e3:.2f} ms" for f in forms]
    print(f"{k:>9s} ({sims[k].state.n_particles} particles): " + ", ".join(row)
          + f"; tables equal: {same}")
