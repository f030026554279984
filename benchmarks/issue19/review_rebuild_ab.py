"""Whole rebuilds of a commit's package against this tree, in one process, alternating
(fourteenth session, the review of the C cells): N = 10^4 and 10^5 rings from ``mixed``
after 30 compiled float32 steps, 2 threads, medians of 8 rounds of 3 rebuilds.

    mkdir -p /tmp/abpkg && cp -r BEFORE/torchrings /tmp/abpkg/torchrings_before
    python benchmarks/issue19/review_rebuild_ab.py
"""

# ruff: noqa: E402  (threads are set and sys.path prepared before the imports)

import sys
import time
from importlib import import_module

import torch

sys.path.insert(0, "/tmp/abpkg")
torch.set_num_threads(2)

sims = {}
for name, pkg in (("before", "torchrings_before"), ("after", "torchrings")):
    bench = import_module(pkg + ".bench")
    simulation = import_module(pkg + ".simulation")
    for N in (10000, 100000):
        params = import_module(pkg + ".params").ModelParams(N=N, **bench.BENCH_MODEL)
        s = import_module(pkg + ".state").init_state(params, mode="mixed", seed=0,
                                                     dtype=torch.float32)
        sim = simulation.Simulation(params, s, seed=0, skin=simulation.DEFAULT_SKIN,
                                    compile=True)
        sim.run(30)
        sims[name, N] = sim
times = {k: [] for k in sims}
for r in range(8):
    for name in (("before", "after") if r % 2 == 0 else ("after", "before")):
        for N in (10000, 100000):
            for _ in range(3):
                t0 = time.perf_counter()
                sims[name, N].rebuild_neighbors()
                times[name, N].append(time.perf_counter() - t0)
for N in (10000, 100000):
    same = torch.equal(sims["before", N].step_pairs.main, sims["after", N].step_pairs.main)
    med = {n: sorted(times[n, N])[len(times[n, N]) // 2] * 1e3 for n in ("before", "after")}
    print(f"N = {N}: rebuild median before {med['before']:.2f} ms, after "
          f"{med['after']:.2f} ms; tables equal {same}")
