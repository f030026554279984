"""A/B/C in one process: the C ring step (this tree), the same tree with the ring step
off (the torch ``ring_forces`` and move compiled by inductor after the C pair sums: what
a user who edits ``kernels.ring_forces`` gets), and a commit's package (imported as
``torchrings_before``), on replica 0 of a campaign checkpoint, compiled, alternating
blocks of steps. Prints particle-steps/s and ms per step of each, and whether the two
forms of this tree ran the same trajectory.

    mkdir -p /tmp/abpkg && git archive COMMIT torchrings | tar -x -C /tmp/abpkg \
        && mv /tmp/abpkg/torchrings /tmp/abpkg/torchrings_before
    python benchmarks/issue19/ring_step_ab.py CHECKPOINT [THREADS] [ROUNDS] [STEPS]
"""

# ruff: noqa: E402  (threads are set and sys.path prepared before the imports)

import sys
import time
from importlib import import_module

import torch
import yaml

sys.path.insert(0, "/tmp/abpkg")
path = sys.argv[1]
torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else 2)
rounds = int(sys.argv[3]) if len(sys.argv) > 3 else 8
steps = int(sys.argv[4]) if len(sys.argv) > 4 else 100

from torchrings import native

ckpt = torch.load(path, weights_only=False)
cfg = yaml.safe_load(ckpt["config_yaml"])


def make(pkg: str):
    params = import_module(pkg + ".config").model_params(cfg)[0]
    state = import_module(pkg + ".state").RingState.from_state_dict(ckpt["sim"]["state"])
    return import_module(pkg + ".simulation").Simulation(params, state.replica(0), seed=3,
                                                         compile=True)


def ring_step(on: bool) -> None:  # the flag the step reads when traced (dynamo guards it)
    native.load()
    native._ring_loaded = on


sims = {"before": make("torchrings_before"), "ring step": make("torchrings"),
        "ring step off": make("torchrings")}
flags = {"before": True, "ring step": True, "ring step off": False}
for name, sim in sims.items():
    ring_step(flags[name])
    sim.run(steps)  # compiles; the table's capacity settles
wall = dict.fromkeys(sims, 0.0)
for r in range(rounds):
    for name in (list(sims) if r % 2 == 0 else list(sims)[::-1]):
        ring_step(flags[name])
        t0 = time.perf_counter()
        sims[name].run(steps)
        wall[name] += time.perf_counter() - t0
ring_step(True)
P = sims["ring step"].state.n_particles
print(f"{path}: replica 0, {P} particles, {rounds} x {steps} steps each, "
      f"{torch.get_num_threads()} thread(s)")
for name in sims:
    print(f"  {name:13s}: {rounds * steps * P / wall[name]:.3e} particle-steps/s, "
          f"{wall[name] / (rounds * steps) * 1e3:.3f} ms per step")
a, b = sims["ring step"].state, sims["ring step off"].state
print(f"  after {a.step} steps: the C ring step and the torch one "
      f"{'equal bit for bit' if torch.equal(a.positions, b.positions) else 'DIFFER'}")
