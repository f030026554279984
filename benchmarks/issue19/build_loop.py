"""The whole table build (``step_table.compiled_step_pairs``, as the compiled step
rebuilds) on the benchmark's state at N rings, median and best of REPS (default 9) after
one untimed build (twelfth session, issue 19):

    REPS=9 python benchmarks/issue19/build_loop.py 100000 2      (N, threads)

The state is ``/tmp/eq_N.pt`` (see ``build_pieces_native.py``).
"""

# ruff: noqa: E402  (threads are set before the imports)

import os
import sys
import time

import torch

torch.set_num_threads(int(sys.argv[2]))
from torchrings import bench, native
from torchrings.params import ModelParams
from torchrings.simulation import DEFAULT_SKIN, same_ring_range
from torchrings.state import RingState
from torchrings.step_table import compiled_step_pairs

assert native.load()
N = int(sys.argv[1])
s = RingState.from_state_dict(torch.load(f"/tmp/eq_{N}.pt", weights_only=True))
p = ModelParams(N=N, **bench.BENCH_MODEL)
radius = 1.5 + DEFAULT_SKIN
same = same_ring_range(p) + DEFAULT_SKIN


def build():
    return compiled_step_pairs(s.positions, s.system, s.n_systems, s.types, radius, same,
                               None, 1.0)


build()
ts = []
for _ in range(int(os.environ.get("REPS", "9"))):
    t0 = time.perf_counter()
    build()
    ts.append(time.perf_counter() - t0)
ts.sort()
print(f"build N={N} threads={sys.argv[2]} median {ts[len(ts) // 2] * 1e3:.1f} ms "
      f"best {ts[0] * 1e3:.1f}")
