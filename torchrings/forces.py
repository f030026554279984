"""Forces and energies of MODEL.md, one term at a time, energy beside force.

Shapes: positions ``x`` are ``(R, n, 2)`` (R rings over all replicas), the
neighbour table is ``(P, K)`` over the ``P = R n`` flattened particles (see
:mod:`torchrings.neighbors`). Pair terms gather over the full table (each pair in
both rows), so every force is a row-wise sum: no scatter, no atomics, deterministic.
All functions are device- and dtype-agnostic and free of host synchronisation.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from .neighbors import radius_table, replica_offsets, ring_of
from .params import ModelParams, check_replicas
from .state import RingState

#: Coordinate of the sentinel particle that pads the neighbour table (far away).
SENTINEL_COORD = 1.0e6

TERMS = ("perimeter", "area", "core", "adhesion", "wall", "tension")
CONSERVATIVE_TERMS = ("perimeter", "area", "core", "adhesion", "wall")


# ---------------------------------------------------------------------- coefficients
@dataclass
class Coefficients:
    """Numerical constants of the step as scalars and per-replica tensors.

    Per-replica tensors (``v0``, ``noise``, ``tension``) have a leading replica axis
    so that batched replicas may differ in Pe, Lambda, Lambda_bar and D_R.
    """

    eps_P: float
    eps_A: float
    eps_c: float
    eps_adh: float
    F_w: float
    l0: float
    sigma: float
    l_adh: float
    l_Lambda: float
    A0: float
    R0: float
    mu: float
    dt: float
    literal_wall: bool
    v0: torch.Tensor  # (B,)
    noise: torch.Tensor  # (B,) sqrt(2 D_R dt)
    tension: torch.Tensor  # (B, 3, 3) Lambda_ab, a, b in (1, 2, M)


def as_param_list(params: ModelParams | Sequence[ModelParams], n_systems: int
                  ) -> list[ModelParams]:
    """One ModelParams per replica (a single one is shared by all)."""
    plist = [params] if isinstance(params, ModelParams) else list(params)
    if len(plist) == 1:
        plist = plist * n_systems
    if len(plist) != n_systems:
        raise ValueError(f"got {len(plist)} parameter sets for {n_systems} replicas")
    check_replicas(plist)
    return plist


def coefficients(params: ModelParams | Sequence[ModelParams], n_systems: int,
                 device: torch.device | str, dtype: torch.dtype) -> Coefficients:
    """Build :class:`Coefficients` for ``n_systems`` replicas."""
    plist = as_param_list(params, n_systems)
    p = plist[0]

    def vec(values: list) -> torch.Tensor:
        return torch.tensor(values, dtype=dtype, device=device)

    return Coefficients(
        eps_P=float(p.eps_P), eps_A=float(p.eps_A), eps_c=float(p.eps_c),
        eps_adh=float(p.eps_adh), F_w=float(p.F_w), l0=float(p.l0), sigma=float(p.sigma),
        l_adh=float(p.l_adh), l_Lambda=float(p.l_Lambda), A0=p.A0, R0=p.R0,
        mu=float(p.mu), dt=float(p.dt), literal_wall=p.wall_form == "literal",
        v0=vec([q.v0 for q in plist]),
        noise=vec([(2.0 * q.D_R * q.dt) ** 0.5 for q in plist]),
        tension=vec([q.tension_matrix() for q in plist]),
    )


# ---------------------------------------------------------------------- pair data
@dataclass
class PairData:
    """A neighbour table with the per-pair flags that stay fixed between builds.

    Attributes:
        table: ``(P, K)`` neighbour indices, sentinel ``P``.
        other: ``(P, K)`` True where the neighbour is a real particle of another ring.
        nbr_type1: ``(P, K)`` True where ``other`` and the neighbour's ring is type 1.
    """

    table: torch.Tensor
    other: torch.Tensor
    nbr_type1: torch.Tensor


def pair_data(table: torch.Tensor, types: torch.Tensor, n: int) -> PairData:
    """Per-pair flags for ``table`` (rings of ``n`` particles with ``types``)."""
    P = table.shape[0]
    ring_of = torch.arange(P, device=table.device) // n
    nbr_ring = torch.div(table, n, rounding_mode="floor")
    other = (table < P) & (nbr_ring != ring_of[:, None])
    ring_type1 = torch.cat([types == 1, types.new_zeros(1, dtype=torch.bool)])
    nbr_type1 = other & ring_type1[nbr_ring.clamp(max=types.shape[0])]
    return PairData(table=table, other=other, nbr_type1=nbr_type1)


def build_pairs(state: RingState, radius: float) -> PairData:
    """All non-bonded pairs within ``radius`` of ``state`` (no skin reuse)."""
    pts = state.positions.detach()
    if state.n_systems > 1:
        pts = pts + replica_offsets(pts, state.system, state.n_systems, 4.0 * radius)[:, None]
    table, _ = radius_table(pts.reshape(-1, 2), radius, ring_size=state.n_per_ring)
    return pair_data(table, state.types, state.n_per_ring)


def gather_separations(x: torch.Tensor, table: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``d_ik = x_i - x_k`` ``(P, K, 2)`` and ``r_ik`` ``(P, K)`` over the table."""
    xf = x.reshape(-1, 2)
    padded = torch.cat([xf, xf.new_full((1, 2), SENTINEL_COORD)])
    d = xf[:, None, :] - padded[table]
    r = torch.sqrt((d * d).sum(-1))
    return d, r


