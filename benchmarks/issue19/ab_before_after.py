"""A/B in one process: before (7d6140b, imported as ``torchrings_before``) against after
(this tree): the rebuild (``Simulation.rebuild_neighbors``) and the runner's record
(``run.measure``), called alternately, so that the machine's drifts hit both alike.

    git worktree add /tmp/before 7d6140b
    mkdir -p /tmp/abpkg && cp -r /tmp/before/torchrings /tmp/abpkg/torchrings_before
    python benchmarks/issue19/profile_rebuild.py 10000 2   # makes the equilibrated state
    python benchmarks/issue19/ab_before_after.py 10000 2 16  # N, threads, calls each
"""

# ruff: noqa: E402  (threads are set and sys.path prepared before the imports)

import sys
import tempfile
import time

import torch

sys.path.insert(0, "/tmp/abpkg")
torch.set_num_threads(int(sys.argv[2]))
N = int(sys.argv[1])
reps = int(sys.argv[3])
import torchrings_before as B

import torchrings as A

res = {}
for name, pkg in (("before", B), ("after", A)):
    from importlib import import_module

    sim_mod = import_module(pkg.__name__ + ".simulation")
    st_mod = import_module(pkg.__name__ + ".state")
    run_mod = import_module(pkg.__name__ + ".run")
    params = import_module(pkg.__name__ + ".params").ModelParams(N=N, Pe=0.4, Lambda=10.0)
    state = st_mod.RingState.from_state_dict(
        torch.load(f"{tempfile.gettempdir()}/torchrings_eq_{N}.pt", weights_only=True)
    )
    sim = sim_mod.Simulation(params, state, seed=1, compile=True)
    sim.run(2)
    res[name] = (sim, run_mod.measure)


def once(f):
    t0 = time.perf_counter()
    f()
    return time.perf_counter() - t0


for what in ("rebuild", "measure"):
    ts = {"before": [], "after": []}
    for r in range(reps):
        for name in ("before", "after") if r % 2 == 0 else ("after", "before"):
            sim, measure = res[name]
            f = sim.rebuild_neighbors if what == "rebuild" else (lambda m=measure, s=sim: m(s))
            ts[name].append(once(f))
    for name in ("before", "after"):
        v = sorted(ts[name])
        print(
            f"{what:8s} {name:6s} min {v[0] * 1e3:7.1f} ms  "
            f"median {v[len(v) // 2] * 1e3:7.1f} ms  ({reps} alternating calls)"
        )
a, b = res["after"][0], res["before"][0]
print(
    "same table:",
    all(torch.equal(x, y)
        for x, y in zip(a.step_pairs.tensors(), b.step_pairs.tensors(), strict=True)),
)
ma, mb = res["after"][1](a)[0], res["before"][1](b)[0]
print("record max rel diff:", max(abs(ma[k] - mb[k]) / max(abs(mb[k]), 1e-30) for k in mb))
