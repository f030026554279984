"""Measurements on a ring state (MODEL.md, "Observables").

Everything here is vectorised over rings (no Python loop over rings) and runs on the
device and in the floating dtype of the state (CPU or CUDA, float32 or float64):

- ring centre ``R_j`` = mean of the ring's particle positions;
- ring neighbour relation: rings j, k are neighbours when ``|R_j - R_k| <= P0/2``
  (``= 5 sigma`` for ``n = 10``, ``l0 = sigma``; MODEL.md and the paper's supplement D),
  found with the cell list of :mod:`torchrings.neighbors` on the centres, O(N);
- segregation parameter ``gamma = < n_2/(n_1 + n_2) >`` over the type-1 rings that have at
  least one neighbour;
- type-1 clusters: connected components of type-1 rings under the neighbour relation,
  found by vectorised hooking + pointer jumping (min-label, Shiloach-Vishkin style);
- ``M`` (number-average cluster size, singletons included), ``M_weight``
  (``sum s^2 / sum s``), the largest cluster, ``c_in = N_largest / N_1`` and
  ``c_out = 1 - c_in`` (the binodal of MODEL.md);
- health diagnostics: mean and spread of the signed shoelace ring area and of the ring
  perimeter;
- frame analyses for the figures (not logged during runs): :func:`type1_spanning`, whether
  the largest type-1 cluster spans the arena (percolation at 50:50, paper Fig. 4), and
  :func:`interior_packing_fraction`, the packing fraction away from the soft wall, to set
  beside the nominal ``phi``.

Undefined values (the rule, applied per replica):

- ``gamma`` is NaN when no type-1 ring has a neighbour (``n_gamma == 0``); type-1 rings
  without any neighbour never enter the average (they still count as clusters of one);
- ``M``, ``M_weight``, ``c_in``, ``c_out`` are NaN and ``largest`` is 0 when the replica has
  no type-1 ring.

Replicas of a batched state (``n_systems > 1``) never see each other: the neighbour search
places them apart with :func:`torchrings.neighbors.replica_offsets` and every candidate pair is
re-checked in the original coordinates and for being in the same replica, so that a replica
gives bit-for-bit the same neighbour table as when it is measured alone.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from . import native
from .neighbors import radius_table, replica_offsets
from .params import ModelParams
from .state import RingState

#: Per-replica keys returned by :func:`observables_per_replica` (in this order).
OBSERVABLE_KEYS = (
    "gamma", "n_gamma", "M", "M_weight", "largest", "n_clusters", "N1", "c_in", "c_out",
    "area_mean", "area_std", "perimeter_mean", "perimeter_std",
)
#: Keys holding integer counts (python ``int`` for one system, int64 tensors per replica).
INTEGER_KEYS = ("n_gamma", "largest", "n_clusters", "N1")


# ---------------------------------------------------------------------- per-ring geometry
def ring_centres(positions: torch.Tensor) -> torch.Tensor:
    """Ring centres ``R_j`` = mean of the particle positions, ``(R, n, 2) -> (R, 2)``."""
    return positions.mean(dim=1)


def ring_areas(positions: torch.Tensor) -> torch.Tensor:
    """Signed shoelace area ``A_j`` of each ring, ``(R, n, 2) -> (R,)``.

    Positive for counter-clockwise rings (MODEL.md, "Energy": ``A_j`` is the signed shoelace
    area, particles not included).
    """
    x, y = positions[..., 0], positions[..., 1]
    xn, yn = torch.roll(x, -1, dims=1), torch.roll(y, -1, dims=1)
    return 0.5 * (x * yn - xn * y).sum(dim=1)


def ring_perimeters(positions: torch.Tensor) -> torch.Tensor:
    """Ring perimeter ``sum_i |r_{i+1} - r_i|`` (closed polygon), ``(R, n, 2) -> (R,)``."""
    bonds = torch.roll(positions, -1, dims=1) - positions
    return bonds.norm(dim=-1).sum(dim=1)


def neighbor_cutoff(params: ModelParams) -> float:
    """Ring-neighbour distance ``P0/2`` between centres (MODEL.md, "Observables")."""
    return 0.5 * params.P0


# ---------------------------------------------------------------------- neighbour relation
def ring_neighbor_table(centres: torch.Tensor, cutoff: float,
                        system: torch.Tensor | None = None,
                        n_systems: int = 1) -> torch.Tensor:
    """Rings whose centres lie within ``cutoff`` of each other, as a padded table.

    Uses the sort-based cell list :func:`torchrings.neighbors.radius_table` on the centres
    (O(R)); for several replicas the centres are first placed apart with
    :func:`torchrings.neighbors.replica_offsets`. Every candidate pair is then re-checked with
    ``|R_j - R_k|^2 <= cutoff^2`` in the original coordinates and for ``system[j] ==
    system[k]``, so the result does not depend on the offsets (nor on their float32
    rounding).

    Args:
        centres: ``(R, 2)`` ring centres.
        cutoff: neighbour distance (``P0/2`` in MODEL.md).
        system: ``(R,)`` replica index of each ring (``None``: one system).
        n_systems: number of replicas.

    Returns:
        ``(R, K)`` int64 table, each row the sorted neighbour indices padded with the
        sentinel ``R`` (``K >= 1``). The relation is symmetric and excludes the ring itself.

    Raises:
        ValueError: some centre is NaN or infinite (a diverged state).
    """
    R = centres.shape[0]
    device = centres.device
    c = centres.detach()
    if R == 0:
        return torch.empty(0, 1, dtype=torch.int64, device=device)
    bad = ~torch.isfinite(c).all(dim=1)
    if bool(bad.any()):
        raise ValueError(f"{int(bad.sum())} ring centre(s) are not finite (first: ring "
                         f"{int(torch.nonzero(bad)[0])}); the state has diverged")
    by_system = system is not None  # else one system: nothing to check
    if native.records_active(c):  # the same table, from a cell grid in C
        table = native.ring_contacts(c, cutoff, system, n_systems)
        if table is not None:
            return table
    if system is None:
        system = torch.zeros(R, dtype=torch.int64, device=device)
    pts = c
    if n_systems > 1:
        pts = c + replica_offsets(c, system, n_systems, 4.0 * cutoff + 1.0)
    scale = float(pts.abs().max()) + cutoff
    slack = 16.0 * torch.finfo(c.dtype).eps * scale + 1e-12
    table, _ = radius_table(pts, cutoff + slack)
    valid = table < R
    j = table.clamp(max=R - 1).reshape(-1)
    dx = c[:, 0].index_select(0, j).view(table.shape) - c[:, 0, None]
    dy = c[:, 1].index_select(0, j).view(table.shape) - c[:, 1, None]
    keep = valid & (dx * dx + dy * dy <= cutoff * cutoff)
    if by_system:
        keep &= system.index_select(0, j).view(table.shape) == system[:, None]
    table = torch.where(keep, table.to(torch.int32), R)  # int32 sorts faster
    table = torch.sort(table, dim=1).values
    width = max(int(keep.sum(1).max()), 1)
    return table[:, :width].to(torch.int64)


def neighbor_type_counts(table: torch.Tensor,
                         types: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Neighbours of type 1 and of type 2 of each ring: ``(n_1, n_2)``, each ``(R,)`` int64."""
    pad = torch.cat([types, types.new_zeros(1)])
    nt = pad[table]
    return (nt == 1).sum(dim=1), (nt == 2).sum(dim=1)


