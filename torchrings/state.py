"""Ring state: positions, polarities, types, replica index, step counter.

One ``RingState`` holds ``B >= 1`` independent systems (replicas) of ``N`` rings
each, flattened along the ring axis (TorchSim-style): per-particle fields have
shape ``(B*N, n, ...)``, per-ring fields ``(B*N,)``, and ``system`` maps each ring to
its replica. For one system (``B = 1``) ``positions`` is MODEL.md's ``(N, n, 2)``.
Every replica has its own arena centred at the origin; replicas never interact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np
import torch

from .params import ModelParams, default_dtype

INIT_MODES = ("mixed", "segregated")


@dataclass
class RingState:
    """State of ``n_systems`` replicas of ``N`` rings.

    Attributes:
        positions: ``(B*N, n, 2)`` particle positions, each ring counter-clockwise.
        theta: ``(B*N,)`` polarity angles.
        types: ``(B*N,)`` int64 ring types in {1, 2}.
        system: ``(B*N,)`` int64 replica index of each ring.
        step: integration step counter (time ``t = step * dt``).
        n_systems: number of replicas ``B``.
    """

    positions: torch.Tensor
    theta: torch.Tensor
    types: torch.Tensor
    system: torch.Tensor
    step: int = 0
    n_systems: int = 1

    def __post_init__(self) -> None:
        """Check the layout (shapes only: no host sync, no copy)."""
        pos = self.positions
        if pos.dim() != 3 or pos.shape[-1] != 2:
            raise ValueError(f"RingState.positions has shape {tuple(pos.shape)}: expected "
                             "(rings, particles per ring, 2)")
        R = pos.shape[0]
        for name in RING_FIELDS:
            shape = tuple(getattr(self, name).shape)
            if shape != (R,):
                raise ValueError(f"RingState.{name} has shape {shape}: expected ({R},), one "
                                 "per ring of positions")
        if self.n_systems < 1 or R % self.n_systems:
            raise ValueError(f"RingState.n_systems = {self.n_systems} does not divide the "
                             f"{R} rings")

    def tensors(self) -> dict[str, torch.Tensor]:
        """The tensor fields by name (``positions``, then the per-ring ones)."""
        return {name: getattr(self, name) for name in TENSOR_FIELDS}

    # -------------------------------------------------------------- shape info
    @property
    def n_rings(self) -> int:
        """Total rings over all replicas (``B*N``)."""
        return self.positions.shape[0]

    @property
    def rings_per_system(self) -> int:
        return self.n_rings // self.n_systems

    @property
    def n_per_ring(self) -> int:
        return self.positions.shape[1]

    @property
    def n_particles(self) -> int:
        return self.positions.shape[0] * self.positions.shape[1]

    @property
    def device(self) -> torch.device:
        return self.positions.device

    @property
    def dtype(self) -> torch.dtype:
        return self.positions.dtype

    def time(self, dt: float) -> float:
        """Simulation time ``step * dt``."""
        return self.step * dt

    def to(self, device: str | torch.device | None = None,
           dtype: torch.dtype | str | None = None) -> RingState:
        """A copy on another device and/or floating dtype."""
        dt = default_dtype(dtype) if dtype is not None else self.dtype
        return replace(self, **{
            name: v.to(device=device, dtype=dt) if name in FLOAT_FIELDS else v.to(device=device)
            for name, v in self.tensors().items()})

    def clone(self) -> RingState:
        return replace(self, **{name: v.clone() for name, v in self.tensors().items()})

    def replica(self, b: int) -> RingState:
        """Replica ``b`` as a single-system state (a copy)."""
        if not 0 <= b < self.n_systems:
            raise ValueError(f"replica index {b} outside 0..{self.n_systems - 1}")
        sl = slice(b * self.rings_per_system, (b + 1) * self.rings_per_system)
        parts = {name: v[sl].clone() for name, v in self.tensors().items()}
        parts["system"] = torch.zeros_like(self.system[sl])
        return replace(self, **parts, n_systems=1)

    # -------------------------------------------------------------- persistence
    def state_dict(self) -> dict[str, object]:
        """Tensors and counters, loadable with ``torch.load(weights_only=True)``."""
        return {**self.tensors(), "step": int(self.step), "n_systems": int(self.n_systems)}

    @classmethod
    def from_state_dict(cls, d: dict[str, object]) -> RingState:
        return cls(**{name: d[name] for name in TENSOR_FIELDS}, step=int(d["step"]),
                   n_systems=int(d["n_systems"]))


#: The fields of :class:`RingState` that are tensors, positions first; ``RING_FIELDS``
#: hold one value per ring, ``FLOAT_FIELDS`` follow the state's dtype.
TENSOR_FIELDS = tuple(f.name for f in fields(RingState) if f.type == "torch.Tensor")
RING_FIELDS = TENSOR_FIELDS[1:]
FLOAT_FIELDS = ("positions", "theta")


def stack_replicas(states: list[RingState]) -> RingState:
    """Batch single-system states (same N, n) into one ``RingState``."""
    if not states:
        raise ValueError("stack_replicas needs at least one state")
    shapes = {tuple(s.positions.shape) for s in states}
    if len(shapes) != 1:
        raise ValueError(f"replicas must have equal shapes, got {sorted(shapes)}")
    steps = {s.step for s in states}
    if len(steps) != 1:
        raise ValueError(f"replicas must be at the same step, got {sorted(steps)}")
    parts = {name: torch.cat([getattr(s, name) for s in states]) for name in TENSOR_FIELDS}
    parts["system"] = torch.cat([torch.full_like(s.system, b) for b, s in enumerate(states)])
    return RingState(**parts, step=states[0].step, n_systems=len(states))


# ------------------------------------------------------------------ initial states
def lattice_spacing(params: ModelParams) -> float:
    """Hexagonal lattice spacing ``sqrt(2 A_r / (phi sqrt 3))`` (MODEL.md, "Initial conditions")."""
    return math.sqrt(2.0 * params.A_r / (params.phi * math.sqrt(3.0)))


def hex_sites(params: ModelParams) -> np.ndarray:
    """The N hexagonal-lattice sites nearest the arena centre, nearest first (``(N, 2)``).

    Ties in distance are broken by angle so that the set is deterministic.
    """
    a = lattice_spacing(params)
    # the index range |i|, |j| <= m is a rhombus whose inscribed circle has radius
    # m a sqrt(3)/2: it must contain the disk of radius R0 (and a margin)
    m = int(math.ceil(2.0 * params.R0 / (math.sqrt(3.0) * a))) + 3
    i, j = np.meshgrid(np.arange(-m, m + 1), np.arange(-m, m + 1), indexing="ij")
    x = a * (i + 0.5 * j)
    y = a * (math.sqrt(3.0) / 2.0) * j
    pts = np.stack([x.ravel(), y.ravel()], axis=1)
    order = nearest_first(pts)
    if order.size < params.N:  # pragma: no cover - m is generous
        raise RuntimeError("lattice too small")
    return pts[order[: params.N]]


def nearest_first(points: np.ndarray) -> np.ndarray:
    """Permutation ordering ``(K, 2)`` points by distance from the origin, ties broken by
    angle (both rounded to 1e-9, so that the order is deterministic)."""
    r = np.round(np.hypot(points[:, 0], points[:, 1]), 9)
    ang = np.round(np.mod(np.arctan2(points[:, 1], points[:, 0]), 2 * np.pi), 9)
    return np.lexsort((ang, r))


def regular_ring(params: ModelParams) -> np.ndarray:
    """Counter-clockwise regular n-gon of area A0 centred at the origin (``(n, 2)``)."""
    n = params.n
    rho = math.sqrt(2.0 * params.A0 / (n * math.sin(2.0 * math.pi / n)))
    phi = 2.0 * math.pi * np.arange(n) / n
    return rho * np.stack([np.cos(phi), np.sin(phi)], axis=1)


def _init_one(params: ModelParams, mode: str, seed: int) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    sites = hex_sites(params)
    ring = regular_ring(params)
    rot = rng.uniform(0.0, 2.0 * np.pi, size=params.N)
    c, s = np.cos(rot), np.sin(rot)
    rx = c[:, None] * ring[None, :, 0] - s[:, None] * ring[None, :, 1]
    ry = s[:, None] * ring[None, :, 0] + c[:, None] * ring[None, :, 1]
    pos = np.stack([rx, ry], axis=2) + sites[:, None, :]
    types = np.full(params.N, 2, dtype=np.int64)
    if mode == "mixed":
        types[rng.permutation(params.N)[: params.N1]] = 1
    else:  # segregated: sites are sorted by distance, nearest first
        types[: params.N1] = 1
    theta = rng.uniform(0.0, 2.0 * np.pi, size=params.N)
    # number the rings row by row of the lattice (a relabelling: the configuration and
    # every observable are unchanged), so that rings near in space are near in memory,
    # like the cell-sorted order of the neighbour search
    perm = spatial_order(sites, lattice_spacing(params))
    return pos[perm], theta[perm], types[perm]


def spatial_order(sites: np.ndarray, a: float) -> np.ndarray:
    """Permutation sorting lattice ``sites`` by lattice row (``y``), then by ``x``."""
    row = np.round(sites[:, 1] / (a * math.sqrt(3.0) / 2.0)).astype(np.int64)
    return np.lexsort((sites[:, 0], row))


def init_state(params: ModelParams, mode: str = "mixed", seed: int | list[int] = 0,
               device: str | torch.device = "cpu",
               dtype: torch.dtype | str = torch.float64,
               replicas: int | None = None) -> RingState:
    """Initial state of MODEL.md ("Initial conditions"), reproducible from ``seed``.

    ``mixed``: rings on the N hexagonal sites nearest the centre, each a randomly
    rotated regular n-gon of area A0, exactly ``round(f N)`` type-1 rings at random
    sites, uniform random polarity. ``segregated``: the same with the type-1 rings on
    the sites nearest the centre. Rings are numbered row by row of the lattice
    (:func:`spatial_order`), for memory locality.

    ``seed`` may be a list of seeds, one per replica; ``replicas=B`` with an int seed
    uses seeds ``seed, seed+1, ..., seed+B-1``. The state is drawn on the CPU in
    float64 and then moved, so it is the same on every device.
    """
    if mode not in INIT_MODES:
        raise ValueError(f"init mode = {mode!r} is invalid: allowed are {INIT_MODES}")
    if isinstance(seed, (list, tuple)):
        seeds = [int(s) for s in seed]
        if replicas is not None and replicas != len(seeds):
            raise ValueError(f"replicas = {replicas} but {len(seeds)} seeds given")
    else:
        b = 1 if replicas is None else int(replicas)
        if b < 1:
            raise ValueError(f"replicas = {replicas} is invalid: allowed range is >= 1")
        seeds = [int(seed) + k for k in range(b)]
    dt = default_dtype(dtype)
    states = []
    for s in seeds:
        pos, theta, types = _init_one(params, mode, s)
        states.append(RingState(
            positions=torch.as_tensor(pos, dtype=torch.float64).to(device=device, dtype=dt),
            theta=torch.as_tensor(theta, dtype=torch.float64).to(device=device, dtype=dt),
            types=torch.as_tensor(types).to(device=device),
            system=torch.zeros(params.N, dtype=torch.int64, device=device)))
    return stack_replicas(states)