# ---------------------------------------------------------------------- bonds
def bond_vectors(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``l_i = r_i - r_{i-1}``, ``|l_i|`` and ``lhat_i`` (MODEL.md, "Energy")."""
    bond = x - torch.roll(x, 1, dims=1)
    length = torch.sqrt((bond * bond).sum(-1))
    return bond, length, bond / length[..., None]


def perimeter_energy(x: torch.Tensor, c: Coefficients) -> torch.Tensor:
    """``sum eps_P/2 (|l_i|/l0 - 1)^2`` over all bonds."""
    _, length, _ = bond_vectors(x)
    return 0.5 * c.eps_P * ((length / c.l0 - 1.0) ** 2).sum()


def perimeter_force(length: torch.Tensor, lhat: torch.Tensor, c: Coefficients) -> torch.Tensor:
    """``F_i = (eps_P/l0) [(|l_{i+1}|/l0 - 1) lhat_{i+1} - (|l_i|/l0 - 1) lhat_i]``."""
    g = (length / c.l0 - 1.0)[..., None] * lhat
    return (c.eps_P / c.l0) * (torch.roll(g, -1, dims=1) - g)


# ---------------------------------------------------------------------- area
def ring_areas(x: torch.Tensor) -> torch.Tensor:
    """Signed shoelace area of each ring ``(R,)`` (positive counter-clockwise)."""
    xn = torch.roll(x, -1, dims=1)
    return 0.5 * (x[..., 0] * xn[..., 1] - xn[..., 0] * x[..., 1]).sum(-1)


def ring_perimeters(x: torch.Tensor) -> torch.Tensor:
    """Perimeter ``sum_i |l_i|`` of each ring ``(R,)``."""
    return bond_vectors(x)[1].sum(-1)


def area_energy(x: torch.Tensor, c: Coefficients) -> torch.Tensor:
    """``sum_j eps_A/2 (A_j/A0 - 1)^2``."""
    return 0.5 * c.eps_A * ((ring_areas(x) / c.A0 - 1.0) ** 2).sum()


def area_force(x: torch.Tensor, c: Coefficients) -> torch.Tensor:
    """``F_i = -(eps_A/A0)(A/A0 - 1) grad_i A`` with ``dA/dx_i = (y_{i+1}-y_{i-1})/2``,
    ``dA/dy_i = (x_{i-1}-x_{i+1})/2`` (MODEL.md fixes the supplement's x/y swap)."""
    xn = torch.roll(x, -1, dims=1)
    xp = torch.roll(x, 1, dims=1)
    area = 0.5 * (x[..., 0] * xn[..., 1] - xn[..., 0] * x[..., 1]).sum(-1)
    grad = 0.5 * torch.stack([xn[..., 1] - xp[..., 1], xp[..., 0] - xn[..., 0]], dim=-1)
    return (-(c.eps_A / c.A0) * (area / c.A0 - 1.0))[:, None, None] * grad


# ---------------------------------------------------------------------- wall
def wall_energy(x: torch.Tensor, c: Coefficients) -> torch.Tensor:
    """``F_w sigma/2 ((|r|-R0)/sigma)^2`` for ``|r| > R0`` (``wall_form="sigma"``), or the
    paper's literal ``F_w R0/2 (|r|/R0 - 1)^2`` (``wall_form="literal"``)."""
    rn = torch.sqrt((x * x).sum(-1))
    over = torch.clamp(rn - c.R0, min=0.0)
    if c.literal_wall:
        return 0.5 * c.F_w * c.R0 * ((over / c.R0) ** 2).sum()
    return 0.5 * c.F_w * c.sigma * ((over / c.sigma) ** 2).sum()


def wall_force(x: torch.Tensor, rn: torch.Tensor, c: Coefficients) -> torch.Tensor:
    """``F_i = -F_w ((|r_i| - R0)/sigma) rhat_i`` for ``|r_i| > R0`` (or the literal
    ``-F_w (|r_i|/R0 - 1) rhat_i``); ``rhat_i`` points from the arena centre."""
    over = torch.clamp(rn - c.R0, min=0.0)
    scale = c.R0 if c.literal_wall else c.sigma
    return (-(c.F_w / scale) * over / rn.clamp(min=1e-30))[..., None] * x


# ---------------------------------------------------------------------- pair terms
def pair_magnitudes(r: torch.Tensor, other: torch.Tensor, c: Coefficients
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """Core and adhesion force magnitudes along ``rhat_ik``, divided by ``r``.

    ``F_i = -(eps/sigma)(r/sigma - 1) rhat_ik``: core for ``r <= sigma`` (every listed
    pair, same-ring non-bonded included), adhesion for ``sigma < r <= l_adh`` (other
    rings only). Returned as coefficients of ``d_ik = r_i - r_k``.
    """
    stretch = r / c.sigma - 1.0
    inv_r = 1.0 / r.clamp(min=1e-30)
    core = torch.where(r <= c.sigma, -(c.eps_c / c.sigma) * stretch * inv_r, 0.0)
    adh_mask = other & (r > c.sigma) & (r <= c.l_adh)
    adh = torch.where(adh_mask, -(c.eps_adh / c.sigma) * stretch * inv_r, 0.0)
    return core, adh


def core_energy(r: torch.Tensor, c: Coefficients) -> torch.Tensor:
    """``eps_c/2 (r/sigma - 1)^2`` for ``r <= sigma``, each pair once."""
    e = torch.where(r <= c.sigma, 0.5 * c.eps_c * (r / c.sigma - 1.0) ** 2, 0.0)
    return 0.5 * e.sum()


def adhesion_energy(r: torch.Tensor, other: torch.Tensor, c: Coefficients) -> torch.Tensor:
    """``eps_adh/2 (r/sigma - 1)^2`` for ``sigma < r <= l_adh``, other rings, each pair once."""
    mask = other & (r > c.sigma) & (r <= c.l_adh)
    e = torch.where(mask, 0.5 * c.eps_adh * (r / c.sigma - 1.0) ** 2, 0.0)
    return 0.5 * e.sum()


# ---------------------------------------------------------------------- tension
def contact_tension(r: torch.Tensor, pairs: PairData, rn: torch.Tensor,
                    types: torch.Tensor, system: torch.Tensor, c: Coefficients
                    ) -> tuple[torch.Tensor, torch.Tensor]:
    """Contact-averaged line tension ``Lambda_i`` and contact count, both ``(R, n)``.

    Contacts of particle i (ring type a): particles k of other rings with
    ``r_ik <= l_Lambda``, each contributing ``Lambda_{a,type(k)}``; the wall counts as
    one more contact contributing ``Lambda_{aM}`` when ``R0 - |r_i| <= sigma/2``.
    ``Lambda_i`` is their mean, 0 without contact (MODEL.md, "Differential line tension").
    """
    R, n = rn.shape
    contact = pairs.other & (r <= c.l_Lambda)
    n1 = (contact & pairs.nbr_type1).sum(-1).reshape(R, n).to(rn.dtype)
    n_all = contact.sum(-1).reshape(R, n).to(rn.dtype)
    n2 = n_all - n1
    wall = (c.R0 - rn <= 0.5 * c.sigma).to(rn.dtype)
    row = c.tension[system, types - 1]  # (R, 3): Lambda_{a1}, Lambda_{a2}, Lambda_{aM}
    total = n1 * row[:, 0:1] + n2 * row[:, 1:2] + wall * row[:, 2:3]
    count = n_all + wall
    lam = torch.where(count > 0, total / count.clamp(min=1.0), 0.0)
    return lam, count


def tension_force(lam: torch.Tensor, lhat: torch.Tensor) -> torch.Tensor:
    """``F_i = Lambda_i (lhat_{i+1} - lhat_i)`` (particle-based form of the paper)."""
    return lam[..., None] * (torch.roll(lhat, -1, dims=1) - lhat)


# ---------------------------------------------------------------------- totals
def _row_sum(coef: torch.Tensor, d: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    return (coef[..., None] * d).sum(1).reshape(shape)


def compute_force_terms(x: torch.Tensor, types: torch.Tensor, system: torch.Tensor,
                        pairs: PairData, c: Coefficients) -> dict[str, torch.Tensor]:
    """Every force term of MODEL.md, each ``(R, n, 2)``."""
    _, length, lhat = bond_vectors(x)
    rn = torch.sqrt((x * x).sum(-1))
    d, r = gather_separations(x, pairs.table)
    core, adh = pair_magnitudes(r, pairs.other, c)
    lam, _ = contact_tension(r, pairs, rn, types, system, c)
    return {
        "perimeter": perimeter_force(length, lhat, c),
        "area": area_force(x, c),
        "core": _row_sum(core, d, x.shape),
        "adhesion": _row_sum(adh, d, x.shape),
        "wall": wall_force(x, rn, c),
        "tension": tension_force(lam, lhat),
    }


def total_force(x: torch.Tensor, types: torch.Tensor, system: torch.Tensor,
                pairs: PairData, c: Coefficients) -> torch.Tensor:
    """Sum of all force terms ``(R, n, 2)``, with the pair terms fused (the hot path)."""
    _, length, lhat = bond_vectors(x)
    rn = torch.sqrt((x * x).sum(-1))
    d, r = gather_separations(x, pairs.table)
    core, adh = pair_magnitudes(r, pairs.other, c)
    lam, _ = contact_tension(r, pairs, rn, types, system, c)
    g = (c.eps_P / c.l0) * (length / c.l0 - 1.0)[..., None] * lhat + lam[..., None] * lhat
    bonded = torch.roll(g, -1, dims=1) - g
    # perimeter + tension: (eps_P/l0)(|l|/l0-1) lhat and Lambda_i lhat share the roll, but
    # the tension of bond i+1 uses Lambda_i, not Lambda_{i+1}: correct for that.
    bonded = bonded + (lam - torch.roll(lam, -1, dims=1))[..., None] * torch.roll(lhat, -1, 1)
    return (bonded + area_force(x, c) + _row_sum(core + adh, d, x.shape)
            + wall_force(x, rn, c))


def compute_energy_terms(x: torch.Tensor, pairs: PairData, c: Coefficients
                         ) -> dict[str, torch.Tensor]:
    """Every conservative energy of MODEL.md as a 0-d tensor (differentiable in ``x``)."""
    _, r = gather_separations(x, pairs.table)
    return {
        "perimeter": perimeter_energy(x, c),
        "area": area_energy(x, c),
        "core": core_energy(r, c),
        "adhesion": adhesion_energy(r, pairs.other, c),
        "wall": wall_energy(x, c),
    }


# ---------------------------------------------------------------------- public API
def _setup(state: RingState, params: ModelParams | Sequence[ModelParams],
           pairs: PairData | None) -> tuple[PairData, Coefficients]:
    c = coefficients(params, state.n_systems, state.device, state.dtype)
    if pairs is None:
        pairs = build_pairs(state, max(c.sigma, c.l_adh, c.l_Lambda))
    return pairs, c


def force_terms(state: RingState, params: ModelParams | Sequence[ModelParams],
                pairs: PairData | None = None) -> dict[str, torch.Tensor]:
    """Per-term forces of ``state``: keys ``perimeter, area, core, adhesion, wall,
    tension``, each ``(R, n, 2)``. Builds the neighbour pairs if not given."""
    pairs, c = _setup(state, params, pairs)
    return compute_force_terms(state.positions, state.types, state.system, pairs, c)


def forces(state: RingState, params: ModelParams | Sequence[ModelParams],
           pairs: PairData | None = None) -> torch.Tensor:
    """Total force on every particle ``(R, n, 2)``."""
    pairs, c = _setup(state, params, pairs)
    return total_force(state.positions, state.types, state.system, pairs, c)


def energy_terms(state: RingState, params: ModelParams | Sequence[ModelParams],
                 pairs: PairData | None = None,
                 positions: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Conservative energies (``perimeter, area, core, adhesion, wall``) as 0-d tensors.

    ``positions`` (default ``state.positions``) may require grad: the result is
    differentiable, which is how the tests compare forces with ``-autograd``.
    """
    pairs, c = _setup(state, params, pairs)
    x = state.positions if positions is None else positions
    return compute_energy_terms(x, pairs, c)


def tension_contacts(state: RingState, params: ModelParams | Sequence[ModelParams],
                     pairs: PairData | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``(Lambda_i, n_contacts)``, both ``(R, n)`` (wall counted as one contact)."""
    pairs, c = _setup(state, params, pairs)
    x = state.positions
    _, r = gather_separations(x, pairs.table)
    rn = torch.sqrt((x * x).sum(-1))
    return contact_tension(r, pairs, rn, state.types, state.system, c)


# ---------------------------------------------------------------------- the step's kernels
#: Columns (particles) per block of the eager step: its temporaries stay in cache.
EAGER_BLOCK = 1 << 13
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


@dataclass
class StepPairs:
    """The neighbour table of the step: narrow, transposed, split into main and overflow.

    Derived from the Verlet list at every build. Same-ring pairs farther apart than
    ``sigma + skin`` are dropped (only the core term, ``r <= sigma``, acts within a ring),
    and each particle's first ``K0`` neighbours sit in ``main[:, p]`` (a ``(K0, P)``
    table, column = particle, so that the step vectorises over particles); the few
    particles with more have their remaining neighbours in one column of ``ov``
    (``(K1, Q)``), added back through the gather ``ov_slot``. Every force is still a sum
    over one particle's own slots: gather only, deterministic. A slot packs the
    neighbour index and its code (:data:`CODE_SAME`, :data:`CODE_TYPE2`,
    :data:`CODE_TYPE1`) as ``index | code << INDEX_BITS`` in an int32; unused slots hold
    the sentinel ``P`` (code 0). Shapes are capacities that only grow.

    Attributes:
        main: ``(K0, P)`` packed slots.
        ov: ``(K1, Q)`` packed slots of the overflow columns.
        ov_rows: ``(Q,)`` int64 particle of each overflow column (``P`` = unused).
        ov_slot: ``(P,)`` int64 overflow column of each particle (``Q`` = none).
        capacity: ``(K0, K1, Q)``.
        blocks: the eager step's per-block arrays (:meth:`prepare_eager`), or None.
    """

    main: torch.Tensor
    ov: torch.Tensor
    ov_rows: torch.Tensor
    ov_slot: torch.Tensor
    capacity: tuple[int, int, int]
    blocks: list | None = None

    def tensors(self) -> tuple[torch.Tensor, ...]:
        return (self.main, self.ov, self.ov_rows, self.ov_slot)

    def pair_data(self) -> PairData:
        """The same pairs as a padded ``(P, K0 + K1)`` :class:`PairData` (gathers only).

        It holds every pair a force or energy term of MODEL.md can see (other-ring pairs
        within the list radius, same-ring non-bonded pairs within ``sigma + skin``), so
        :func:`forces` and :func:`energy_terms` on it equal their values on the full
        Verlet list, at a fraction of the cost of searching that list.
        """
        P = self.main.shape[1]
        K1 = self.ov.shape[0]
        none = self.ov.new_full((K1, 1), P)
        extra = torch.cat([self.ov, none], 1).index_select(1, self.ov_slot)  # (K1, P)
        idx, other, type1 = unpack_slots(torch.cat([self.main, extra], 0).T.contiguous())
        return PairData(table=idx.to(torch.int64), other=other, nbr_type1=type1)

    def prepare_eager(self, block: int, eps_adh: float, dtype: torch.dtype) -> StepPairs:
        """Per-block contiguous arrays for the eager step: ``(start, stop, idx, adh, other,
        type1)`` with the slot flags as floats (``adh = eps_adh`` on other-ring slots);
        the overflow columns are the last block (``start = None``)."""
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
        out.append(pack(self.ov, None, None))
        self.blocks = out
        return self


def _round_up(v: int, m: int) -> int:
    return -(-int(v) // m) * m


def choose_capacity(counts: torch.Tensor, old: tuple[int, int, int] | None,
                    growth: float = 1.5, adapt: bool = True) -> tuple[int, int, int]:
    """``(K0, K1, Q)`` for per-particle neighbour ``counts``.

    ``K0`` minimises the slots ``K0 P + K1 Q`` of the present counts; it is kept while
    it stays within 30% of the best (and then only grows), and between changes of
    ``K0``, ``K1`` and ``Q`` only grow, with headroom: the shapes change a bounded
    number of times.
    """
    P = counts.shape[0]
    hist = torch.bincount(counts, minlength=1).tolist()
    kmax = len(hist) - 1
    above = [0] * (kmax + 2)  # above[k]: particles with more than k neighbours
    for k in range(kmax - 1, -1, -1):
        above[k] = above[k + 1] + hist[k + 1]

    def cost(k0: int) -> float:
        q = above[k0] if k0 <= kmax else 0
        return k0 * P + growth * growth * max(kmax - k0, 1) * max(q, 16)

    best = min(range(1, max(kmax, 1) + 1), key=cost)
    if old is None or (adapt and best > old[0] and cost(old[0]) > 1.3 * cost(best)):
        K0, K1, Q = best, 0, 0
    else:
        K0, K1, Q = old
    need_k1 = max(kmax - K0, 1)
    need_q = above[K0] if K0 <= kmax else 0
    if need_k1 > K1:
        K1 = max(need_k1, int(math.ceil(need_k1 * growth)))
    if need_q > Q:
        Q = _round_up(max(need_q, math.ceil(need_q * growth)), 16)
    return K0, K1, max(Q, 16)


def overflow_columns(counts: torch.Tensor, K0: int, Q: int
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(ov_rows, ov_slot)`` of :class:`StepPairs`: the particles with more than ``K0``
    neighbours in ascending order, padded with the sentinel ``P`` to ``Q`` columns, and
    each particle's column (``Q`` = none)."""
    P = counts.shape[0]
    ov_rows = (counts > K0).nonzero().squeeze(1)
    q = ov_rows.shape[0]
    ov_slot = torch.full((P,), Q, dtype=torch.int64, device=counts.device)
    ov_slot[ov_rows] = torch.arange(q, device=counts.device)
    return torch.cat([ov_rows, ov_rows.new_full((Q - q,), P)]), ov_slot


def step_pairs(i: torch.Tensor, j: torch.Tensor, d2: torch.Tensor, group: torch.Tensor,
               P: int, n: int, types: torch.Tensor, same_ring_radius: float,
               capacity: tuple[int, int, int] | None, adapt: bool = True) -> StepPairs:
    """Build :class:`StepPairs` from a Verlet list's compact pairs (see
    :func:`torchrings.neighbors.neighbour_pairs`) of rings of ``n`` particles, with at
    least ``capacity`` (see :func:`choose_capacity`; ``adapt=False`` keeps its K0)."""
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
    K0, K1, Q = choose_capacity(counts, capacity, adapt=adapt)
    if P >= 1 << INDEX_BITS:
        raise ValueError(f"{P} particles: the step table packs indices below 2**{INDEX_BITS}")
    packed = j.to(torch.int32) | (code.to(torch.int32) << INDEX_BITS)
    main_t = torch.full((K0, P), P, dtype=torch.int32, device=device)
    sel = (rank < K0).nonzero().squeeze(1)
    flat = rank.index_select(0, sel) * P + i.index_select(0, sel)
    main_t.view(-1).index_put_((flat,), packed.index_select(0, sel))
    ov_rows, ov_slot = overflow_columns(counts, K0, Q)
    ov_t = torch.full((K1, Q), P, dtype=torch.int32, device=device)
    extra = (rank >= K0).nonzero().squeeze(1)
    if extra.numel():
        flat = (rank.index_select(0, extra) - K0) * Q + ov_slot.index_select(
            0, i.index_select(0, extra))
        ov_t.view(-1).index_put_((flat,), packed.index_select(0, extra))
    return StepPairs(main_t, ov_t, ov_rows, ov_slot, (K0, K1, Q))


def step_constants(c: Coefficients) -> tuple:
    """The scalar constants of the step (a hashable tuple of Python floats and a bool)."""
    return (c.eps_P / c.l0, 1.0 / c.l0, c.eps_A / c.A0, 1.0 / c.A0, c.eps_c, c.eps_adh,
            1.0 / c.sigma, c.sigma * c.sigma, c.l_adh * c.l_adh,
            c.l_Lambda * c.l_Lambda, c.R0, 0.5 * c.sigma,
            c.F_w / (c.R0 if c.literal_wall else c.sigma), c.dt, c.mu)


def _take(src: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    return src.index_select(0, idx.reshape(-1)).view(idx.shape)


def pair_block(xs: torch.Tensor, ys: torch.Tensor, px: torch.Tensor, py: torch.Tensor,
               pk: torch.Tensor, k: tuple
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Core + adhesion force and tension contact counts of the columns of one block.

    ``xs, ys``: ``(P+1,)`` coordinates with the sentinel last; ``px, py``: ``(m,)`` the
    columns' own coordinates; ``pk``: ``(K, m)`` packed slots (see :class:`StepPairs`).
    Returns ``(fx, fy, n1, n_all)``, each ``(m,)``: ``sum coef (x_k - x_i)`` (the pair
    force is ``-fx / sigma``) and the numbers of type-1 and of all other-ring particles
    within ``l_Lambda``.
    """
    eps_c, eps_adh, inv_s, s2, la2, lL2 = k[4], k[5], k[6], k[7], k[8], k[9]
    idx, other, type1 = unpack_slots(pk)
    gx = _take(xs, idx) - px  # x_k - x_i
    gy = _take(ys, idx) - py
    r2 = gx * gx + gy * gy
    w = torch.where(r2 <= s2, eps_c, (other & (r2 <= la2)).to(xs.dtype) * eps_adh)
    coef = w * (torch.rsqrt(r2.clamp(min=1e-30)) - inv_s)
    fx = (coef * gx).sum(0)
    fy = (coef * gy).sum(0)
    cont = (other & (r2 <= lL2)).to(xs.dtype)
    n_all = cont.sum(0)
    n1 = torch.where(type1, cont, 0.0).sum(0)
    return fx, fy, n1, n_all


def _eager_pairs(xs: torch.Tensor, ys: torch.Tensor, sp: StepPairs, k: tuple
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`pair_block` over the eager blocks of ``sp``, with fewer, in-place ops."""
    eps_c, inv_s, s2, la2, lL2 = k[4], k[6], k[7], k[8], k[9]
    xy = torch.stack([xs, ys])  # (2, P+1)
    res = []
    for a, b, idx, adh, other, type1 in sp.blocks:
        if a is None:
            own = xy.index_select(1, sp.ov_rows)
            m = own.shape[1]
        else:
            own = xy[:, a:b]
            m = b - a
        kk = idx.shape[0] // m
        g = xy.index_select(1, idx).view(2, kk, m).sub_(own[:, None, :])  # x_k - x_i
        r2 = g[0] * g[0]
        r2.addcmul_(g[1], g[1])
        near = r2 <= la2
        w = adh.view(kk, m).mul(near).masked_fill_(r2 <= s2, eps_c)  # eps of each slot
        contact = near if lL2 == la2 else (r2 <= lL2)
        coef = r2.clamp_(min=1e-30).rsqrt_().sub_(inv_s).mul_(w)
        f = g.mul_(coef).sum(1)  # (2, m)
        res.append((f, other.view(kk, m).mul(contact).sum(0),
                    type1.view(kk, m).mul(contact).sum(0)))
    ov = res.pop()
    f = torch.cat([r[0] for r in res], dim=1) if len(res) > 1 else res[0][0]
    na = torch.cat([r[1] for r in res]) if len(res) > 1 else res[0][1]
    n1 = torch.cat([r[2] for r in res]) if len(res) > 1 else res[0][2]
    zero = f.new_zeros(2, 1)
    f = f + torch.cat([ov[0], zero], dim=1).index_select(1, sp.ov_slot)
    z1 = na.new_zeros(1)
    na = na + torch.cat([ov[1], z1]).index_select(0, sp.ov_slot)
    n1 = n1 + torch.cat([ov[2], z1]).index_select(0, sp.ov_slot)
    return f[0], f[1], n1, na


def step_force_planes(x: torch.Tensor, sp: tuple[torch.Tensor, ...] | StepPairs,
                      lam_rows: torch.Tensor, k: tuple
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Total force of MODEL.md on positions ``x`` ``(R, n, 2)`` (the step's hot path), as
    planes ``(x, y, F_x, F_y)``, each ``(R, n)`` (see :func:`step_force`).

    ``sp`` is :meth:`StepPairs.tensors` (all particles at once: the form for
    ``torch.compile``) or a :class:`StepPairs` prepared with
    :meth:`StepPairs.prepare_eager` (blocks of particles, so that the temporaries stay
    in cache). ``lam_rows`` ``(R, 3)`` is the tension row ``Lambda_{a1}, Lambda_{a2},
    Lambda_{aM}`` of each ring.

    The coordinates are copied once into contiguous planes laid out as
    ``[n pad | P particles | sentinel | n pad]``: the pair gathers read them from the
    particles on (the sentinel at index ``P``), and a ring neighbour ``i -/+ 1`` is an
    affine shift of the same plane (``i + n - 1`` or ``i - n + 1`` at the ring's ends,
    chosen by a mask) rather than a ``torch.roll``, so that the compiled per-ring loop
    vectorizes. The pads are never selected.
    """
    R, n, _ = x.shape
    P = R * n
    pad = x.new_zeros(n)
    sentinel = x.new_full((1,), SENTINEL_COORD)
    xb = torch.cat([pad, x[..., 0].reshape(-1), sentinel, pad])
    yb = torch.cat([pad, x[..., 1].reshape(-1), sentinel, pad])
    xs, ys = xb[n:], yb[n:]  # (P + 1 + n,): particle i at i, the sentinel at P
    if isinstance(sp, StepPairs):  # eager: blocks of particles, then the overflow columns
        fx, fy, n1, na = _eager_pairs(xs, ys, sp, k)
    else:  # all at once (the form for torch.compile)
        main, ov, ov_rows, ov_slot = sp
        fx, fy, n1, na = pair_block(xs, ys, xs[:P], ys[:P], main, k)
        ox, oy, o1, oa = pair_block(xs, ys, _take(xs, ov_rows), _take(ys, ov_rows), ov, k)
        zero = ox.new_zeros(1)
        fx = fx + _take(torch.cat([ox, zero]), ov_slot)
        fy = fy + _take(torch.cat([oy, zero]), ov_slot)
        n1 = n1 + _take(torch.cat([o1, zero]), ov_slot)
        na = na + _take(torch.cat([oa, zero]), ov_slot)
    fx, fy, n1, na = fx.view(R, n), fy.view(R, n), n1.view(R, n), na.view(R, n)

    def shifted(plane: torch.Tensor, offset: int) -> torch.Tensor:  # plane[i + offset]
        return plane[n + offset:n + offset + P].view(R, n)

    pos = torch.arange(n, device=x.device)
    first, last = (pos == 0)[None, :], (pos == n - 1)[None, :]
    xx, yy = shifted(xb, 0), shifted(yb, 0)
    xp = torch.where(first, shifted(xb, n - 1), shifted(xb, -1))  # particle i - 1
    yp = torch.where(first, shifted(yb, n - 1), shifted(yb, -1))
    xn = torch.where(last, shifted(xb, 1 - n), shifted(xb, 1))  # particle i + 1
    yn = torch.where(last, shifted(yb, 1 - n), shifted(yb, 1))
    fpx = -k[6] * fx  # F_i = sum (eps/sigma)(1/r - 1/sigma)(x_i - x_k)
    fpy = -k[6] * fy
    # wall and the contact-averaged tension
    rn = torch.sqrt(xx * xx + yy * yy)
    wall = (k[10] - rn <= k[11]).to(x.dtype)
    total = n1 * lam_rows[:, 0:1] + (na - n1) * lam_rows[:, 1:2] + wall * lam_rows[:, 2:3]
    count = na + wall
    lam = torch.where(count > 0, total / count.clamp(min=1.0), 0.0)
    wf = -k[12] * torch.clamp(rn - k[10], min=0.0) / rn.clamp(min=1e-30)
    # bonds: perimeter + tension, F_i = (a_{i+1} + L_i) u_{i+1} - (a_i + L_i) u_i, with
    # bond i from particle i - 1 to i
    bx = xx - xp
    by = yy - yp
    length = torch.sqrt(bx * bx + by * by)
    ux = bx / length
    uy = by / length
    bxn = xn - xx
    byn = yn - yy
    length_n = torch.sqrt(bxn * bxn + byn * byn)
    uxn = bxn / length_n
    uyn = byn / length_n
    cn = k[0] * (length_n * k[1] - 1.0) + lam
    cs = k[0] * (length * k[1] - 1.0) + lam
    # area: F = -(eps_A/A0)(A/A0 - 1) grad A
    area = 0.5 * (xx * yn - xn * yy).sum(1, keepdim=True)
    ga = (-0.5 * k[2]) * (area * k[3] - 1.0)
    fx_all = fpx + cn * uxn - cs * ux + ga * (yn - yp) + wf * xx
    fy_all = fpy + cn * uyn - cs * uy + ga * (xp - xn) + wf * yy
    return xx, yy, fx_all, fy_all


def step_force(x: torch.Tensor, sp: tuple[torch.Tensor, ...] | StepPairs,
               lam_rows: torch.Tensor, k: tuple) -> torch.Tensor:
    """Total force ``(R, n, 2)`` of MODEL.md on positions ``x`` (:func:`step_force_planes`
    stacked)."""
    _, _, fx, fy = step_force_planes(x, sp, lam_rows, k)
    return torch.stack([fx, fy], dim=-1)