def connected_components(table: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
    """Connected components of the ``active`` rings under the relation in ``table``.

    Only edges between two active rings count. Vectorised hooking with full pointer jumping
    (each root hooks onto the smallest root it touches; no Python loop over rings), on the
    device of ``table``.

    Args:
        table: ``(R, K)`` padded symmetric neighbour table (sentinel ``R``).
        active: ``(R,)`` bool, the rings that take part (type 1 for MODEL.md's clusters).

    Returns:
        ``(R,)`` int64 labels: for an active ring the smallest ring index of its component,
        ``-1`` for inactive rings.
    """
    R = table.shape[0]
    device = table.device
    parent = torch.arange(R, device=device)
    if R == 0:
        return parent
    if native.records_active(table):  # the same labels, by union-find in C
        return native.ring_components(table, active)
    act_pad = torch.cat([active, active.new_zeros(1)])
    edge = (table < R) & active[:, None] & act_pad[table]
    u = torch.arange(R, device=device)[:, None].expand_as(table)[edge]
    v = table[edge]
    while True:
        pu, pv = parent[u], parent[v]
        low = torch.minimum(pu, pv)
        new = parent.clone()
        new.scatter_reduce_(0, pu, low, reduce="amin", include_self=True)
        new.scatter_reduce_(0, pv, low, reduce="amin", include_self=True)
        while True:  # pointer jumping until every tree is a star
            jumped = new[new]
            if torch.equal(jumped, new):
                break
            new = jumped
        if torch.equal(new, parent):
            break
        parent = new
    return torch.where(active, parent, torch.full_like(parent, -1))


# ---------------------------------------------------------------------- helpers
def _model_params(params: ModelParams | Sequence[ModelParams]) -> ModelParams:
    if isinstance(params, ModelParams):
        return params
    plist = list(params)
    if not plist:
        raise ValueError("params: an empty list of ModelParams was given")
    p0s = {p.P0 for p in plist}
    if len(p0s) != 1:
        raise ValueError(f"batched replicas must share P0 = n l0, got {sorted(p0s)}")
    return plist[0]


def _check_layout(state: RingState) -> tuple[int, int]:
    B = int(state.n_systems)
    R = state.n_rings
    if B < 1 or R % B:
        raise ValueError(f"state has {R} rings, not a multiple of n_systems = {B}")
    N = R // B
    expect = torch.arange(B, device=state.device).repeat_interleave(N)
    if not torch.equal(state.system.to(torch.int64), expect):
        raise ValueError("state.system must list replicas in contiguous blocks of N rings "
                         "(the RingState layout)")
    return B, N


def _nan_div(num: torch.Tensor, den: torch.Tensor) -> torch.Tensor:
    num = num.to(torch.float64)
    den = den.to(torch.float64)
    out = num / torch.where(den > 0, den, torch.ones_like(den))
    return torch.where(den > 0, out, torch.full_like(out, float("nan")))


# ---------------------------------------------------------------------- public measurements
def ring_neighbors(state: RingState, params: ModelParams | Sequence[ModelParams]) -> torch.Tensor:
    """The ring neighbour table of a state (MODEL.md: ``|R_j - R_k| <= P0/2``).

    Returns the ``(B*N, K)`` padded table of :func:`ring_neighbor_table` (sentinel ``B*N``);
    rings of different replicas are never neighbours.
    """
    p = _model_params(params)
    system = state.system if state.n_systems > 1 else None  # one system: nothing to check
    return ring_neighbor_table(ring_centres(state.positions), neighbor_cutoff(p),
                               system, state.n_systems)


def cluster_labels(state: RingState,
                   params: ModelParams | Sequence[ModelParams]) -> torch.Tensor:
    """Type-1 cluster label of each ring (MODEL.md, "Observables": connected components).

    Returns ``(B*N,)`` int64: the smallest ring index of the ring's cluster for type-1
    rings, ``-1`` for type-2 rings. A type-1 ring with no type-1 neighbour is a cluster of one.
    """
    table = ring_neighbors(state, params)
    return connected_components(table, state.types == 1)


def cluster_sizes(state: RingState,
                  params: ModelParams | Sequence[ModelParams]) -> list[np.ndarray]:
    """Sizes of the type-1 clusters of each replica, largest first (one int64 array each)."""
    B, N = _check_layout(state)
    labels = cluster_labels(state, params).cpu()
    out = []
    for b in range(B):
        lab = labels[b * N:(b + 1) * N]
        lab = lab[lab >= 0]
        if lab.numel() == 0:
            out.append(np.zeros(0, dtype=np.int64))
            continue
        sizes = torch.unique(lab, return_counts=True)[1].numpy().astype(np.int64)
        out.append(np.sort(sizes)[::-1].copy())
    return out


def observables_per_replica(state: RingState,
                            params: ModelParams | Sequence[ModelParams]
                            ) -> dict[str, torch.Tensor]:
    """All observables of MODEL.md ("Observables"), one value per replica.

    Args:
        state: a :class:`~torchrings.state.RingState` with ``B = n_systems >= 1`` replicas
            (any device, float32 or float64).
        params: the model parameters (only ``P0 = n l0`` is used: the neighbour distance
            ``P0/2``); a list of per-replica parameters is accepted if they share ``P0``.

    Returns:
        A dict of 1-D CPU tensors of length ``B`` (float64, or int64 for counts), keys
        :data:`OBSERVABLE_KEYS`:

        - ``gamma``: ``< n_2/(n_1+n_2) >`` over type-1 rings with at least one neighbour;
          NaN when there is none (``n_gamma == 0``);
        - ``n_gamma``: number of type-1 rings entering ``gamma``;
        - ``M``: number-average type-1 cluster size ``N_1 / n_clusters`` (singletons included);
        - ``M_weight``: weight-average size ``sum s^2 / sum s``;
        - ``largest``: size of the largest type-1 cluster ``N_largest`` (0 without type 1);
        - ``n_clusters``: number of type-1 clusters; ``N1``: number of type-1 rings;
        - ``c_in = N_largest / N_1``, ``c_out = 1 - c_in``;
        - ``area_mean``, ``area_std``: mean and population standard deviation (ddof = 0) of
          the signed shoelace ring area; ``perimeter_mean``, ``perimeter_std`` likewise.

        ``M``, ``M_weight``, ``c_in`` and ``c_out`` are NaN for a replica without type-1 rings.
    """
    B, N = _check_layout(state)
    types = state.types
    red = types == 1
    table = ring_neighbors(state, params)
    n1, n2 = neighbor_type_counts(table, types)
    tot = n1 + n2
    has = red & (tot > 0)
    frac = n2.to(torch.float64) / torch.where(tot > 0, tot, 1).to(torch.float64)
    frac = torch.where(has, frac, torch.zeros_like(frac))
    gamma_sum = frac.reshape(B, N).sum(dim=1)
    n_gamma = has.reshape(B, N).sum(dim=1)

    labels = connected_components(table, red)
    R = B * N
    idx = torch.where(red, labels, torch.full_like(labels, R))
    sizes = torch.bincount(idx, minlength=R + 1)[:R].reshape(B, N)  # size at each root
    N1 = red.reshape(B, N).sum(dim=1)
    n_clusters = (sizes > 0).sum(dim=1)
    sum_s2 = (sizes.to(torch.float64) ** 2).sum(dim=1)
    largest = sizes.max(dim=1).values

    area = ring_areas(state.positions).detach().reshape(B, N).to(torch.float64)
    perim = ring_perimeters(state.positions).detach().reshape(B, N).to(torch.float64)

    c_in = _nan_div(largest, N1)
    out = {
        "gamma": _nan_div(gamma_sum, n_gamma),
        "n_gamma": n_gamma,
        "M": _nan_div(N1, n_clusters),
        "M_weight": _nan_div(sum_s2, N1),
        "largest": largest,
        "n_clusters": n_clusters,
        "N1": N1,
        "c_in": c_in,
        "c_out": 1.0 - c_in,
        "area_mean": area.mean(dim=1),
        "area_std": area.std(dim=1, unbiased=False),
        "perimeter_mean": perim.mean(dim=1),
        "perimeter_std": perim.std(dim=1, unbiased=False),
    }
    return {k: (v.to(torch.int64) if k in INTEGER_KEYS else v.to(torch.float64)).cpu()
            for k, v in out.items()}


def observables(state: RingState, params: ModelParams | Sequence[ModelParams]
                ) -> dict[str, float | int | torch.Tensor]:
    """The observables of MODEL.md ("Observables") of a state.

    For one system (``state.n_systems == 1``) returns a dict of python numbers: floats for
    ``gamma, M, M_weight, c_in, c_out, area_mean, area_std, perimeter_mean, perimeter_std``
    and ints for the counts ``n_gamma, largest, n_clusters, N1``.

    For a batched state (``n_systems > 1``) returns exactly
    :func:`observables_per_replica`: the same keys, each a 1-D CPU tensor with one entry per
    replica (float64, int64 for the counts). Never averaged over replicas: use
    :func:`torchrings.analysis.replica_average` for that.

    Undefined values are NaN, never an exception: ``gamma`` when no type-1 ring has a
    neighbour (type-1 rings without neighbours are left out of the average), and ``M``,
    ``M_weight``, ``c_in``, ``c_out`` when there is no type-1 ring (``largest`` is then 0).
    See :func:`observables_per_replica` for each definition.
    """
    per = observables_per_replica(state, params)
    if state.n_systems > 1:
        return per
    return {k: (int(v[0]) if k in INTEGER_KEYS else float(v[0])) for k, v in per.items()}


# ---------------------------------------------------------------------- frame analyses
#: Default angular separation (radians) two wall-band rings of one cluster must reach for
#: the cluster to span the arena: within 45 degrees of antipodal.
SPAN_MIN_ANGLE = 0.75 * math.pi


@dataclass(frozen=True)
class Spanning:
    """Whether the largest type-1 cluster of one frame spans the arena.

    Attributes:
        spans: the cluster holds rings in the wall band (centres at ``|R| >= R0 - band``) at
            two angles at least ``min_angle`` apart (see :func:`type1_spanning`).
        c_in: ``N_largest / N_1``, the fraction of type-1 rings in the largest cluster
            (MODEL.md's ``c_in``; NaN without type-1 rings).
        largest: size of the largest type-1 cluster.
        N1: number of type-1 rings.
        extent: the cluster's largest extent (its diameter, the maximum over directions of
            the spread of its centres' projections) divided by the arena diameter ``2 R0``.
        wall_angle: largest angular separation, in ``[0, pi]``, between two of its rings in
            the wall band (NaN with fewer than two there).
        wall_rings: number of its rings in the wall band.
    """

    spans: bool
    c_in: float
    largest: int
    N1: int
    extent: float
    wall_angle: float
    wall_rings: int


def _as_tensor(x: np.ndarray | torch.Tensor, dtype: torch.dtype | None = None) -> torch.Tensor:
    t = x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))
    return t.detach().cpu().to(dtype) if dtype is not None else t.detach().cpu()


