"""The C table build's count and fill passes, before and after the eleventh session's
change (issue 19), in one process, alternating, on the inputs of one build.

"before": the count pass 8 particles a vector with hardware gathers (``_count_form =
"avx2"``), its words ``(5, P)``, and the fill that reads them and the runs' starts from
two arrays. "after": the count pass one particle at a time, each stencil run's
candidates 8 a vector with plain loads (``"runs"``), its words and starts one 64-byte
record per particle, and the fill that reads the records. Both give the same words,
counts and tables (asserted here).

    python benchmarks/issue19/count_fill_ab.py CHECKPOINT_OR_STATE THREADS [SKIN]

A runner checkpoint (``ckpt_*.pt``; its list positions and skin) or a saved state
(``torchrings.bench.equilibrate``'s ``/tmp/eq_N.pt``; the default skin unless SKIN).
"""

# ruff: noqa: E402  (threads are set before the imports)

import sys
import time

import torch

torch.set_num_threads(int(sys.argv[2]) if len(sys.argv) > 2 else 1)
from torchrings import native
from torchrings import step_table as st
from torchrings.neighbors import cell_runs, replica_offsets, ring_of
from torchrings.params import ModelParams
from torchrings.simulation import DEFAULT_SKIN, same_ring_range
from torchrings.state import RingState

assert native.load()
saved = torch.load(sys.argv[1], weights_only=False)
if "sim" in saved:  # a runner checkpoint
    import yaml

    from torchrings.config import model_params

    params = model_params(yaml.safe_load(saved["config_yaml"]))[0]
    state = RingState.from_state_dict(saved["sim"]["state"])
    skin = float(saved["sim"]["neighbours"]["skin"])
    listed = saved["sim"].get("list_positions")
    x = (state.positions if listed is None else listed).to(state.dtype)
else:  # a state saved by the benchmark's equilibration
    from torchrings.bench import BENCH_MODEL

    state = RingState.from_state_dict(saved)
    params = ModelParams(N=state.rings_per_system, **BENCH_MODEL)
    skin, x = DEFAULT_SKIN, state.positions
if len(sys.argv) > 3:
    skin = float(sys.argv[3])
B = state.n_systems
R, n, _ = x.shape
P = R * n
radius, same = params.cutoff + skin, same_ring_range(params) + skin
pts = x + replica_offsets(x, state.system, B, 4.0 * radius)[:, None, :] if B > 1 else x
order, sx, sy, start, length = cell_runs(pts.reshape(P, 2), radius)
ring_s = ring_of(P, n, x.device).index_select(0, order)
tagged = order | ((state.types == 1).index_select(0, ring_s).to(torch.int32) << st.TAG_BIT)
first = ring_s * n


def count(form: str) -> tuple[torch.Tensor, torch.Tensor]:
    native._count_form = form
    return native.table_count(sx, sy, tagged, first, start, length, n, radius**2, same**2)


(w_before, counts), (w_after, c_after) = count("avx2"), count("runs")
ref = count("scalar")
assert torch.equal(native.plain_words(w_after, P), w_before) and torch.equal(c_after, counts)
assert torch.equal(ref[0], w_before) and torch.equal(ref[1], counts)
cap = st.choose_capacity(counts, None)
shapes = st.level_shapes(cap)
levels = [(*sh, st.overflow_columns(counts, sh[0], sh[2])[1]) for sh in shapes]


def fill(words: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
    return native.table_fill(words, start, tagged, first, n, cap[0], levels)


a, b = fill(w_before), fill(w_after)
assert torch.equal(a[0], b[0]) and all(torch.equal(u, v) for u, v in zip(a[1], b[1], strict=True))
print(f"{sys.argv[1]}: P = {P}, skin {skin}, mean run {float(length.float().mean()):.2f}, "
      f"capacity {cap}; words, counts and tables equal")
pieces = {"count before": lambda: count("avx2"), "count after": lambda: count("runs"),
          "fill before": lambda: fill(w_before), "fill after": lambda: fill(w_after)}
times: dict[str, list[float]] = {k: [] for k in pieces}
for _ in range(9):
    for name, fn in pieces.items():
        t0 = time.perf_counter()
        fn()
        times[name].append(time.perf_counter() - t0)
for name, ts in times.items():
    ts.sort()
    print(f"  {name:13s} median {ts[4] * 1e3:8.2f} ms  best {ts[0] * 1e3:8.2f} ms")
