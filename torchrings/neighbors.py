"""Neighbour search: a sort-based cell list feeding a Verlet list.

The search (:func:`neighbor_pairs`) sorts the points by cell (:func:`cell_runs`), so that
the cells of one grid row of a point's stencil are one contiguous run of the sorted order; each
point's candidates are its runs, enumerated exactly (no padding to the fullest
cell), filtered by distance and compacted. Time and memory are O(P) (points are
processed in chunks), never O(P^2); the result is a compact pair list grouped by point.

From it, :func:`radius_table` and :attr:`VerletList.table` give the padded table of static
shape ``(P, K)`` with sentinel index ``P`` in unused slots (as in JAX-MD and HOOMD), each
row sorted ascending. It is a *full* list (each pair in both rows), so forces are
gathered row-wise with no scatter: deterministic and free of atomics. The simulation's
step uses a narrower table derived from the same pairs (see :mod:`torchrings.step_table`,
``StepPairs``); the padded table is materialised only when asked for. The
:class:`VerletList` also holds its rebuild policy (:meth:`VerletList.update`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from . import native

#: Points processed per chunk when building (bounds the build's memory).
BUILD_CHUNK = 1 << 14
#: Cells per cutoff length: 2 gives a 5 x 5 stencil of cells of half the cutoff, which
#: holds about 30% fewer candidates than the 3 x 3 stencil of cells of the cutoff.
CELLS_PER_CUTOFF = 2
#: With ``check_every > 1``: factor on the last seen per-step displacement when planning
#: the next check (the list must last until then).
SPEED_MARGIN = 1.5
#: Per-replica rebuilds (:meth:`VerletList.update`): when one replica's list has run out
#: (a particle moved ``skin/2``), the replicas past this fraction of ``skin/2`` are
#: rebuilt with it, in the same build; the others keep their lists. 0 rebuilds every
#: replica whenever one needs it; 1 only those that need it. Replicas that move alike
#: are then rebuilt together (one build, as a whole batch: a build's fixed cost makes
#: several small ones dearer), and a replica that moves at a fraction of the speed of
#: the others is not rebuilt with them (benchmarks/RESULTS.md, issue 19, thirteenth
#: session).
REBUILD_ALONG = 0.6
#: When at least this fraction of the replicas is due by :data:`REBUILD_ALONG`, those past
#: :data:`REBUILD_MOST_ALONG` of ``skin/2`` are rebuilt too: a build of most replicas
#: costs nearly a whole one (a partial build's splice and level columns are O(all
#: particles)), and the few left out would each soon need a build of their own, while a
#: replica that has hardly moved (a slow one) still keeps its list. On the bench's
#: 16 x 500 rings this rebuilt in 7% less time than ``REBUILD_ALONG = 0.5`` alone, and in
#: 4% more than whole-batch builds (the cheapest for replicas that move alike); on a
#: batch of Pe 0.2, 0.2, 0.8, 0.8 it keeps the slow replicas' lists as 0.5 did
#: (benchmarks/RESULTS.md, issue 19, sixteenth session).
REBUILD_MOST = 0.625
REBUILD_MOST_ALONG = 0.2
#: Adaptive skin (``target_steps > 0``): lists over which the mean list life is measured
#: before the skin is reconsidered, the step in which the skin moves, and the relative
#: change below which it stays (twice that to reverse the last move), so that the skin,
#: and with it the compiled shapes, change rarely and never flip back and forth.
SKIN_WINDOW = 8
SKIN_QUANTUM = 0.05
SKIN_HYSTERESIS = 0.10
#: Steps a window must also span before the skin is reconsidered: a change compiles the
#: step for its new table (a minute or more on a CPU), which the thinner list repays only
#: over thousands of steps, and the fast-relaxing start of a run must not spend changes.
SKIN_WINDOW_STEPS = 5000
#: Changes of the adaptive skin allowed per simulation (each one compiles the step for its
#: new table; this bounds them, well below ``compile_options.RECOMPILE_LIMIT``).
SKIN_CHANGES_MAX = 12
#: Default bounds of the adaptive skin, in units of sigma (the simulation scales them).
SKIN_RANGE = (0.2, 2.0)


def replica_offsets(positions: torch.Tensor, system: torch.Tensor, n_systems: int,
                    margin: float) -> torch.Tensor:
    """Per-ring translation placing each replica in its own tile of a square grid.

    ``positions`` is ``(R, n, 2)`` (or ``(R, 2)`` ring centres). Replicas are centred at
    the origin; tiles are ``2 max|r| + margin`` wide, so that no two points of
    different replicas are within ``margin`` of each other. Returns ``(R, 2)``.
    """
    if n_systems == 1:
        return torch.zeros(positions.shape[0], 2, dtype=positions.dtype,
                           device=positions.device)
    extent = float(positions.detach().norm(dim=-1).max()) * 2.0 + margin
    cols = int(math.ceil(math.sqrt(n_systems)))
    col = system % cols
    row = torch.div(system, cols, rounding_mode="floor")
    return torch.stack([col, row], dim=1).to(positions.dtype) * extent


def take(src: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``src[idx]`` for a 1-D ``src`` and indices ``idx`` of one or more dimensions, all
    in range.

    Written as ``torch.gather``, which inductor lowers without the negative-index wrap
    that ``src[idx]`` and ``index_select`` get (an int64 compare and blend per lane before
    every gather). The compiled pair loop, the table passes and :func:`stencil_runs`
    gather through it (``benchmarks/RESULTS.md``, issue 19, sixth session).
    """
    # gather along the last dimension of ``src`` broadcast to ``idx``'s shape: no reshape
    # of ``idx``, which would make inductor write the indices to memory first
    wide = src.expand(*idx.shape[:-1], src.shape[0]) if idx.dim() > 1 else src
    return torch.gather(wide, -1, idx.to(torch.int64))


