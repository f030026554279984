"""The step with the native C code (:mod:`torchrings.native`) against torch, in one
process, alternating, from one checkpoint (``Simulation.run``: rebuilds, noise and all).
Three variants: ``torch`` (no C), ``pairs`` (the C pair loop, the torch table build) and
``native`` (the C pair loop and the C table build). Prints ms per step and particle-steps/s
of each (median and best round) and whether the runs stayed equal bit for bit (compiled)
or how far apart they drifted (eager: different summation orders).

    python benchmarks/issue19/native_ab.py CHECKPOINT THREADS ROUNDS STEPS \
        [one|all] [compiled|eager]

``one`` (default) runs replica 0 of the checkpoint, ``all`` every replica. The skin is
the checkpoint's (the adaptive skin's current value), fixed for all. CHECKPOINT may also
be a state saved by ``torchrings.bench.equilibrate`` (the benchmark's early state; its
model and skin then):

    python -c "from torchrings.bench import equilibrate as e; \
        e(10000, 1, 1000, 0, None, '/tmp/eq_10000.pt')"
"""

# ruff: noqa: E402  (threads are set before the imports)

import contextlib
import statistics
import sys
import time

import torch

torch.set_num_threads(int(sys.argv[2]))
import yaml

from torchrings import native
from torchrings.bench import BENCH_MODEL
from torchrings.config import model_params
from torchrings.params import ModelParams
from torchrings.simulation import DEFAULT_SKIN, Simulation
from torchrings.state import RingState

path, rounds, steps = sys.argv[1], int(sys.argv[3]), int(sys.argv[4])
which = sys.argv[5] if len(sys.argv) > 5 else "one"
mode = sys.argv[6] if len(sys.argv) > 6 else "compiled"
ckpt = torch.load(path, weights_only=False)
if "config_yaml" in ckpt:  # a runner checkpoint
    cfg = yaml.safe_load(ckpt["config_yaml"])
    params, state = model_params(cfg), RingState.from_state_dict(ckpt["sim"]["state"])
    if which == "one":
        params, state = params[0], state.replica(0)
    skin = float(ckpt["sim"]["neighbours"]["skin"])
else:  # a state saved by torchrings.bench.equilibrate: the bench's model and skin
    state = RingState.from_state_dict(ckpt)
    params, skin = ModelParams(N=state.rings_per_system, **BENCH_MODEL), DEFAULT_SKIN
compile_ = mode == "compiled"


_build_active = native.build_active


@contextlib.contextmanager
def context(name):
    if name == "torch":
        with native.disabled():
            yield
        return
    native.build_active = _build_active if name == "native" else (lambda x: False)
    try:
        yield
    finally:
        native.build_active = _build_active


VARIANTS = ("torch", "pairs", "native")
sims = {}
for name in VARIANTS:
    with context(name):
        sims[name] = Simulation(params, state, seed=3, skin=skin, compile=compile_)
        sims[name].run(2)  # compile, first build
assert native.active(state.positions), "the native loop is not available here"
ms = {name: [] for name in sims}
for r in range(rounds):
    for name in (VARIANTS if r % 2 == 0 else VARIANTS[::-1]):
        with context(name):
            t0 = time.perf_counter()
            sims[name].run(steps)
            ms[name].append((time.perf_counter() - t0) / steps * 1e3)
P = state.n_particles
for name, v in ms.items():
    print(f"{mode} {name:6s}: median {statistics.median(v):.3f} ms/step "
          f"({P / statistics.median(v) * 1e3:.3e} particle-steps/s), best {min(v):.3f} ms "
          f"({P / min(v) * 1e3:.3e})")
print(f"{P} particles, skin {skin}, {rounds} x {steps} steps each, "
      f"{torch.get_num_threads()} thread(s), capacity {sims['native'].step_pairs.capacity}, "
      f"builds {[sims[v].nlist.n_builds for v in VARIANTS]}")
a = sims["torch"].state.positions
for name in VARIANTS[1:]:
    b = sims[name].state.positions
    print(f"{name} against torch: positions equal bit for bit: {torch.equal(a, b)}; "
          f"max |difference| {float((a - b).abs().max()):.3e}")
