"""torchrings: active deformable rings in PyTorch (MODEL.md).

The data's path: :mod:`params` (ModelParams) -> :mod:`state` (RingState, init_state)
-> :mod:`neighbors` (cell list, Verlet list and its rebuild policy) -> :mod:`forces`
(the registry of terms: energies, forces, public API) -> :mod:`step_table` (the step's
neighbour table) -> :mod:`kernels` (the step's fused force) -> :mod:`integrate`
(Euler-Maruyama) -> :mod:`simulation` (Simulation) -> :mod:`observables` -> writers
(:mod:`run`).
"""

from __future__ import annotations

# first: in the runner's process this catches the stop signals before torch is imported
from . import stopsignals as _stopsignals  # noqa: F401, I001
from .forces import energy_terms, force_terms, forces, tension_contacts
from .observables import observables, observables_per_replica
from .params import ModelParams
from .simulation import Simulation
from .state import RingState, init_state, stack_replicas

__version__ = "0.1.0"

__all__ = [
    "ModelParams", "RingState", "Simulation", "energy_terms", "force_terms", "forces",
    "init_state", "observables", "observables_per_replica", "read_trajectory",
    "stack_replicas", "tension_contacts", "__version__",
]


def __getattr__(name: str):  # lazy: pulls in h5py
    if name == "read_trajectory":
        from .io.reader import read_trajectory
        return read_trajectory
    raise AttributeError(f"module 'torchrings' has no attribute {name!r}")
