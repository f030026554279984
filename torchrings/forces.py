"""Forces and energies of MODEL.md: a registry of terms, energy beside force.

Each term of the model is one :class:`Term` record in :data:`TERMS` (name, the
parameters it reads, its energy and its force; pair terms also their range), in the
tradition of tyssue's effectors. The public functions :func:`force_terms`,
:func:`forces` and :func:`energy_terms` loop over the registry, and the tests
(``tests/test_forces.py``) are parametrized over it: a new term is checked against
``-autograd`` of its energy and against an O(P^2) pair search by being registered.
The simulation's step runs a hand-fused kernel of the same sum
(:mod:`torchrings.kernels`), tested equal to :func:`forces`; see ``docs/adding_a_term.md``.

Shapes: positions ``x`` are ``(R, n, 2)`` (R rings over all replicas), the
neighbour table is ``(P, K)`` over the ``P = R n`` flattened particles (see
:mod:`torchrings.neighbors`). Pair terms gather over the full table (each pair in
both rows), so every force is a row-wise sum: no scatter, no atomics, deterministic.
All functions are device- and dtype-agnostic and free of host synchronisation.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from .neighbors import radius_table, replica_offsets, ring_of
from .observables import ring_areas
from .params import PER_REPLICA_KEYS, ModelParams, check_replicas
from .state import RingState

#: Coordinate of the sentinel particle that pads the neighbour table (far away).
SENTINEL_COORD = 1.0e6


# ---------------------------------------------------------------------- coefficients
@dataclass
class Coefficients:
    """Numerical constants of the step: the shared parameters and per-replica tensors.

    Every parameter shared by all replicas (and the derived ``A0``, ``R0``, ...) reads
    as an attribute, ``c.eps_P``, from :attr:`params`. Per-replica tensors (``v0``,
    ``noise``, ``tension``) have a leading replica axis so that batched replicas may
    differ in Pe, Lambda, Lambda_bar and D_R.
    """

    params: ModelParams  # replica 0's (all agree outside PER_REPLICA_KEYS)
    literal_wall: bool
    v0: torch.Tensor  # (B,)
    noise: torch.Tensor  # (B,) sqrt(2 D_R dt)
    tension: torch.Tensor  # (B, 3, 3) Lambda_ab, a, b in (1, 2, M)

    def __getattr__(self, name: str):
        if name.startswith("_") or name == "params":
            raise AttributeError(name)
        if name in PER_REPLICA_KEYS:
            raise AttributeError(f"{name} may differ between replicas: use the per-replica "
                                 "tensors (v0, noise, tension)")
        return getattr(self.params, name)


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
        params=p, literal_wall=p.wall_form == "literal",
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
    rings = ring_of(P, n, table.device)
    nbr_ring = torch.div(table, n, rounding_mode="floor")
    other = (table < P) & (nbr_ring != rings[:, None])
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
    # index_select of the flat table, not padded[table] (advanced indexing is several
    # times slower on the CPU); the same values
    d = xf[:, None, :] - padded.index_select(0, table.reshape(-1)).view(*table.shape, 2)
    r = torch.sqrt((d * d).sum(-1))
    return d, r


def gather_distances(x: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """``r_ik`` ``(P, K)`` over the table alone (what the energies read), from one gather
    per coordinate plane; equal to ``gather_separations(x, table)[1]``."""
    xf = x.reshape(-1, 2)
    sentinel = xf.new_full((1,), SENTINEL_COORD)
    flat = table.reshape(-1)
    out = []
    for a in range(2):
        plane = torch.cat([xf[:, a], sentinel])
        out.append(xf[:, a, None] - plane.index_select(0, flat).view(table.shape))
    dx, dy = out
    return torch.sqrt(dx * dx + dy * dy)


def bond_vectors(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``l_i = r_i - r_{i-1}``, ``|l_i|`` and ``lhat_i`` (MODEL.md, "Energy")."""
    bond = x - torch.roll(x, 1, dims=1)
    length = torch.sqrt((bond * bond).sum(-1))
    return bond, length, bond / length[..., None]


def _row_sum(coef: torch.Tensor, d: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    """``sum_k coef_ik d_ik`` ``(R, n, 2)``: a pair force from its coefficients of ``d``."""
    return (coef[..., None] * d).sum(1).reshape(shape)


# ---------------------------------------------------------------------- geometry
class cached_property:  # noqa: N801  (named as the functools one it replaces)
    """A property computed on first use and then kept in the instance's ``__dict__``.

    ``functools.cached_property`` takes a lock on Python < 3.12, which ``torch.compile``
    cannot trace: every :class:`Geometry` property broke the compiled energies into
    separate graphs with eager code between them. This one takes no lock (a
    :class:`Geometry` lives inside one call)."""

    def __init__(self, fn: Callable) -> None:
        self.fn, self.name, self.__doc__ = fn, fn.__name__, fn.__doc__

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, obj: object, owner: type | None = None):
        if obj is None:
            return self
        value = self.fn(obj)
        obj.__dict__[self.name] = value
        return value


