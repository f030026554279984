"""Which skin is fastest on a settled state? (issue 19: "a skin chosen per system")

Replica 0 of a campaign checkpoint is run compiled at several skins in one process,
alternating blocks of steps (so that a shared machine's drift hits every skin alike);
prints particle-steps/s, rebuilds per step and the step table's capacity for each. Rounds
in which an adaptive skin moved (and so compiled the step for its new table) are left out
of its rate and counted.
A skin written ``1.0@20`` is the adaptive skin (``skin_steps=20``) started at 1.0; every
simulation first runs WARM steps (compiles; the adaptive skin settles).

    python benchmarks/issue19/skin_settled.py CHECKPOINT [THREADS] [ROUNDS] [STEPS] [SKINS]
        [WARM] [MODE]

``MODE`` is ``compiled`` (default) or ``eager``.

``CHECKPOINT`` ``fresh:N`` starts instead from the bench's state: ``mixed``, N rings, the
bench's model, 1000 eager steps (``python -m torchrings.bench``'s default warm-up).
"""

import sys
import time

import torch
import yaml

from torchrings import config as C
from torchrings.simulation import Simulation
from torchrings.state import RingState

path = sys.argv[1]
torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else 1)
rounds = int(sys.argv[3]) if len(sys.argv) > 3 else 6
steps = int(sys.argv[4]) if len(sys.argv) > 4 else 200
skins = (sys.argv[5] if len(sys.argv) > 5 else "0.6,0.8,1.0,1.2").split(",")
warm = int(sys.argv[6]) if len(sys.argv) > 6 else steps
compiled = (sys.argv[7] if len(sys.argv) > 7 else "compiled") == "compiled"

if path.startswith("fresh:"):
    from torchrings.bench import BENCH_MODEL
    from torchrings.params import ModelParams
    from torchrings.state import init_state

    params = ModelParams(N=int(path[6:]), **BENCH_MODEL)
    eq = Simulation(params, init_state(params, mode="mixed", seed=0, dtype=torch.float32),
                    seed=0)
    eq.run(1000)
    state = eq.state
else:
    ckpt = torch.load(path, weights_only=False)
    cfg = yaml.safe_load(ckpt["config_yaml"])
    params = C.model_params(cfg)[0]
    state = RingState.from_state_dict(ckpt["sim"]["state"]).replica(0)
sims = {}
for name in skins:
    skin, _, target = name.partition("@")
    sim = Simulation(params, state, seed=3, skin=float(skin), compile=compiled,
                     skin_steps=int(target or 0))
    sim.run(warm)  # compile; the table's capacity (and an adaptive skin) settles
    sims[name] = sim
wall = {k: 0.0 for k in sims}
counted = {k: 0 for k in sims}
built = {k: 0 for k in sims}
for r in range(rounds):
    for k in (skins if r % 2 == 0 else skins[::-1]):
        sim = sims[k]
        skin0, b0 = sim.nlist.skin, sim.nlist.n_builds
        t0 = time.perf_counter()
        sim.run(steps)
        dt = time.perf_counter() - t0
        if sim.nlist.skin == skin0:  # a round in which the skin moved holds a compile
            wall[k] += dt
            counted[k] += 1
            built[k] += sim.nlist.n_builds - b0
P = state.n_particles
print(f"{path}: replica 0, {state.rings_per_system} rings, {rounds} x {steps} steps per skin, "
      f"{'compiled' if compiled else 'eager'}")
for k, sim in sims.items():
    n = counted[k] * steps
    rate = f"{n * P / wall[k]:.3e}" if n else "n/a"
    print(f"  skin {k:>7s}: {rate} particle-steps/s over {counted[k]} of {rounds} rounds "
          f"(the others changed the skin), {built[k] / max(n, 1):.4f} rebuilds per step, "
          f"skin now {sim.nlist.skin:g}, capacity {sim.step_pairs.capacity}")
