"""A/B in one process: a commit's package (imported as ``torchrings_before``) against
this tree, on replica 0 of a campaign checkpoint, compiled, alternating blocks of steps
(so that a shared machine's drift hits both alike). Prints particle-steps/s, steps per
rebuild and the step table's capacity of each.

    git worktree add /tmp/before COMMIT
    mkdir -p /tmp/abpkg && cp -r /tmp/before/torchrings /tmp/abpkg/torchrings_before
    python benchmarks/issue19/ab_commits.py CHECKPOINT [THREADS] [ROUNDS] [STEPS] [SKIN|B,A] [all]

``all`` runs every replica of the checkpoint (a batched system) instead of replica 0.
"""

# ruff: noqa: E402  (threads are set and sys.path prepared before the imports)

import sys
import time
from importlib import import_module

import torch
import yaml

sys.path.insert(0, "/tmp/abpkg")
path = sys.argv[1]
torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else 1)
rounds = int(sys.argv[3]) if len(sys.argv) > 3 else 6
steps = int(sys.argv[4]) if len(sys.argv) > 4 else 150
# SKIN, or BEFORE_SKIN,AFTER_SKIN (e.g. the old default 1.0 against the adaptive skin's 0.65)
skins = [float(v) for v in (sys.argv[5] if len(sys.argv) > 5 else "0.65").split(",")]
skin_of = {"before": skins[0], "after": skins[-1]}
every_replica = len(sys.argv) > 6 and sys.argv[6] == "all"

ckpt = torch.load(path, weights_only=False)
cfg = yaml.safe_load(ckpt["config_yaml"])
sims = {}
for name, pkg in (("before", "torchrings_before"), ("after", "torchrings")):
    params = import_module(pkg + ".config").model_params(cfg)
    state = import_module(pkg + ".state").RingState.from_state_dict(ckpt["sim"]["state"])
    if not every_replica:
        params, state = params[0], state.replica(0)
    sim = import_module(pkg + ".simulation").Simulation(params, state, seed=3,
                                                         skin=skin_of[name], compile=True)
    sim.run(steps)  # compiles; the table's capacity settles
    sims[name] = sim
wall = dict.fromkeys(sims, 0.0)
builds = dict.fromkeys(sims, 0)
for r in range(rounds):
    for k in (("before", "after") if r % 2 == 0 else ("after", "before")):
        sim = sims[k]
        b0, cap = sim.nlist.n_builds, sim.step_pairs.capacity
        t0 = time.perf_counter()
        sim.run(steps)
        wall[k] += time.perf_counter() - t0
        builds[k] += sim.nlist.n_builds - b0
        if sim.step_pairs.capacity != cap:
            print(f"  round {r}: {k} capacity {cap} -> {sim.step_pairs.capacity} (compiled)")
P = sims["after"].state.n_particles
which = "all replicas" if every_replica else "replica 0"
print(f"{path}: {which}, {P} particles, {rounds} x {steps} steps each, skin {skin_of}, "
      f"{torch.get_num_threads()} thread(s)")
for k, sim in sims.items():
    print(f"  {k:6s}: {rounds * steps * P / wall[k]:.3e} particle-steps/s, "
          f"{rounds * steps / max(builds[k], 1):.1f} steps per rebuild, "
          f"capacity {sim.step_pairs.capacity}")
a, b = sims["before"].state, sims["after"].state
if a.step == b.step:  # the same state, seed and steps: the trajectories of the two trees
    print(f"  after {a.step} steps: max |x_before - x_after| = "
          f"{float((a.positions - b.positions).abs().max()):.3g}")
