"""Whether a change moved the trajectories (sixteenth session, issue 19): run under two
frozen copies of the package, then compare.

    PYTHONPATH=/tmp/s16_before python benchmarks/issue19/trajectory_ab.py OUT_BEFORE.pt
    PYTHONPATH=/tmp/s16_after python benchmarks/issue19/trajectory_ab.py OUT_AFTER.pt
    python benchmarks/issue19/trajectory_ab.py OUT_BEFORE.pt OUT_AFTER.pt

One system of 200 rings (Pe 0.4) and a batch of 3 x 60 (Pe 0.8, 0.1, 0.8), compiled,
400 steps from seed 2 (state) and 5 (noise); prints the builds and, comparing, whether
positions and headings are equal bit for bit and their largest difference.
"""

import sys

import torch

if len(sys.argv) == 3:
    a, b = (torch.load(p, weights_only=True) for p in sys.argv[1:])
    for k in a:
        print(f"{k}: positions equal {torch.equal(a[k][0], b[k][0])}, headings equal "
              f"{torch.equal(a[k][1], b[k][1])}, largest difference "
              f"{float((a[k][0] - b[k][0]).abs().max()):.3g}; builds and replica builds "
              f"{a[k][2].tolist()} / {b[k][2].tolist()}")
    sys.exit()

import torchrings as tr

torch.set_num_threads(2)
res = {}
for name, pes in (("single", (0.4,)), ("batch", (0.8, 0.1, 0.8))):
    plist = [tr.ModelParams(N=200 if len(pes) == 1 else 60, Pe=pe) for pe in pes]
    st = tr.init_state(plist[0], seed=2, replicas=len(pes))
    sim = tr.Simulation(plist if len(pes) > 1 else plist[0], st, seed=5, compile=True)
    sim.run(400)
    res[name] = (sim.state.positions.clone(), sim.state.theta.clone(),
                 torch.tensor([sim.nlist.n_builds, sim.nlist.n_replica_builds]))
torch.save(res, sys.argv[1])
print(tr.__file__, {k: v[2].tolist() for k, v in res.items()})