def type1_spanning(centres: np.ndarray | torch.Tensor, types: np.ndarray | torch.Tensor,
                   R0: float, cutoff: float = 5.0, band: float | None = None,
                   min_angle: float = SPAN_MIN_ANGLE, n_directions: int = 180) -> Spanning:
    """Does the largest type-1 cluster of one frame (one replica) span the arena?

    The clusters are MODEL.md's ("Observables"): connected components of the type-1 rings
    with ``|R_j - R_k| <= cutoff`` (``P0/2 = 5 sigma``), from :func:`ring_neighbor_table`
    and :func:`connected_components`, as logged in ``c_in``. The largest one (ties: the one
    with the smallest ring index) is tested.

    Criterion (the disc's version of "a cluster touching two opposite sides of the box"):
    the cluster *spans* when it has ring centres in the wall band ``|R| >= R0 - band`` at
    two polar angles at least ``min_angle`` apart (default ``3 pi / 4``: within 45 degrees
    of antipodal). The default band is ``2 cutoff = P0 = 10 sigma``, about two and a half
    ring diameters: the type-1 rings shun the wall (``Lambda_1M = 12 Lambda_bar``,
    ``Lambda_2M = 0``), so a type-1 domain that crosses the arena typically ends one
    wetting layer of type-2 rings short of it; a band of one neighbour distance would miss
    those. Two band rings at angles ``>= 3 pi / 4`` apart lie at least
    ``2 (R0 - band) sin(3 pi / 8) ~ 1.85 (R0 - band)`` apart (0.77 of the diameter at
    N = 1000, 0.87 at N = 10^4). A compact domain, or one that touches the wall on one
    side only, does not span. ``extent`` is reported beside it for other thresholds.

    Args:
        centres: ``(N, 2)`` ring centres of one replica (e.g. ``ring_centres`` of a frame).
        types: ``(N,)`` ring types in {1, 2}.
        R0: arena radius (``ModelParams.R0``).
        cutoff: ring-neighbour distance (``neighbor_cutoff(params)``, ``P0/2``).
        band: width of the wall band (default ``2 cutoff``).
        min_angle: the angular separation that counts as opposite sides.
        n_directions: directions over ``[0, pi)`` for ``extent`` (relative error
            ``<= 1 - cos(pi / (2 n_directions))``, 4e-5 for 180).

    Returns:
        :class:`Spanning`.
    """
    c = _as_tensor(centres, torch.float64)
    ty = _as_tensor(types).to(torch.int64)
    if c.ndim != 2 or c.shape[1] != 2 or ty.shape != (c.shape[0],):
        raise ValueError(f"centres must be (N, 2) and types (N,), got {tuple(c.shape)} and "
                         f"{tuple(ty.shape)}")
    band = 2.0 * cutoff if band is None else float(band)
    red = ty == 1
    N1 = int(red.sum())
    if N1 == 0:
        return Spanning(False, math.nan, 0, 0, math.nan, math.nan, 0)
    labels = connected_components(ring_neighbor_table(c, cutoff), red)
    lab = labels[red]
    roots, counts = torch.unique(lab, return_counts=True)
    best = roots[counts == counts.max()].min()
    members = c[labels == best].numpy()
    largest = int(members.shape[0])
    ang = np.pi * np.arange(n_directions) / n_directions
    proj = members @ np.stack([np.cos(ang), np.sin(ang)])
    extent = float((proj.max(axis=0) - proj.min(axis=0)).max()) / (2.0 * R0)
    r = np.hypot(members[:, 0], members[:, 1])
    wall = members[r >= R0 - band]
    wall_angle = math.nan
    if wall.shape[0] >= 2:
        phi = np.unique(np.round(np.arctan2(wall[:, 1], wall[:, 0]), 4))  # <= 6e4 angles
        d = np.abs(phi[:, None] - phi[None, :])  # pairwise, band rings only (~ R0 / sigma)
        wall_angle = float(np.minimum(d, 2 * np.pi - d).max())
    spans = bool(np.isfinite(wall_angle) and wall_angle >= min_angle)
    return Spanning(spans, largest / N1, largest, N1, extent, wall_angle, int(wall.shape[0]))


