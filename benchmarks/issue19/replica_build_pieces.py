"""Where a 16 x 500 rebuild's extra time goes against an 8000-ring one (fourteenth
session, issue 19): both systems as the bench makes them (``bench.equilibrate``, then
compiled float32 at the default skin), in one process; whole rebuilds timed in
alternating blocks, with the time in each piece (C cell runs, count, fill; capacity,
overflow columns, the list's bookkeeping), and the grid's and candidates' sizes.

    python benchmarks/issue19/replica_build_pieces.py [THREADS] [ROUNDS]
"""

# ruff: noqa: E402  (threads are set before the imports)

import sys
import time

import torch

torch.set_num_threads(int(sys.argv[1]) if len(sys.argv) > 1 else 2)
rounds = int(sys.argv[2]) if len(sys.argv) > 2 else 6

from pair_systems import pair_systems

import torchrings.simulation as simulation
from torchrings import native
from torchrings import neighbors as nb
from torchrings import step_table as st

spent: dict[str, dict[str, float]] = {}
current = [""]


def timed(module, name):
    inner = getattr(module, name)

    def wrapper(*args, **kw):
        t0 = time.perf_counter()
        out = inner(*args, **kw)
        d = spent.setdefault(current[0], {})
        d[name] = d.get(name, 0.0) + time.perf_counter() - t0
        return out

    setattr(module, name, wrapper)


sims = pair_systems()

for name in ("compiled_step_pairs", "choose_capacity"):
    timed(simulation, name)
timed(st, "overflow_columns")
timed(st, "choose_capacity")
for name in ("cell_runs", "table_count", "table_fill"):
    timed(native, name)
timed(nb.VerletList, "mark_built")

reps = 5
times: dict[str, list[float]] = {k: [] for k in sims}
for r in range(rounds):
    for k in (list(sims) if r % 2 == 0 else list(sims)[::-1]):
        current[0] = k
        for _ in range(reps):
            t0 = time.perf_counter()
            sims[k].rebuild_neighbors()
            times[k].append(time.perf_counter() - t0)
for k, sim in sims.items():
    x = sim.state.positions.detach()
    P = x.shape[0] * x.shape[1]
    cid, ncx, ncy = nb.cell_ids(x.reshape(P, 2), sim.nlist.radius, sim.state.n_systems)
    v = sorted(times[k])
    n = len(v)
    runs = native.cell_runs(x.reshape(P, 2), sim.nlist.radius, sim.state.n_systems)
    cand = int(runs[4].to(torch.int64).sum())
    print(f"{k:9s}: rebuild median {v[n // 2] * 1e3:.2f} ms, best {v[0] * 1e3:.2f} ms "
          f"({n} builds); {ncx} x {ncy} = {ncx * ncy} cells; {cand / P:.1f} candidates "
          f"per particle; capacity {sim.step_pairs.capacity}")
    print("           mean ms per rebuild: " + ", ".join(
        f"{name} {t / n * 1e3:.2f}" for name, t in spent[k].items()))
