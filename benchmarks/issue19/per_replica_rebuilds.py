"""Would per-replica rebuilds, or a pair-exact rebuild criterion, pay? (issue 19)

Runs a settled campaign checkpoint (compiled, as the campaign does) and, at every step,
emulates two other rebuild policies beside the real one (one list for the whole batch,
rebuilt when a particle has moved skin/2):

- **per replica**: each replica keeps its own list positions and rebuilds when one of
  *its* particles has moved skin/2;
- **top-2 rings**: one list, rebuilt when the two largest ring displacements (ring = the
  largest displacement of its particles; two different rings) sum to more than the skin,
  or when twice the largest deformation of a ring (a particle's displacement relative
  to its ring's first particle) exceeds it. That bound is exact for every pair (the
  pair distance changes by at most |d_i| + |d_j|, or |d_i - d_j| in one ring), and looser
  than 2 x the largest displacement only when the fastest ring moves alone.

It then times the compiled build of the whole batch against one replica's build
(alternating, medians of 12), since per-replica rebuilds replace one batched build by
several small ones. The predicted rebuild cost of per-replica rebuilds, relative to now,
is (replica builds / B) / (batch builds) x (B x one replica's build) / (batch build).

    python benchmarks/issue19/per_replica_rebuilds.py CHECKPOINT [STEPS] [THREADS]
"""

import sys
import time

import torch
import yaml

from torchrings import config as C
from torchrings.forces import same_ring_range
from torchrings.simulation import Simulation
from torchrings.state import RingState
from torchrings.step_table import compiled_step_pairs

path = sys.argv[1]
steps = int(sys.argv[2]) if len(sys.argv) > 2 else 600
torch.set_num_threads(int(sys.argv[3]) if len(sys.argv) > 3 else 1)

ckpt = torch.load(path, weights_only=False)
cfg = yaml.safe_load(ckpt["config_yaml"])
state = RingState.from_state_dict(ckpt["sim"]["state"])
sim = Simulation(C.model_params(cfg), state, seed=C.replica_seeds(cfg), skin=cfg["skin"],
                 compile=True)
sim.load_state_dict(ckpt["sim"])
B, N, n = state.n_systems, state.rings_per_system, state.n_per_ring
skin = sim.nlist.skin

# ---- rebuild counts of the three policies over the same trajectory
ref_rep = sim.state.positions.clone()
ref_top2 = ref_rep.clone()
per_replica = [0] * B
top2 = {"pair bound": 0, "deformation bound": 0}
second_over_first = []
built0 = sim.nlist.n_builds
for _ in range(steps):
    sim.step()
    x = sim.state.positions
    d_rep = ((x - ref_rep) ** 2).sum(-1).view(B, N * n).amax(1).sqrt()
    for b in (d_rep > 0.5 * skin).nonzero().flatten().tolist():
        per_replica[b] += 1
        ref_rep[b * N:(b + 1) * N] = x[b * N:(b + 1) * N]
    dv = x - ref_top2
    two = torch.topk((dv * dv).sum(-1).amax(1).sqrt(), 2).values
    deform = ((dv - dv[:, :1]) ** 2).sum(-1).amax().sqrt()
    if two.sum() > skin or 2 * deform > skin:
        top2["pair bound" if two.sum() > skin else "deformation bound"] += 1
        second_over_first.append(float(two[1] / two[0]))
        ref_top2 = x.clone()
batch_builds = sim.nlist.n_builds - built0

# ---- build cost: the whole batch against one replica
nl, s = sim.nlist, sim.state
same = same_ring_range(sim.params) + nl.skin
one = s.replica(0)


def batch():
    return compiled_step_pairs(s.positions, s.system, B, s.types, nl.radius, same, None)


def replica():
    return compiled_step_pairs(one.positions, one.system, 1, one.types, nl.radius, same,
                               None)


for f in (batch, replica, batch, replica):  # compile both shapes
    f()
times = {batch: [], replica: []}
for r in range(12):
    for f in ((batch, replica) if r % 2 == 0 else (replica, batch)):
        t0 = time.perf_counter()
        f()
        times[f].append(time.perf_counter() - t0)
t_batch, t_one = (sorted(times[f])[6] for f in (batch, replica))

rate_ratio = sum(per_replica) / B / max(batch_builds, 1)
cost_ratio = B * t_one / t_batch
print(f"{path}\n  B = {B} replicas of N = {N} rings, {steps} steps from step {ckpt['step']}")
print(f"  batch list (now): {batch_builds} builds ({batch_builds / steps:.4f} per step)")
print(f"  per replica: {per_replica} builds (mean {sum(per_replica) / B:.1f}; "
      f"{rate_ratio:.3f} of the batch's)")
print(f"  top-2 rings: {sum(top2.values())} builds {top2}; second / first ring "
      f"displacement when it fired: {sum(second_over_first) / max(len(second_over_first), 1):.3f}")
print(f"  build: batch {t_batch * 1e3:.1f} ms, one replica {t_one * 1e3:.1f} ms (median of 12); "
      f"B x one / batch = {cost_ratio:.2f}")
print(f"  predicted rebuild cost with per-replica rebuilds: {rate_ratio * cost_ratio:.2f} x now")
