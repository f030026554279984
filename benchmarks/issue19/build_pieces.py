"""Pieces shared by the issue-19 build scripts (imported from the scripts' folder): the
inputs of the compiled table build, the fused-pops variant of the main table and a timing
helper."""

import time
from collections.abc import Callable
from types import SimpleNamespace

import torch

from torchrings import neighbors as nb
from torchrings import step_table as st
from torchrings.simulation import same_ring_range


def build_inputs(sim, capacity: tuple[int, ...] | None) -> SimpleNamespace:
    """The first half of ``step_table.compiled_step_pairs`` on ``sim``'s positions (one
    system): the cell runs, the tagged order, the count pass (``count``, compiled, with its
    arguments ``cargs``), ``K0`` from ``capacity`` and the inverse order."""
    x, s, nl = sim.state.positions, sim.state, sim.nlist
    P, n = x.shape[0] * x.shape[1], s.n_per_ring
    pts = x.detach().reshape(P, 2)
    cut2, same2 = nl.radius**2, (same_ring_range(sim.params) + nl.skin) ** 2
    order, sx, sy, start, length = nb.cell_runs(pts, nl.radius, st._compiled_runs)
    L = st.run_length(length)
    ring_s = nb.ring_of(P, n, x.device).index_select(0, order)
    tagged = order | ((s.types == 1).index_select(0, ring_s).to(torch.int32) << st.TAG_BIT)
    first = ring_s * n
    count = st._compiled("count", st._count_pass)
    cargs = (sx, sy, tagged, first, start, length, n, cut2, same2)
    words, counts = count(*cargs, L)
    inverse = torch.empty_like(order).index_put_((order.to(torch.int64),),
                                                 torch.arange(P, dtype=torch.int32))
    return SimpleNamespace(P=P, n=n, pts=pts, radius=nl.radius, sx=sx, sy=sy, start=start,
                           length=length, L=L, tagged=tagged, first=first, count=count,
                           cargs=cargs, words=words, counts=counts, inverse=inverse,
                           K0=st.choose_capacity(counts, capacity)[0])


def pops_fused(words, start, first, inverse, tagged, n: int, K0: int) -> torch.Tensor:
    """The ``K0`` pops of ``step_table._main_rows`` in one function (to compile as one),
    the variant tried in the sixth session and not kept."""
    w, stt, rf = st._pop_setup(words, start, first, inverse)
    out = []
    for _ in range(K0):
        w, slots = st._pop_lowest(w, stt, rf, tagged, n)
        out.append(slots)
    return torch.stack(out)


def call_times(f: Callable[[], object], calls: int) -> list[float]:
    """Seconds of ``calls`` calls of ``f`` after one untimed call, sorted."""
    f()
    ts = []
    for _ in range(calls):
        t0 = time.perf_counter()
        f()
        ts.append(time.perf_counter() - t0)
    return sorted(ts)


def best_ms(f: Callable[[], object], calls: int) -> float:
    """Milliseconds of the fastest of ``calls`` calls of ``f`` (after one untimed call)."""
    return call_times(f, calls)[0] * 1e3