def take_columns(src: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
    """``src[:, cols]`` for a 2-D ``src`` (:func:`take` along the columns)."""
    index = cols.to(torch.int64)[None, :].expand(src.shape[0], -1)
    return torch.gather(src, 1, index)


def check_finite(points: torch.Tensor) -> None:
    """Raise a ``ValueError`` that says so when ``points`` hold NaN or inf (a host sync)."""
    if not bool(torch.isfinite(points).all()):
        raise ValueError("positions are not finite (NaN or inf): the system blew up "
                         "(is dt too large for the stiffness?)")


def cell_ids(points: torch.Tensor, radius: float, replicas: int = 1
             ) -> tuple[torch.Tensor, int, int]:
    """The cell of each of ``(P, 2)`` points (cells ``radius / CELLS_PER_CUTOFF`` wide):
    ``(cid, ncx, ncy)``, ``cid`` int32 row major (``x + ncx y``) on an ``ncx x ncy`` grid.

    With ``replicas = B > 1`` the points are ``B`` equal contiguous blocks (one per
    replica), and each block is gridded on its own: from its own lower left corner, as if
    it were alone, its cells then shifted by whole cells into its own tile of a square
    grid of tiles (:func:`replica_tiles`). So a replica's cells, their order and the
    points in them are those of the replica alone: a build of any set of replicas gives
    each replica's rows exactly as its build alone does (the per-replica rebuilds of
    :meth:`VerletList.update` rely on it). Points that are not finite raise
    :func:`check_finite`'s error (they make the grid's extent NaN or inf, which the
    extent's check catches: no pass of its own). The C build computes the same ids
    (:func:`torchrings.native.cell_ids`)."""
    cell = float(radius) / CELLS_PER_CUTOFF
    B = int(replicas)
    if B > 1:  # each block from its own corner
        blocks = points.reshape(B, points.shape[0] // B, 2)
        fxy = torch.floor((blocks - blocks.amin(dim=1, keepdim=True)) / cell).view(-1, 2)
    else:
        fxy = torch.floor((points - points.min(dim=0).values) / cell)
    ncx, ncy, tile_w, tile_h, cols = cell_grid(fxy.max(dim=0).values.tolist(), cell, B,
                                               points)
    cxy = fxy.to(torch.int32)
    if B > 1:  # each replica's cells into its tile (whole cells: exact)
        b = torch.arange(B, device=points.device, dtype=torch.int32)
        tile = torch.stack([(b % cols) * tile_w, (b // cols) * tile_h], dim=1)
        cxy = (cxy.view(B, -1, 2) + tile[:, None, :]).view(-1, 2)
    return cxy[:, 0] + ncx * cxy[:, 1], ncx, ncy


def cell_grid(top: list[float], cell: float, replicas: int, points: torch.Tensor
              ) -> tuple[int, int, int, int, int]:
    """The grid of :func:`cell_ids` whose replicas' largest cell indices are ``top``
    (x, y): ``(ncx, ncy, tile_w, tile_h, cols)``, tiles ``tile_w x tile_h`` cells apart in
    ``cols`` columns; a clear error where the ids would not fit int32 (a particle far
    away) or ``points`` are not finite (which make ``top`` NaN or inf)."""
    # checked before the int32 cast, which would wrap
    if not (top[0] < 1 << 31 and top[1] < 1 << 31):
        check_finite(points)
        raise ValueError(f"points spread over {top[0] + 1:.3g} x {top[1] + 1:.3g} cells of "
                         f"width {cell:g}: too many for int32 cell ids (a particle far away "
                         "or not finite: has the system blown up?)")
    wx, wy = int(top[0]) + 1, int(top[1]) + 1
    cols, rows, gap = replica_tiles(replicas)
    ncx, ncy = cols * (wx + gap) - gap, rows * (wy + gap) - gap
    if ncx * ncy >= 1 << 31:
        raise ValueError(f"{ncx} x {ncy} cells of width {cell:g}: too many for int32 cell "
                         "ids (are the points spread over a huge area?)")
    return ncx, ncy, wx + gap, wy + gap, cols


#: Empty cells between two replicas' tiles of :func:`cell_ids` (more than a stencil's
#: reach, so that no stencil run of one replica holds a cell of another).
TILE_GAP = CELLS_PER_CUTOFF + 1


def replica_tiles(replicas: int) -> tuple[int, int, int]:
    """``(columns, rows, gap)`` of :func:`cell_ids`' square grid of replica tiles (tile
    ``b`` at column ``b % columns``, row ``b // columns``; ``gap`` empty cells between
    tiles). One replica: one tile, no gap (the plain grid)."""
    if replicas <= 1:
        return 1, 1, 0
    cols = int(math.ceil(math.sqrt(replicas)))
    return cols, -(-replicas // cols), TILE_GAP


def cell_sort(points: torch.Tensor, radius: float, replicas: int = 1
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor,
                         torch.Tensor]:
    """Sort ``(P, 2)`` points by cell (:func:`cell_ids`).

    Returns ``(order, sorted_points, sorted_cell, shape, starts, ends)``: the stable
    cell-sorted order (int64), the points in that order, their cell ids (int32, row
    major), ``shape = (ncx, ncy)`` (int64 tensor) and the first and one-past-last sorted
    position of each cell (int32). The first half of :func:`cell_runs` (``replicas`` as
    in :func:`cell_ids`).
    """
    cid, ncx, ncy = cell_ids(points, radius, replicas)
    scid, order = torch.sort(cid, stable=True)
    counts = torch.bincount(cid, minlength=ncx * ncy)
    ends = torch.cumsum(counts, 0).to(torch.int32)
    starts = ends - counts.to(torch.int32)
    shape = torch.tensor([ncx, ncy], dtype=torch.int64, device=points.device)
    return order, points.index_select(0, order), scid, shape, starts, ends


def stencil_runs(sorted_cell: torch.Tensor, shape: torch.Tensor, starts: torch.Tensor,
                 ends: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(start, length)`` (int32, ``(2 CELLS_PER_CUTOFF + 1, P)``): the runs of the sorted
    order that hold the cells of each stencil row of each sorted point. The second half of
    :func:`cell_runs`; pure integer arithmetic (compiled by the compiled build)."""
    reach = CELLS_PER_CUTOFF
    ncx, ncy = shape[0].to(torch.int32), shape[1].to(torch.int32)
    scy = torch.div(sorted_cell, ncx, rounding_mode="floor")
    scx = sorted_cell - scy * ncx
    left = (scx - reach).clamp(min=0)
    right = torch.minimum(scx + reach, ncx - 1)
    dys = torch.arange(-reach, reach + 1, device=sorted_cell.device, dtype=torch.int32)
    ry = scy[None, :] + dys[:, None]  # (stencil rows, P)
    inside = (ry >= 0) & (ry < ncy)
    ry = torch.minimum(ry.clamp(min=0), ncy - 1) * ncx
    start = take(starts, left[None, :] + ry)
    length = torch.where(inside, take(ends, right[None, :] + ry) - start, 0)
    return start, length


def cell_runs(points: torch.Tensor, radius: float,
              runs: Callable[..., tuple[torch.Tensor, torch.Tensor]] = stencil_runs,
              replicas: int = 1
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Sort ``(P, 2)`` points by cell; return ``(order, sx, sy, start, length)``.

    Cells are ``radius / CELLS_PER_CUTOFF`` wide. ``order`` (int32) is the cell-sorted
    order, ``sx, sy`` the sorted coordinates and ``start, length`` (int32,
    ``(2 CELLS_PER_CUTOFF + 1, P)``, sorted order) the runs of the sorted order that hold
    the cells of each stencil row of each point (:func:`cell_sort`, then ``runs``:
    :func:`stencil_runs` or its compiled form; both in C, :func:`torchrings.native.cell_runs`,
    where :func:`torchrings.native.build_active`: the same integers and coordinates).
    Used by :func:`neighbor_pairs` and by the compiled build (:mod:`torchrings.step_table`).
    ``replicas``: the points are that many equal blocks, each gridded alone
    (:func:`cell_ids`); the coordinates are the points' own, never shifted.
    """
    if native.build_active(points):  # the same sort and runs in C
        return native.cell_runs(points, radius, replicas)
    order, sp, scid, shape, starts, ends = cell_sort(points, radius, replicas)
    start, length = runs(scid, shape, starts, ends)
    return (order.to(torch.int32), sp[:, 0].contiguous(), sp[:, 1].contiguous(),
            start.contiguous(), length.to(torch.int32).contiguous())


def neighbor_pairs(points: torch.Tensor, cutoff: float, ring_size: int | None = None,
                   replicas: int = 1
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """All ordered pairs ``(i, j)``, ``i != j``, with ``|x_i - x_j| <= cutoff``.

    Args:
        points: ``(P, 2)`` coordinates.
        cutoff: pair distance that enters the list.
        ring_size: if given, points are particles of rings of this size (ring
            ``i // ring_size``) and bonded neighbours (same ring, adjacent index) are
            excluded.
        replicas: the points are that many equal contiguous blocks (replicas), each
            searched on its own grid (:func:`cell_ids`); no pair joins two blocks.

    Returns:
        ``(i, j, d2, group)``: int32 ``i``, ``j``, the squared distance ``d2`` (dtype of
        ``points``) and a non-decreasing int32 ``group`` (the cell-sorted position of
        ``i``). Pairs of one ``i`` are contiguous; the order is a pure function of
        ``points``.
    """
    P = points.shape[0]
    device = points.device
    pts = points.detach()
    empty = torch.empty(0, dtype=torch.int32, device=device)
    if P == 0:
        return empty, empty, pts.new_empty(0), empty
    order, sx, sy, start, length = cell_runs(pts, cutoff, replicas=replicas)
    seg_lo = start.T.contiguous()  # (P, rows): the runs of each point, contiguous
    seg_len = length.T.to(torch.int64).contiguous()
    cut2 = cutoff * cutoff

    per_point = seg_len.sum(1)
    out_i, out_j, out_d = [], [], []
    for c0 in range(0, P, BUILD_CHUNK):
        c1 = min(P, c0 + BUILD_CHUNK)
        lens = seg_len[c0:c1].reshape(-1)
        csum = torch.cumsum(lens, 0)
        total = int(csum[-1])
        owner = torch.repeat_interleave(lens, output_size=total)  # segment of each candidate
        off = seg_lo[c0:c1].reshape(-1) - (csum - lens).to(torch.int32)
        cand = torch.arange(total, device=device, dtype=torch.int32).add_(
            off.index_select(0, owner))
        me = torch.repeat_interleave(torch.arange(c0, c1, device=device, dtype=torch.int32),
                                     per_point[c0:c1], output_size=total)
        dx = sx.index_select(0, cand).sub_(sx.index_select(0, me))
        dy_ = sy.index_select(0, cand).sub_(sy.index_select(0, me))
        r2 = dx.mul_(dx).addcmul_(dy_, dy_)
        keep = (r2 <= cut2).nonzero().squeeze(1)
        out_i.append(me.index_select(0, keep))
        out_j.append(cand.index_select(0, keep))
        out_d.append(r2.index_select(0, keep))
    me = torch.cat(out_i) if len(out_i) > 1 else out_i[0]
    cand = torch.cat(out_j) if len(out_j) > 1 else out_j[0]
    d2 = torch.cat(out_d) if len(out_d) > 1 else out_d[0]
    i, j = order.index_select(0, me), order.index_select(0, cand)
    keep = me != cand
    del cand
    if ring_size is not None:
        prev, nxt = _bonded(P, ring_size, device)
        keep &= (j != prev.index_select(0, i)) & (j != nxt.index_select(0, i))
    keep = keep.nonzero().squeeze(1)
    i, j = i.index_select(0, keep), j.index_select(0, keep)
    d2, me = d2.index_select(0, keep), me.index_select(0, keep)
    return i, j, d2, me


_BONDED: dict = {}


def _bonded(P: int, n: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices of the previous and next particle of each particle of rings of ``n``."""
    key = (P, n, str(device))
    if key not in _BONDED:
        if len(_BONDED) > 8:
            _BONDED.clear()
        k = torch.arange(P, device=device)
        base = k - torch.remainder(k, n)
        _BONDED[key] = ((base + torch.remainder(k - 1 - base, n)).to(torch.int32),
                        (base + torch.remainder(k + 1 - base, n)).to(torch.int32))
    return _BONDED[key]


def ring_of(P: int, n: int, device: torch.device) -> torch.Tensor:
    """Ring index ``k // n`` of each of ``P`` particles (cached)."""
    key = (P, n, str(device), "ring")
    if key not in _BONDED:
        if len(_BONDED) > 8:
            _BONDED.clear()
        _BONDED[key] = torch.div(torch.arange(P, device=device, dtype=torch.int32), n,
                                 rounding_mode="floor")
    return _BONDED[key]


def _row_ranks(group: torch.Tensor, P: int) -> torch.Tensor:
    """Rank of each pair within its (contiguous) group."""
    per = torch.bincount(group, minlength=P)
    first = torch.cumsum(per, 0) - per
    return torch.arange(group.shape[0], device=group.device) - first[group]


def pairs_to_table(i: torch.Tensor, j: torch.Tensor, P: int, width: int,
                   rank: torch.Tensor | None = None, group: torch.Tensor | None = None
                   ) -> torch.Tensor:
    """The padded ``(P, width)`` int64 table (rows ascending, sentinel ``P``) of pairs."""
    if rank is None:
        rank = _row_ranks(group, P)
    table = torch.full((P, max(width, 1)), P, dtype=torch.int64, device=i.device)
    table.view(-1).index_put_((i.to(torch.int64) * table.shape[1] + rank,), j.to(torch.int64))
    return torch.sort(table, dim=1).values


def radius_table(points: torch.Tensor, cutoff: float, capacity: int = 0,
                 ring_size: int | None = None) -> tuple[torch.Tensor, int]:
    """All pairs within ``cutoff`` of each point, as a padded ``(P, K)`` table.

    Args:
        points: ``(P, 2)`` coordinates.
        cutoff: pair distance ``|x_i - x_k| <= cutoff`` that enters the table.
        capacity: minimum row width ``K``; the table is widened when some point
            has more neighbours (never silently dropping a pair).
        ring_size: if given, points are particles of rings of this size (ring
            ``i // ring_size``) and bonded neighbours (same ring, adjacent index)
            are excluded.

    Returns:
        ``(table, max_count)``: table ``(P, K)`` int64 with ``K = max(capacity,
        max_count)``, each row sorted ascending, padded with the sentinel ``P``;
        ``max_count`` the largest number of neighbours of any point.
    """
    P = points.shape[0]
    if P == 0:
        return torch.empty(0, max(capacity, 1), dtype=torch.int64,
                           device=points.device), 0
    i, j, _, group = neighbor_pairs(points, cutoff, ring_size)
    count = torch.bincount(i, minlength=P)
    max_count = int(count.max()) if i.numel() else 0
    table = pairs_to_table(i, j, P, max(capacity, max_count, 1), group=group)
    return table, max_count


def brute_force_table(points: torch.Tensor, cutoff: float,
                      ring_size: int | None = None) -> list[set[int]]:
    """O(P^2) reference: the neighbour set of each point (for tests)."""
    P = points.shape[0]
    d = torch.cdist(points.double(), points.double())
    ok = d <= cutoff
    ok.fill_diagonal_(False)
    if ring_size is not None:
        i = torch.arange(P)
        same = (i[:, None] // ring_size) == (i[None, :] // ring_size)
        gap = torch.remainder(i[None, :] - i[:, None], ring_size)
        ok &= ~(same & ((gap == 1) | (gap == ring_size - 1)))
    return [set(torch.nonzero(row).flatten().tolist()) for row in ok]


def table_sets(table: torch.Tensor) -> list[set[int]]:
    """The neighbour set of each row of a padded table (for tests)."""
    P = table.shape[0]
    return [set(v for v in row.tolist() if v < P) for row in table.cpu()]


def worst_of(values: list[float]) -> float:
    """The largest of per-replica ``values``, NaN if any is NaN (Python's ``max`` would
    skip a NaN that is not first, and a blown-up replica would go unnoticed)."""
    return float("nan") if any(v != v for v in values) else max(values)


def _roots(d2: torch.Tensor) -> list[float]:
    """The square roots of the ``(B,)`` squared displacements ``d2``, in double precision
    on the host (one sync; the same wherever the policy reads them)."""
    return [v ** 0.5 for v in d2.tolist()]


class VerletList:
    """A Verlet list with a skin over the particles of a :class:`RingState`, and its
    rebuild policy.

    Holds the pairs within ``cutoff + skin`` at the last build; it must be rebuilt
    before some particle has moved more than ``skin / 2`` since then. ``capacity`` (the
    row width K of :attr:`table`) only grows, so that shapes change rarely.

    With batched replicas each replica has its own list (its own list positions, age and
    displacement; the replicas are gridded apart, :func:`cell_ids`): it is rebuilt when
    one of *its* particles has moved ``skin/2``, together with the replicas that have
    moved more than :data:`REBUILD_ALONG` of that, while the others keep theirs.

    The policy (:meth:`update`, called before each step, and :meth:`record`, after it):
    with ``check_every = 1`` each replica's displacement from its list positions (which
    the step computes anyway) is read every step and its list rebuilt when it exceeds
    ``skin/2``.
    With ``check_every > 1`` (no host sync per step) the largest displacement and the
    largest per-step motion since the last check are kept on the device; the check
    after next is planned from the last seen speed (times :data:`SPEED_MARGIN`) so that
    no particle leaves ``skin/2`` unnoticed, and if one did anyway a ``RuntimeError`` is
    raised (never a silently missed pair).

    The skin (one for all replicas) may adapt (``target_steps > 0``): every
    :data:`SKIN_WINDOW` lists per replica (and at least :data:`SKIN_WINDOW_STEPS` steps
    per replica) the mean
    number of steps a list lasted, ``T``, is compared with ``target_steps`` and the skin
    for the next lists becomes ``skin (target_steps / T)^(1/4)`` (rounded to
    :data:`SKIN_QUANTUM`, kept within ``skin_range``, changed only when it moves by more
    than :data:`SKIN_HYSTERESIS`, twice that against the direction of its last move).
    The damped power converges in a few windows whether particles move ballistically
    (``T`` grows as the skin) or diffusively (as its square). The choice depends on the
    trajectory only, never on timings, so a run stays deterministic; the rebuild
    criterion is the same (``skin/2`` of the list in use), so no pair is missed at any
    skin. After :data:`SKIN_CHANGES_MAX` changes the skin stays where it is.

    Attributes:
        cutoff: interaction range (``max(sigma, l_adh, l_Lambda)``).
        skin: Verlet skin.
        ring_size: particles per ring (for the bonded exclusion).
        capacity: current row width K (grown with ``growth`` headroom on overflow).
        growth: factor of headroom given when the capacity grows.
        check_every: steps between rebuild checks, at most (see above).
        reference: the ``(R, n, 2)`` list positions (each replica's at its last build).
        n_systems: replicas of the last build (equal contiguous blocks of rings).
        pair_i, pair_j, pair_d2, pair_group: the compact pair list of the last build
            (see :func:`neighbor_pairs`); ``counts`` the neighbours of each particle.
        n_builds, n_replica_builds, n_grows: builds so far (each of some replicas or
            all), replica lists built so far, capacity growths so far.
        since_check, next_check, speed: steps since the last check, steps from it to the
            next one, the largest per-step motion seen at the last check.
        disp2, disp_for: each replica's largest squared displacement of the positions
            ``disp_for`` from its list positions (``(B,)``, from the step); ``disp``
            their roots as floats (read each step with ``check_every = 1``).
        dmax2, vmax2: ``check_every > 1``: each replica's largest squared displacement
            and per-step motion since the last check (``(B,)`` on the device), or None.
        target_steps, skin_range: the adaptive skin's target list life in steps (0: the
            skin is fixed) and its bounds.
        steps, age: steps recorded; steps taken with each replica's current list (a
            list; setting an int sets every replica's). window: ``[steps, lists, last,
            changes]``: the replica lists' steps and number retired since the skin was
            last reconsidered,
            the sign of its last move (0: none yet) and the number of changes so far.
    """

    def __init__(self, cutoff: float, skin: float, ring_size: int, capacity: int = 0,
                 growth: float = 1.25, check_every: int = 1, target_steps: int = 0,
                 skin_range: tuple[float, float] = SKIN_RANGE) -> None:
        if not skin > 0:
            raise ValueError(f"skin = {skin} is invalid: allowed range is skin > 0")
        if check_every < 1:
            raise ValueError(f"check_every = {check_every} is invalid: allowed range is >= 1")
        if target_steps < 0:
            raise ValueError(f"skin_steps = {target_steps} is invalid: allowed range is >= 0 "
                             "(0: a fixed skin)")
        self.cutoff = float(cutoff)
        self.skin = float(skin)
        self.ring_size = int(ring_size)
        self.capacity = int(capacity)
        self.growth = float(growth)
        self.check_every = int(check_every)
        self.reference: torch.Tensor | None = None
        self.n_builds = 0
        self.n_grows = 0
        self.n_particles = 0
        self.pair_i = self.pair_j = self.pair_d2 = self.pair_group = None
        self.counts: torch.Tensor | None = None
        self._table: torch.Tensor | None = None
        self._pending: tuple[torch.Tensor, int] | None = None
        self.since_check = 0
        self.next_check = 1
        self.speed = 0.0
        self.disp2: torch.Tensor | None = None
        self.disp: float | None = None
        self.disp_for: torch.Tensor | None = None
        self.dmax2: torch.Tensor | None = None
        self.vmax2: torch.Tensor | None = None
        self.target_steps = int(target_steps)
        # the range holds the first skin, so that a move to grow never shrinks it
        self.skin_range = (min(float(skin_range[0]), self.skin),
                           max(float(skin_range[1]), self.skin))
        self.steps = 0
        self.n_systems = 1
        self.n_replica_builds = 0
        self._built_at: list[int] = [0]
        self.window = [0, 0, 0, 0]

    def __repr__(self) -> str:
        return (f"VerletList(cutoff={self.cutoff}, skin={self.skin}, ring_size="
                f"{self.ring_size}, capacity={self.capacity}, n_builds={self.n_builds})")

    @property
    def radius(self) -> float:
        return self.cutoff + self.skin

    @property
    def table(self) -> torch.Tensor | None:
        """The padded ``(P, capacity)`` int64 table of the last build (rows ascending,
        sentinel ``P``); made on first access after a build."""
        self.ensure_pairs()
        if self._table is None and self.pair_i is not None:
            self._table = pairs_to_table(self.pair_i, self.pair_j, self.n_particles,
                                         self.capacity, group=self.pair_group)
        return self._table

    def build(self, positions: torch.Tensor, system: torch.Tensor, n_systems: int) -> None:
        """Rebuild from ``(R, n, 2)`` positions of ``n_systems`` replicas (each gridded
        alone: :func:`cell_ids`)."""
        self._search(positions, system, n_systems)
        self.reference = positions.detach().clone()
        self._built(None, n_systems)

    def mark_built(self, positions: torch.Tensor, system: torch.Tensor, n_systems: int,
                   replicas: list[int] | None = None) -> None:
        """Record a build done elsewhere (the compiled step table) at ``positions``; the
        pair list and :attr:`table` of these positions are then searched on first use.
        ``replicas``: only those were rebuilt (their list positions become
        ``positions``'; the others' stay)."""
        self.pair_i = self.pair_j = self.pair_d2 = self.pair_group = None
        self.counts = self._table = None
        x = positions.detach()
        if replicas is None or self.reference is None:
            self.reference = x.clone()
        else:
            rep = torch.tensor(replicas, device=x.device)
            self.reference.view(n_systems, -1, *x.shape[1:]).index_copy_(
                0, rep, x.view(n_systems, -1, *x.shape[1:]).index_select(0, rep))
        self._pending = (system, n_systems)
        self._built(replicas, n_systems)

    def _built(self, replicas: list[int] | None, n_systems: int) -> None:
        """Count a build of ``replicas`` (None: all ``n_systems``) and restart their lists'
        ages and the motion kept since the last build."""
        self.n_builds += 1
        if replicas is None or len(self._built_at) != n_systems:
            self._built_at = [self.steps] * n_systems
            self.n_replica_builds += n_systems
        else:
            for b in replicas:
                self._built_at[b] = self.steps
            self.n_replica_builds += len(replicas)
        self.n_systems = n_systems
        self._forget_motion()

    @property
    def age(self) -> list[int]:
        """Steps taken with each replica's current list (one entry per replica)."""
        return [self.steps - b for b in self._built_at]

    @age.setter
    def age(self, value: int | list[int]) -> None:
        ages = [int(value)] * max(len(self._built_at), 1) if isinstance(value, int) else value
        self._built_at = [self.steps - int(a) for a in ages]

    def ensure_pairs(self) -> None:
        """Search the pairs of the last :meth:`mark_built` positions if not done yet."""
        if self.pair_i is None and self._pending is not None and self.reference is not None:
            self._search(self.reference, *self._pending)

    def _search(self, positions: torch.Tensor, system: torch.Tensor, n_systems: int) -> None:
        R, n, _ = positions.shape
        pts = positions.detach()
        P = R * n
        self.pair_i = self.pair_j = self.pair_d2 = self.pair_group = None  # free first
        self._table = None
        self._pending = None
        check_finite(pts)
        i, j, d2, group = neighbor_pairs(pts.reshape(P, 2), self.radius, ring_size=n,
                                         replicas=n_systems)
        counts = torch.bincount(i, minlength=P)
        max_count = int(counts.max()) if i.numel() else 0
        if max_count > self.capacity:
            if self.capacity:
                self.n_grows += 1
            self.capacity = max(max_count, int(math.ceil(max_count * self.growth)))
        self.capacity = max(self.capacity, 1)
        self.pair_i, self.pair_j, self.pair_d2, self.pair_group = i, j, d2, group
        self.counts = counts
        self.n_particles = P
        self._table = None

    def max_displacement(self, positions: torch.Tensor) -> torch.Tensor:
        """Largest particle displacement since the last build (a 0-d tensor)."""
        return (positions - self.reference).norm(dim=-1).max()

    def replica_d2(self, d2: torch.Tensor) -> torch.Tensor:
        """``(B,)`` per-replica maxima of per-ring (or per-particle) squared displacements
        ``d2`` of the ``B`` replicas of the last build (contiguous, equal blocks)."""
        return d2.reshape(self.n_systems, -1).amax(1)

    # ------------------------------------------------------------------ rebuild policy
    def _forget_motion(self) -> None:
        self.disp2 = self.disp = None
        self.dmax2 = self.vmax2 = None

    def _adapt_skin(self, replicas: list[int] | None = None) -> None:
        """Before a rebuild that the policy asked for: retire the current lists of
        ``replicas`` (None: all) into the window and, once the window holds
        :data:`SKIN_WINDOW` lists and :data:`SKIN_WINDOW_STEPS` steps per replica, choose
        the skin of the next ones (see the class docstring)."""
        if not self.target_steps or self.window[3] >= SKIN_CHANGES_MAX:
            return
        ages = self.age
        retired = ages if replicas is None else [ages[b] for b in replicas]
        B = len(ages)
        self.window[0] += sum(retired)
        self.window[1] += len(retired)
        if self.window[1] < SKIN_WINDOW * B or self.window[0] < SKIN_WINDOW_STEPS * B:
            return
        life = self.window[0] / self.window[1]
        self.window[:2] = [0, 0]
        last = self.window[2]
        lo, hi = self.skin_range
        factor = (self.target_steps / max(life, 1.0)) ** 0.25
        move = 1 if factor > 1.0 else -1
        if abs(factor - 1.0) <= SKIN_HYSTERESIS * (2 if move == -last else 1):
            return
        want = round(min(hi, max(lo, round(self.skin * factor / SKIN_QUANTUM)
                                 * SKIN_QUANTUM)), 6)
        if want != self.skin:
            self.skin = want
            self.window[2] = move
            self.window[3] += 1

    def is_built_for(self, positions: torch.Tensor) -> bool:
        """True when the list was built, for positions of this shape."""
        return self.reference is not None and self.reference.shape == positions.shape

    def displacements(self, positions: torch.Tensor) -> list[float]:
        """Largest displacement of ``positions`` since the last build, per replica (from
        the step's ``d2`` when it was recorded for them, else computed as the step does
        it: a host sync; so a resumed run's first check is the uninterrupted run's)."""
        if self.disp is not None and self.disp_for is positions:
            return self.disp
        if self.disp2 is not None and self.disp_for is positions:
            return _roots(self.disp2)
        d = positions - self.reference
        return _roots(self.replica_d2((d * d).sum(-1)))

    def record(self, before: torch.Tensor, after: torch.Tensor, d2: torch.Tensor
               ) -> list[float] | None:
        """After a step from ``before`` to ``after``: keep ``d2``, the ``(B,)`` largest
        squared displacement of each replica of ``after`` from the list positions (as
        the step computes it).

        With ``check_every = 1`` returns their roots (one host sync per step, which the
        rebuild check needs anyway); otherwise updates the device-side interval maxima
        (no sync) and returns None.
        """
        self.disp2, self.disp_for = d2, after
        self.disp = None
        self.steps += 1
        if self.check_every > 1:
            dx = after - before
            v2 = self.replica_d2((dx * dx).sum(-1))
            self.dmax2 = d2 if self.dmax2 is None else torch.maximum(self.dmax2, d2)
            self.vmax2 = v2 if self.vmax2 is None else torch.maximum(self.vmax2, v2)
            return None
        self.disp = _roots(d2)
        return self.disp

    def _due(self, reach: list[float], half: float) -> list[int] | None:
        """The replicas to rebuild when one's ``reach`` (its displacement, plus a step's
        margin at sparse checks) has passed ``half``: those past ``REBUILD_ALONG * half``
        too, and when they are :data:`REBUILD_MOST` of all, those past
        ``REBUILD_MOST_ALONG * half`` (None: all of them)."""
        due = [b for b, r in enumerate(reach) if r > REBUILD_ALONG * half]
        if len(due) >= REBUILD_MOST * len(reach):
            low = min(REBUILD_MOST_ALONG, REBUILD_ALONG) * half
            due = [b for b, r in enumerate(reach) if r > low]
        return None if len(due) == len(reach) else due

    def update(self, positions: torch.Tensor, rebuild: Callable[..., None],
               max_motion: float, diverged: Callable[[float | None], None],
               stale: bool = False) -> None:
        """Before a step at ``positions``: call ``rebuild(replicas=...)`` (which builds
        this list, by :meth:`build` or :meth:`mark_built`) when the policy says so, with
        the replicas whose lists must be rebuilt (None: all).

        Each replica's list lasts until one of *its* particles has moved ``skin/2``:
        a replica whose particles stayed is not rebuilt with the one whose particle
        moved, except where it is close to its own limit too (:data:`REBUILD_ALONG`).

        ``max_motion``: the largest per-step motion of a stable run; a larger one seen
        at a sparse check, or a non-finite displacement, calls ``diverged(motion)``
        (``None`` when not finite), which should raise. ``stale``: the caller's tables
        are gone (rebuild now, as for a list never built).
        """
        if stale or not self.is_built_for(positions):
            rebuild(replicas=None)
            self.since_check = 0
            self.next_check = self._safe_steps(0.0)
            return
        self.since_check += 1
        if self.since_check < self.next_check:
            return
        self.since_check = 0
        half = 0.5 * self.skin
        if self.check_every == 1:
            disps = self.displacements(positions)
            if worst_of(disps) > half:  # NaN: the step's own check raises
                due = self._due(disps, half)
                self._adapt_skin(due)
                rebuild(replicas=due)
            return
        # sparse checks: every step since the last check must have kept within skin/2
        worsts = _roots(self.dmax2) if self.dmax2 is not None else [0.0]
        speeds = _roots(self.vmax2) if self.vmax2 is not None else [0.0]
        self.dmax2 = self.vmax2 = None
        disps = self.displacements(positions)
        worst, speed, disp = worst_of(worsts), worst_of(speeds), worst_of(disps)
        if not (worst == worst and disp == disp):  # a position is not finite
            diverged(None)
        if not speed <= max_motion:
            diverged(speed if speed == speed else None)
        if max(worst, disp) > half:
            raise RuntimeError(
                f"a particle moved {max(worst, disp):.3f} > skin/2 = {half} from the list "
                f"positions between two checks (check_every = {self.check_every}): pairs may "
                "have been missed; use a larger skin or a smaller check_every")
        self.speed = speed
        if len(speeds) != len(disps):  # no motion kept since the build: one 0 for all
            speeds = speeds * len(disps)
        reach = [d + SPEED_MARGIN * v for d, v in zip(disps, speeds, strict=True)]
        if worst_of(reach) > half:  # the next step might leave the skin
            due = self._due(reach, half)
            self._adapt_skin(due)
            rebuild(replicas=due)
            disp = 0.0 if due is None else max(
                [d for b, d in enumerate(disps) if b not in due], default=0.0)
        self.next_check = self._safe_steps(disp)

    def _safe_steps(self, disp: float) -> int:
        """Steps until the next check: at most ``check_every``, and few enough that at the
        last seen speed (with margin) no particle leaves skin/2 before it."""
        if self.check_every == 1:
            return 1
        if self.speed <= 0.0:
            return 1 if self.n_builds <= 1 else self.check_every
        room = (0.5 * self.skin - disp) / (SPEED_MARGIN * self.speed)
        return max(1, min(self.check_every, int(room)))

    def bookkeeping(self) -> dict[str, object]:
        """What a checkpoint needs to rebuild the same table shape and continue the
        policy: the capacity, the build counts, each replica's list age and the skin's
        window."""
        return {"capacity": int(self.capacity), "n_builds": int(self.n_builds),
                "n_grows": int(self.n_grows), "age": [int(a) for a in self.age],
                "replica_builds": int(self.n_replica_builds),
                "skin_window": [int(v) for v in self.window]}