@dataclass(frozen=True)
class InteriorDensity:
    """Packing fraction inside ``|r| < r_in`` of one replica.

    Attributes:
        phi: area of ring material inside the disc of radius ``r_in`` over ``pi r_in^2``,
            each ring's measured area ``|A_j| + n pi sigma^2 / 8`` (shoelace area plus the
            half-particles outside the polygon, MODEL.md's ``A_r`` with the actual ``A_j``)
            shared equally among its ``n`` particles and counted by particle.
        phi_nominal: the same with every ring at the nominal ``A_r = A0 + n pi sigma^2/8``,
            i.e. ``A_r`` times the number density of particles inside over ``n``; differs
            from ``phi`` by the rings' compression.
        r_in: the radius used.
        rings: number of rings inside (particles inside divided by ``n``).
    """

    phi: float
    phi_nominal: float
    r_in: float
    rings: float


def interior_packing_fraction(positions: np.ndarray | torch.Tensor, R0: float,
                              A_r: float, sigma: float = 1.0,
                              margin: float = 10.0) -> InteriorDensity:
    """Packing fraction of one replica away from the wall, to report beside ``phi``.

    ``phi`` (MODEL.md) is nominal: ``N A_r / (pi R0^2)``. With the soft wall the outer rings
    spill past ``R0``, so the interior is less dense than ``phi``. This measures it inside
    ``r_in = R0 - margin`` (default margin ``10 sigma = P0``, about two and a half ring
    diameters, beyond the layer that feels the wall).

    Estimator: every particle carries ``1/n`` of its ring's area
    ``a_j = |A_j| + n pi sigma^2 / 8`` (the signed shoelace area of :func:`ring_areas`
    plus the half-particles outside the polygon, as in MODEL.md's ``A_r``), and
    ``phi = sum_{i: |r_i| < r_in} a_{j(i)} / n / (pi r_in^2)``. Counting particles rather
    than whole rings by their centre splits the rings that straddle ``r_in``, which lowers
    the noise from the boundary. For rings on the initial hexagonal lattice (area ``A0``,
    spacing ``sqrt(2 A_r / (phi sqrt 3))``) it returns ``phi`` up to that boundary noise.

    Args:
        positions: ``(N, n, 2)`` particle positions of one replica.
        R0: arena radius.
        A_r: nominal ring area ``ModelParams.A_r`` (for ``phi_nominal``).
        sigma: particle diameter.
        margin: ``r_in = R0 - margin``.

    Returns:
        :class:`InteriorDensity`.
    """
    pos = _as_tensor(positions, torch.float64)
    if pos.ndim != 3 or pos.shape[-1] != 2:
        raise ValueError(f"positions must be (N, n, 2), got {tuple(pos.shape)}")
    r_in = float(R0) - float(margin)
    if r_in <= 0:
        raise ValueError(f"margin = {margin} leaves no interior in R0 = {R0}")
    n = pos.shape[1]
    a = ring_areas(pos).abs() + n * math.pi * sigma**2 / 8.0
    inside = (pos * pos).sum(-1) < r_in * r_in  # (N, n)
    k = inside.sum(dim=1).to(torch.float64)
    disc = math.pi * r_in * r_in
    return InteriorDensity(float((k * a).sum()) / n / disc, float(k.sum()) / n * A_r / disc,
                           r_in, float(k.sum()) / n)
