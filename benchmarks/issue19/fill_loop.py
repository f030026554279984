"""The native fill (or count) pass alone, called REPS times on the benchmark's state at N
rings (twelfth session, issue 19): the mean ms per call, for A/B runs of the C between
frozen copies of the package and for ``perf record``:

    python -c "from torchrings.bench import equilibrate as e; e(100000, 1, 1000, 0, None, \\
        '/tmp/eq_100000.pt')"
    REPS=30 FROZEN=/tmp/s12_before python benchmarks/issue19/frozen_run.py \\
        benchmarks/issue19/fill_loop.py 100000 1            (WHAT=count: the count pass)
"""

# ruff: noqa: E402  (threads are set before the imports)

import os
import sys
import time

import torch

torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else 2)
from torchrings import bench, native
from torchrings import step_table as st
from torchrings.neighbors import ring_of
from torchrings.params import ModelParams
from torchrings.simulation import DEFAULT_SKIN, same_ring_range
from torchrings.state import RingState

if os.environ.get("PATCH"):
    old, new = (t.replace("\\n", "\n") for t in os.environ["PATCH"].split("=>"))
    assert old in native.SOURCE, "patch target not found"
    native.SOURCE = native.SOURCE.replace(old, new)
assert native.load()
N = int(sys.argv[1])
state = RingState.from_state_dict(torch.load(f"/tmp/eq_{N}.pt", weights_only=True))
params = ModelParams(N=N, **bench.BENCH_MODEL)
x = state.positions
R, n, _ = x.shape
P = R * n
radius = 1.5 + DEFAULT_SKIN
same = same_ring_range(params) + DEFAULT_SKIN
pts = x.reshape(P, 2)
order, sx, sy, start, length = native.cell_runs(pts, radius)
ring_s = ring_of(P, n, x.device).index_select(0, order)
tagged = order | ((state.types == 1).index_select(0, ring_s).to(torch.int32) << st.TAG_BIT)
first = ring_s * n
words, counts = native.table_count(sx, sy, tagged, first, start, length, n, radius**2, same**2)
cap = st.choose_capacity(counts, None)
shapes = st.level_shapes(cap)
cols = [st.overflow_columns(counts, f0, Q) for f0, _, Q in shapes]
levels = [(*sh, sl) for sh, (_, sl) in zip(shapes, cols, strict=True)]
what = os.environ.get("WHAT", "fill")
t0 = time.perf_counter()
for _ in range(int(os.environ.get("REPS", "100"))):
    if what == "fill":
        native.table_fill(words, start, tagged, first, n, cap[0], levels)
    else:
        native.table_count(sx, sy, tagged, first, start, length, n, radius**2, same**2)
print(what, (time.perf_counter() - t0) * 1e3 / int(os.environ.get("REPS", "100")), "ms")
