"""The step's neighbour table: :class:`StepPairs`, its eager build (:func:`step_pairs`)
and its build by two compiled passes (:func:`compiled_step_pairs`, the compiled step's
rebuild).

:class:`StepPairs` is the narrow, transposed table the step's kernels
(:mod:`torchrings.kernels`) read; :func:`step_pairs` derives it from a Verlet list's
compact pairs (:func:`torchrings.neighbors.neighbor_pairs`), and
:func:`choose_capacity` picks its shapes.

:func:`torchrings.neighbors.neighbor_pairs` followed by :func:`step_pairs` builds the step
table with about fifty eager passes
over the candidates and the pairs (compactions, gathers, scatters). Here the same table
(bit for bit: same pairs, same slot order, same capacities) comes from two fused loops that
``torch.compile`` turns into one C++ (or Triton) kernel each, with static shapes (the
overflow levels' are dynamic):

1. :func:`torchrings.neighbors.cell_runs` (O(P), shared with the eager build): sort the
   points by cell (cells of half the list radius; the sort is eager), then, compiled with
   a dynamic number of cells (:func:`_compiled_runs`), the five grid rows of each point's
   5 x 5 stencil as five contiguous runs ``start[dy] .. start[dy] + length[dy]`` of the
   sorted order.
2. :func:`_count_pass` visits the ``5 x L`` candidates of every point (``L`` the longest
   run) and keeps a candidate when it is within the list radius, not the point itself,
   not a bonded neighbour, and (same ring only) within ``sigma + skin``; the keep flags of
   each run are packed as the bits of an integer word. The per-particle counts choose the
   capacities (:func:`choose_capacity`) on the host.
3. The main part ``(K0, P)`` is filled row by row: :func:`_pop_lowest`, one compiled
   pointwise pass over the particles called ``K0`` times, takes each particle's lowest
   remaining set bit (its next neighbour in run order, the order in which
   :func:`neighbor_pairs` lists the pairs), writes its packed slot and clears the bit.
   The few overflow columns of each level (``(K, Q)``) are filled by
   :func:`_fill_pass`, which finds each slot's ``k``-th set bit directly (binary
   lifting), so that the bits before them need not be popped. Gathers only: no
   scatter, no compaction.

Only the rebuild syncs with the host (``L`` and the capacities are chosen there), as the
eager build does. The compiled passes are shared per process; the count pass compiles
once per ``(P, L)``, the stencil runs and the row pass once per ``P``, and the overflow
fill, whose shapes are dynamic (its columns and ranks are marked, as
:func:`mark_levels_dynamic` marks the step's tables), once per ``P`` and word
type (or twice, where a level is one slot deep). ``L`` is rounded up so that it rarely
changes, and the capacities only grow while the table's layout stays
(:func:`choose_capacity`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from . import compile_options, native
from .forces import PairData
from .neighbors import (
    CELLS_PER_CUTOFF,
    cell_runs,
    ring_of,
    stencil_runs,
    take,
    take_columns,
)

# ---------------------------------------------------------------------- the table
#: Codes of a slot of :class:`StepPairs`: sentinel or same ring, other ring of type 2 / 1.
CODE_SAME, CODE_TYPE2, CODE_TYPE1 = 0, 1, 2


#: Bits of a packed slot of :class:`StepPairs` below the code (index < 2**29).
INDEX_BITS = 29
INDEX_MASK = (1 << INDEX_BITS) - 1


def unpack_slots(pk: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(index, other, type1)`` of packed :class:`StepPairs` slots: the neighbour index
    (the sentinel ``P`` for an unused slot), whether it is another ring's particle, and
    whether that ring is of type 1."""
    code = pk >> INDEX_BITS
    return pk & INDEX_MASK, code > 0, code == CODE_TYPE1


class OverflowLevel(NamedTuple):
    """One overflow level of :class:`StepPairs`: the slots ``start .. start + K - 1`` (in
    a particle's neighbour order) of the particles with more than ``start`` neighbours,
    one column each.

    Attributes:
        table: ``(K, Q)`` packed slots.
        rows: ``(Q,)`` int64 particle of each column (``P`` = unused).
        slot: ``(P,)`` int64 column of each particle (``Q`` = none).
    """

    table: torch.Tensor
    rows: torch.Tensor
    slot: torch.Tensor


