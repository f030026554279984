"""Pieces shared by the issue-19 build scripts (imported from the scripts' folder): the
fused-pops variant of the main table and a timing helper."""

import time
from collections.abc import Callable

import torch

from torchrings import step_table as st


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
