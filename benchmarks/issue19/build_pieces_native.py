"""The native table build's passes alone, at N rings (tenth session, issue 19).

On the benchmark's equilibrated state (``torchrings.bench.equilibrate``, saved at
``/tmp/eq_N.pt``), at the list radius of the default skin, times the C cell sort and runs,
the count pass, the overflow columns (torch) and the fill, median and best of 7. ``PATCH``
(``OLD=>NEW``, ``\\n`` for newlines) edits ``native.SOURCE`` before the build, for A/B
runs of a change to the C:

    python -c "from torchrings.bench import equilibrate as e; e(100000, 1, 1000, 0, None, \\
        '/tmp/eq_100000.pt')"
    python benchmarks/issue19/build_pieces_native.py 100000 2

``LOOP=fill`` (or ``count``) instead calls that one pass ``REPS`` times (default 100)
and prints its mean ms per call: for ``perf record`` and for A/B runs between frozen
copies of the package (twelfth session):

    LOOP=fill REPS=30 FROZEN=/tmp/s12_before python benchmarks/issue19/frozen_run.py \\
        benchmarks/issue19/build_pieces_native.py 100000 1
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


def timed(name, fn, k=7):
    fn()
    times = []
    for _ in range(k):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    times.sort()
    print(f"{name:12s} median {times[k // 2] * 1e3:8.2f} ms  best {times[0] * 1e3:8.2f}")
    return out


def count():
    return native.table_count(sx, sy, tagged, first, start, length, n, radius**2, same**2)


loop = os.environ.get("LOOP")
if loop is None:
    timed("cell_runs", lambda: native.cell_runs(pts, radius))
words, counts = timed("count", count) if loop is None else count()
cap = st.choose_capacity(counts, None)
shapes = st.level_shapes(cap)
cols = [st.overflow_columns(counts, f0, Q) for f0, _, Q in shapes]
levels = [(*sh, sl) for sh, (_, sl) in zip(shapes, cols, strict=True)]


def fill():
    return native.table_fill(words, start, tagged, first, n, cap[0], levels)


if loop is None:
    timed("overflow_col", lambda: [st.overflow_columns(counts, f0, Q) for f0, _, Q in shapes])
    timed("fill", fill)
    print(f"N = {N}, P = {P}, capacity {cap}")
else:
    reps = int(os.environ.get("REPS", "100"))
    t0 = time.perf_counter()
    for _ in range(reps):
        {"fill": fill, "count": count}[loop]()
    print(f"{loop} {(time.perf_counter() - t0) * 1e3 / reps:.2f} ms per call")