@dataclass
class StepPairs:
    """The neighbour table of the step: narrow, transposed, split into a main part and
    overflow levels.

    Derived from the Verlet list at every build. Same-ring pairs farther apart than
    ``sigma + skin`` are dropped (only the core term, ``r <= sigma``, acts within a ring),
    and each particle's first ``K0`` neighbours sit in ``main[:, p]`` (a ``(K0, P)``
    table, column = particle, so that the step vectorises over particles). The few
    particles with more have their next ``K1`` neighbours in one column of the first
    :class:`OverflowLevel` (``(K1, Q1)``), and, when there are two levels, the fewer
    still with more than ``K0 + K1`` their remaining ones in a column of the second
    (``(K2, Q2)``): most overflow columns hold one to three neighbours, and a single
    level would pad every one of them to the longest. Each level is added back through
    its gather ``slot``. Every force is still a sum over one particle's own slots
    (main, then the levels in order): gather only, deterministic. A slot packs the
    neighbour index and its code (:data:`CODE_SAME`, :data:`CODE_TYPE2`,
    :data:`CODE_TYPE1`) as ``index | code << INDEX_BITS`` in an int32; unused slots hold
    the sentinel ``P`` (code 0). Shapes are capacities that only grow.

    Attributes:
        main: ``(K0, P)`` packed slots.
        levels: the overflow levels (one or two).
        capacity: ``(K0, K1, Q1)`` or ``(K0, K1, Q1, K2, Q2)``.
        blocks: the eager step's per-block arrays (:meth:`prepare_eager`), or None.
        counts: ``(P,)`` neighbours of each particle (what the capacity was chosen
            from; :func:`splice_replicas` merges them), or None.
    """

    main: torch.Tensor
    levels: tuple[OverflowLevel, ...]
    capacity: tuple[int, ...]
    blocks: list | None = None
    counts: torch.Tensor | None = None

    def tensors(self) -> tuple[torch.Tensor, ...]:
        """``(main, table1, rows1, slot1[, table2, rows2, slot2])``: the form the compiled
        step takes (:meth:`from_tensors` reads it back)."""
        return (self.main,) + tuple(t for level in self.levels for t in level)

    @classmethod
    def from_tensors(cls, tensors: tuple[torch.Tensor, ...]) -> StepPairs:
        """The :class:`StepPairs` of :meth:`tensors` (capacity from the shapes)."""
        main, rest = tensors[0], tensors[1:]
        levels = tuple(OverflowLevel(*rest[i:i + 3]) for i in range(0, len(rest), 3))
        capacity = (main.shape[0],) + tuple(d for lv in levels for d in lv.table.shape)
        return cls(main, levels, capacity)

    def pair_data(self) -> PairData:
        """The same pairs as a padded ``(P, K0 + K1 [+ K2])`` :class:`PairData` (gathers
        only).

        It holds every pair a force or energy term of MODEL.md can see (other-ring pairs
        within the list radius, same-ring non-bonded pairs within ``sigma + skin``), so
        :func:`forces` and :func:`energy_terms` on it equal their values on the full
        Verlet list, at a fraction of the cost of searching that list.
        """
        P = self.main.shape[1]
        parts = [self.main]
        for table, _, slot in self.levels:
            none = table.new_full((table.shape[0], 1), P)
            parts.append(torch.cat([table, none], 1).index_select(1, slot))  # (K, P)
        idx, other, type1 = unpack_slots(torch.cat(parts, 0).T.contiguous())
        return PairData(table=idx.to(torch.int64), other=other, nbr_type1=type1)

    def prepare_eager(self, block: int, eps_adh: float, dtype: torch.dtype) -> StepPairs:
        """Per-block contiguous arrays for the eager step: ``(start, stop, idx, adh, other,
        type1)`` with the slot flags as floats (``adh = eps_adh`` on other-ring slots);
        the overflow levels are the last blocks (``start = None``, ``stop`` = the
        level)."""
        P = self.main.shape[1]
        out = []

        def pack(pk, a, b):
            idx, other, type1 = unpack_slots(pk)
            other = other.to(dtype)
            return (a, b, idx.reshape(-1).contiguous(), other * eps_adh, other,
                    type1.to(dtype))

        for a in range(0, P, block):
            b = min(a + block, P)
            out.append(pack(self.main[:, a:b], a, b))
        for i, level in enumerate(self.levels):
            out.append(pack(level.table, None, i))
        self.blocks = out
        return self


