"""What a partial rebuild of k of the bench's 16 x 500 replicas costs against a whole
one (sixteenth session, issue 19): the bench's batch (``torchrings.bench.equilibrate``,
then compiled float32 at the default skin, 80 steps), then REPS rounds of one rebuild of
each size (random replicas), 3 steps between rounds; medians and minima per size.

    python benchmarks/issue19/partial_sizes.py [THREADS] [REPS]

Runs against whatever ``torchrings`` imports (a frozen copy on ``PYTHONPATH`` for A/B).
"""

# ruff: noqa: E402  (threads are set before the imports)

import random
import sys
import tempfile
import time
from pathlib import Path

import torch

torch.set_num_threads(int(sys.argv[1]) if len(sys.argv) > 1 else 2)
reps = int(sys.argv[2]) if len(sys.argv) > 2 else 21

from torchrings import bench
from torchrings.params import ModelParams
from torchrings.simulation import DEFAULT_SKIN, Simulation
from torchrings.state import RingState

with tempfile.TemporaryDirectory() as tmp:
    path = Path(tmp) / "eq.pt"
    bench.equilibrate(500, 16, 1000, 0, None, path)
    state = RingState.from_state_dict(torch.load(path, weights_only=True))
sim = Simulation(ModelParams(N=500, **bench.BENCH_MODEL), state, seed=1, skin=DEFAULT_SKIN,
                 compile=True)
sim.run(80)
sizes = [16, 15, 14, 12, 10, 8, 6, 4, 2, 1]
spent = {k: [] for k in sizes}
rng = random.Random(0)
for _ in range(reps):
    for k in sizes:
        replicas = None if k == 16 else sorted(rng.sample(range(16), k))
        t0 = time.perf_counter()
        sim.rebuild_neighbors(replicas=replicas)
        spent[k].append(time.perf_counter() - t0)
    sim.run(3)
for k in sizes:
    v = sorted(spent[k])
    print(f"{'whole' if k == 16 else k:>5}: median {v[len(v) // 2] * 1e3:.2f} ms, "
          f"min {v[0] * 1e3:.2f} ms")
