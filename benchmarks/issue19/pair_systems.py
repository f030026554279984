"""The bench's replica pair, 16 x 500 rings and one system of 8000 (the same 80,000
particles), as the benchmark makes them: ``torchrings.bench.equilibrate`` (1000 eager
steps from ``mixed``), then compiled float32 at the engine's default skin, 80 steps to
compile and settle. Shared by ``bench_pair_alternating.py`` and
``replica_build_pieces.py``."""

import tempfile
from pathlib import Path

import torch

from torchrings import bench
from torchrings.params import ModelParams
from torchrings.simulation import DEFAULT_SKIN, Simulation
from torchrings.state import RingState


def pair_systems() -> dict[str, Simulation]:
    """``{"16 x 500": ..., "8000": ...}``, settled compiled simulations."""
    sims = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, N, B in (("16 x 500", 500, 16), ("8000", 8000, 1)):
            path = Path(tmp) / f"eq_{N}_{B}.pt"
            bench.equilibrate(N, B, 1000, 0, None, path)
            state = RingState.from_state_dict(torch.load(path, weights_only=True))
            sim = Simulation(ModelParams(N=N, **bench.BENCH_MODEL), state, seed=1,
                             skin=DEFAULT_SKIN, compile=True)
            sim.run(80)  # compile, settle
            sims[name] = sim
    return sims
