"""Forces and energies of MODEL.md, one term at a time, energy beside force.

Shapes: positions ``x`` are ``(R, n, 2)`` (R rings over all replicas), the
neighbour table is ``(P, K)`` over the ``P = R n`` flattened particles (see
:mod:`torchrings.neighbors`). Pair terms gather over the full table (each pair in
both rows), so every force is a row-wise sum: no scatter, no atomics, deterministic.
All functions are device- and dtype-agnostic and free of host synchronisation.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from .neighbors import radius_table, replica_offsets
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
