"""Neighbour search: a sort-based cell list feeding a padded Verlet table.

The table has a static shape ``(P, K)`` with sentinel index ``P`` in unused slots
(as in JAX-MD and HOOMD). It is a *full* list (each pair appears in both rows), so
forces are gathered row-wise with no scatter: deterministic and free of atomics.
Rows are sorted by neighbour index, so a table is a pure function of the positions
it was built from. Building costs O(P) time and memory (particles are processed in
chunks; the cell grid covers only the occupied box).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

#: Particles processed per chunk when building (bounds the build's memory).
BUILD_CHUNK = 1 << 15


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
    device = points.device
    pts = points.detach()
    if P == 0:
        return torch.empty(0, max(capacity, 1), dtype=torch.int64, device=device), 0
    cell = float(cutoff)
    lo = pts.min(dim=0).values
    span = pts.max(dim=0).values - lo
    ncx, ncy = (int(v) for v in (torch.floor(span / cell).long() + 1).tolist())
    cxy = torch.floor((pts - lo) / cell).long()
    cx = cxy[:, 0].clamp_(0, ncx - 1)
    cy = cxy[:, 1].clamp_(0, ncy - 1)
    cid = cx + ncx * cy
    order = torch.argsort(cid, stable=True)
    counts = torch.bincount(cid, minlength=ncx * ncy)
    starts = torch.cumsum(counts, 0) - counts
    C = int(counts.max())
    slot = torch.arange(C, device=device)
    cut2 = cutoff * cutoff
    offsets = [(dx, dy) for dy in (-1, 0, 1) for dx in (-1, 0, 1)]

    rows: list[torch.Tensor] = []
    max_count = 0
    for c0 in range(0, P, BUILD_CHUNK):
        sl = slice(c0, min(P, c0 + BUILD_CHUNK))
        me = torch.arange(sl.start, sl.stop, device=device)
        cands, masks = [], []
        for dx, dy in offsets:
            nx, ny = cx[sl] + dx, cy[sl] + dy
            inside = (nx >= 0) & (nx < ncx) & (ny >= 0) & (ny < ncy)
            ncid = (nx.clamp(0, ncx - 1) + ncx * ny.clamp(0, ncy - 1))
            cnt = torch.where(inside, counts[ncid], 0)
            pos = (starts[ncid][:, None] + slot[None, :]).clamp_(max=P - 1)
            cand = order[pos]
            ok = slot[None, :] < cnt[:, None]
            cands.append(cand)
            masks.append(ok)
        cand = torch.cat(cands, dim=1)
        ok = torch.cat(masks, dim=1)
        d = pts[cand] - pts[sl][:, None, :]
        ok &= (d * d).sum(-1) <= cut2
        ok &= cand != me[:, None]
        if ring_size is not None:
            same = torch.div(cand, ring_size, rounding_mode="floor") == \
                torch.div(me, ring_size, rounding_mode="floor")[:, None]
            gap = torch.remainder(cand - me[:, None], ring_size)
            ok &= ~(same & ((gap == 1) | (gap == ring_size - 1)))
        key = torch.where(ok, cand, P)
        key = torch.sort(key, dim=1).values
        cnt = int(ok.sum(1).max()) if ok.numel() else 0
        max_count = max(max_count, cnt)
        rows.append(key)
    width = max(capacity, max_count, 1)
    table = torch.full((P, width), P, dtype=torch.int64, device=device)
    for c0, key in zip(range(0, P, BUILD_CHUNK), rows):
        w = min(width, key.shape[1])
        table[c0:c0 + key.shape[0], :w] = key[:, :w]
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


@dataclass
class VerletList:
    """A Verlet list with a skin over the particles of a :class:`RingState`.

    Holds the pairs within ``cutoff + skin`` at the last build; it is rebuilt when
    some particle has moved more than ``skin / 2`` since then. ``capacity`` (the row
    width K) only grows, so compiled code sees few distinct shapes.

    Attributes:
        cutoff: interaction range (``max(sigma, l_adh, l_Lambda)``).
        skin: Verlet skin.
        ring_size: particles per ring (for the bonded exclusion).
        capacity: current row width K (grown with ``growth`` headroom on overflow).
        growth: factor of headroom given when the capacity grows.
    """

    cutoff: float
    skin: float
    ring_size: int
    capacity: int = 0
    growth: float = 1.25
    table: torch.Tensor | None = None
    reference: torch.Tensor | None = None
    n_builds: int = 0
    n_grows: int = 0

    def __post_init__(self) -> None:
        if not self.skin > 0:
            raise ValueError(f"skin = {self.skin} is invalid: allowed range is skin > 0")

    @property
    def radius(self) -> float:
        return self.cutoff + self.skin

    def build(self, positions: torch.Tensor, system: torch.Tensor, n_systems: int) -> None:
        """Rebuild from ``(R, n, 2)`` positions (replicas placed apart)."""
        R, n, _ = positions.shape
        pts = positions.detach()
        if n_systems > 1:
            pts = pts + replica_offsets(pts, system, n_systems, 4.0 * self.radius)[:, None, :]
        table, max_count = radius_table(pts.reshape(R * n, 2), self.radius, self.capacity,
                                        ring_size=n)
        if max_count > self.capacity:
            if self.capacity:
                self.n_grows += 1
            self.capacity = max(max_count, int(math.ceil(max_count * self.growth)))
            pad = self.capacity - table.shape[1]
            table = torch.nn.functional.pad(table, (0, pad), value=R * n)
        self.table = table
        self.reference = positions.detach().clone()
        self.n_builds += 1

    def max_displacement(self, positions: torch.Tensor) -> torch.Tensor:
        """Largest particle displacement since the last build (a 0-d tensor)."""
        return (positions - self.reference).norm(dim=-1).max()

    def needs_rebuild(self, positions: torch.Tensor) -> bool:
        """True when the list is missing or some particle moved more than skin/2."""
        if self.table is None or self.reference is None:
            return True
        if self.reference.shape != positions.shape:
            return True
        return bool(self.max_displacement(positions) > 0.5 * self.skin)

    def bookkeeping(self) -> dict[str, int]:
        """What a checkpoint needs to rebuild the same table shape."""
        return {"capacity": int(self.capacity), "n_builds": int(self.n_builds),
                "n_grows": int(self.n_grows)}
