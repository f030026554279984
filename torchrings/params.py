"""Model parameters of MODEL.md, validated when set.

Every symbol of MODEL.md appears under its MODEL.md name. Energies that the paper
quotes as ratios to ``eps_P`` default to that ratio times ``eps_P`` (MODEL.md,
"Units"): ``eps_c = eps_P``, ``eps_A = 35 eps_P``, ``eps_adh = 5e-4 eps_P``,
``F_w = eps_P / sigma``. Give them explicitly to override.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, Literal

import torch

WALL_FORMS = ("sigma", "literal")

#: Ratios to eps_P used when an energy is not given (MODEL.md, "Parameters").
EPS_RATIOS = {"eps_c": 1.0, "eps_A": 35.0, "eps_adh": 5e-4}
#: Energies that default (None) to their ratio to eps_P.
OPTIONAL_ENERGIES = (*EPS_RATIOS, "F_w")


@dataclass(frozen=True)
class ModelParams:
    """All parameters of the active-ring model (MODEL.md).

    Defaults are MODEL.md's values. ``eps_P = 10`` and ``Lambda_bar = 1.0``
    (``Lambda_bar/eps_P = 0.1``) are MODEL.md's calibration starting point from
    reference runs (MODEL.md, "Calibrating eps_P and Lambda_bar"), kept after our sweep
    (eps_P = 1, 3, 10; ratios 0.01-0.3) and the N = 1000 Fig. 2 run: evidence and its
    limits in ``experiments/README.md`` ("Calibrating", "Figures 2-4").

    Attributes:
        N: number of rings (>= 2).
        n: particles per ring (>= 3).
        f: fraction of type-1 (red, minority) rings, in (0, 1).
        Pe: Peclet number; the self-propulsion speed is ``v0 = Pe * sigma * D_R``.
        Lambda: differential contraction ratio ``Lambda_12 / Lambda_bar``.
        Lambda_bar: absolute line-tension scale ``Lambda_11 = Lambda_22``.
        eps_P: perimeter (bond) stiffness.
        eps_A: area stiffness (default ``35 eps_P``).
        eps_c: core repulsion (default ``eps_P``).
        eps_adh: adhesion strength (default ``5e-4 eps_P``).
        F_w: wall force scale (default ``eps_P / sigma``).
        l0: rest bond length.
        sigma: particle diameter.
        l_adh: adhesion range.
        l_Lambda: contact range for the line tension.
        phi: packing fraction fixing the arena radius R0.
        p0: target shape index ``P0/sqrt(A0)``.
        dt: time step (in tau_R).
        D_R: rotational diffusion coefficient.
        mu: mobility.
        Lambda_1M_ratio: ``Lambda_1M / Lambda_bar`` (paper: 12).
        Lambda_2M_ratio: ``Lambda_2M / Lambda_bar`` (paper: 0).
        wall_form: ``"sigma"`` (MODEL.md default, ``F = -F_w (|r|-R0)/sigma``) or
            ``"literal"`` (the paper's ``F = -F_w (|r|/R0 - 1)``).
    """

    N: int = 500
    n: int = 10
    f: float = 0.3
    Pe: float = 0.4
    Lambda: float = 1.0
    Lambda_bar: float = 1.0
    eps_P: float = 10.0
    eps_A: float | None = None
    eps_c: float | None = None
    eps_adh: float | None = None
    F_w: float | None = None
    l0: float = 1.0
    sigma: float = 1.0
    l_adh: float = 1.5
    l_Lambda: float = 1.5
    phi: float = 0.895
    p0: float = 4.0
    dt: float = 0.01
    D_R: float = 1.0
    mu: float = 1.0
    Lambda_1M_ratio: float = 12.0
    Lambda_2M_ratio: float = 0.0
    wall_form: Literal["sigma", "literal"] = "sigma"

    def __post_init__(self) -> None:
        self._coerce()
        for name in ("eps_P", "sigma"):  # the derived defaults divide/scale by these
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"ModelParams.{name} = {value!r} is invalid: allowed range "
                                 f"is {name} > 0 (finite)")
        for key, ratio in EPS_RATIOS.items():
            if getattr(self, key) is None:
                object.__setattr__(self, key, ratio * self.eps_P)
        if self.F_w is None:
            object.__setattr__(self, "F_w", self.eps_P / self.sigma)
        self._validate()

    def _coerce(self) -> None:
        """Numbers as float (ints exactly as int); anything else raises naming the field."""
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("N", "n"):
                if isinstance(value, bool) or not isinstance(value, int):
                    raise ValueError(f"ModelParams.{f.name} = {value!r} must be an integer")
            elif f.name == "wall_form":
                continue
            elif value is None and f.name in OPTIONAL_ENERGIES:
                continue
            else:
                if isinstance(value, (bool, str)) or not isinstance(value, (int, float)):
                    raise ValueError(f"ModelParams.{f.name} = {value!r} must be a number")
                object.__setattr__(self, f.name, float(value))

    # ------------------------------------------------------------------ validation
    def _validate(self) -> None:
        def need(name: str, ok: bool, allowed: str) -> None:
            if not ok:
                raise ValueError(
                    f"ModelParams.{name} = {getattr(self, name)!r} is invalid: "
                    f"allowed range is {allowed}"
                )

        need("N", self.N >= 2, "N >= 2")
        need("n", self.n >= 3, "n >= 3")
        need("f", 0.0 < self.f < 1.0, "0 < f < 1")
        need("wall_form", self.wall_form in WALL_FORMS, f"one of {WALL_FORMS}")
        for name in ("Pe", "Lambda", "Lambda_bar", "eps_P", "eps_A", "eps_c", "eps_adh",
                     "F_w", "Lambda_1M_ratio", "Lambda_2M_ratio"):
            value = float(getattr(self, name))
            need(name, math.isfinite(value) and value >= 0.0, f"{name} >= 0 (finite)")
        for name in ("l0", "sigma", "phi", "p0", "dt", "D_R", "mu"):
            value = float(getattr(self, name))
            need(name, math.isfinite(value) and value > 0.0, f"{name} > 0 (finite)")
        need("phi", self.phi < 1.0, "0 < phi < 1")
        need("l_adh", self.l_adh >= self.sigma, "l_adh >= sigma")
        need("l_Lambda", self.l_Lambda > 0.0, "l_Lambda > 0")
        need("f", 1 <= round(self.f * self.N) <= self.N - 1,
             "a value giving 1 <= round(f*N) <= N-1 rings of type 1")

    # ------------------------------------------------------------------ derived
    @property
    def P0(self) -> float:
        """Target perimeter ``P0 = n l0``."""
        return self.n * self.l0

    @property
    def A0(self) -> float:
        """Target area ``A0 = (n l0 / p0)^2`` (6.25 for the defaults)."""
        return (self.n * self.l0 / self.p0) ** 2

    @property
    def A_r(self) -> float:
        """Ring area including half-particles ``A0 + n pi sigma^2 / 8``."""
        return self.A0 + self.n * math.pi * self.sigma**2 / 8.0

    @property
    def R0(self) -> float:
        """Arena radius ``sqrt(N A_r / (pi phi))``."""
        return math.sqrt(self.N * self.A_r / (math.pi * self.phi))

    @property
    def v0(self) -> float:
        """Self-propulsion speed ``v0 = Pe sigma D_R`` (MODEL.md, "Units")."""
        return self.Pe * self.sigma * self.D_R

    @property
    def N1(self) -> int:
        """Number of type-1 rings, ``round(f N)``."""
        return int(round(self.f * self.N))

    @property
    def cutoff(self) -> float:
        """Largest interaction range of the pair terms (``max(sigma, l_adh, l_Lambda)``),
        read from the terms' registry (:func:`torchrings.forces.interaction_range`)."""
        from .forces import interaction_range  # forces imports this module

        return interaction_range(self)

    def tension_matrix(self) -> list[list[float]]:
        """Line tensions ``Lambda_ab``, a, b in (1, 2, M) (MODEL.md, "Differential line tension").

        ``Lambda_11 = Lambda_22 = Lambda_bar``, ``Lambda_12 = Lambda_21 = Lambda Lambda_bar``,
        ``Lambda_1M = 12 Lambda_bar``, ``Lambda_2M = 0``. Row/column 0, 1, 2 = type 1, 2, M.
        """
        lb = self.Lambda_bar
        l12 = self.Lambda * lb
        l1m = self.Lambda_1M_ratio * lb
        l2m = self.Lambda_2M_ratio * lb
        return [[lb, l12, l1m], [l12, lb, l2m], [l1m, l2m, 0.0]]

    # ------------------------------------------------------------------ helpers
    def replace(self, **changes: Any) -> ModelParams:
        """A copy with some values changed (validated again).

        Derived energies left at their default ratio follow a changed ``eps_P``.
        """
        values = self.to_dict()
        if "eps_P" in changes:
            for key, ratio in EPS_RATIOS.items():
                if key not in changes and values[key] == ratio * self.eps_P:
                    values[key] = None
            if "F_w" not in changes and values["F_w"] == self.eps_P / self.sigma:
                values["F_w"] = None
        values.update(changes)
        return ModelParams(**values)

    def to_dict(self) -> dict[str, Any]:
        """All parameters (resolved) as a plain dict."""
        return asdict(self)

    @classmethod
    def field_names(cls) -> list[str]:
        return [f.name for f in fields(cls)]

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> ModelParams:
        """Build from a mapping, rejecting unknown keys by name."""
        unknown = sorted(set(values) - set(cls.field_names()))
        if unknown:
            raise ValueError(f"unknown model parameter(s): {', '.join(unknown)}")
        return cls(**values)


#: Parameters that may differ between batched replicas; all others must agree.
PER_REPLICA_KEYS = ("Pe", "Lambda", "Lambda_bar", "Lambda_1M_ratio", "Lambda_2M_ratio", "D_R")


def check_replicas(params: list[ModelParams]) -> None:
    """Raise if batched replicas differ in a parameter outside ``PER_REPLICA_KEYS``."""
    first = params[0]
    for k, p in enumerate(params[1:], start=1):
        for key in ModelParams.field_names():
            if key not in PER_REPLICA_KEYS and getattr(p, key) != getattr(first, key):
                raise ValueError(
                    f"replica {k} has {key} = {getattr(p, key)!r} but replica 0 has "
                    f"{getattr(first, key)!r}: batched replicas may differ only in "
                    f"{', '.join(PER_REPLICA_KEYS)}"
                )


def default_dtype(dtype: torch.dtype | str | None) -> torch.dtype:
    """Resolve a dtype given as torch dtype or name ("float32", "float64")."""
    if dtype is None:
        return torch.float64
    if isinstance(dtype, torch.dtype):
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype = {dtype} is invalid: allowed are float32, float64")
        return dtype
    names = {"float32": torch.float32, "float64": torch.float64,
             "float": torch.float32, "double": torch.float64}
    if dtype not in names:
        raise ValueError(f"dtype = {dtype!r} is invalid: allowed are float32, float64")
    return names[dtype]