class Geometry:
    """What the terms read, each computed once on first use and shared.

    Attributes:
        x: positions ``(R, n, 2)`` (may require grad, for the energies).
        types, system: per-ring type in {1, 2} and replica index ``(R,)``.
        pairs: the neighbour table and its flags.
        c: the coefficients.
    """

    def __init__(self, x: torch.Tensor, types: torch.Tensor, system: torch.Tensor,
                 pairs: PairData, c: Coefficients) -> None:
        self.x, self.types, self.system, self.pairs, self.c = x, types, system, pairs, c

    @cached_property
    def bonds(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(l_i, |l_i|, lhat_i)`` of :func:`bond_vectors`."""
        return bond_vectors(self.x)

    @cached_property
    def rn(self) -> torch.Tensor:
        """Distance ``|r_i|`` of each particle from the arena centre ``(R, n)``."""
        return torch.sqrt((self.x * self.x).sum(-1))

    @cached_property
    def separations(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(d_ik, r_ik)`` over the table (:func:`gather_separations`)."""
        return gather_separations(self.x, self.pairs.table)

    @cached_property
    def distances(self) -> torch.Tensor:
        """``r_ik`` ``(P, K)`` over the table: from :attr:`separations` when they are
        computed, else by :func:`gather_distances` (cheaper; energies need no ``d_ik``)."""
        if "separations" in self.__dict__:
            return self.separations[1]
        return gather_distances(self.x, self.pairs.table)

    @cached_property
    def pair_coefficients(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Core and adhesion coefficients of ``d_ik`` (:func:`pair_magnitudes`)."""
        return pair_magnitudes(self.distances, self.pairs.other, self.c)

    @cached_property
    def tension(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(Lambda_i, n_contacts)`` (:func:`contact_tension`)."""
        return contact_tension(self.distances, self.pairs, self.rn, self.types,
                               self.system, self.c)


# ---------------------------------------------------------------------- the registry
@dataclass(frozen=True)
class Term:
    """One term of the model: its force and (if conservative) its energy.

    Attributes:
        name: the key in :func:`force_terms` and :func:`energy_terms`.
        params: the :class:`ModelParams` it reads (documentation; MODEL.md names).
        force: ``force(g)`` ``(R, n, 2)`` from a :class:`Geometry`.
        energy: ``energy(g)`` a 0-d tensor with ``force = -grad energy``, or None for a
            non-conservative term (the tension).
        pair_range: pair terms only, the parameter (attribute of :class:`ModelParams`)
            that is the term's range: the neighbour list reaches the largest
            (:func:`interaction_range`).
        same_ring: pair terms only, whether the term acts on non-bonded pairs of the
            same ring too (the step table keeps those only within the largest such
            range plus the skin: :func:`same_ring_range`).
    """

    name: str
    params: tuple[str, ...]
    force: Callable[[Geometry], torch.Tensor]
    energy: Callable[[Geometry], torch.Tensor] | None = None
    pair_range: str | None = None
    same_ring: bool = False


# -- perimeter (bonded)
def perimeter_energy(g: Geometry) -> torch.Tensor:
    """``sum eps_P/2 (|l_i|/l0 - 1)^2`` over all bonds."""
    c, length = g.c, g.bonds[1]
    return 0.5 * c.eps_P * ((length / c.l0 - 1.0) ** 2).sum()


def perimeter_force(g: Geometry) -> torch.Tensor:
    """``F_i = (eps_P/l0) [(|l_{i+1}|/l0 - 1) lhat_{i+1} - (|l_i|/l0 - 1) lhat_i]``."""
    c, (_, length, lhat) = g.c, g.bonds
    q = (length / c.l0 - 1.0)[..., None] * lhat
    return (c.eps_P / c.l0) * (torch.roll(q, -1, dims=1) - q)


PERIMETER = Term("perimeter", ("eps_P", "l0"), perimeter_force, perimeter_energy)


# -- area (per ring)
def area_energy(g: Geometry) -> torch.Tensor:
    """``sum_j eps_A/2 (A_j/A0 - 1)^2``."""
    c = g.c
    return 0.5 * c.eps_A * ((ring_areas(g.x) / c.A0 - 1.0) ** 2).sum()


def area_force(g: Geometry) -> torch.Tensor:
    """``F_i = -(eps_A/A0)(A/A0 - 1) grad_i A`` with ``dA/dx_i = (y_{i+1}-y_{i-1})/2``,
    ``dA/dy_i = (x_{i-1}-x_{i+1})/2`` (MODEL.md fixes the supplement's x/y swap)."""
    x, c = g.x, g.c
    xn = torch.roll(x, -1, dims=1)
    xp = torch.roll(x, 1, dims=1)
    area = 0.5 * (x[..., 0] * xn[..., 1] - xn[..., 0] * x[..., 1]).sum(-1)
    grad = 0.5 * torch.stack([xn[..., 1] - xp[..., 1], xp[..., 0] - xn[..., 0]], dim=-1)
    return (-(c.eps_A / c.A0) * (area / c.A0 - 1.0))[:, None, None] * grad


AREA = Term("area", ("eps_A", "n", "l0", "p0"), area_force, area_energy)


# -- core and adhesion (pairs)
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


def core_energy(g: Geometry) -> torch.Tensor:
    """``eps_c/2 (r/sigma - 1)^2`` for ``r <= sigma``, each pair once."""
    c, r = g.c, g.distances
    e = torch.where(r <= c.sigma, 0.5 * c.eps_c * (r / c.sigma - 1.0) ** 2, 0.0)
    return 0.5 * e.sum()


def core_force(g: Geometry) -> torch.Tensor:
    """``F_i = -(eps_c/sigma) sum_k (r_ik/sigma - 1) rhat_ik`` over ``r_ik <= sigma``."""
    d = g.separations[0]  # first, so that g.distances reuses its r_ik
    return _row_sum(g.pair_coefficients[0], d, g.x.shape)


CORE = Term("core", ("eps_c", "sigma"), core_force, core_energy, pair_range="sigma",
            same_ring=True)


def adhesion_energy(g: Geometry) -> torch.Tensor:
    """``eps_adh/2 (r/sigma - 1)^2`` for ``sigma < r <= l_adh``, other rings, each pair once."""
    c, r = g.c, g.distances
    mask = g.pairs.other & (r > c.sigma) & (r <= c.l_adh)
    e = torch.where(mask, 0.5 * c.eps_adh * (r / c.sigma - 1.0) ** 2, 0.0)
    return 0.5 * e.sum()


def adhesion_force(g: Geometry) -> torch.Tensor:
    """``F_i = -(eps_adh/sigma) sum_k (r_ik/sigma - 1) rhat_ik`` over other rings'
    ``sigma < r_ik <= l_adh``."""
    d = g.separations[0]  # first, so that g.distances reuses its r_ik
    return _row_sum(g.pair_coefficients[1], d, g.x.shape)


ADHESION = Term("adhesion", ("eps_adh", "sigma", "l_adh"), adhesion_force, adhesion_energy,
                pair_range="l_adh")


# -- wall (one body)
def wall_energy(g: Geometry) -> torch.Tensor:
    """``F_w sigma/2 ((|r|-R0)/sigma)^2`` for ``|r| > R0`` (``wall_form="sigma"``), or the
    paper's literal ``F_w R0/2 (|r|/R0 - 1)^2`` (``wall_form="literal"``)."""
    c = g.c
    over = torch.clamp(g.rn - c.R0, min=0.0)
    if c.literal_wall:
        return 0.5 * c.F_w * c.R0 * ((over / c.R0) ** 2).sum()
    return 0.5 * c.F_w * c.sigma * ((over / c.sigma) ** 2).sum()


def wall_force(g: Geometry) -> torch.Tensor:
    """``F_i = -F_w ((|r_i| - R0)/sigma) rhat_i`` for ``|r_i| > R0`` (or the literal
    ``-F_w (|r_i|/R0 - 1) rhat_i``); ``rhat_i`` points from the arena centre."""
    c, rn = g.c, g.rn
    over = torch.clamp(rn - c.R0, min=0.0)
    scale = c.R0 if c.literal_wall else c.sigma
    return (-(c.F_w / scale) * over / rn.clamp(min=1e-30))[..., None] * g.x


WALL = Term("wall", ("F_w", "sigma", "wall_form", "N", "phi"), wall_force, wall_energy)


# -- tension (pairs and wall, not conservative)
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


def tension_force(g: Geometry) -> torch.Tensor:
    """``F_i = Lambda_i (lhat_{i+1} - lhat_i)`` (particle-based form of the paper)."""
    lam, lhat = g.tension[0], g.bonds[2]
    return lam[..., None] * (torch.roll(lhat, -1, dims=1) - lhat)


TENSION = Term("tension", ("Lambda", "Lambda_bar", "Lambda_1M_ratio", "Lambda_2M_ratio",
                           "l_Lambda"), tension_force, pair_range="l_Lambda")


#: Every term of MODEL.md, in the order of :func:`force_terms` and of the sum
#: :func:`forces`. Register a new term here (see ``docs/adding_a_term.md``).
TERMS: tuple[Term, ...] = (PERIMETER, AREA, CORE, ADHESION, WALL, TENSION)


def conservative_terms() -> tuple[Term, ...]:
    """The terms with an energy (the keys of :func:`energy_terms`)."""
    return tuple(t for t in TERMS if t.energy is not None)


def interaction_range(params: ModelParams | Coefficients) -> float:
    """The largest range of the pair terms (``params.cutoff``, the neighbour list's
    cutoff)."""
    return max(getattr(params, t.pair_range) for t in TERMS if t.pair_range is not None)


def same_ring_range(params: ModelParams | Coefficients) -> float:
    """The largest range of the pair terms that act within a ring (``sigma``): the step
    table keeps same-ring pairs within it plus the skin."""
    return max(getattr(params, t.pair_range) for t in TERMS if t.same_ring)


# ---------------------------------------------------------------------- totals
def compute_force_terms(x: torch.Tensor, types: torch.Tensor, system: torch.Tensor,
                        pairs: PairData, c: Coefficients) -> dict[str, torch.Tensor]:
    """Every force term of :data:`TERMS`, each ``(R, n, 2)``."""
    g = Geometry(x, types, system, pairs, c)
    return {t.name: t.force(g) for t in TERMS}


def total_force(x: torch.Tensor, types: torch.Tensor, system: torch.Tensor,
                pairs: PairData, c: Coefficients) -> torch.Tensor:
    """Sum of all force terms ``(R, n, 2)``, in the order of :data:`TERMS`."""
    g = Geometry(x, types, system, pairs, c)
    total = None
    for t in TERMS:
        f = t.force(g)
        total = f if total is None else total + f
    return total


def compute_energy_terms(x: torch.Tensor, pairs: PairData, c: Coefficients,
                         types: torch.Tensor | None = None,
                         system: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Every conservative energy of :data:`TERMS` as a 0-d tensor (differentiable in
    ``x``)."""
    g = Geometry(x, types, system, pairs, c)
    return {t.name: t.energy(g) for t in TERMS if t.energy is not None}


# ---------------------------------------------------------------------- public API
def _setup(state: RingState, params: ModelParams | Sequence[ModelParams],
           pairs: PairData | None) -> tuple[PairData, Coefficients]:
    c = coefficients(params, state.n_systems, state.device, state.dtype)
    if pairs is None:
        pairs = build_pairs(state, interaction_range(c))
    return pairs, c


def force_terms(state: RingState, params: ModelParams | Sequence[ModelParams],
                pairs: PairData | None = None) -> dict[str, torch.Tensor]:
    """Per-term forces of ``state`` (one key per term of :data:`TERMS`: ``perimeter,
    area, core, adhesion, wall, tension``), each ``(R, n, 2)``. Builds the neighbour
    pairs if not given."""
    pairs, c = _setup(state, params, pairs)
    return compute_force_terms(state.positions, state.types, state.system, pairs, c)


def forces(state: RingState, params: ModelParams | Sequence[ModelParams],
           pairs: PairData | None = None) -> torch.Tensor:
    """Total force on every particle ``(R, n, 2)``: the sum of :func:`force_terms`."""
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
    return compute_energy_terms(x, pairs, c, state.types, state.system)


def tension_contacts(state: RingState, params: ModelParams | Sequence[ModelParams],
                     pairs: PairData | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """``(Lambda_i, n_contacts)``, both ``(R, n)`` (wall counted as one contact)."""
    pairs, c = _setup(state, params, pairs)
    return Geometry(state.positions, state.types, state.system, pairs, c).tension


# ---------------------------------------------------------------------- moved names
_MOVED = {
    **dict.fromkeys(("StepPairs", "step_pairs", "choose_capacity", "overflow_columns",
                     "unpack_slots", "INDEX_BITS", "INDEX_MASK", "CODE_SAME", "CODE_TYPE1",
                     "CODE_TYPE2"), "step_table"),
    **dict.fromkeys(("EAGER_BLOCK", "StepConstants", "step_constants", "pair_block",
                     "step_force_planes", "step_force"), "kernels"),
}


def __getattr__(name: str):  # the step's layers lived here before (issue 18)
    if name in _MOVED:
        import importlib

        return getattr(importlib.import_module(f".{_MOVED[name]}", __package__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