def _round_up(v: int, m: int) -> int:
    return -(-int(v) // m) * m


#: Most overflow levels of :class:`StepPairs` (:func:`choose_capacity`).
MAX_LEVELS = 2
#: Fixed cost of one overflow level in main-table rows (its add-back gathers over the
#: particles), for :func:`choose_capacity`.
LEVEL_COST = 0.5
#: The table's layout is chosen afresh when the present one costs this much more than
#: the best for the present counts.
RELAYOUT = 1.3


def _grow(old: int, need: int, growth: float, multiple: int = 1) -> int:
    if need <= old:
        return old
    return _round_up(max(need, math.ceil(need * growth)), multiple)


def choose_capacity(counts: torch.Tensor, old: tuple[int, ...] | None,
                    growth: float = 1.5, adapt: bool = True,
                    max_levels: int = MAX_LEVELS) -> tuple[int, ...]:
    """The capacity of :class:`StepPairs` for per-particle neighbour ``counts``:
    ``(K0, K1, Q1)`` (one overflow level) or ``(K0, K1, Q1, K2, Q2)`` (two).

    The layout (``K0``, and ``K1`` when there are two levels) minimises the slots
    ``K0 P + sum K Q`` of the present counts, counting each overflow slot ``growth^2``
    times (headroom) and each level :data:`LEVEL_COST` rows. It is kept (``adapt=False``:
    always) while it costs at most :data:`RELAYOUT` times the best; meanwhile the
    widths and column counts that follow the counts (the last level's ``K``, every
    ``Q``) only grow, with headroom, so that the shapes change a bounded number of
    times. An ``old`` of three values is a one-level layout.
    """
    P = counts.shape[0]
    hist = torch.bincount(counts, minlength=1).tolist()
    kmax = len(hist) - 1
    above = [0] * (kmax + 2)  # above[k]: particles with more than k neighbours
    for k in range(kmax - 1, -1, -1):
        above[k] = above[k + 1] + hist[k + 1]

    def cost(layout: tuple[int, ...]) -> float:
        return layout_cost(layout, P, above, growth)

    def q_of(k: int) -> int:
        return above[k] if k <= kmax else 0

    best = best_layout(P, above, growth, max_levels)
    levels = level_shapes(old) if old is not None else []
    layout = (old[0], *(K for _, K, _ in levels[:-1])) if old is not None else best
    if old is None or (adapt and layout != best and cost(layout) > RELAYOUT * cost(best)):
        layout = best
        levels = [(0, 0, 0)] * len(best)  # nothing to keep: every shape from the counts
    out, start = [layout[0]], layout[0]
    for i, (_, K_old, Q_old) in enumerate(levels):
        last = i == len(levels) - 1  # only the last level's width follows the counts
        K = _grow(K_old, max(kmax - start, 1), growth) if last else layout[i + 1]
        out += [K, max(_grow(Q_old, q_of(start), growth, 16), 16)]
        start += K
    return tuple(out)


def layout_cost(layout: tuple[int, ...], P: int, above: list[int], growth: float) -> float:
    """:func:`choose_capacity`'s cost of ``layout`` (``(K0,)`` or ``(K0, K1)``) for ``P``
    particles of which ``above[k]`` have more than ``k`` neighbours (``above`` ends with
    the two zeros past the most neighbours): the main table's slots, then each level's
    slots ``growth^2`` times and :data:`LEVEL_COST` rows per level."""
    kmax, g2 = len(above) - 2, growth * growth

    def q_of(k: int) -> int:
        return above[k] if k <= kmax else 0

    start, total = layout[0], float(layout[0] * P)
    for width in layout[1:]:  # fixed-width levels
        total += g2 * width * max(q_of(start), 16) + LEVEL_COST * P
        start += width
    return total + g2 * max(kmax - start, 1) * max(q_of(start), 16) + LEVEL_COST * P


def best_layout(P: int, above: list[int], growth: float, max_levels: int = MAX_LEVELS
                ) -> tuple[int, ...]:
    """The layout of least :func:`layout_cost`: of ``(K0,)``, ``K0 = 1 .. kmax``, then
    (``max_levels >= 2``) ``(K0, K1)`` with ``K0 + K1 < kmax``, the first of equal costs in
    that order; every cost at once, in float64 with :func:`layout_cost`'s operations in
    its order (so the same sums: a test compares them). A loop over the ~kmax^2 / 2
    layouts made ``choose_capacity`` cost 2.0-8.1 ms at 31-66 neighbours, this way in
    torch 0.7-1.0 ms, and both 1.1 ms at 19 (``benchmarks/issue19/choose_capacity_ab.py``).
    In numpy, whose small arrays cost less per operation, it takes 0.09 ms against
    torch's 0.28 at 25 neighbours, which every build pays, a batch's partial ones too."""
    kmax, g2 = len(above) - 2, growth * growth
    q = np.array([max(a, 16) for a in above[:kmax + 1]] + [16], dtype=np.float64)
    level = LEVEL_COST * P
    k0 = np.arange(1, max(kmax, 1) + 1)
    rest = np.maximum(kmax - k0, 1).astype(np.float64)
    costs = [(k0 * P).astype(np.float64) + g2 * rest * q[k0] + level]  # k0 <= kmax + 1
    if max_levels >= 2 and kmax > 2:
        a, b = np.meshgrid(np.arange(1, kmax), np.arange(1, kmax), indexing="ij")
        keep = a + b < kmax
        a, b = a[keep], b[keep]  # K0 major, as the loop's order
        first = (a * P).astype(np.float64) + (g2 * b.astype(np.float64) * q[a] + level)
        costs.append(first + g2 * np.maximum(kmax - a - b, 1).astype(np.float64)
                     * q[a + b] + level)
    at = int(np.argmin(np.concatenate(costs)))  # the first of equal least costs
    if at < k0.shape[0]:
        return (int(k0[at]),)
    at -= k0.shape[0]
    return int(a[at]), int(b[at])


def level_shapes(capacity: tuple[int, ...]) -> list[tuple[int, int, int]]:
    """``(start, K, Q)`` of each overflow level of ``capacity`` (see
    :func:`choose_capacity`): its first slot, its rows and its columns."""
    start, out = capacity[0], []
    for i in range(1, len(capacity), 2):
        K, Q = capacity[i], capacity[i + 1]
        out.append((start, K, Q))
        start += K
    return out


def overflow_columns(counts: torch.Tensor, start: int, Q: int
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(rows, slot)`` of an :class:`OverflowLevel`: the particles with more than
    ``start`` neighbours in ascending order, padded with the sentinel ``P`` to ``Q``
    columns, and each particle's column (``Q`` = none)."""
    P = counts.shape[0]
    if native.index_active(counts) and counts.dtype == torch.int64:  # one pass, in C
        return native.overflow_columns(counts.contiguous(), start, Q)
    rows = (counts > start).nonzero().squeeze(1)
    q = rows.shape[0]
    slot = torch.full((P,), Q, dtype=torch.int64, device=counts.device)
    slot[rows] = torch.arange(q, device=counts.device)
    return torch.cat([rows, rows.new_full((Q - q,), P)]), slot


def layout(capacity: tuple[int, ...]) -> tuple[int, ...]:
    """What of ``capacity`` decides which slots of a particle sit where: ``K0`` and the
    widths of every overflow level but the last (:func:`choose_capacity` keeps them while
    the layout stays; the last width and every ``Q`` only grow)."""
    return (capacity[0], *(K for _, K, _ in level_shapes(capacity)[:-1]))


def merge_counts(counts: torch.Tensor, part: torch.Tensor, replicas: torch.Tensor
                 ) -> torch.Tensor:
    """A batch's per-particle ``counts`` ``(B m,)`` with those of ``replicas`` (int64
    ``(S,)``, ascending) replaced by ``part`` ``(S m,)``, the counts of a build of those
    replicas alone."""
    S = replicas.shape[0]
    m = part.shape[0] // S
    full = counts.clone().view(-1, m)
    full.index_copy_(0, replicas, part.view(S, m).to(full.dtype))
    return full.view(-1)


def splice_replicas(old: StepPairs, part: StepPairs, replicas: torch.Tensor,
                    counts: torch.Tensor, in_place: bool = False) -> StepPairs:
    """The batch's :class:`StepPairs` with the rows of ``replicas`` (int64 ``(S,)``,
    ascending) taken from ``part``, a build of those replicas alone (their particles
    ``0 .. S m - 1`` in the same order), and every other row from ``old``.

    ``part`` was built with the capacity chosen from the merged ``counts``
    (:func:`merge_counts`), whose :func:`layout` is ``old``'s; the last level of ``old``
    may be narrower (its extra slots are sentinels). Since each replica's cells are its
    own (:func:`torchrings.neighbors.cell_ids`), the result is the table a build of the
    whole batch at these positions gives, bit for bit (tested): gathers and copies only,
    O(P), with no search. ``in_place``: ``old``'s main table is reused (its columns of
    ``replicas`` overwritten; in C, where the other columns cost nothing) and ``old``
    must not be used after."""
    P = old.main.shape[1]
    S = replicas.shape[0]
    m = part.main.shape[1] // S
    device = old.main.device
    capacity = part.capacity
    if layout(capacity) != layout(old.capacity) or len(part.levels) != len(old.levels):
        raise ValueError(f"splice_replicas: the part's layout {layout(capacity)} is not the "
                         f"batch's {layout(old.capacity)}")
    if native.index_active(old.main):  # one pass over each table, in C
        main = native.splice_main(old.main, part.main.contiguous(), replicas, in_place)
        levels = []
        for (start, K, Q), mine, theirs in zip(level_shapes(capacity), old.levels,
                                               part.levels, strict=True):
            rows, slot = overflow_columns(counts, start, Q)
            table = native.splice_level(mine.table.contiguous(), mine.slot,
                                        theirs.table.contiguous(), theirs.slot, rows, K, P,
                                        replicas)
            levels.append(OverflowLevel(table, rows, slot))
        return StepPairs(main, tuple(levels), capacity, counts=counts)
    # a part's index k is particle k % m of replica replicas[k // m]: each column holds
    # one replica's particles (or the part's sentinel S m, which becomes P)
    first = ((replicas - torch.arange(S, device=device)) * m).to(torch.int32)

    def moved(pk: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
        return torch.where(pk == S * m, P, pk + shift)

    pieces, at, s0 = [], 0, 0
    reps = replicas.tolist()
    for s1 in range(1, S + 1):  # runs of consecutive replicas: one slice each
        if s1 < S and reps[s1] == reps[s1 - 1] + 1:
            continue
        a, b = reps[s0] * m, (reps[s1 - 1] + 1) * m
        pieces += [old.main[:, at:a],
                   moved(part.main[:, s0 * m:s1 * m], first[s0:s1].repeat_interleave(m))]
        at, s0 = b, s1
    main = torch.cat(pieces + [old.main[:, at:]], 1)
    member = torch.full((P // m + 1,), -1, dtype=torch.int64, device=device)
    member[replicas] = torch.arange(S, device=device)
    levels = []
    for (start, K, Q), mine, theirs in zip(level_shapes(capacity), old.levels, part.levels,
                                           strict=True):
        rows, slot = overflow_columns(counts, start, Q)
        kept = mine.table
        if kept.shape[0] < K:  # the last level grew: its new slots are sentinels
            kept = torch.cat([kept, kept.new_full((K - kept.shape[0], kept.shape[1]), P)])
        q_old, q_part = kept.shape[1], theirs.table.shape[1]
        owner = torch.div(theirs.rows.clamp(max=S * m - 1), m, rounding_mode="floor")
        both = torch.cat([kept, moved(theirs.table, first.index_select(0, owner)),
                          kept.new_full((K, 1), P)], 1)
        row = rows.clamp(max=P - 1)
        block = torch.div(row, m, rounding_mode="floor")
        s_of = member.index_select(0, block)
        local = s_of.clamp(min=0) * m + row - block * m
        src = torch.where(s_of >= 0, q_old + theirs.slot.index_select(0, local),
                          mine.slot.index_select(0, row))
        src = torch.where(rows < P, src, q_old + q_part)
        levels.append(OverflowLevel(both.index_select(1, src), rows, slot))
    return StepPairs(main, tuple(levels), capacity, counts=counts)


def step_pairs(i: torch.Tensor, j: torch.Tensor, d2: torch.Tensor, group: torch.Tensor,
               P: int, n: int, types: torch.Tensor, same_ring_radius: float,
               capacity: tuple[int, ...] | None, adapt: bool = True,
               choose: Callable[[torch.Tensor], tuple[int, ...]] | None = None) -> StepPairs:
    """Build :class:`StepPairs` from a Verlet list's compact pairs (see
    :func:`torchrings.neighbors.neighbor_pairs`) of rings of ``n`` particles, with at
    least ``capacity`` (see :func:`choose_capacity`; ``adapt=False`` keeps its layout).
    ``choose``: the capacity from the per-particle counts instead (a part of a batch:
    :func:`splice_replicas`)."""
    device = i.device
    rings = ring_of(P, n, device)
    ring_j = rings.index_select(0, j)
    other = rings.index_select(0, i) != ring_j
    keep = (other | (d2 <= same_ring_radius * same_ring_radius)).nonzero().squeeze(1)
    i, j, group = i.index_select(0, keep), j.index_select(0, keep), group.index_select(0, keep)
    other, ring_j = other.index_select(0, keep), ring_j.index_select(0, keep)
    type1 = (types == 1).index_select(0, ring_j)
    code = other.to(torch.int32) + (other & type1).to(torch.int32)  # CODE_* values
    per = torch.bincount(group, minlength=P)
    rank = torch.arange(group.shape[0], device=device) - (
        torch.cumsum(per, 0) - per).index_select(0, group)
    counts = torch.bincount(i, minlength=P)
    capacity = (choose_capacity(counts, capacity, adapt=adapt) if choose is None
                else choose(counts))
    if P >= 1 << INDEX_BITS:
        raise ValueError(f"{P} particles: the step table packs indices below 2**{INDEX_BITS}")
    packed = j.to(torch.int32) | (code.to(torch.int32) << INDEX_BITS)
    K0 = capacity[0]
    main_t = torch.full((K0, P), P, dtype=torch.int32, device=device)
    sel = (rank < K0).nonzero().squeeze(1)
    flat = rank.index_select(0, sel) * P + i.index_select(0, sel)
    main_t.view(-1).index_put_((flat,), packed.index_select(0, sel))
    levels = []
    for start, K, Q in level_shapes(capacity):
        rows, slot = overflow_columns(counts, start, Q)
        table = torch.full((K, Q), P, dtype=torch.int32, device=device)
        sel = ((rank >= start) & (rank < start + K)).nonzero().squeeze(1)
        if sel.numel():
            flat = (rank.index_select(0, sel) - start) * Q + slot.index_select(
                0, i.index_select(0, sel))
            table.view(-1).index_put_((flat,), packed.index_select(0, sel))
        levels.append(OverflowLevel(table, rows, slot))
    return StepPairs(main_t, tuple(levels), capacity, counts=counts)


# ---------------------------------------------------------------------- the compiled build
#: Bits of one int64 word that hold keep flags (the sign bit and one more stay clear).
WORD_BITS = 62
#: Stencil rows (``2 * CELLS_PER_CUTOFF + 1``).
ROWS = 2 * CELLS_PER_CUTOFF + 1
#: Longest run this build handles (one run per word); denser packings use the eager build.
MAX_RUN = WORD_BITS
#: Bit of the type-1 flag in the sorted particles' tagged index (indices stay below it).
TAG_BIT = 30
TAG_MASK = (1 << TAG_BIT) - 1
#: ``L`` is rounded up to a multiple of this (fewer recompiles as the system evolves).
RUN_ROUND = 4


def _popcount(x: torch.Tensor) -> torch.Tensor:
    """Set bits of non-negative int32 or int64 ``x`` (SWAR; no multiplication, so no
    overflow)."""
    wide = x.dtype == torch.int64
    m1, m2, m4 = ((0x5555555555555555, 0x3333333333333333, 0x0F0F0F0F0F0F0F0F) if wide
                  else (0x55555555, 0x33333333, 0x0F0F0F0F))
    x = x - ((x >> 1) & m1)
    x = (x & m2) + ((x >> 2) & m2)
    x = (x + (x >> 4)) & m4
    x = x + (x >> 8)
    x = x + (x >> 16)
    if wide:
        x = x + (x >> 32)
    return x & 0x7F


def word_dtype(L: int) -> torch.dtype:
    """int32 words for runs of up to 30 candidates, else int64 (sign bit kept clear)."""
    return torch.int32 if L <= 30 else torch.int64


def word_bits(dtype: torch.dtype) -> int:
    return 30 if dtype == torch.int32 else WORD_BITS


def _candidates(sx, sy, tagged, first, start, length, n: int, cut2: float, same2: float,
                L: int):
    """Keep flags of the ``(ROWS, L, P)`` candidates (see the module docstring).

    ``tagged``: sorted particles' original index with the type-1 flag at bit 30;
    ``first``: the original index of the first particle of each sorted particle's ring.
    """
    P = sx.shape[0]
    b = torch.arange(L, device=sx.device, dtype=torch.int32)[None, :, None]
    valid = b < length[:, None, :]
    cand = torch.where(valid, start[:, None, :] + b, 0)
    dx = take(sx, cand) - sx
    dy = take(sy, cand) - sy
    r2 = dx * dx + dy * dy
    j = take(tagged, cand) & TAG_MASK
    i = tagged & TAG_MASK
    same = (j >= first) & (j < first + n)
    gap = (j - i).abs()
    bonded = (gap == 1) | (gap == n - 1)
    me = cand == torch.arange(P, device=sx.device, dtype=torch.int32)
    # one threshold per candidate, so that r2 is used once and stays in a register
    # (two uses made inductor write the (ROWS, L, P) r2 to memory and read it back); the
    # thresholds in the coordinates' dtype (Python floats would make them float32, and a
    # float64 build would then cut at a rounded radius, unlike the eager build)
    cut, inner = sx.new_full((), cut2), sx.new_full((), min(same2, cut2))
    limit = torch.where(same, torch.where(me | bonded, -1.0, inner), cut)
    return valid & (r2 <= limit), b


def _count_pass(sx, sy, tagged, first, start, length, n: int, cut2: float, same2: float,
                L: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(words, counts)``: the keep bits of each run ``(ROWS, P)`` (sorted order)
    and the neighbours of each particle ``(P,)`` int64 (original order)."""
    keep, b = _candidates(sx, sy, tagged, first, start, length, n, cut2, same2, L)
    wt = word_dtype(L)
    words = (keep.to(wt) << b.to(wt)).sum(1, dtype=wt)
    per = _popcount(words).sum(0, dtype=torch.int64)
    counts = torch.zeros_like(per).index_put(((tagged & TAG_MASK).to(torch.int64),), per)
    return words, counts


def _fill_pass(words, tagged, first, start, inverse, cols, ranks, n: int) -> torch.Tensor:
    """``(K, C)`` packed slots of the particles ``cols`` (original indices; ``P`` =
    none): row ``k`` holds the particle's ``ranks[k]``-th kept candidate in run order
    (``ranks``: ``(K,)`` consecutive ranks in the words' dtype), or the sentinel ``P``.
    ``K`` and ``C`` are passed as shapes, not integers, so that they can stay dynamic
    (:func:`compiled_step_pairs` marks them).

    The candidate lies in the first run whose cumulative bit count exceeds its rank;
    inside that run, its bit is found by binary lifting on prefix bit counts.
    """
    P = tagged.shape[0]
    real = cols < P
    at = take(inverse, torch.where(real, cols, 0))
    w = take_columns(words, at)  # (ROWS, C)
    st = take_columns(start, at)
    ring_first = take(first, at)
    pc = _popcount(w)
    cum = torch.cumsum(pc, 0, dtype=w.dtype)
    k = ranks[:, None]
    run = (cum[:, None, :] <= k[None]).sum(0)  # (rows, C): the run of slot k, ROWS = none
    found = (run < ROWS) & real
    run = run.clamp(max=ROWS - 1)
    wk = w.gather(0, run)
    kk = k - (cum - pc).gather(0, run)  # rank of the slot inside its run
    m = torch.zeros_like(wk)
    top = word_bits(w.dtype)
    for step in (32, 16, 8, 4, 2, 1)[(1 if top < 32 else 0):]:
        t = (m + step).clamp(max=top)  # largest m with popcount(wk below bit m) <= kk
        # an arithmetic select, not torch.where: inductor's AVX2 code for a where whose
        # condition holds a shift by a vector always took ``t`` (torch 2.13; see
        # tests/test_step_table.py::test_compiled_build_and_step_equal_eager_at_every_vector_width)
        m = m + (_popcount(wk & ((1 << t) - 1)) <= kk).to(m.dtype) * (t - m)
    tj = take(tagged, torch.where(found, st.gather(0, run) + m.to(torch.int32), 0))
    j = tj & TAG_MASK
    other = (j < ring_first) | (j >= ring_first + n)
    code = other.to(torch.int32) + (other & ((tj >> TAG_BIT) > 0)).to(torch.int32)
    return torch.where(found, j | (code << INDEX_BITS), P)


def _pop_setup(words, start, first, inverse):
    """The run words, run starts and ring-first index of every particle in original order
    (``(ROWS, P)``, ``(ROWS, P)``, ``(P,)``), for :func:`_pop_lowest`."""
    return take_columns(words, inverse), take_columns(start, inverse), take(first, inverse)


def _pop_lowest(words, start, ring_first, tagged, n: int
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """One row of the main table: ``(words', slots)``.

    For each particle (column), the lowest set bit of its first non-empty run is its next
    neighbour in run order; ``slots`` holds it packed (the sentinel ``P`` when no bit is
    left) and ``words'`` is ``words`` with that bit cleared. Pointwise over the
    particles (the five runs are unrolled), so that it vectorizes; row ``k`` of the
    table is the ``k``-th call. The same slots as :func:`_fill_pass`, bit for bit.
    """
    P = tagged.shape[0]
    nonzero = words != 0
    cur, st = words[ROWS - 1], start[ROWS - 1]
    for r in range(ROWS - 2, -1, -1):
        cur = torch.where(nonzero[r], words[r], cur)
        st = torch.where(nonzero[r], start[r], st)
    found = cur != 0
    bit = _popcount((cur & -cur) - 1)  # index of the lowest set bit (garbage if none)
    tj = take(tagged, torch.where(found, st + bit.to(st.dtype), 0))
    j = tj & TAG_MASK
    other = (j < ring_first) | (j >= ring_first + n)
    code = other.to(torch.int32) + (other & ((tj >> TAG_BIT) > 0)).to(torch.int32)
    slots = torch.where(found, j | (code << INDEX_BITS), P)
    rows, taken = [], torch.zeros_like(found)
    for r in range(ROWS):
        rows.append(torch.where(nonzero[r] & ~taken, words[r] & (words[r] - 1), words[r]))
        taken = taken | nonzero[r]
    return torch.stack(rows), slots


def _main_rows(words, tagged, first, start, inverse, n: int, K0: int) -> torch.Tensor:
    """The ``(K0, P)`` main table: ``K0`` calls of the compiled :func:`_pop_lowest`."""
    w, st, ring_first = _compiled("pop_setup", _pop_setup)(words, start, first, inverse)
    pop = _compiled("pop", _pop_lowest)
    main = torch.empty((K0, tagged.shape[0]), dtype=torch.int32, device=tagged.device)
    for k in range(K0):
        w, main[k] = pop(w, st, ring_first, tagged, n)
    return main


def _compiled(name: str, fn: Callable) -> Callable:
    """One ``torch.compile`` per pass and process (shared by every simulation)."""
    return compile_options.compiled(name, fn)


def _compiled_runs(sorted_cell: torch.Tensor, shape: torch.Tensor, starts: torch.Tensor,
                   ends: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Compiled :func:`~torchrings.neighbors.stencil_runs`; the number of cells varies as
    the system moves, so that dimension is dynamic (no recompilation)."""
    import torch._dynamo

    torch._dynamo.mark_dynamic(starts, 0)
    torch._dynamo.mark_dynamic(ends, 0)
    return _compiled("runs", stencil_runs)(sorted_cell, shape, starts, ends)


def run_length(length: torch.Tensor) -> int | None:
    """``L`` for the candidate passes (the longest run, rounded up), or None when a run
    is longer than one word holds (then the eager build is used)."""
    longest = int(length.max()) if length.numel() else 0
    if longest > MAX_RUN:
        return None
    return min(MAX_RUN, max(RUN_ROUND, RUN_ROUND * math.ceil(longest / RUN_ROUND)))


def compiled_step_pairs(positions: torch.Tensor, system: torch.Tensor, n_systems: int,
                        types: torch.Tensor, radius: float, same_ring_radius: float,
                        capacity: tuple[int, ...] | None, adapt: bool = True,
                        compile_runs: bool = True,
                        choose: Callable[[torch.Tensor], tuple[int, ...]] | None = None
                        ) -> StepPairs | None:
    """:class:`StepPairs` of ``(R, n, 2)`` positions of ``n_systems`` equal replicas
    (each gridded alone: :func:`torchrings.neighbors.cell_ids`), equal to
    ``step_pairs(*neighbor_pairs(...))`` (``adapt`` and ``choose`` as there), or None
    when the packing is too dense for one word per run (the caller then builds
    eagerly). The cell sort, the stencil runs and the count and fill passes run in C
    where :func:`torchrings.native.build_active` (the eager step uses this build only
    then, with ``compile_runs=False``: nothing compiled)."""
    R, n, _ = positions.shape
    P = R * n
    if P >= 1 << INDEX_BITS:
        raise ValueError(f"{P} particles: the step table packs indices below 2**{INDEX_BITS}")
    pts = positions.detach()
    # not finite: check_finite's error, raised by the grid's extent check (cell_ids)
    order, sx, sy, start, length = cell_runs(pts.reshape(P, 2), radius,
                                             _compiled_runs if compile_runs else stencil_runs,
                                             replicas=n_systems)
    L = run_length(length)
    if L is None:
        return None
    in_c = native.build_active(sx)  # both passes in C (torchrings.native)
    ring_s = ring_of(P, n, positions.device).index_select(0, order)
    tagged = order | ((types == 1).index_select(0, ring_s).to(torch.int32) << TAG_BIT)
    first = ring_s * n
    cut2, same2 = float(radius) ** 2, float(same_ring_radius) ** 2
    if in_c:
        words, counts = native.table_count(sx, sy, tagged, first, start, length, n, cut2,
                                           same2)
    else:
        words, counts = _compiled("count", _count_pass)(sx, sy, tagged, first, start,
                                                        length, n, cut2, same2, L)
    capacity = (choose_capacity(counts, capacity, adapt=adapt) if choose is None
                else choose(counts))
    shapes = level_shapes(capacity)
    columns = [overflow_columns(counts, first_slot, Q) for first_slot, _, Q in shapes]
    if in_c:
        main, tables = native.table_fill(words, start, tagged, first, n, capacity[0],
                                         [(*shape, slot) for shape, (_, slot)
                                          in zip(shapes, columns, strict=True)])
    else:
        inverse = torch.empty_like(order).index_put_((order.to(torch.int64),),
                                                     torch.arange(P, device=order.device,
                                                                  dtype=torch.int32))
        main = _main_rows(words, tagged, first, start, inverse, n, capacity[0])
        fill = _compiled("fill", _fill_pass)
        tables = []
        for (first_slot, K, _), (rows, _) in zip(shapes, columns, strict=True):
            cols = rows.to(torch.int32)
            ranks = torch.arange(first_slot, first_slot + K, device=words.device,
                                 dtype=words.dtype)
            _maybe_dynamic(cols, 0)
            _maybe_dynamic(ranks, 0)
            tables.append(fill(words, tagged, first, start, inverse, cols, ranks, n))
    levels = [OverflowLevel(table, rows, slot)
              for table, (rows, slot) in zip(tables, columns, strict=True)]
    return StepPairs(main, tuple(levels), capacity, counts=counts)


def _maybe_dynamic(t: torch.Tensor, dim: int) -> None:
    """Compile ``t``'s dimension ``dim`` as a symbol, not a constant (torch's
    ``maybe_mark_dynamic``: a size of 0 or 1 is still specialised, without error)."""
    import torch._dynamo  # only where something is compiled (it takes seconds to import)

    torch._dynamo.maybe_mark_dynamic(t, dim)


def mark_levels_dynamic(sp: StepPairs) -> StepPairs:
    """Mark the overflow levels' shapes (``K`` and ``Q`` of each table, ``Q`` of its
    ``rows``) dynamic for ``torch.compile``, and return ``sp``.

    These are the shapes that follow the neighbour counts: from a fresh lattice they
    grow at almost every rebuild of the first thousand steps, and with static shapes the
    step and the fill pass recompiled at each growth (the first 1500 steps of a
    1000-ring run on one thread: 21 graphs and 382 s, against 7 and 57 s marked;
    ``benchmarks/RESULTS.md``, issue 19, eighth session). The simulation marks every
    table its compiled step takes (:meth:`Simulation.rebuild_neighbors`, either build).
    Marked, the step compiles once for all level shapes; the main table
    ``(K0, P)`` stays static (its layout rarely changes), so the pair loop that does
    most of the work keeps its constant trip counts.
    """
    for level in sp.levels:
        _maybe_dynamic(level.table, 0)
        _maybe_dynamic(level.table, 1)
        _maybe_dynamic(level.rows, 0)
    return sp
